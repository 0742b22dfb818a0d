//! The sensor bridge: the lab PXI's observation datagrams (720 bytes, 90 big-endian
//! doubles, PXI_PROTOCOL.md) in, `react/<rig>/sensors` out, so that a tunnel run and a
//! simulated run look the same to every other node.
//!
//! It stamps `seq` (its own counter, strictly increasing) and `t_ns` (host clock at
//! receipt) and U, ρ, ν from its config or from `react/<rig>/tunnel/flow`. A datagram of
//! the wrong size or with NaN/inf in a used channel is dropped and counted in NodeStats
//! `decode_errors`; one from a sender outside `allow_from` in `rejected`; a silence longer
//! than 1.5 PXI periods is a gap whose missing ticks are counted in `deadline_misses`.
//! All are logged with the sender's address, at most once a second. The stream goes on.
//!
//! Depends on react-messages and react-runtime. Never on tch.

pub mod channels;
pub mod node;

pub use channels::{ChannelMap, Channels, DatagramError, Flow};
pub use node::{run, FlowConfig, FlowSource, SensorBridgeConfig};
