//! The 100 Hz hot-path messages: frames in, commands and setpoints out.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_big_array::BigArray;

use crate::codec::Message;

/// Base-pressure taps on the body (8 × 8 grid).
pub const N_TAPS: usize = 64;
/// Actuated flaps (left, right).
pub const N_FLAPS: usize = 2;

/// One tick of the clock source (PXI or simulator): everything the controller observes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SensorFrame {
    /// Tick counter of the clock source, strictly increasing within a run.
    pub seq: u64,
    /// Source clock, ns since the Unix epoch.
    pub t_ns: u64,
    /// Gauge base pressures in tap order, Pa.
    #[serde(with = "BigArray")]
    #[schemars(with = "Vec<f32>", length(equal = 64))]
    pub pressure_pa: [f32; N_TAPS],
    /// Streamwise force, N, positive = drag.
    pub drag_n: f32,
    /// Electrical power drawn by each flap actuator, W.
    pub flap_power_w: [f32; N_FLAPS],
    /// Actuator supply voltage, V.
    pub flap_voltage_v: [f32; N_FLAPS],
    /// Measured flap angles, rad, where the source knows them (the simulator does).
    #[serde(default)]
    pub flap_angle_rad: Option<[f32; N_FLAPS]>,
    /// Freestream speed, m/s.
    pub u_inf_mps: f32,
    /// Air density, kg/m³.
    pub rho_kgm3: f32,
    /// Kinematic viscosity, m²/s.
    pub nu_m2s: f32,
}

impl SensorFrame {
    /// A frame with zero readings at the given tick and flow conditions.
    pub fn zeroed(seq: u64, t_ns: u64, u_inf_mps: f32, rho_kgm3: f32, nu_m2s: f32) -> Self {
        Self {
            seq,
            t_ns,
            pressure_pa: [0.0; N_TAPS],
            drag_n: 0.0,
            flap_power_w: [0.0; N_FLAPS],
            flap_voltage_v: [0.0; N_FLAPS],
            flap_angle_rad: None,
            u_inf_mps,
            rho_kgm3,
            nu_m2s,
        }
    }

    /// Dynamic pressure q = ½ρU², Pa.
    pub fn dynamic_pressure_pa(&self) -> f32 {
        crate::aero::dynamic_pressure(self.rho_kgm3, self.u_inf_mps)
    }

    /// Total flap electrical power, W.
    pub fn total_flap_power_w(&self) -> f32 {
        self.flap_power_w.iter().sum()
    }
}

impl Message for SensorFrame {
    const TYPE_NAME: &'static str = "SensorFrame";
    const REALTIME: bool = true;

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        // Pressures and drag may be NaN on the wire (a broken tap is the consumer's call),
        // but the flow conditions scale every coefficient and must be physical.
        if !(self.u_inf_mps.is_finite() && self.u_inf_mps >= 0.0) {
            return Err(format!("u_inf_mps must be finite and >= 0, got {}", self.u_inf_mps));
        }
        if !(self.rho_kgm3.is_finite() && self.rho_kgm3 > 0.0) {
            return Err(format!("rho_kgm3 must be finite and > 0, got {}", self.rho_kgm3));
        }
        if !(self.nu_m2s.is_finite() && self.nu_m2s > 0.0) {
            return Err(format!("nu_m2s must be finite and > 0, got {}", self.nu_m2s));
        }
        Ok(())
    }
}

/// A controller's answer to one SensorFrame, before the safety envelope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FlapCommand {
    /// The SensorFrame seq this command answers.
    pub seq: u64,
    pub t_ns: u64,
    /// Normalised command per flap (left, right) in [-1, 1]. The actuator bridge rejects
    /// anything non-finite and clamps the rest; decoding does not, so that a bad command
    /// is seen and counted by the safety layer rather than vanishing in the codec.
    pub action: [f32; N_FLAPS],
    /// Which controller produced it, e.g. `react:v12`, `proportional`, `replay`, `neutral`.
    pub controller: String,
    pub policy_version: u64,
    /// Time spent computing the action, µs.
    pub compute_us: f32,
}

impl Message for FlapCommand {
    const TYPE_NAME: &'static str = "FlapCommand";
    const REALTIME: bool = true;

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }
}

/// Why the actuator bridge changed (or did not change) a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SetpointReason {
    Ok,
    Clamped,
    Slew,
    Stale,
    Nan,
    Estop,
}

impl SetpointReason {
    /// The setpoint follows a valid command of its own tick (possibly slewed or clamped),
    /// as opposed to a hold, a ramp or neutral the envelope chose without one.
    pub fn fresh(self) -> bool {
        matches!(self, Self::Ok | Self::Slew | Self::Clamped)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Clamped => "clamped",
            Self::Slew => "slew",
            Self::Stale => "stale",
            Self::Nan => "nan",
            Self::Estop => "estop",
        }
    }
}

/// What is actually applied to the flaps for one tick, after the safety envelope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FlapSetpoint {
    pub seq: u64,
    pub t_ns: u64,
    /// Normalised command per flap after the envelope, in [-1, 1].
    pub action: [f32; N_FLAPS],
    /// The flap angle this command asks for, rad.
    pub angle_rad: [f32; N_FLAPS],
    /// True when the envelope changed the command.
    pub limited: bool,
    pub reason: SetpointReason,
}

impl Message for FlapSetpoint {
    const TYPE_NAME: &'static str = "FlapSetpoint";
    const REALTIME: bool = true;

    fn stamp_ns(&self) -> Option<u64> {
        Some(self.t_ns)
    }

    fn validate(&self) -> Result<(), String> {
        // A setpoint is what reaches the flaps: NaN or out-of-range is never legitimate.
        for (i, a) in self.action.iter().enumerate() {
            if !a.is_finite() || a.abs() > 1.0 {
                return Err(format!("action[{i}] must be finite and in [-1, 1], got {a}"));
            }
        }
        for (i, a) in self.angle_rad.iter().enumerate() {
            if !a.is_finite() {
                return Err(format!("angle_rad[{i}] must be finite, got {a}"));
            }
        }
        Ok(())
    }
}
