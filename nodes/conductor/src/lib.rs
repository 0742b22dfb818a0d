//! The experiment engine behind `react run` and `react report`:
//!
//! - [`scenario`]: scenario files (one protocol each), checked before anything starts;
//! - [`plan`]: a scenario expanded into phases, and the phase log a run leaves;
//! - [`derive`]: the deploy manifest a run actually starts, on the nodes' typed configs;
//! - [`run`]: the conductor, which starts the graph and drives the phases on rig ticks,
//!   every rig of the graph at once (its driver module: one rig through the phases);
//! - [`report`]: the benchmark tables and figures of a run folder.

pub mod derive;
mod driver;
pub mod plan;
pub mod progress;
pub mod report;
pub mod run;
pub mod scenario;

pub use run::{run, RunOptions};
