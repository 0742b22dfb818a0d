//! Simple flap inputs used to calibrate the model: static and sinusoidal deflections and
//! linear feedback of the measured CoP_z. These are calibration probes, not the policy
//! server's controllers (which live in their own crate).

use react_messages::aero::cop_z;
use react_messages::rig::RigGeometry;
use react_messages::SensorFrame;

/// CoP_z of a fully deflected uncontrolled wake (≈ the state level): normalises gains.
pub const COP_REF: f64 = 0.04;

/// A flap input law: `next(frame) -> action`.
#[derive(Debug, Clone)]
pub enum Probe {
    /// Flaps at rest.
    Neutral,
    /// Static deflection: symmetric (inward > 0) and antisymmetric parts, normalised.
    Static { sym: f64, anti: f64 },
    /// Antisymmetric sinusoid at Strouhal `st`, normalised amplitude.
    Sine { st: f64, amplitude: f64, tick: u64, u_over_w: f64 },
    /// Antisymmetric proportional feedback of CoP_z, optionally through a first-order
    /// low-pass with corner `corner_st` (0 = wide-band).
    Feedback { gain: f64, corner_st: f64, state: f64, u_over_w: f64 },
    /// Replays recorded actions in order (then neutral).
    Replay { actions: Vec<[f32; 2]>, next: usize },
}

impl Probe {
    pub fn sine(st: f64, amplitude: f64, u: f64, w: f64) -> Self {
        Probe::Sine { st, amplitude, tick: 0, u_over_w: u / w }
    }
    pub fn feedback(gain: f64, corner_st: f64, u: f64, w: f64) -> Self {
        Probe::Feedback { gain, corner_st, state: 0.0, u_over_w: u / w }
    }

    /// The action for the next tick, from the frame just measured.
    pub fn next(&mut self, frame: &SensorFrame, rig: &RigGeometry) -> [f32; 2] {
        let anti = |c: f64| {
            let c = c.clamp(-1.0, 1.0) as f32;
            [-c, c]
        };
        match self {
            Probe::Neutral => [0.0, 0.0],
            Probe::Static { sym, anti: a } => {
                let (s, a) = (*sym, *a);
                [(s - a).clamp(-1.0, 1.0) as f32, (s + a).clamp(-1.0, 1.0) as f32]
            }
            Probe::Sine { st, amplitude, tick, u_over_w } => {
                *tick += 1;
                let t_star = *tick as f64 * 0.01 * *u_over_w;
                anti(*amplitude * (2.0 * std::f64::consts::PI * *st * t_star).sin())
            }
            Probe::Feedback { gain, corner_st, state, u_over_w } => {
                let c = cop_z(&frame.pressure_pa, rig).map(f64::from).unwrap_or(0.0) / COP_REF;
                let filtered = if *corner_st > 0.0 {
                    let dt_star = 0.01 * *u_over_w;
                    let alpha = 1.0 - (-2.0 * std::f64::consts::PI * *corner_st * dt_star).exp();
                    *state += alpha * (c - *state);
                    *state
                } else {
                    c
                };
                anti(-*gain * filtered)
            }
            Probe::Replay { actions, next } => {
                let a = actions.get(*next).copied().unwrap_or([0.0, 0.0]);
                *next += 1;
                a
            }
        }
    }
}
