//! The real tunnel's side channels: flow conditions from the tunnel controller, and the
//! actuator bridge's status (for `react check-rig`).

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codec::Message;
use crate::EStopLatch;

/// Freestream conditions, published by whatever knows them (the tunnel's speed controller,
/// an operator script); the sensor bridge stamps them on every frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FlowConditions {
    pub t_ns: u64,
    pub u_inf_mps: f32,
    pub rho_kgm3: f32,
    pub nu_m2s: f32,
}

impl Message for FlowConditions {
    const TYPE_NAME: &'static str = "FlowConditions";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        if !(self.u_inf_mps.is_finite() && (0.0..=100.0).contains(&self.u_inf_mps)) {
            return Err(format!("u_inf_mps must be finite and in [0, 100], got {}", self.u_inf_mps));
        }
        if !(self.rho_kgm3.is_finite() && (0.5..=2.0).contains(&self.rho_kgm3)) {
            return Err(format!("rho_kgm3 must be in [0.5, 2], got {}", self.rho_kgm3));
        }
        if !(self.nu_m2s.is_finite() && (5e-6..=5e-5).contains(&self.nu_m2s)) {
            return Err(format!("nu_m2s must be in [5e-6, 5e-5], got {}", self.nu_m2s));
        }
        Ok(())
    }
}

/// The actuator bridge's answer on `react/<rig>/actuator/status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ActuatorStatus {
    pub t_ns: u64,
    /// `bus` or `pxi-udp <address>`.
    pub backend: String,
    /// The running envelope as JSON (the node config's `[envelope]` table).
    pub envelope_json: String,
    /// Ticks from the last valid command to neutral, at most.
    pub ticks_to_neutral: u32,
    pub estopped: bool,
    /// The latched e-stop, if any: an [`crate::EStopReset`] must name its `id`.
    #[serde(default)]
    pub latch: Option<EStopLatch>,
    /// The latch could not be written to its file: a restart would not remember it.
    #[serde(default)]
    pub latch_unsaved: bool,
    /// Resets refused since start (wrong operator, wrong latch, not engaged).
    #[serde(default)]
    pub resets_refused: u64,
    /// Sensor frames refused since start (a second clock source, or above the rate limit).
    #[serde(default)]
    pub frames_refused: u64,
    /// Actuator writes (setpoints applied) and failed writes since start.
    pub writes: u64,
    pub write_errors: u64,
    /// Times the wall-clock bound (`envelope.neutral_within_ms`) drove neutral between
    /// ticks because no tick came in time to ramp on.
    #[serde(default)]
    pub neutral_between_ticks: u64,
}

impl Message for ActuatorStatus {
    const TYPE_NAME: &'static str = "ActuatorStatus";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }
}
