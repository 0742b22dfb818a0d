//! The PIV trigger: acquisition bursts aligned with the data stream, as the lab's LabVIEW
//! host does when acquisition starts. A `react/<rig>/piv/command` (PivCommand: N frames at
//! R Hz, B bursts, interval) or the Start of a configured scenario phase starts a
//! [`schedule::Schedule`]; each burst fires at a rig tick (the first at the next frame) and
//! is announced on `react/<rig>/piv/trigger` with that tick's seq. Backends: `bus` (the
//! simulator answers with synthetic PivFrames) or `tcp`, a delay generator reached with a
//! line command (`*TRG`, confirmed with `*OPC?`, both configurable) under a timeout; a
//! burst the instrument did not take is logged as NOT triggered, counted (`rejected`) and
//! not announced.
//!
//! Depends on react-messages and react-runtime. Never on tch.

pub mod backend;
pub mod node;
pub mod schedule;

pub use node::{run, PivTriggerConfig};
