//! The learner's configuration: a preset (`small`, `medium`, `paper`) with overrides,
//! validated at start-up, and the configs of the actor, critics and SAC derived from it.

use react_messages::reward::RewardConfig;
use react_rl::critic::{CriticConfig, CriticKind};
use react_rl::obs::OBS_DIM;
use react_rl::{ActorConfig, SacConfig, TargetAggregation};
use serde::{Deserialize, Serialize};
use tch::Device;

/// A config error naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct TrainerConfigError {
    pub field: String,
    pub problem: String,
}

/// Networks, SAC and replay: a preset, then any section given in full replaces the
/// preset's (`[node.config.trainer.sac]` takes every SacConfig field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainerConfig {
    /// `small` (CPU, CI), `medium` (the small networks trained with the lab's protocol)
    /// or `paper` (LEARNING.md sizes and protocol).
    pub preset: String,
    /// `mamba` (the paper's), `lstm` or `mlp` (ablations).
    pub critic_kind: String,
    pub actor: Option<ActorConfig>,
    pub critic: Option<CriticConfig>,
    pub sac: Option<SacConfig>,
    /// Replay buffer memory budget, MiB (oldest episodes are evicted beyond it).
    pub replay_budget_mib: u64,
    /// `auto` (CUDA when available), `cpu` or `cuda`.
    pub device: String,
    /// Seeds libtorch (weights, sampling) and the learner's RNG.
    pub seed: u64,
    /// libtorch intra-op threads on the CPU (small networks train several times faster
    /// on one thread than on two that the OS shares with the loop).
    pub threads: usize,
    pub reward: RewardConfig,
}

impl Default for TrainerConfig {
    fn default() -> Self {
        Self {
            preset: "small".into(),
            critic_kind: "mamba".into(),
            actor: None,
            critic: None,
            sac: None,
            replay_budget_mib: 2048,
            device: "auto".into(),
            seed: 1,
            threads: 1,
            reward: RewardConfig::default(),
        }
    }
}

fn kind(name: &str) -> Result<CriticKind, TrainerConfigError> {
    match name {
        "mamba" => Ok(CriticKind::Mamba),
        "lstm" => Ok(CriticKind::Lstm),
        "mlp" => Ok(CriticKind::Mlp),
        other => Err(TrainerConfigError {
            field: "critic_kind".into(),
            problem: format!("unknown {other:?} (mamba, lstm or mlp)"),
        }),
    }
}

impl TrainerConfig {
    pub fn preset(preset: &str, critic: &str, seed: u64) -> anyhow::Result<Self> {
        let c = Self { preset: preset.into(), critic_kind: critic.into(), seed, ..Self::default() };
        c.validate()?;
        Ok(c)
    }

    /// The preset's SAC settings with another target entropy and/or a fixed α.
    pub fn with_temperature(mut self, target_entropy: Option<f64>, fixed_alpha: Option<f64>) -> anyhow::Result<Self> {
        if target_entropy.is_none() && fixed_alpha.is_none() {
            return Ok(self);
        }
        let mut s = self.sac_config()?;
        if let Some(h) = target_entropy {
            s.target_entropy = Some(h);
        }
        if let Some(a) = fixed_alpha {
            s.fixed_alpha = Some(a);
        }
        self.sac = Some(s);
        self.validate()?;
        Ok(self)
    }

    /// The preset's SAC settings with another ensemble size and/or target aggregation
    /// (the ablations); validated against each other.
    pub fn with_ensemble(mut self, critics: Option<usize>, target: Option<TargetAggregation>) -> anyhow::Result<Self> {
        if critics.is_none() && target.is_none() {
            return Ok(self);
        }
        let mut s = self.sac_config()?;
        if let Some(n) = critics {
            s.ensemble.critics = n;
        }
        if let Some(t) = target {
            s.ensemble.target = t;
        }
        self.sac = Some(s);
        self.validate()?;
        Ok(self)
    }

    /// The preset's SAC settings with the critics' target and/or the actor's Q term on
    /// the actor's mean action ([`react_rl::SacConfig::mean_target`],
    /// [`react_rl::SacConfig::mean_actor`]); `false` leaves the preset's.
    pub fn with_mean_action(mut self, target: bool, actor: bool) -> anyhow::Result<Self> {
        if !target && !actor {
            return Ok(self);
        }
        let mut s = self.sac_config()?;
        s.mean_target |= target;
        s.mean_actor |= actor;
        self.sac = Some(s);
        self.validate()?;
        Ok(self)
    }

    /// The preset's critics with an advantage head ([`react_rl::critic`]'s module doc);
    /// `false` leaves the preset's.
    pub fn with_advantage_head(mut self, on: bool) -> anyhow::Result<Self> {
        if on {
            self.critic = Some(self.critic_config()?.with_advantage(true));
            self.validate()?;
        }
        Ok(self)
    }

    /// The preset's SAC settings with a penalty on the actor's pre-tanh mean
    /// ([`react_rl::SacConfig::mean_penalty`]).
    pub fn with_mean_penalty(mut self, weight: Option<f64>) -> anyhow::Result<Self> {
        let Some(w) = weight else { return Ok(self) };
        let mut s = self.sac_config()?;
        s.mean_penalty = w;
        self.sac = Some(s);
        self.validate()?;
        Ok(self)
    }

    /// The preset's SAC settings with the observation normaliser on or off.
    pub fn with_obs_norm(mut self, on: bool) -> anyhow::Result<Self> {
        let mut s = self.sac_config()?;
        if s.normalise_observations != on {
            s.normalise_observations = on;
            self.sac = Some(s);
        }
        Ok(self)
    }

    /// Another replay budget, MiB (a 4097-tick episode of 65 channels is ≈ 1.1 MiB): the
    /// oldest episodes are evicted beyond it, so a small budget learns from recent
    /// policies only.
    pub fn with_replay_budget(mut self, mib: Option<u64>) -> anyhow::Result<Self> {
        if let Some(m) = mib {
            self.replay_budget_mib = m;
            self.validate()?;
        }
        Ok(self)
    }

    fn err(field: &str, e: impl std::fmt::Display) -> TrainerConfigError {
        TrainerConfigError { field: field.into(), problem: e.to_string() }
    }

    pub fn actor_config(&self) -> Result<ActorConfig, TrainerConfigError> {
        match &self.actor {
            Some(a) => Ok(a.clone()),
            None => ActorConfig::preset(&self.preset).map_err(|e| Self::err("preset", e)),
        }
    }

    pub fn critic_config(&self) -> Result<CriticConfig, TrainerConfigError> {
        match &self.critic {
            Some(c) => Ok(c.clone()),
            None => CriticConfig::preset(&self.preset, kind(&self.critic_kind)?).map_err(|e| Self::err("preset", e)),
        }
    }

    pub fn sac_config(&self) -> Result<SacConfig, TrainerConfigError> {
        let mut s = match &self.sac {
            Some(s) => s.clone(),
            None => SacConfig::preset(&self.preset).map_err(|e| Self::err("preset", e))?,
        };
        s.seed = self.seed;
        Ok(s)
    }

    pub fn updates_per_episode(&self) -> usize {
        self.sac_config().map_or(40, |s| s.updates_per_episode)
    }

    pub fn device(&self) -> Result<Device, TrainerConfigError> {
        match self.device.as_str() {
            "auto" => Ok(Device::cuda_if_available()),
            "cpu" => Ok(Device::Cpu),
            "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
            "cuda" => Err(Self::err("device", "cuda requested but libtorch sees no CUDA device")),
            other => Err(Self::err("device", format!("unknown {other:?} (auto, cpu or cuda)"))),
        }
    }

    pub fn validate(&self) -> Result<(), TrainerConfigError> {
        let a = self.actor_config()?;
        a.validate().map_err(|e| Self::err("actor", e))?;
        let c = self.critic_config()?;
        c.validate().map_err(|e| Self::err("critic", e))?;
        self.sac_config()?.validate().map_err(|e| Self::err("sac", e))?;
        if c.io() != (a.obs_dim, a.act_dim) {
            return Err(Self::err(
                "critic",
                format!("sizes {:?} do not match the actor's ({}, {})", c.io(), a.obs_dim, a.act_dim),
            ));
        }
        if a.obs_dim != OBS_DIM {
            return Err(Self::err(
                "actor.obs_dim",
                format!("the observation pipeline gives {OBS_DIM} values, got {}", a.obs_dim),
            ));
        }
        if !(16..=1_048_576).contains(&self.replay_budget_mib) {
            return Err(Self::err(
                "replay_budget_mib",
                format!("expected 16 to 1048576, got {}", self.replay_budget_mib),
            ));
        }
        self.device()?;
        if !(1..=256).contains(&self.threads) {
            return Err(Self::err("threads", format!("expected 1 to 256, got {}", self.threads)));
        }
        if self.reward.window_ticks == 0 {
            return Err(Self::err("reward.window_ticks", "must be at least 1"));
        }
        Ok(())
    }
}
