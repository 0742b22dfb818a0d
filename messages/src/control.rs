//! Experiment control: controller selection, episode phases, e-stop, simulator control.

use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codec::Message;

/// Selects the controller the policy server runs (conductor → policy server).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ControlMode {
    pub t_ns: u64,
    /// Controller name: `neutral`, `proportional`, `filtered`, `loop-shaped`, `replay`, `policy`.
    pub controller: String,
    /// For `policy`: evaluate tanh(mean) instead of sampling.
    #[serde(default)]
    pub deterministic: bool,
    /// Controller parameters by name (gains, corners, ...); meaning is the controller's.
    #[serde(default)]
    pub params: BTreeMap<String, f64>,
    /// For `replay`: the command file to play, on the policy server's machine (empty: the
    /// server's configured default).
    #[serde(default)]
    pub source: String,
}

impl Message for ControlMode {
    const TYPE_NAME: &'static str = "ControlMode";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        if self.controller.trim().is_empty() {
            return Err("controller must not be empty".into());
        }
        if let Some((k, v)) = self.params.iter().find(|(_, v)| !v.is_finite()) {
            return Err(format!("params.{k} must be finite, got {v}"));
        }
        Ok(())
    }
}

/// A phase of an episode or benchmark (ARCHITECTURE.md, Episodes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EpisodePhase {
    /// Flaps neutral, uncontrolled drag measured.
    Baseline,
    /// Stochastic policy acting (training data).
    Interaction,
    /// Flaps neutral while the learner trains.
    Update,
    /// A controller evaluated (benchmarks, deterministic policy).
    Evaluation,
    /// Between phases.
    Idle,
}

/// What happens to the phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PhaseEvent {
    Start,
    End,
    /// The learner finished an update phase.
    Ready,
}

/// Announces phase boundaries (conductor → learner, logger) and learner readiness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EpisodeEvent {
    pub t_ns: u64,
    /// The rig tick at which the event applies.
    pub seq: u64,
    pub episode: u64,
    pub phase: EpisodePhase,
    pub event: PhaseEvent,
    /// Planned phase length in ticks (0 when open-ended).
    #[serde(default)]
    pub phase_ticks: u64,
    /// Free-form label (scenario and phase name).
    #[serde(default)]
    pub label: String,
}

impl Message for EpisodeEvent {
    const TYPE_NAME: &'static str = "EpisodeEvent";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }
}

/// Emergency stop: `engage = true` latches the flaps at neutral, `false` is the explicit reset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EStop {
    pub t_ns: u64,
    pub engage: bool,
    /// Who sent it (node, user, script).
    pub source: String,
    #[serde(default)]
    pub reason: String,
}

impl Message for EStop {
    const TYPE_NAME: &'static str = "EStop";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }
}

/// Request to the simulator's control queryable. Absent fields are left unchanged.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SimControlRequest {
    #[serde(default)]
    pub u_inf_mps: Option<f32>,
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub no_flaps: Option<bool>,
    /// Re-initialise the model state (with the new seed if one is given).
    #[serde(default)]
    pub reset: bool,
}

impl Message for SimControlRequest {
    const TYPE_NAME: &'static str = "SimControlRequest";

    fn validate(&self) -> Result<(), String> {
        match self.u_inf_mps {
            Some(u) if !(u.is_finite() && u > 0.0) => Err(format!("u_inf_mps must be finite and > 0, got {u}")),
            _ => Ok(()),
        }
    }
}

/// The simulator's answer: the state after the request was applied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SimControlReply {
    pub ok: bool,
    pub message: String,
    pub seq: u64,
    pub u_inf_mps: f32,
    pub seed: u64,
    pub no_flaps: bool,
}

impl Message for SimControlReply {
    const TYPE_NAME: &'static str = "SimControlReply";
}
