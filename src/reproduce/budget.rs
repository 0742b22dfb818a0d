//! How long each stage of the reproduction runs, per budget. The budget's name is the main
//! training time; the other stages are sized to it (the pipeline prints its estimate of the
//! whole before it starts).

use std::str::FromStr;

/// One in-process training run's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainBudget {
    pub preset: &'static str,
    /// Wall-clock limit; `None`: until `episodes`.
    pub minutes: Option<f64>,
    pub episodes: usize,
    /// SAC updates after each loop of `envs` episodes.
    pub updates: usize,
    pub envs: usize,
    pub baseline_ticks: u64,
    pub interaction_ticks: u64,
    pub exploration: &'static str,
    /// `None`: the preset's.
    pub target_entropy: Option<f64>,
    pub options: LearnerOptions,
}

/// The learner options beyond the lab's SAC that the pipeline trains with (README, "In-process
/// training": each measured side by side against the run without it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearnerOptions {
    /// `--offset-exploration W`: a symmetric offset per episode from U(−W, W).
    pub offset_exploration: f64,
    /// `--mean-actor`: the actor's Q term at its mean action.
    pub mean_actor: bool,
    /// `--advantage-head`: critics V(s) + H(s, a) − H(s, ā).
    pub advantage_head: bool,
}

/// What the best measured runs used (W = 1.0, mean actor, advantage head: ΔD −2.80 and
/// −2.90 %, E_net 199 and 209 J per 10 min at 15 m/s after 150 loops, two seeds), for REACT
/// and every ablation variant alike.
pub const REACT_OPTIONS: LearnerOptions =
    LearnerOptions { offset_exploration: 1.0, mean_actor: true, advantage_head: true };

/// Every stage's length for one budget.
#[derive(Debug, Clone, PartialEq)]
pub struct Budget {
    pub name: &'static str,
    /// Baseline tuning in-process (`react-wake-sim headroom`): seconds per candidate run,
    /// its own evaluation, direct-search evaluations of the privileged law.
    pub tune_seconds: f64,
    pub tune_eval_seconds: f64,
    pub search_evaluations: usize,
    pub train: TrainBudget,
    /// Each ablation variant's training (the reference variant included, so every variant
    /// has the same wall time).
    pub ablation: TrainBudget,
    /// In-process evaluation at 15 m/s: seconds × repeats per controller.
    pub eval_seconds: f64,
    pub eval_repeats: u64,
    /// The bus runs (paper protocol): benchmark phases × repeats, replay phase.
    pub bus_phase_seconds: f64,
    pub bus_repeats: u64,
    pub replay_seconds: f64,
    /// Recordings at 15 and 17 m/s for offline training, and its updates.
    pub record_phase_seconds: f64,
    pub record_repeats: u64,
    pub offline_updates: usize,
    /// The Reynolds-number sweep in-process: seconds × repeats per speed.
    pub sweep_seconds: f64,
    pub sweep_repeats: u64,
}

impl FromStr for Budget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "smoke" => Ok(smoke()),
            "1h" => Ok(hours(1.0)),
            "2h" => Ok(hours(2.0)),
            "full" => Ok(full()),
            other => Err(format!("unknown budget {other:?} (smoke, 1h, 2h or full)")),
        }
    }
}

/// Seconds of a minute-long stage in a smoke run: enough for every table to have rows.
fn smoke() -> Budget {
    let tiny = TrainBudget {
        preset: "small",
        minutes: None,
        episodes: 2,
        updates: 1,
        envs: 2,
        baseline_ticks: 100,
        interaction_ticks: 256,
        exploration: "pink",
        target_entropy: None,
        options: REACT_OPTIONS,
    };
    Budget {
        name: "smoke",
        tune_seconds: 2.0,
        tune_eval_seconds: 2.0,
        search_evaluations: 8,
        train: tiny.clone(),
        ablation: TrainBudget { episodes: 2, ..tiny },
        eval_seconds: 3.0,
        eval_repeats: 1,
        bus_phase_seconds: 3.0,
        bus_repeats: 1,
        replay_seconds: 3.0,
        record_phase_seconds: 4.0,
        record_repeats: 1,
        offline_updates: 2,
        sweep_seconds: 3.0,
        sweep_repeats: 1,
    }
}

/// The `medium` preset (the lab's protocol on the small networks) for `h` hours with
/// pink exploration, which found the feedback's direction where white did not, and
/// [`REACT_OPTIONS`] (README); ablations on `small` for speed, all variants alike.
fn hours(h: f64) -> Budget {
    Budget {
        name: if h < 1.5 { "1h" } else { "2h" },
        tune_seconds: 120.0,
        tune_eval_seconds: 600.0,
        search_evaluations: 120,
        train: TrainBudget {
            preset: "medium",
            minutes: Some(60.0 * h),
            episodes: 100_000,
            updates: 8,
            envs: 2,
            baseline_ticks: 1000,
            interaction_ticks: 4096,
            exploration: "pink",
            target_entropy: None,
            options: REACT_OPTIONS,
        },
        ablation: TrainBudget {
            preset: "small",
            minutes: Some(8.0 * h),
            episodes: 100_000,
            updates: 20,
            envs: 2,
            baseline_ticks: 1000,
            interaction_ticks: 4096,
            exploration: "pink",
            target_entropy: Some(react_lab_target_entropy()),
            options: REACT_OPTIONS,
        },
        eval_seconds: 600.0,
        eval_repeats: 3,
        bus_phase_seconds: 300.0 * h,
        bus_repeats: 3,
        replay_seconds: 300.0 * h,
        record_phase_seconds: 60.0 * h,
        record_repeats: 5,
        offline_updates: (200.0 * h) as usize,
        sweep_seconds: 300.0,
        sweep_repeats: 3,
    }
}

/// The paper's protocol: 300 episodes with the lab's 40 updates each (hours on a CPU).
fn full() -> Budget {
    let mut b = hours(2.0);
    b.name = "full";
    b.train.minutes = None;
    b.train.episodes = 300;
    b.train.updates = 40;
    b.ablation.minutes = Some(30.0);
    b.bus_phase_seconds = 600.0;
    b.replay_seconds = 600.0;
    b.record_phase_seconds = 120.0;
    b.offline_updates = 1000;
    b.sweep_seconds = 600.0;
    b
}

/// The lab's target entropy in our action units, −|A|(1 + ln 2.5) (LEARNING.md).
fn react_lab_target_entropy() -> f64 {
    -2.0 * (1.0 + 2.5f64.ln())
}

impl Budget {
    /// Rough wall-clock estimate of the whole pipeline on 2 cores, minutes: training and
    /// ablations by their limits, bus runs at ≈ 3.5× real time (lockstep on 2 cores).
    pub fn estimate_minutes(&self, ablation_variants: usize, jobs: usize) -> f64 {
        let train = self.train.minutes.unwrap_or(self.train.episodes as f64 / 2.0 * 0.6);
        let ablations = self.ablation.minutes.unwrap_or(0.0) * ablation_variants.div_ceil(jobs.max(1)) as f64;
        let bus_rig_s = 2.0 * 2.0 * self.bus_phase_seconds * self.bus_repeats as f64
            + 4.0 * self.replay_seconds
            + 2.0 * 2.0 * self.record_phase_seconds * self.record_repeats as f64;
        train + ablations + bus_rig_s / 3.5 / 60.0 + 5.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_parse_and_grow_with_their_name() {
        let b: Vec<Budget> = ["smoke", "1h", "2h", "full"].iter().map(|s| s.parse().unwrap()).collect();
        assert_eq!(b[1].train.minutes, Some(60.0));
        assert_eq!(b[2].train.minutes, Some(120.0));
        assert_eq!(b[3].train.episodes, 300);
        assert!(b[0].estimate_minutes(8, 2) < b[1].estimate_minutes(8, 2));
        assert!(b[1].estimate_minutes(8, 2) < b[2].estimate_minutes(8, 2));
        assert!("3h".parse::<Budget>().unwrap_err().contains("smoke, 1h, 2h or full"));
        assert!((react_lab_target_entropy() + 3.8326).abs() < 1e-3);
    }
}
