//! The Foxglove bridge: a node that serves the bus to Foxglove (or Lichtblick ≥ 1.22, which
//! speaks the SDK's `foxglove.sdk.v1` subprotocol) over the official `foxglove` crate's
//! WebSocket server.
//!
//! Every key under the configured expression (default `react/**`) becomes a channel named
//! by the key, JSON-encoded, with its message type's JSON Schema (`$ref`s inlined, so
//! viewers that do not resolve references decode it too). Payloads are decoded with the
//! topic's type as `react tap` does; one that does not decode is counted and not sent.
//! Derived channels carry what a plot panel needs directly, per rig
//! ([`react_messages::live`]): `derived/<rig>/aero` (CoP_z, C_d, the flaps' C_P, mean base Cp, drag
//! and its 0.6 s mean, the frame's bus latency), `derived/<rig>/aero_10hz` (10-frame means
//! for slow links), `derived/<rig>/taps` (the base Cp as rows × columns) and
//! `derived/<rig>/controller` (who commands the flaps: controller, policy version, u_s,
//! u_a).
//!
//! The bus is never slowed: the subscription's queue is bounded (overflow is dropped and
//! counted in this node's NodeStats), and the server keeps a bounded backlog per client,
//! dropping a slow client's oldest messages.
//!
//! [`client`] is a minimal client of the protocol, for tests and health checks.
//!
//! Depends on react-messages and react-runtime. Never on tch.

pub mod client;
pub mod node;

pub use node::{run, FoxgloveConfig};
