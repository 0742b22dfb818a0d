//! The critic ensemble (LEARNING.md): `N` critics (default 2, up to 10), each with a
//! target copy moved by Polyak averaging, and the aggregation of the target critics'
//! values into the bootstrap value of the SAC target:
//!
//! - [`TargetAggregation::Min`]: `min_i Q̃_i` over all `N` (clipped double Q; default);
//! - [`TargetAggregation::Redq`]: a uniformly random subset of `M` critics, then the min
//!   (REDQ, Chen et al. 2021);
//! - [`TargetAggregation::Pessimism`]: weights `softmax(β·[mean − Q̄_i]_+)` over the
//!   critics' batch means `Q̄_i` (so critics below the ensemble mean are favoured),
//!   weighted sampling of `M` critics without replacement, then the min.
//!
//! Subsets are drawn once per update (per batch, as in REDQ), from the caller's seeded RNG:
//! the same seed gives the same draws.

use rand::Rng;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::config::{check_count, check_real, ConfigError};
use crate::critic::{copy_of, Critic, CriticConfig};

/// Most critics in an ensemble.
pub const MAX_CRITICS: usize = 10;

/// How target critics are combined into the bootstrap value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TargetAggregation {
    Min,
    Redq { subset: usize },
    Pessimism { subset: usize, beta: f64 },
}

/// `min`, `redq:<subset>` or `pessimism:<subset>:<beta>` (the learner's `--aggregation`).
impl std::str::FromStr for TargetAggregation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let count = |v: &str| v.parse::<usize>().map_err(|_| format!("aggregation {s:?}: subset {v:?} is not a count"));
        match parts.as_slice() {
            ["min"] => Ok(Self::Min),
            ["redq", m] => Ok(Self::Redq { subset: count(m)? }),
            ["pessimism", m, b] => {
                let beta = b.parse::<f64>().map_err(|_| format!("aggregation {s:?}: beta {b:?} is not a number"))?;
                Ok(Self::Pessimism { subset: count(m)?, beta })
            }
            _ => Err(format!("unknown aggregation {s:?} (min, redq:<subset> or pessimism:<subset>:<beta>)")),
        }
    }
}

impl TargetAggregation {
    pub fn validate(&self, critics: usize) -> Result<(), ConfigError> {
        match self {
            Self::Min => Ok(()),
            Self::Redq { subset } => check_count("subset", *subset, 1, critics),
            Self::Pessimism { subset, beta } => {
                check_count("subset", *subset, 1, critics)?;
                check_real("beta", *beta, 0.0, 1e6)
            }
        }
    }

    /// Which of `N` critics enter the min, given their batch means `q_means` (one per
    /// critic). Sorted ascending.
    pub fn select(&self, q_means: &[f64], rng: &mut impl Rng) -> Vec<usize> {
        let n = q_means.len();
        let mut chosen = match self {
            Self::Min => (0..n).collect(),
            Self::Redq { subset } => rand::seq::index::sample(rng, n, (*subset).min(n)).into_vec(),
            Self::Pessimism { subset, beta } => {
                let mut w = pessimism_weights(q_means, *beta);
                let mut chosen = Vec::with_capacity(*subset);
                for _ in 0..(*subset).min(n) {
                    let total: f64 = w.iter().sum();
                    let mut x = rng.gen::<f64>() * total;
                    // The last positive weight catches rounding at the top end.
                    let mut pick = w.iter().rposition(|&wi| wi > 0.0).unwrap_or(0);
                    for (i, &wi) in w.iter().enumerate() {
                        if wi > 0.0 && x < wi {
                            pick = i;
                            break;
                        }
                        x -= wi;
                    }
                    chosen.push(pick);
                    w[pick] = 0.0;
                }
                chosen
            }
        };
        chosen.sort_unstable();
        chosen
    }

    /// The aggregated target value `[B, L, 1]` of the target critics' values `q` (each
    /// `[B, L, 1]`) and the critics used. `mask [B, L, 1]` selects the positions that
    /// enter the batch means.
    pub fn aggregate(&self, q: &[Tensor], mask: &Tensor, rng: &mut impl Rng) -> (Tensor, Vec<usize>) {
        let means: Vec<f64> = match self {
            Self::Pessimism { .. } => q.iter().map(|qi| masked_mean(qi, mask).double_value(&[])).collect(),
            _ => vec![0.0; q.len()],
        };
        let chosen = self.select(&means, rng);
        let picked: Vec<&Tensor> = chosen.iter().map(|&i| &q[i]).collect();
        (Tensor::stack(&picked, 0).amin(0, false), chosen)
    }
}

/// `softmax(β·[mean − Q̄_i]_+)`.
pub fn pessimism_weights(q_means: &[f64], beta: f64) -> Vec<f64> {
    let n = q_means.len().max(1) as f64;
    let mean = q_means.iter().sum::<f64>() / n;
    let logits: Vec<f64> = q_means.iter().map(|q| beta * (mean - q).max(0.0)).collect();
    let top = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| x / s).collect()
}

/// `Σ x·mask / max(Σ mask, 1)` (shapes broadcast).
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    (x * mask).sum(Kind::Float) / (mask.sum(Kind::Float) * x.numel() as f64 / mask.numel() as f64).clamp_min(1.0)
}

/// `θ' ← τ·θ + (1 − τ)·θ'` for every variable of `target` (same names in `source`).
pub fn soft_update(target: &mut VarStore, source: &VarStore, tau: f64) {
    let src = source.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            if let Some(s) = src.get(&name) {
                let _ = t.lerp_(s, tau);
            }
        }
    });
}

/// Sizes of the ensemble.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleConfig {
    pub critics: usize,
    pub target: TargetAggregation,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self { critics: 2, target: TargetAggregation::Min }
    }
}

impl EnsembleConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_count("critics", self.critics, 1, MAX_CRITICS)?;
        self.target.validate(self.critics).map_err(|e| e.within("target"))
    }
}

/// `N` critics and their targets (initialised equal).
#[derive(Debug)]
pub struct Ensemble {
    pub critics: Vec<Box<dyn Critic>>,
    pub targets: Vec<Box<dyn Critic>>,
}

impl Ensemble {
    /// `n` independently initialised critics of `config` on `device`.
    pub fn new(config: &CriticConfig, n: usize, device: Device) -> Result<Self, ConfigError> {
        check_count("critics", n, 1, MAX_CRITICS)?;
        let mut critics = Vec::with_capacity(n);
        let mut targets = Vec::with_capacity(n);
        for _ in 0..n {
            let c = config.build(device)?;
            targets.push(copy_of(c.as_ref())?);
            critics.push(c);
        }
        Ok(Self { critics, targets })
    }

    pub fn len(&self) -> usize {
        self.critics.len()
    }

    pub fn is_empty(&self) -> bool {
        self.critics.is_empty()
    }

    /// Polyak step of every target towards its critic.
    pub fn soft_update(&mut self, tau: f64) {
        for (t, c) in self.targets.iter_mut().zip(&self.critics) {
            soft_update(t.var_store_mut(), c.var_store(), tau);
        }
    }
}
