//! The SAC update's hyper-parameters (LEARNING.md, lab setup), serde + validated.

use serde::{Deserialize, Serialize};

use crate::config::{check_count, check_real, ConfigError};
use crate::ensemble::EnsembleConfig;

/// The lab's action range: its commands are `2.5 · tanh(u)`, ours `tanh(u)`
/// (RigasLab/REACT `RLtraining`). Its log-probabilities are ours − ln 2.5 per dimension,
/// its squared action errors 2.5² times ours.
pub const LAB_ACTION_RANGE: f64 = 2.5;

/// The lab's offline behaviour-cloning weight, 2.5 on squared errors of actions in its
/// ±2.5 units: 2.5 · 2.5² = 15.625 on ours.
pub const LAB_BC_WEIGHT: f64 = 2.5 * LAB_ACTION_RANGE * LAB_ACTION_RANGE;

/// The lab's target entropy −|A| on its log-probabilities, in our units:
/// −|A|(1 + ln 2.5) ≈ −3.83 for two flaps.
pub fn lab_target_entropy(act_dim: usize) -> f64 {
    -(act_dim as f64) * (1.0 + LAB_ACTION_RANGE.ln())
}

/// How rewards are standardised before the reward scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardStandardisation {
    /// Raw rewards (offline, as the lab).
    Off,
    /// Zero mean, unit variance over all the batch's loss positions.
    Batch,
    /// Per time index across the batch's sequences (the lab's `(r − r.mean(0)) /
    /// (r.std(0) + 1e-6)` over episodes that all start at the episode start): removes
    /// what every episode shares at that moment (the start transient, the baseline
    /// phase's end), keeps what differs between them. Needs whole episodes and a batch of
    /// at least 2.
    PerTimeIndex,
}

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
    pub reward_standardisation: RewardStandardisation,
    /// Initial temperature α.
    pub init_alpha: f64,
    /// Target entropy of the automatic temperature; `None`: the lab's, in our units
    /// ([`lab_target_entropy`], ≈ −3.83 for two flaps).
    pub target_entropy: Option<f64>,
    /// A fixed α (no temperature learning), as offline.
    pub fixed_alpha: Option<f64>,
    /// Weight of the behaviour-cloning term `mean((ã − a_data)²)` in the actor loss, `ã`
    /// the policy's sampled action (as the lab); 0 = off (online).
    pub bc_weight: f64,
    /// Weight of `E[Σ μ²]`, the actor's pre-tanh mean, in the actor loss (SAC v1's mean
    /// regulariser, 1e-3 there); 0 = off (the lab's). A pull towards the centre that grows
    /// with |μ|, against critics whose slope drives a command into saturation.
    #[serde(default)]
    pub mean_penalty: f64,
    /// The critics' target takes the actor's mean action at the next state and no entropy
    /// term: the value of the deterministic policy that is evaluated, not SAC's soft value
    /// of the sampled one (the lab's, `false`). Near the bounds the tanh squash shrinks the
    /// applied noise, and the noise costs servo power, so the soft value credits a held
    /// deflection near saturation with the exploration it no longer pays for.
    #[serde(default)]
    pub mean_target: bool,
    /// The actor's Q term at its mean action: the mean follows `∇_a min_i Q_i(s, tanh μ)`
    /// (a deterministic policy gradient), the spread follows SAC's `E[Q(s, tanh(μ + σε))]`
    /// with the mean held fixed; the entropy term is SAC's (the lab's, `false`: both from
    /// the sampled action). Q is concave in the action around a held command (the servo's
    /// θ̇² cost of a jump), so a sampled action pays about `c · Var(a)`, and the squash
    /// shrinks `Var(a)` near the bounds: SAC's actor is pulled outward by its own noise.
    #[serde(default)]
    pub mean_actor: bool,
    /// Merge every episode added into the actor's running observation statistics (taps
    /// only: `obs::NORMALISED_CHANNELS`). Not the lab's (it fed raw Cp: a ±0.025
    /// asymmetry signal beside a mean of −0.1 and a context value ≈ 2); `false` is.
    pub normalise_observations: bool,
    /// Clip each network's gradient norm to this; `None`: no clipping.
    pub max_grad_norm: Option<f64>,
    /// Seed of the learner's RNG (subset draws, replay sampling).
    pub seed: u64,
}

impl SacConfig {
    /// The lab's online setup: batch 6 whole episodes (4096 ticks), 40 updates per
    /// episode, γ 0.99, τ 0.05, Adam 3e-4, auto-α towards the lab's target entropy,
    /// rewards standardised per time index across the batch × 10, 2 critics with the full
    /// min.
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
            reward_standardisation: RewardStandardisation::PerTimeIndex,
            init_alpha: 1.0,
            target_entropy: None,
            fixed_alpha: None,
            bc_weight: 0.0,
            mean_penalty: 0.0,
            mean_target: false,
            mean_actor: false,
            normalise_observations: true,
            max_grad_norm: None,
            seed: 0,
        }
    }

    /// CPU/CI: batch 4 sub-sequences of 256 transitions with 32 of burn-in (so rewards
    /// are standardised over the batch: a window's time index is not the episode's), 4
    /// updates per episode, target entropy −6 (= −3 per flap), a tuning choice: with −2
    /// (the lab's −|A| read in our units, 1.8 nats wider than the lab's) the in-process
    /// runs kept raising α (0.9 → 3.4 in 45 min) and gave back their drag reduction; −6
    /// held α near 0.2 (README, "In-process training on the simulator").
    pub fn small() -> Self {
        Self {
            batch: 4,
            seq_len: Some(256),
            burn_in: 32,
            updates_per_episode: 4,
            reward_standardisation: RewardStandardisation::Batch,
            target_entropy: Some(-6.0),
            ..Self::paper()
        }
    }

    /// `paper`, `small`, or `medium`: the lab's protocol ([`SacConfig::paper`]: whole
    /// episodes, batch 6, 40 updates per episode, 240 transition-gradients per new
    /// transition) on the small networks, which a 2-core CPU can train at that rate
    /// (`ActorConfig::preset`).
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "paper" | "medium" => Ok(Self::paper()),
            "small" => Ok(Self::small()),
            other => Err(ConfigError::new("preset", format!("unknown preset {other:?} (paper, medium or small)"))),
        }
    }

    /// Transition-gradients per new transition: `updates_per_episode` batches of `batch`
    /// windows (their loss positions: burn-in excluded) or whole episodes of
    /// `episode_ticks`, per `new_ticks` new transitions.
    pub fn update_to_data_ratio(&self, episode_ticks: usize, new_ticks: usize) -> f64 {
        let window = self.seq_len.map_or(episode_ticks, |l| l.saturating_sub(self.burn_in).min(episode_ticks));
        (self.updates_per_episode * self.batch * window) as f64 / new_ticks.max(1) as f64
    }

    /// The offline variant of `self` (lab setup): behaviour cloning on sampled actions
    /// with the lab's weight ([`LAB_BC_WEIGHT`]), fixed α 0.1, no reward standardisation,
    /// and rewards in the lab's units: its reward `(ΔF·U − P)/(qU)` is ours `(ΔF·U −
    /// P)/(qUA)` times the frontal area `area_m2`, and the lab scales only inside the
    /// online standardisation. (α needs no conversion: the lab's log-probabilities differ
    /// from ours by a constant, which moves neither gradient.)
    pub fn offline(self, area_m2: f64) -> Self {
        Self {
            bc_weight: LAB_BC_WEIGHT,
            fixed_alpha: Some(0.1),
            reward_standardisation: RewardStandardisation::Off,
            reward_scale: area_m2,
            ..self
        }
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
        if self.reward_standardisation == RewardStandardisation::PerTimeIndex {
            if let Some(s) = self.seq_len {
                return Err(ConfigError::new(
                    "reward_standardisation",
                    format!("per-time-index needs whole episodes, seq_len is {s} (use \"batch\")"),
                ));
            }
            if self.batch < 2 {
                return Err(ConfigError::new(
                    "reward_standardisation",
                    "per-time-index needs a batch of at least 2 episodes (use \"batch\")".to_string(),
                ));
            }
        }
        check_real("reward_scale", self.reward_scale, 1e-9, 1e9)?;
        check_real("init_alpha", self.init_alpha, 1e-9, 1e6)?;
        if let Some(h) = self.target_entropy {
            check_real("target_entropy", h, -1e6, 1e6)?;
        }
        if let Some(a) = self.fixed_alpha {
            check_real("fixed_alpha", a, 0.0, 1e6)?;
        }
        check_real("bc_weight", self.bc_weight, 0.0, 1e6)?;
        check_real("mean_penalty", self.mean_penalty, 0.0, 1e6)?;
        if let Some(g) = self.max_grad_norm {
            check_real("max_grad_norm", g, 1e-12, 1e12)?;
        }
        Ok(())
    }
}
