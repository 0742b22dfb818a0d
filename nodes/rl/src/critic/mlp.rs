//! The vanilla-SAC critic (ablation): `concat(s_t, a_t)` through `layers` ReLU layers to
//! one value. It has no sequence context: its `Q_t` depends on step `t` alone.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::{linear, Critic, CriticConfig, ValueHead};
use crate::config::{check_count, ConfigError};
use crate::obs::OBS_DIM;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpCriticConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: usize,
    /// Hidden layers.
    pub layers: usize,
    /// A state-value branch and the action value centred on the policy (the module doc of
    /// [`crate::critic`]); absent in configs from before it: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub advantage: bool,
}

impl MlpCriticConfig {
    pub fn paper() -> Self {
        Self { obs_dim: OBS_DIM, act_dim: 2, hidden: 512, layers: 2, advantage: false }
    }

    pub fn small() -> Self {
        Self { hidden: 64, ..Self::paper() }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        check_count("obs_dim", self.obs_dim, 1, 4096)?;
        check_count("act_dim", self.act_dim, 1, 16)?;
        check_count("hidden", self.hidden, 1, 8192)?;
        check_count("layers", self.layers, 1, 16)
    }
}

#[derive(Debug)]
pub struct MlpCritic {
    vs: nn::VarStore,
    config: CriticConfig,
    layers: Vec<nn::Linear>,
    out: nn::Linear,
    value: Option<ValueHead>,
}

impl MlpCritic {
    pub fn new(config: MlpCriticConfig, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let mut layers = Vec::with_capacity(config.layers);
        let mut width = config.obs_dim + config.act_dim;
        for i in 0..config.layers {
            layers.push(linear(&root / format!("fc{i}"), width, config.hidden));
            width = config.hidden;
        }
        let out = linear(&root / "out", width, 1);
        let value = ValueHead::new(&root, config.advantage, config.obs_dim, config.hidden, 0);
        Self { vs, config: CriticConfig::Mlp(config), layers, out, value }
    }
}

impl Critic for MlpCritic {
    /// No context: `[B, L, 0]`.
    fn context(&self, obs: &Tensor, _prev_act: &Tensor) -> Tensor {
        let s = obs.size();
        Tensor::zeros([s[0], s[1], 0], (Kind::Float, obs.device()))
    }

    fn head(&self, obs: &Tensor, act: &Tensor, _context: &Tensor) -> Tensor {
        let x = self.layers.iter().fold(Tensor::cat(&[obs, act], -1), |x, l| l.forward(&x).relu());
        self.out.forward(&x)
    }

    /// Without a sequence context the value branch sees `s_t` alone.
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
