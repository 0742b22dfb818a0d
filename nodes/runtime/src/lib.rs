//! The bus runtime of REACT-rs: the only crate that touches zenoh.
//!
//! A node is a process that opens a [`Bus`], declares a liveliness token
//! (`react/@alive/<node>`), publishes its [`NodeStats`](react_messages::NodeStats) at 1 Hz
//! and stops on SIGINT/SIGTERM with a bounded drain and an explicit session close. The
//! [`Node`] type does all of that; [`run_node`] wraps it for a four-line `main.rs`.
//!
//! [`Bus`] has two backends with one interface: zenoh ([`Bus::open`]) and in-memory
//! ([`Bus::memory`]), so node logic is tested by feeding messages into its `run` function
//! with no network. Publishers and subscribers are typed over the one codec of
//! `react-messages`; a payload that does not decode is counted and logged, never fatal.
//!
//! Depends on: react-messages, zenoh, tokio, tracing. Never on tch.

mod access;
mod args;
mod bus;
mod certs;
mod config;
pub mod denials;
mod error;
pub mod estop;
mod memory;
mod node;
mod ratelimit;
mod shutdown;
mod stats;
mod telemetry;
mod tool;

pub use access::{ensure_identities, missing_identities, write_policy, Proof, Rights, PASSWORDS_FILE, POLICY_FILE};
pub use args::{free_loopback_endpoint, validate_endpoint, BusArgs, Mode, NodeArgs, DEFAULT_ENDPOINT};
pub use bus::{
    AliveToken, Bus, IncomingQuery, Outbox, Publisher, Queryable, RawSample, RawSubscriber, Received, Reply,
    SubscribeOptions, Subscriber,
};
pub use certs::{ensure_certificates, missing_certificates, CERTS_DIR, VALID_YEARS};
pub use config::{load_config, rig_list, ConfigError, FieldError, NodeConfig};
pub use denials::{Denial, DenialCounter};
pub use error::RuntimeError;
pub use node::{open_bus, run_node, start_config, start_runtime, Node, DEFAULT_DRAIN};
pub use ratelimit::RateLimited;
pub use shutdown::Shutdown;
pub use stats::{LatencyWindow, StatsRecorder};
pub use telemetry::init_tracing;
pub use tool::{block_on_tool, build_runtime, exit_status};

/// Result type of this crate.
pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;
