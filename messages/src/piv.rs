//! PIV acquisition: triggers aligned with the data stream and (synthetic) velocity fields.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::codec::Message;

/// Start of a PIV burst: `frames` images at `rate_hz`, the first aligned to tick `seq`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PivTrigger {
    pub t_ns: u64,
    pub seq: u64,
    pub burst: u64,
    pub frames: u32,
    pub rate_hz: f32,
}

impl Message for PivTrigger {
    const TYPE_NAME: &'static str = "PivTrigger";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(format!("rate_hz must be finite and > 0, got {}", self.rate_hz));
        }
        Ok(())
    }
}

/// Request to the PIV trigger (anyone → piv-trigger): `bursts` bursts of `frames` images
/// at `rate_hz`, `interval_s` apart, the first at the next tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PivCommand {
    pub t_ns: u64,
    pub frames: u32,
    pub rate_hz: f32,
    #[serde(default = "one")]
    pub bursts: u32,
    #[serde(default)]
    pub interval_s: f32,
}

fn one() -> u32 {
    1
}

impl Message for PivCommand {
    const TYPE_NAME: &'static str = "PivCommand";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        if self.frames == 0 || self.bursts == 0 {
            return Err("frames and bursts must be at least 1".into());
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 100_000.0) {
            return Err(format!("rate_hz must be in (0, 1e5], got {}", self.rate_hz));
        }
        if !(self.interval_s.is_finite() && self.interval_s >= 0.0) {
            return Err(format!("interval_s must be >= 0, got {}", self.interval_s));
        }
        Ok(())
    }
}

/// The PIV trigger's answer on `react/<rig>/piv/status`: whether an acquisition is armed,
/// what it triggered, and whether its instrument answers (checked by `react check-rig`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PivStatus {
    pub t_ns: u64,
    /// `bus` (the simulator renders the frames) or `tcp <address>` (a delay generator).
    pub backend: String,
    /// Bursts still to trigger in the current acquisition (0: none armed).
    pub bursts_left: u32,
    /// Acquisitions started since start, by command or by a scenario phase.
    pub acquisitions: u64,
    /// Bursts triggered since start, and bursts the instrument did not take.
    pub bursts_triggered: u64,
    pub bursts_failed: u64,
    /// Whether the delay generator answered its last contact (None: the bus backend).
    pub instrument_answers: Option<bool>,
    /// The instrument's last error, empty if none.
    #[serde(default)]
    pub last_error: String,
}

impl Message for PivStatus {
    const TYPE_NAME: &'static str = "PivStatus";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }
}

/// One two-component velocity field on an x–z grid behind the base, row-major
/// (`index = ix * nz + iz`), velocities in m/s, coordinates in m from the base centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PivFrame {
    pub t_ns: u64,
    /// The tick the frame belongs to.
    pub seq: u64,
    pub burst: u64,
    /// Frame number within the burst.
    pub index: u32,
    pub nx: u32,
    pub nz: u32,
    pub x_m: Vec<f32>,
    pub z_m: Vec<f32>,
    pub u_mps: Vec<f32>,
    pub w_mps: Vec<f32>,
}

impl Message for PivFrame {
    const TYPE_NAME: &'static str = "PivFrame";

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        let cells = self.nx as usize * self.nz as usize;
        let checks = [
            ("x_m", self.x_m.len(), self.nx as usize),
            ("z_m", self.z_m.len(), self.nz as usize),
            ("u_mps", self.u_mps.len(), cells),
            ("w_mps", self.w_mps.len(), cells),
        ];
        for (field, got, want) in checks {
            if got != want {
                return Err(format!("{field} has {got} values, expected {want} (nx={}, nz={})", self.nx, self.nz));
            }
        }
        Ok(())
    }
}
