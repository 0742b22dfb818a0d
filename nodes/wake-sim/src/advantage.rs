//! What a critic of a static policy should learn: the true advantage of deviating from a
//! held command for a few ticks, by Monte Carlo on the wake model with common random
//! numbers.
//!
//! At each sampled state of a run that holds `hold` on both flaps, the model (RNG
//! included) and the learner's reward (its moving windows) are cloned; one copy keeps
//! holding, the others apply `hold ± δ` (symmetric axis) or `±δ` antisymmetrically for
//! `deviation_ticks` and then hold again. Both copies draw the same noise, so the
//! difference of their discounted rewards is the deviation's effect alone:
//! `A(s, δ) = Σ_t γ^t (r'_t − r_t)` over `horizon_ticks`, i.e. `Q^π(s, a') − Q^π(s, a)` for
//! the static policy π (exact up to the horizon). The reward is the learner's
//! ([`PowerReward`]), so these are the numbers `react-learner probe` can be read against:
//! a critic whose curve rises where `A` falls is wrong, not the objective.
//!
//! On the antisymmetric axis the per-state advantage is also regressed on the state's
//! CoP_z (in units of its standard deviation over the sampled states): the slope is what
//! feedback is worth per tick of deviation, and its sign says which way opposes the wake.

use react_analysis::signal::{mean, sample_std};
use react_messages::aero::cop_z;
use react_messages::reward::{PowerReward, RewardConfig, RewardInput};
use serde::Serialize;

use react_wake_model::model::WakeModel;

/// Which command a deviation moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Axis {
    /// Both flaps together: `(hold + δ, hold + δ)`.
    Symmetric,
    /// Opposite ways: `(hold − δ, hold + δ)` (left, right).
    Antisymmetric,
}

/// One study's settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AdvantageOptions {
    /// The static policy's symmetric command on both flaps, normalised.
    pub hold: f64,
    pub axis: Axis,
    /// Deviations tried, normalised command units (non-zero).
    pub deltas: Vec<f64>,
    /// Ticks the deviation lasts before the policy holds again.
    pub deviation_ticks: usize,
    /// Ticks of each rollout after the deviation starts.
    pub horizon_ticks: usize,
    /// Discounts the advantage is summed with (1 = undiscounted up to the horizon).
    pub gammas: Vec<f64>,
    /// States sampled, `spacing_ticks` apart after `warmup_ticks` of holding.
    pub states: usize,
    pub spacing_ticks: usize,
    pub warmup_ticks: usize,
    pub reward: RewardConfig,
}

impl AdvantageOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(-1.0..=1.0).contains(&self.hold) {
            return Err(format!("hold: expected -1 to 1, got {}", self.hold));
        }
        if self.deltas.is_empty() || self.deltas.iter().any(|d| !d.is_finite() || *d == 0.0 || d.abs() > 2.0) {
            return Err(format!("deltas: expected non-zero values within ±2, got {:?}", self.deltas));
        }
        if self.gammas.is_empty() || self.gammas.iter().any(|g| !(0.0..=1.0).contains(g)) {
            return Err(format!("gammas: expected values in [0, 1], got {:?}", self.gammas));
        }
        if self.states < 2 || self.horizon_ticks == 0 || self.deviation_ticks == 0 || self.spacing_ticks == 0 {
            return Err("states (≥ 2), horizon, deviation and spacing ticks must be positive".into());
        }
        if self.deviation_ticks > self.horizon_ticks {
            return Err(format!(
                "deviation_ticks {} exceeds horizon_ticks {}",
                self.deviation_ticks, self.horizon_ticks
            ));
        }
        Ok(())
    }
}

/// The advantage of one deviation under one discount, over the sampled states.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AdvantageRow {
    pub delta: f64,
    pub gamma: f64,
    /// Mean of `A(s, δ)` (nondimensional reward × ticks) and its standard error.
    pub mean: f64,
    pub stderr: f64,
    /// Antisymmetric axis: least-squares slope of `A(s, δ)` on CoP_z(s)/std(CoP_z), and
    /// its standard error. Negative for δ > 0: pushing the right flap in pays when the
    /// wake's pressure centre is at −z (opposition, as the CoP_z baselines do).
    pub cop_slope: Option<(f64, f64)>,
    /// Standard deviation over states of the held policy's own discounted return: the
    /// spread a critic regresses through to find `A` (its signal-to-noise is `|A| / this`).
    pub return_std: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Advantage {
    pub options: AdvantageOptions,
    pub rows: Vec<AdvantageRow>,
}

/// Runs the study on `model` (its speed and seed as set).
pub fn advantage(mut model: WakeModel, opts: &AdvantageOptions) -> Result<Advantage, String> {
    opts.validate()?;
    let hold = [opts.hold as f32; 2];
    let area = model.rig().frontal_area_m2();
    let mut reward = PowerReward::new(0.0, area, opts.reward);
    let mut frame = model.step(hold);
    for _ in 0..opts.warmup_ticks {
        frame = model.step(hold);
        reward.push(RewardInput::from_frame(&frame));
    }
    // per[delta][gamma][state]
    let mut per = vec![vec![Vec::with_capacity(opts.states); opts.gammas.len()]; opts.deltas.len()];
    let mut cops = Vec::with_capacity(opts.states);
    let mut returns = vec![Vec::with_capacity(opts.states); opts.gammas.len()];
    for _ in 0..opts.states {
        for _ in 0..opts.spacing_ticks {
            frame = model.step(hold);
            reward.push(RewardInput::from_frame(&frame));
        }
        cops.push(cop_z(&frame.pressure_pa, model.rig()).map_or(0.0, f64::from));
        let base = rollout(&model, &reward, hold, hold, opts);
        let base_returns: Vec<f64> = opts.gammas.iter().map(|g| discounted(&base, *g)).collect();
        for (r, b) in returns.iter_mut().zip(&base_returns) {
            r.push(*b);
        }
        for (d, per_d) in opts.deltas.iter().zip(per.iter_mut()) {
            let alt = rollout(&model, &reward, hold, deviated(opts, *d), opts);
            for ((g, per_g), b) in opts.gammas.iter().zip(per_d.iter_mut()).zip(&base_returns) {
                per_g.push(discounted(&alt, *g) - b);
            }
        }
    }
    let cop_scaled = standardised(&cops);
    let mut rows = Vec::new();
    for (d, per_d) in opts.deltas.iter().zip(&per) {
        for ((g, a), r) in opts.gammas.iter().zip(per_d).zip(&returns) {
            let (avg, stderr) = (mean(a), sample_std(a) / (a.len() as f64).sqrt());
            let return_std = sample_std(r);
            let cop_slope = match opts.axis {
                Axis::Symmetric => None,
                Axis::Antisymmetric => Some(slope(&cop_scaled, a)),
            };
            rows.push(AdvantageRow { delta: *d, gamma: *g, mean: avg, stderr, cop_slope, return_std });
        }
    }
    Ok(Advantage { options: opts.clone(), rows })
}

fn deviated(opts: &AdvantageOptions, delta: f64) -> [f32; 2] {
    let clamp = |u: f64| u.clamp(-1.0, 1.0) as f32;
    match opts.axis {
        Axis::Symmetric => [clamp(opts.hold + delta); 2],
        Axis::Antisymmetric => [clamp(opts.hold - delta), clamp(opts.hold + delta)],
    }
}

/// Rewards of a copy of `model` that applies `first` for the deviation, then `hold`.
fn rollout(model: &WakeModel, reward: &PowerReward, hold: [f32; 2], first: [f32; 2], o: &AdvantageOptions) -> Vec<f64> {
    let (mut model, mut reward) = (model.clone(), reward.clone());
    (0..o.horizon_ticks)
        .map(|t| {
            let frame = model.step(if t < o.deviation_ticks { first } else { hold });
            reward.push(RewardInput::from_frame(&frame)).map_or(0.0, f64::from)
        })
        .collect()
}

fn discounted(rewards: &[f64], gamma: f64) -> f64 {
    rewards.iter().rev().fold(0.0, |acc, r| r + gamma * acc)
}

fn standardised(x: &[f64]) -> Vec<f64> {
    let (m, sd) = (mean(x), sample_std(x));
    x.iter().map(|v| if sd > 0.0 { (v - m) / sd } else { 0.0 }).collect()
}

/// Least-squares slope of `y` on `x` (`x` already centred) and its standard error.
fn slope(x: &[f64], y: &[f64]) -> (f64, f64) {
    let sxx: f64 = x.iter().map(|v| v * v).sum();
    if sxx == 0.0 || x.len() < 3 {
        return (0.0, f64::INFINITY);
    }
    let b = x.iter().zip(y).map(|(a, c)| a * c).sum::<f64>() / sxx;
    let my = mean(y);
    let rss: f64 = x.iter().zip(y).map(|(a, c)| (c - my - b * a).powi(2)).sum();
    (b, (rss / (x.len() as f64 - 2.0) / sxx).sqrt())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn options(hold: f64, axis: Axis, deltas: Vec<f64>) -> AdvantageOptions {
        AdvantageOptions {
            hold,
            axis,
            deltas,
            deviation_ticks: 1,
            horizon_ticks: 600,
            gammas: vec![0.99],
            states: 12,
            spacing_ticks: 50,
            warmup_ticks: 500,
            reward: RewardConfig::default(),
        }
    }

    #[test]
    fn a_held_over_deflection_gains_from_a_small_step_back_and_loses_from_a_large_one() {
        // v1 at 15 m/s: the best constant deflection is ≈ 0.5 (headroom study), so at 0.95
        // the value falls with more deflection; a one-tick jump also pays the servo's
        // motion (∝ θ̇²), so only a small step back gains and a large one loses.
        let a = advantage(WakeModel::paper(3), &options(0.95, Axis::Symmetric, vec![-0.03, 0.03, -0.3])).unwrap();
        let (back, further, jump) = (&a.rows[0], &a.rows[1], &a.rows[2]);
        assert!(back.mean > 5.0 * back.stderr, "{back:?}");
        assert!(further.mean < -5.0 * further.stderr, "{further:?}");
        assert!(jump.mean < -5.0 * jump.stderr, "{jump:?}");
    }

    #[test]
    fn common_random_numbers_leave_only_the_deviations_effect() {
        // The same deviation twice: with shared noise the spread over states is small
        // against the effect; independent noise would make it the drag's turbulence.
        let a = advantage(WakeModel::paper(4), &options(0.5, Axis::Symmetric, vec![-0.3])).unwrap();
        let row = &a.rows[0];
        assert!(row.stderr < 0.05 * row.mean.abs(), "{row:?}");
    }

    #[test]
    fn opposing_the_wakes_side_is_what_an_antisymmetric_step_is_worth() {
        // The right flap in (δ > 0) pays when CoP_z < 0, the left when CoP_z > 0: the
        // advantage's slope on CoP_z changes sign with δ, each beyond its error.
        let o =
            AdvantageOptions { states: 150, horizon_ticks: 300, ..options(0.5, Axis::Antisymmetric, vec![0.1, -0.1]) };
        let a = advantage(WakeModel::paper(5), &o).unwrap();
        let (right, left) = (a.rows[0].cop_slope.unwrap(), a.rows[1].cop_slope.unwrap());
        assert!(right.0 < -3.0 * right.1, "{right:?}");
        assert!(left.0 > 3.0 * left.1, "{left:?}");
        let s = advantage(WakeModel::paper(5), &options(0.5, Axis::Symmetric, vec![0.1])).unwrap();
        assert_eq!(s.rows[0].cop_slope, None);
    }

    #[test]
    fn bad_options_are_named() {
        let mut o = options(0.5, Axis::Symmetric, vec![0.0]);
        assert!(o.validate().unwrap_err().contains("deltas"));
        o.deltas = vec![0.1];
        o.gammas = vec![1.5];
        assert!(o.validate().unwrap_err().contains("gammas"));
        o.gammas = vec![0.99];
        o.hold = 2.0;
        assert!(o.validate().unwrap_err().contains("hold"));
    }
}
