//! The node graph a deploy manifest describes, as the `react` CLI and the conductor use it:
//!
//! - [`manifest`]: the manifest file (hosts, nodes, bus, supervision), checked field by
//!   field before anything starts;
//! - [`rigs`]: a `[rigs]` section's nodes repeated per rig;
//! - [`groups`]: nodes that run as tasks of one process (`process = "..."`);
//! - [`access`]: the authenticated bus's identities and rights, derived from the graph;
//! - [`supervisor`]: `react up`, this host's nodes as supervised child processes.

pub mod access;
pub mod groups;
pub mod manifest;
pub mod rigs;
pub mod supervisor;

pub use groups::GROUPABLE_BINS;
pub use manifest::RestartPolicy;
