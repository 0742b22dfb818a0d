//! Critics: sequence-to-sequence action values `Q(s_t, a_t | s_≤t, a_<t)` over whole
//! sequences (LEARNING.md), behind one [`Critic`] trait so the SAC update, the ensemble and
//! the benchmark never know which one they run:
//!
//! - [`MambaCritic`]: the paper's critic, an instant branch on `(s_t, a_t)` and a sequence
//!   branch on `(s_t, a_{t−1})` through a Mamba block ([`crate::mamba`]);
//! - [`LstmCritic`]: the same with an LSTM as the sequence branch (ablation);
//! - [`MlpCritic`]: vanilla SAC, `(s_t, a_t)` only, no sequence context (ablation).
//!
//! The sequence branch never sees the current action, so a critic splits into
//! [`Critic::context`] (the expensive, action-free part over the sequence) and
//! [`Critic::head`] (the cheap per-step part that takes the action). The actor's loss
//! evaluates the critics at the policy's actions through `head` alone, on a context
//! computed once.
//!
//! All three are strictly causal: `Q_τ` depends on inputs up to `τ` only (tested).
//!
//! **Advantage head** (`advantage = true` in any of the three configs; off by default, the
//! lab's critics): a second, action-free branch gives a state value `V(s)` and the critic's
//! action value is [`action_value`] `= V(s) + H(s, a) − H(s, ā)`, with `H` the head above
//! and `ā` the policy's mean action at the same state (the dueling form of Wang et al. 2016,
//! centred on the policy instead of an average over actions). `H` then learns only from how
//! the taken action deviates from the policy's, the exploration, while the state's large
//! value goes to `V`: an action input that correlates with the state (a held level that
//! the policy changes slowly) cannot stand in for it.
//!
//! Back-propagate critic losses with [`crate::scan::backward`] (or [`crate::optim::Adam::
//! backward_step`], which uses it): on a CPU the Mamba critic's scan is the fused kernel,
//! whose gradient a plain `loss.backward()` does not reach.

mod lstm;
mod mamba;
mod mlp;

pub use lstm::{LstmCritic, LstmCriticConfig};
pub use mamba::{MambaCritic, MambaCriticConfig};
pub use mlp::{MlpCritic, MlpCriticConfig};

use serde::{Deserialize, Serialize};
use tch::nn::{self, Init, Module};
use tch::{Device, Tensor};

use crate::config::ConfigError;

/// A critic network in its own VarStore.
pub trait Critic: Send + std::fmt::Debug {
    /// The action-free sequence context `[B, L, F]` from `obs [B, L, obs_dim]` and
    /// `prev_act [B, L, act_dim]` (`a_{t−1}`, zero at episode start). `F` may be 0.
    fn context(&self, obs: &Tensor, prev_act: &Tensor) -> Tensor;

    /// `Q [B, L, 1]` from `obs [B, L, obs_dim]`, `act [B, L, act_dim]` and a context
    /// from [`Critic::context`] over the same positions.
    fn head(&self, obs: &Tensor, act: &Tensor, context: &Tensor) -> Tensor;

    /// The state value `V [B, L, 1]` of a critic with an advantage head (see the module
    /// doc), from the same inputs as [`Critic::head`] but the action; `None` without one.
    fn value(&self, _obs: &Tensor, _context: &Tensor) -> Option<Tensor> {
        None
    }

    /// The head's `Q [B, L, 1]` of `(s_t, a_t)` after the history `(s_≤t, a_<t)` (for a
    /// critic with an advantage head the action value is [`action_value`]).
    fn forward(&self, obs: &Tensor, act: &Tensor, prev_act: &Tensor) -> Tensor {
        self.head(obs, act, &self.context(obs, prev_act))
    }

    /// The parameters (names are the safetensors tensor names).
    fn var_store(&self) -> &nn::VarStore;
    fn var_store_mut(&mut self) -> &mut nn::VarStore;
    fn config(&self) -> &CriticConfig;
}

/// Which critic, with its sizes. JSON: `{"kind": "mamba", "obs_dim": 65, ...}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CriticConfig {
    Mamba(MambaCriticConfig),
    Lstm(LstmCriticConfig),
    Mlp(MlpCriticConfig),
}

/// The three critic kinds, for presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticKind {
    Mamba,
    Lstm,
    Mlp,
}

impl std::str::FromStr for CriticKind {
    type Err = ConfigError;
    fn from_str(s: &str) -> Result<Self, ConfigError> {
        match s {
            "mamba" => Ok(Self::Mamba),
            "lstm" => Ok(Self::Lstm),
            "mlp" => Ok(Self::Mlp),
            other => Err(ConfigError::new("kind", format!("unknown critic {other:?} (mamba, lstm or mlp)"))),
        }
    }
}

impl CriticConfig {
    /// The lab's sizes (LEARNING.md): hidden 512; Mamba d_model 512, d_state 64, d_conv 4,
    /// expand 2; LSTM 512.
    pub fn paper(kind: CriticKind) -> Self {
        match kind {
            CriticKind::Mamba => Self::Mamba(MambaCriticConfig::paper()),
            CriticKind::Lstm => Self::Lstm(LstmCriticConfig::paper()),
            CriticKind::Mlp => Self::Mlp(MlpCriticConfig::paper()),
        }
    }

    /// CPU tests and CI: hidden 64; Mamba d_model 32, d_state 8; LSTM 32.
    pub fn small(kind: CriticKind) -> Self {
        match kind {
            CriticKind::Mamba => Self::Mamba(MambaCriticConfig::small()),
            CriticKind::Lstm => Self::Lstm(LstmCriticConfig::small()),
            CriticKind::Mlp => Self::Mlp(MlpCriticConfig::small()),
        }
    }

    /// `paper`, or `small` and `medium` (the small networks).
    pub fn preset(name: &str, kind: CriticKind) -> Result<Self, ConfigError> {
        match name {
            "paper" => Ok(Self::paper(kind)),
            "small" | "medium" => Ok(Self::small(kind)),
            other => Err(ConfigError::new("preset", format!("unknown preset {other:?} (paper, medium or small)"))),
        }
    }

    pub fn kind(&self) -> CriticKind {
        match self {
            Self::Mamba(_) => CriticKind::Mamba,
            Self::Lstm(_) => CriticKind::Lstm,
            Self::Mlp(_) => CriticKind::Mlp,
        }
    }

    /// `(obs_dim, act_dim)`.
    pub fn io(&self) -> (usize, usize) {
        match self {
            Self::Mamba(c) => (c.obs_dim, c.act_dim),
            Self::Lstm(c) => (c.obs_dim, c.act_dim),
            Self::Mlp(c) => (c.obs_dim, c.act_dim),
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        match self {
            Self::Mamba(c) => c.validate(),
            Self::Lstm(c) => c.validate(),
            Self::Mlp(c) => c.validate(),
        }
    }

    /// Whether the critic has an advantage head (see the module doc).
    pub fn advantage(&self) -> bool {
        match self {
            Self::Mamba(c) => c.advantage,
            Self::Lstm(c) => c.advantage,
            Self::Mlp(c) => c.advantage,
        }
    }

    /// The same critic with or without an advantage head.
    pub fn with_advantage(mut self, on: bool) -> Self {
        match &mut self {
            Self::Mamba(c) => c.advantage = on,
            Self::Lstm(c) => c.advantage = on,
            Self::Mlp(c) => c.advantage = on,
        }
        self
    }

    /// A freshly initialised critic on `device` (seed libtorch first for reproducible
    /// weights).
    pub fn build(&self, device: Device) -> Result<Box<dyn Critic>, ConfigError> {
        self.validate()?;
        Ok(match self {
            Self::Mamba(c) => Box::new(MambaCritic::new(c.clone(), device)),
            Self::Lstm(c) => Box::new(LstmCritic::new(c.clone(), device)),
            Self::Mlp(c) => Box::new(MlpCritic::new(c.clone(), device)),
        })
    }
}

/// The critic's action value of `act` at states whose policy mean action is `centre`
/// (`[B, L, act_dim]`, treated as a constant): `V + H(act) − H(centre)` with an advantage
/// head, `H(act)` without one (`centre` unused).
pub fn action_value(critic: &dyn Critic, obs: &Tensor, act: &Tensor, centre: &Tensor, context: &Tensor) -> Tensor {
    let q = critic.head(obs, act, context);
    match critic.value(obs, context) {
        Some(v) => v + q - critic.head(obs, &centre.detach(), context),
        None => q,
    }
}

/// A second critic of the same architecture holding a copy of `src`'s weights (a target
/// network).
pub fn copy_of(src: &dyn Critic) -> Result<Box<dyn Critic>, ConfigError> {
    let mut c = src.config().build(src.var_store().device())?;
    c.var_store_mut().copy(src.var_store()).map_err(|e| ConfigError::new("critic", format!("copying weights: {e}")))?;
    Ok(c)
}

/// Kaiming-uniform weights and zero biases (the actor's init, LEARNING.md).
pub(crate) fn linear(p: nn::Path<'_>, i: usize, o: usize) -> nn::Linear {
    let cfg =
        nn::LinearConfig { ws_init: nn::init::DEFAULT_KAIMING_UNIFORM, bs_init: Some(Init::Const(0.0)), bias: true };
    nn::linear(p, i as i64, o as i64, cfg)
}

/// The advantage head's state value: `s → Linear → ReLU → LayerNorm`, then `concat(·,
/// context) → Linear → ReLU → Linear(1)`, the instant head's shape without the action.
#[derive(Debug)]
pub(crate) struct ValueHead {
    instant: nn::Linear,
    instant_norm: nn::LayerNorm,
    merge: nn::Linear,
    out: nn::Linear,
}

impl ValueHead {
    /// `Some` when `advantage` (tensor names under `value.`).
    pub(crate) fn new(
        root: &nn::Path<'_>,
        advantage: bool,
        obs_dim: usize,
        hidden: usize,
        context: usize,
    ) -> Option<Self> {
        let p = root / "value";
        advantage.then(|| Self {
            instant: linear(&p / "instant", obs_dim, hidden),
            instant_norm: nn::layer_norm(&p / "instant_norm", vec![hidden as i64], Default::default()),
            merge: linear(&p / "merge", hidden + context, hidden),
            out: linear(&p / "out", hidden, 1),
        })
    }

    pub(crate) fn forward(&self, obs: &Tensor, context: &Tensor) -> Tensor {
        let inst = self.instant_norm.forward(&self.instant.forward(obs).relu());
        self.out.forward(&self.merge.forward(&Tensor::cat(&[&inst, context], -1)).relu())
    }
}

/// The instant branch `concat(s, a) → Linear → ReLU → LayerNorm` and the merge
/// `concat(instant, context) → Linear → ReLU → Linear(1)` shared by the Mamba and LSTM
/// critics.
#[derive(Debug)]
pub(crate) struct InstantHead {
    instant: nn::Linear,
    instant_norm: nn::LayerNorm,
    merge: nn::Linear,
    out: nn::Linear,
}

impl InstantHead {
    pub(crate) fn new(root: &nn::Path<'_>, obs_dim: usize, act_dim: usize, hidden: usize, context: usize) -> Self {
        Self {
            instant: linear(root / "instant", obs_dim + act_dim, hidden),
            instant_norm: nn::layer_norm(root / "instant_norm", vec![hidden as i64], Default::default()),
            merge: linear(root / "merge", hidden + context, hidden),
            out: linear(root / "out", hidden, 1),
        }
    }

    pub(crate) fn forward(&self, obs: &Tensor, act: &Tensor, context: &Tensor) -> Tensor {
        let inst = self.instant_norm.forward(&self.instant.forward(&Tensor::cat(&[obs, act], -1)).relu());
        self.out.forward(&self.merge.forward(&Tensor::cat(&[&inst, context], -1)).relu())
    }
}
