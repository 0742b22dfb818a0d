//! One row of an in-process evaluation (`react-learner evaluate`), as its JSON holds it and
//! `react reproduce` reads it back.

use serde::{Deserialize, Serialize};

use crate::actuation::{ActuationSummary, StateActionMap};
use crate::metrics::Summary;

/// One controller at one speed, over its repeats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRow {
    /// The policy's label, or the baseline's role in `tuned.toml`.
    pub role: String,
    /// `policy` or the baseline's controller.
    pub controller: String,
    /// The checkpoint, or the baseline's parameters.
    pub source: String,
    /// Free-stream speed, m/s.
    pub u_mps: f64,
    /// The report's conventions: ΔD negative = less drag, ΔP positive = recovery.
    pub summary: Summary,
    /// What the controller did with the flaps.
    pub actuation: ActuationSummary,
    /// Over every run of the row together.
    pub state_action: Option<StateActionMap>,
    /// Ticks at which the controller gave no finite action (neutral was held instead).
    pub neutral_ticks: usize,
}
