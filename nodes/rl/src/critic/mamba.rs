//! The paper's critic (LEARNING.md): instant branch `concat(s, a) → Linear(hidden) → ReLU →
//! LayerNorm`; sequence branch `concat(s, a_prev) → Linear(d_model) → SiLU → Mamba block →
//! LayerNorm`; `concat → Linear(hidden) → ReLU → Linear(1)`.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Tensor};

use super::{linear, Critic, CriticConfig, InstantHead, ValueHead};
use crate::config::{check_count, ConfigError};
use crate::mamba::{MambaBlock, MambaConfig};
use crate::obs::OBS_DIM;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MambaCriticConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Width of the instant branch and the merge layer.
    pub hidden: usize,
    /// The sequence branch's block; its input layer is `d_model` wide.
    pub mamba: MambaConfig,
    /// A state-value branch and the action value centred on the policy (the module doc of
    /// [`crate::critic`]); absent in configs from before it: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub advantage: bool,
}

impl MambaCriticConfig {
    pub fn paper() -> Self {
        Self { obs_dim: OBS_DIM, act_dim: 2, hidden: 512, mamba: MambaConfig::paper(), advantage: false }
    }

    pub fn small() -> Self {
        Self { hidden: 64, mamba: MambaConfig::small(), ..Self::paper() }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        check_count("obs_dim", self.obs_dim, 1, 4096)?;
        check_count("act_dim", self.act_dim, 1, 16)?;
        check_count("hidden", self.hidden, 1, 8192)?;
        self.mamba.validate().map_err(|e| e.within("mamba"))
    }
}

#[derive(Debug)]
pub struct MambaCritic {
    vs: nn::VarStore,
    config: CriticConfig,
    head: InstantHead,
    seq_in: nn::Linear,
    block: MambaBlock,
    seq_norm: nn::LayerNorm,
    value: Option<ValueHead>,
}

impl MambaCritic {
    /// `config` must have passed validation ([`CriticConfig::build`] checks).
    pub fn new(config: MambaCriticConfig, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let dm = config.mamba.d_model;
        let head = InstantHead::new(&root, config.obs_dim, config.act_dim, config.hidden, dm);
        let seq_in = linear(&root / "seq_in", config.obs_dim + config.act_dim, dm);
        let block = MambaBlock::new(&root / "mamba", config.mamba.clone());
        let seq_norm = nn::layer_norm(&root / "seq_norm", vec![dm as i64], Default::default());
        // Created last, so the other weights are those of the same seed without it.
        let value = ValueHead::new(&root, config.advantage, config.obs_dim, config.hidden, dm);
        Self { vs, config: CriticConfig::Mamba(config), head, seq_in, block, seq_norm, value }
    }

    /// The Mamba block (e.g. to switch its scan implementation in a benchmark).
    pub fn block_mut(&mut self) -> &mut MambaBlock {
        &mut self.block
    }
}

impl Critic for MambaCritic {
    fn context(&self, obs: &Tensor, prev_act: &Tensor) -> Tensor {
        let x = self.seq_in.forward(&Tensor::cat(&[obs, prev_act], -1)).silu();
        self.seq_norm.forward(&self.block.forward(&x))
    }

    fn head(&self, obs: &Tensor, act: &Tensor, context: &Tensor) -> Tensor {
        self.head.forward(obs, act, context)
    }

    fn value(&self, obs: &Tensor, context: &Tensor) -> Option<Tensor> {
        self.value.as_ref().map(|v| v.forward(obs, context))
    }

    fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }

    fn config(&self) -> &CriticConfig {
        &self.config
    }
}
