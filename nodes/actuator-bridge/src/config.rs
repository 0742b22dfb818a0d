//! The actuator bridge's configuration (TOML), validated at start-up.

use std::path::PathBuf;

use react_messages::RigName;
use react_runtime::{FieldError, NodeConfig};
use serde::{Deserialize, Serialize};

use crate::backend::{BackendKind, PxiOutput};
use crate::envelope::EnvelopeConfig;

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActuatorBridgeConfig {
    /// Rig name in the topic keys.
    pub rig: String,
    /// `bus` (simulated tunnel) or `pxi-udp` (the lab's PXI).
    pub backend: BackendKind,
    /// How long after a frame arrives its command may still be applied, ms. In real time it
    /// must leave the actuator path time before the next 10 ms tick; in lockstep it only
    /// bounds how long a silent controller can stall the simulator.
    pub deadline_ms: u64,
    /// No frame for this long: the source or the bus is gone, go to neutral now, ms.
    pub source_timeout_ms: u64,
    /// While the source is lost, neutral is sent again every this many ms (a PXI that
    /// missed a datagram, or restarted, gets it again), ms.
    pub neutral_repeat_ms: u64,
    pub envelope: EnvelopeConfig,
    /// Used by the `pxi-udp` backend.
    pub pxi: PxiOutput,
    /// Where the e-stop latch is kept across restarts; empty: `state/estop-<rig>.json`
    /// in the working directory.
    pub latch_file: PathBuf,
    /// Frames beyond this many in any one second are refused and alarmed: it bounds the
    /// ticks, hence the slew, per second whatever a stray publisher sends. 0: no limit
    /// (lockstep simulation runs as fast as the loop); the tunnel manifests set 150.
    pub max_frame_rate_hz: u32,
    /// Who may reset a latched e-stop (`EStopReset.operator`); empty: any named operator,
    /// leaving who may publish a reset at all to the bus's access control.
    pub operators: Vec<String>,
}

impl Default for ActuatorBridgeConfig {
    fn default() -> Self {
        Self {
            rig: "sim0".into(),
            backend: BackendKind::Bus,
            deadline_ms: 8,
            source_timeout_ms: 50,
            neutral_repeat_ms: 10,
            envelope: EnvelopeConfig::default(),
            pxi: PxiOutput::default(),
            latch_file: PathBuf::new(),
            max_frame_rate_hz: 0,
            operators: Vec::new(),
        }
    }
}

impl ActuatorBridgeConfig {
    /// The latch file this config names.
    pub fn latch_path(&self) -> PathBuf {
        if self.latch_file.as_os_str().is_empty() {
            PathBuf::from("state").join(format!("estop-{}.json", self.rig))
        } else {
            self.latch_file.clone()
        }
    }
}

impl NodeConfig for ActuatorBridgeConfig {
    fn validate(&self) -> Result<(), FieldError> {
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        if !(1..=60_000).contains(&self.deadline_ms) {
            return Err(FieldError::new("deadline_ms", format!("expected 1 to 60000, got {}", self.deadline_ms)));
        }
        if self.source_timeout_ms < 10 || self.source_timeout_ms > 600_000 {
            return Err(FieldError::new(
                "source_timeout_ms",
                format!("expected 10 to 600000, got {}", self.source_timeout_ms),
            ));
        }
        if !(1..=1000).contains(&self.neutral_repeat_ms) {
            return Err(FieldError::new(
                "neutral_repeat_ms",
                format!("expected 1 to 1000, got {}", self.neutral_repeat_ms),
            ));
        }
        self.envelope.validate().map_err(|e| FieldError::new(format!("envelope.{}", e.field), e.problem))?;
        if self.backend == BackendKind::PxiUdp {
            self.pxi.validate()?;
        }
        if self.max_frame_rate_hz != 0 && !(101..=100_000).contains(&self.max_frame_rate_hz) {
            return Err(FieldError::new(
                "max_frame_rate_hz",
                format!(
                    "expected 0 (no limit) or 101 to 100000 (above the 100 Hz tick), got {}",
                    self.max_frame_rate_hz
                ),
            ));
        }
        if let Some(i) = self.operators.iter().position(|o| o.trim().is_empty()) {
            return Err(FieldError::new(format!("operators[{i}]"), "an operator needs a name"));
        }
        Ok(())
    }
}
