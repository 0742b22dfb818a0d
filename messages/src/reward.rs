//! The power-based reward and cumulative energy (LEARNING.md; paper Methods).
//!
//! Per tick, `r = (⟨|F_x0|⟩ − |F_x(t)|)·U − P_flap(t)`, both terms averaged over the last
//! `window` ticks (lab setup: 50), nondimensionalised by `P_ref = ½ρU³A`:
//! `r̃ = (⟨|C_d0|⟩ − |C_d(t)|) − C_P,flap(t)`. `⟨|C_d0|⟩` is the mean |Cd| of the episode's
//! uncontrolled baseline phase, re-measured every episode because the load cell drifts.

use serde::{Deserialize, Serialize};

use crate::aero::{drag_coefficient, dynamic_pressure, power_coefficient};

/// Reward settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Moving-average window over which drag and power are averaged, ticks.
    pub window_ticks: usize,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self { window_ticks: 50 }
    }
}

/// Running mean of the last `n` values, O(1) per push, no allocation after creation.
#[derive(Debug, Clone)]
pub struct MovingMean {
    buf: Vec<f64>,
    next: usize,
    filled: usize,
    sum: f64,
}

impl MovingMean {
    pub fn new(window: usize) -> Self {
        Self { buf: vec![0.0; window.max(1)], next: 0, filled: 0, sum: 0.0 }
    }

    pub fn push(&mut self, v: f64) -> f64 {
        let n = self.buf.len();
        if self.filled == n {
            self.sum -= self.buf[self.next];
        } else {
            self.filled += 1;
        }
        self.buf[self.next] = v;
        self.sum += v;
        self.next = (self.next + 1) % n;
        // Re-sum once per wrap so rounding error cannot accumulate over long runs.
        if self.next == 0 {
            self.sum = self.buf.iter().sum();
        }
        self.mean()
    }

    pub fn mean(&self) -> f64 {
        if self.filled == 0 {
            0.0
        } else {
            self.sum / self.filled as f64
        }
    }

    pub fn reset(&mut self) {
        self.next = 0;
        self.filled = 0;
        self.sum = 0.0;
    }
}

/// Mean of everything pushed (the baseline phase's ⟨|C_d0|⟩).
#[derive(Debug, Clone, Default)]
pub struct Mean {
    sum: f64,
    n: u64,
}

impl Mean {
    pub fn push(&mut self, v: f64) {
        if v.is_finite() {
            self.sum += v;
            self.n += 1;
        }
    }
    pub fn count(&self) -> u64 {
        self.n
    }
    pub fn get(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
}

/// One tick's worth of what the reward needs, taken from a SensorFrame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardInput {
    pub drag_n: f32,
    pub flap_power_w: f32,
    pub u_inf_mps: f32,
    pub rho_kgm3: f32,
}

impl RewardInput {
    pub fn from_frame(f: &crate::SensorFrame) -> Self {
        Self { drag_n: f.drag_n, flap_power_w: f.total_flap_power_w(), u_inf_mps: f.u_inf_mps, rho_kgm3: f.rho_kgm3 }
    }
}

/// The per-tick nondimensional reward r̃ against a baseline ⟨|C_d0|⟩.
#[derive(Debug, Clone)]
pub struct PowerReward {
    baseline_abs_cd: f64,
    area_m2: f32,
    abs_cd: MovingMean,
    cp_flap: MovingMean,
}

impl PowerReward {
    pub fn new(baseline_abs_cd: f64, area_m2: f32, config: RewardConfig) -> Self {
        Self {
            baseline_abs_cd,
            area_m2,
            abs_cd: MovingMean::new(config.window_ticks),
            cp_flap: MovingMean::new(config.window_ticks),
        }
    }

    /// The reward for this tick, or `None` when the flow conditions make coefficients
    /// meaningless (tunnel off) or a reading is not finite; the windows are not advanced.
    pub fn push(&mut self, x: RewardInput) -> Option<f32> {
        let q = dynamic_pressure(x.rho_kgm3, x.u_inf_mps);
        let cd = drag_coefficient(x.drag_n, q, self.area_m2)?;
        let cp = power_coefficient(x.flap_power_w, x.rho_kgm3, x.u_inf_mps, self.area_m2)?;
        let abs_cd = self.abs_cd.push(f64::from(cd.abs()));
        let cp_flap = self.cp_flap.push(f64::from(cp.abs()));
        Some((self.baseline_abs_cd - abs_cd - cp_flap) as f32)
    }

    pub fn reset(&mut self, baseline_abs_cd: f64) {
        self.baseline_abs_cd = baseline_abs_cd;
        self.abs_cd.reset();
        self.cp_flap.reset();
    }
}

/// Cumulative energy saved by drag reduction and consumed by the actuators (Methods):
/// `E(t_n) = Σ (P_saved − P_consumed)·Δt`, `P_saved = (⟨|F_x0|⟩ − |F_x|)·U`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct CumulativeEnergy {
    pub saved_j: f64,
    pub consumed_j: f64,
}

impl CumulativeEnergy {
    /// Adds one tick of length `dt_s` (0.01 s at 100 Hz). Non-finite readings are skipped.
    pub fn push(&mut self, baseline_abs_drag_n: f64, x: RewardInput, dt_s: f64) {
        let saved = (baseline_abs_drag_n - f64::from(x.drag_n.abs())) * f64::from(x.u_inf_mps);
        let consumed = f64::from(x.flap_power_w.abs());
        if saved.is_finite() && consumed.is_finite() {
            self.saved_j += saved * dt_s;
            self.consumed_j += consumed * dt_s;
        }
    }

    /// E_net = saved − consumed, J.
    pub fn net_j(&self) -> f64 {
        self.saved_j - self.consumed_j
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::rig::RigGeometry;

    fn input(drag_n: f32, flap_power_w: f32) -> RewardInput {
        RewardInput { drag_n, flap_power_w, u_inf_mps: 15.0, rho_kgm3: 1.225 }
    }

    #[test]
    fn moving_mean_windows_and_resets() {
        let mut m = MovingMean::new(3);
        assert_eq!(m.push(3.0), 3.0);
        assert_eq!(m.push(6.0), 4.5);
        assert_eq!(m.push(9.0), 6.0);
        assert_eq!(m.push(12.0), 9.0);
        m.reset();
        assert_eq!(m.mean(), 0.0);
        assert_eq!(m.push(1.0), 1.0);
    }

    #[test]
    fn reward_matches_the_dimensional_formula() {
        let area = RigGeometry::default().frontal_area_m2();
        let q = dynamic_pressure(1.225, 15.0);
        let base_drag = 1.357f32;
        let base_cd = f64::from(base_drag / (q * area));
        let mut r = PowerReward::new(base_cd, area, RewardConfig { window_ticks: 50 });
        let mut last = 0.0;
        for _ in 0..50 {
            last = r.push(input(1.30, 0.12)).expect("usable");
        }
        // Dimensional r = (1.357 − 1.30)·15 − 0.12 W, divided by P_ref = q·U·A.
        let expected = ((1.357 - 1.30) * 15.0 - 0.12) / (q * 15.0 * area);
        assert!((last - expected).abs() < 1e-5, "{last} vs {expected}");
        assert_eq!(r.push(RewardInput { u_inf_mps: 0.0, ..input(1.3, 0.1) }), None);
    }

    #[test]
    fn reward_averages_over_the_window() {
        let area = 0.03456;
        let mut r = PowerReward::new(0.3, area, RewardConfig { window_ticks: 2 });
        let q = dynamic_pressure(1.225, 15.0);
        let d = |cd: f32| cd * q * area;
        r.push(input(d(0.2), 0.0));
        let v = r.push(input(d(0.4), 0.0)).expect("usable");
        assert!((v - 0.0).abs() < 1e-5, "mean |Cd| 0.3 equals baseline: {v}");
    }

    #[test]
    fn cumulative_energy_accounts_saved_and_consumed() {
        let mut e = CumulativeEnergy::default();
        for _ in 0..100 {
            e.push(1.357, input(1.30, 0.12), 0.01);
        }
        assert!((e.saved_j - 0.057 * 15.0).abs() < 1e-4);
        assert!((e.consumed_j - 0.12).abs() < 1e-6);
        assert!((e.net_j() - (0.855 - 0.12)).abs() < 1e-4);
        e.push(1.357, input(f32::NAN, 0.1), 0.01);
        assert!(e.net_j().is_finite());
    }
}
