//! The logger: records every topic (default `react/**`) of a run to MCAP with
//! [`react_recording`], off the receive path. Chunks are flushed at least every
//! `flush_ms` (500 ms), so SIGKILL loses at most that; a clean shutdown writes the summary.
//! The run's metadata: run name, start, software, host, keys, the deploy manifest (the one
//! `react up` started, via `REACT_MANIFEST`), the simulators' seed and speed, and every
//! policy release as it happens (version, hash). If the writer falls behind, the backlog
//! is logged; a message that cannot be queued is counted in NodeStats `dropped` and logged
//! as NOT recorded: never silently.
//!
//! Depends on react-messages, react-recording, react-runtime. Never on tch.

pub mod bench;
pub mod node;

pub use node::{run, LoggerConfig};
