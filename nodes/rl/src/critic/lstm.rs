//! The LSTM-branch critic (ablation): the Mamba critic with its sequence branch
//! `concat(s, a_prev) → Linear(hidden) → SiLU → 1-layer LSTM(lstm_hidden) → LayerNorm`.
//! LSTM init as the actor's: input weights Xavier, recurrent orthogonal, forget-gate
//! bias 1.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Init, Module};
use tch::{Device, Kind, Tensor};

use super::{linear, Critic, CriticConfig, InstantHead, ValueHead};
use crate::config::{check_count, ConfigError};
use crate::obs::OBS_DIM;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LstmCriticConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Width of the instant branch, the merge layer and the LSTM's input layer.
    pub hidden: usize,
    pub lstm_hidden: usize,
    /// A state-value branch and the action value centred on the policy (the module doc of
    /// [`crate::critic`]); absent in configs from before it: off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub advantage: bool,
}

impl LstmCriticConfig {
    pub fn paper() -> Self {
        Self { obs_dim: OBS_DIM, act_dim: 2, hidden: 512, lstm_hidden: 512, advantage: false }
    }

    pub fn small() -> Self {
        Self { hidden: 64, lstm_hidden: 32, ..Self::paper() }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        check_count("obs_dim", self.obs_dim, 1, 4096)?;
        check_count("act_dim", self.act_dim, 1, 16)?;
        check_count("hidden", self.hidden, 1, 8192)?;
        check_count("lstm_hidden", self.lstm_hidden, 1, 8192)
    }
}

#[derive(Debug)]
pub struct LstmCritic {
    vs: nn::VarStore,
    config: CriticConfig,
    head: InstantHead,
    seq_in: nn::Linear,
    /// `weight_ih [4H, hidden]`, `weight_hh [4H, H]`, `bias_ih`, `bias_hh [4H]`.
    lstm: [Tensor; 4],
    seq_norm: nn::LayerNorm,
    value: Option<ValueHead>,
}

impl LstmCritic {
    pub fn new(config: LstmCriticConfig, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let (h, l) = (config.hidden as i64, config.lstm_hidden as i64);
        let head = InstantHead::new(&root, config.obs_dim, config.act_dim, config.hidden, config.lstm_hidden);
        let seq_in = linear(&root / "seq_in", config.obs_dim + config.act_dim, config.hidden);
        let lp = &root / "lstm";
        let xavier = (6.0 / (h + 4 * l) as f64).sqrt();
        let w_ih = lp.var("weight_ih", &[4 * l, h], Init::Uniform { lo: -xavier, up: xavier });
        let w_hh = lp.var("weight_hh", &[4 * l, l], Init::Orthogonal { gain: 1.0 });
        let b_ih = lp.var("bias_ih", &[4 * l], Init::Const(0.0));
        let b_hh = lp.var("bias_hh", &[4 * l], Init::Const(0.0));
        tch::no_grad(|| {
            // Forget-gate bias 1 (gate order i, f, g, o).
            let _ = b_ih.narrow(0, l, l).fill_(1.0);
        });
        let seq_norm = nn::layer_norm(&root / "seq_norm", vec![l], Default::default());
        let value = ValueHead::new(&root, config.advantage, config.obs_dim, config.hidden, config.lstm_hidden);
        let lstm = [w_ih, w_hh, b_ih, b_hh];
        Self { vs, config: CriticConfig::Lstm(config), head, seq_in, lstm, seq_norm, value }
    }
}

impl Critic for LstmCritic {
    fn context(&self, obs: &Tensor, prev_act: &Tensor) -> Tensor {
        let x = self.seq_in.forward(&Tensor::cat(&[obs, prev_act], -1)).silu();
        let (b, l) = (obs.size()[0], self.lstm[1].size()[1]);
        let z = Tensor::zeros([1, b, l], (Kind::Float, obs.device()));
        let w: Vec<&Tensor> = self.lstm.iter().collect();
        let (out, _, _) = x.lstm(&[&z, &z], &w, true, 1, 0.0, false, false, true);
        self.seq_norm.forward(&out)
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
