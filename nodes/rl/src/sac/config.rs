//! The SAC update's hyper-parameters (LEARNING.md, lab setup), serde + validated.

use serde::{Deserialize, Serialize};

use crate::config::{check_count, check_real, ConfigError};
use crate::ensemble::EnsembleConfig;

/// SAC hyper-parameters. `paper` is the lab's online setup, [`SacConfig::offline`] its
/// offline variant, `small` a CPU/CI setup.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacConfig {
    pub gamma: f64,
    /// Polyak factor of the target critics: `θ' ← τθ + (1 − τ)θ'`.
    pub tau: f64,
    pub lr_actor: f64,
    pub lr_critic: f64,
    pub lr_alpha: f64,
    pub ensemble: EnsembleConfig,
    /// Sequences per batch.
    pub batch: usize,
    /// Transitions per sampled sub-sequence, burn-in included; `None`: whole episodes.
    pub seq_len: Option<usize>,
    /// Leading transitions of a sub-sequence that start mid-episode which only warm the
    /// recurrent/SSM state and are left out of every loss.
    pub burn_in: usize,
    /// Gradient updates after each episode (the learner's loop uses it).
    pub updates_per_episode: usize,
    /// Rewards are multiplied by this (after standardisation, if on).
    pub reward_scale: f64,
    /// Standardise rewards per batch (zero mean, unit variance over the loss positions).
    pub standardise_rewards: bool,
    /// Initial temperature α.
    pub init_alpha: f64,
    /// Target entropy of the automatic temperature; `None`: −|A|.
    pub target_entropy: Option<f64>,
    /// A fixed α (no temperature learning), as offline.
    pub fixed_alpha: Option<f64>,
    /// Weight of the behaviour-cloning term `mean((tanh μ(s) − a_data)²)` in the actor
    /// loss; 0 = off (online).
    pub bc_weight: f64,
    /// Clip each network's gradient norm to this; `None`: no clipping.
    pub max_grad_norm: Option<f64>,
    /// Seed of the learner's RNG (subset draws, replay sampling).
    pub seed: u64,
}

impl SacConfig {
    /// The lab's online setup: batch 6 whole episodes (4096 ticks), 40 updates per
    /// episode, γ 0.99, τ 0.05, Adam 3e-4, auto-α towards −|A|, rewards standardised
    /// per batch × 10, 2 critics with the full min.
    pub fn paper() -> Self {
        Self {
            gamma: 0.99,
            tau: 0.05,
            lr_actor: 3e-4,
            lr_critic: 3e-4,
            lr_alpha: 3e-4,
            ensemble: EnsembleConfig::default(),
            batch: 6,
            seq_len: None,
            burn_in: 0,
            updates_per_episode: 40,
            reward_scale: 10.0,
            standardise_rewards: true,
            init_alpha: 1.0,
            target_entropy: None,
            fixed_alpha: None,
            bc_weight: 0.0,
            max_grad_norm: None,
            seed: 0,
        }
    }

    /// CPU/CI: batch 4 sub-sequences of 256 transitions with 32 of burn-in, 4 updates
    /// per episode, target entropy −6 (= −3 per flap). With the paper's −|A| = −2 the
    /// in-process runs on the simulator kept raising α (0.9 → 3.4 in 45 min) and gave
    /// back their drag reduction; −6 held α near 0.2 and kept improving (README,
    /// "In-process training on the simulator").
    pub fn small() -> Self {
        Self {
            batch: 4,
            seq_len: Some(256),
            burn_in: 32,
            updates_per_episode: 4,
            target_entropy: Some(-6.0),
            ..Self::paper()
        }
    }

    /// `paper` or `small`.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "paper" => Ok(Self::paper()),
            "small" => Ok(Self::small()),
            other => Err(ConfigError::new("preset", format!("unknown preset {other:?} (paper or small)"))),
        }
    }

    /// The offline variant of `self` (lab setup): behaviour cloning weight 2.5, fixed
    /// α 0.1, no reward standardisation (the reward scale stays).
    pub fn offline(self) -> Self {
        Self { bc_weight: 2.5, fixed_alpha: Some(0.1), standardise_rewards: false, ..self }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        check_real("gamma", self.gamma, 0.0, 1.0)?;
        check_real("tau", self.tau, 0.0, 1.0)?;
        check_real("lr_actor", self.lr_actor, 0.0, 1.0)?;
        check_real("lr_critic", self.lr_critic, 0.0, 1.0)?;
        check_real("lr_alpha", self.lr_alpha, 0.0, 1.0)?;
        self.ensemble.validate().map_err(|e| e.within("ensemble"))?;
        check_count("batch", self.batch, 1, 65536)?;
        if let Some(s) = self.seq_len {
            check_count("seq_len", s, 1, 1 << 24)?;
            if self.burn_in >= s {
                return Err(ConfigError::new(
                    "burn_in",
                    format!("{} leaves no transition of seq_len {s}", self.burn_in),
                ));
            }
        }
        check_count("updates_per_episode", self.updates_per_episode, 0, 1 << 20)?;
        check_real("reward_scale", self.reward_scale, 1e-9, 1e9)?;
        check_real("init_alpha", self.init_alpha, 1e-9, 1e6)?;
        if let Some(h) = self.target_entropy {
            check_real("target_entropy", h, -1e6, 1e6)?;
        }
        if let Some(a) = self.fixed_alpha {
            check_real("fixed_alpha", a, 0.0, 1e6)?;
        }
        check_real("bc_weight", self.bc_weight, 0.0, 1e6)?;
        if let Some(g) = self.max_grad_norm {
            check_real("max_grad_norm", g, 1e-12, 1e12)?;
        }
        Ok(())
    }
}
