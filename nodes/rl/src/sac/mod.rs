//! Soft actor-critic over batches of whole sequences (LEARNING.md): the LSTM actor, an
//! ensemble of sequence critics with target copies, automatic or fixed temperature, and
//! the offline behaviour-cloning term.
//!
//! One [`Sac::update`] on a [`Batch`] of `B` sequences of `S` transitions:
//!
//! 1. the actor runs once over all `S + 1` observations (zero LSTM state at the sequence
//!    start), giving `ã_t ~ π(·|h_t)` and `log π(ã_t|h_t)` for `t = 0..=S`;
//! 2. target: the target critics run over the same `S + 1` positions with the recorded
//!    previous actions, so the value at position `t + 1` is `Q̃(s_{t+1}, ã_{t+1})` after
//!    the recorded history up to `t` (the sequence branch only ever sees recorded actions;
//!    only the instant branch sees `ã_{t+1}`). `y_t = r̂_t + γ(1 − d_t)[agg_i Q̃_i −
//!    α log π(ã_{t+1})]`, no gradient;
//! 3. critics: `Q_i(s_t, a_t)` over positions `0..S−1`, loss the mean over critics of the
//!    masked MSE to `y`; one Adam step per critic;
//! 4. actor: the updated critics' sequence contexts (no gradient; they do not depend on
//!    the current action) and their heads at `ã_t`: loss `E[α log π − min_i Q_i] +
//!    w_bc·E[(ã − a_data)²] + w_μ·E[Σ μ²]` (with [`SacConfig::mean_actor`], the Q term's
//!    gradient reaches the mean at `tanh μ` and the spread at the sample: [`q_at_mean`]);
//! 5. temperature (when not fixed): loss `−log α · E[log π + H̄]`, `H̄` the lab's target
//!    in our units by default ([`config::lab_target_entropy`]);
//! 6. Polyak step of the targets.
//!
//! Critics with an advantage head ([`crate::critic`]) are evaluated everywhere above as
//! [`action_value`], centred on the current actor's mean action `tanh μ_t` (no gradient)
//! at the same position.
//!
//! `r̂` is the reward standardised as configured ([`RewardStandardisation`]) times the
//! reward scale. Every expectation is over the loss positions (`mask`): burn-in and
//! padding are excluded, though their inputs still shape the recurrent state.

mod batch;
mod config;
mod probe;
mod state;

pub use batch::Batch;
pub use config::{lab_target_entropy, RewardStandardisation, SacConfig, LAB_ACTION_RANGE, LAB_BC_WEIGHT};
pub use probe::{Probe, ProbePoint};
pub use state::{LearnerMeta, LEARNER_FORMAT};

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;
use tch::nn::{self, Init};
use tch::{Device, Kind, Tensor};

use crate::actor::{squashed_from_noise, Actor, ActorConfig, Sample};
use crate::checkpoint::CheckpointError;
use crate::config::ConfigError;
use crate::critic::{action_value, CriticConfig};
use crate::ensemble::{masked_mean, Ensemble};
use crate::optim::Adam;
use crate::replay::{ReplayBuffer, ReplayError, SampleSpec};
use crate::store::StoreError;

/// Why an update or a learner state was refused.
#[derive(Debug, thiserror::Error)]
pub enum SacError {
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    #[error("batch: {0}")]
    Batch(String),
    #[error("replay: {0}")]
    Replay(#[from] ReplayError),
    #[error("{0}")]
    Store(#[from] StoreError),
    #[error("actor checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
    #[error("learner state: {0}")]
    State(String),
}

/// What one update did (one JSON object per update for the learner's log).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UpdateStats {
    /// Updates done, this one included.
    pub update: u64,
    /// Mean over critics of the masked MSE to the target.
    pub critic_loss: f64,
    /// The actor loss, behaviour cloning included.
    pub actor_loss: f64,
    /// α used in this update's losses.
    pub alpha: f64,
    /// `−E[log π]` over the loss positions.
    pub entropy: f64,
    /// Mean `Q_i(s_t, a_t)` over critics and loss positions.
    pub mean_q: f64,
    /// Disagreement: the standard deviation across critics, averaged over positions.
    pub q_std: f64,
    /// Mean target `y`.
    pub target_mean: f64,
    /// The behaviour-cloning term (before its weight), when on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bc_loss: Option<f64>,
    /// `E[Σ μ²]` of the actor's pre-tanh mean (before its weight), when penalised.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_penalty: Option<f64>,
    /// Target critics that entered the aggregation.
    pub target_critics: Vec<usize>,
    /// Transitions in the losses.
    pub transitions: u64,
}

/// The learner: actor, critics, targets, temperature, optimisers, counters.
#[derive(Debug)]
pub struct Sac {
    pub actor: Actor,
    pub ensemble: Ensemble,
    /// Holds `log_alpha` `[1]`.
    pub temperature: nn::VarStore,
    log_alpha: Tensor,
    pub config: SacConfig,
    actor_opt: Adam,
    critic_opts: Vec<Adam>,
    alpha_opt: Option<Adam>,
    rng: Xoshiro256PlusPlus,
    /// Gradient updates done.
    pub updates: u64,
    /// Episodes the caller reported learning from (bookkeeping for checkpoints).
    pub episodes: u64,
}

impl Sac {
    /// A fresh learner on `device` (call `tch::manual_seed` first for reproducible
    /// weights; `config.seed` seeds the learner's own RNG).
    pub fn new(
        actor: &ActorConfig,
        critic: &CriticConfig,
        config: SacConfig,
        device: Device,
    ) -> Result<Self, SacError> {
        actor.validate().map_err(|e| ConfigError::new("actor", e))?;
        let actor = Actor::new(actor.clone(), device).map_err(|e| ConfigError::new("actor", e))?;
        Self::with_actor(actor, critic, config)
    }

    /// A learner around an existing actor (e.g. one loaded from a checkpoint for offline
    /// fine-tuning), with fresh critics on the actor's device.
    pub fn with_actor(actor: Actor, critic: &CriticConfig, config: SacConfig) -> Result<Self, SacError> {
        config.validate().map_err(|e| e.within("sac"))?;
        critic.validate().map_err(|e| e.within("critic"))?;
        let (o, a) = critic.io();
        if (o, a) != (actor.config.obs_dim, actor.config.act_dim) {
            return Err(ConfigError::new(
                "critic.obs_dim",
                format!(
                    "critic takes {o} observations and {a} actions, the actor {} and {}",
                    actor.config.obs_dim, actor.config.act_dim
                ),
            )
            .into());
        }
        let device = actor.device();
        let ensemble = Ensemble::new(critic, config.ensemble.critics, device).map_err(|e| e.within("critic"))?;
        let temperature = nn::VarStore::new(device);
        let init = config.fixed_alpha.unwrap_or(config.init_alpha).max(1e-12).ln();
        let log_alpha = temperature.root().var("log_alpha", &[1], Init::Const(init));
        let mut actor_opt = Adam::new(&[&actor.vs], config.lr_actor);
        actor_opt.max_grad_norm = config.max_grad_norm;
        let critic_opts = ensemble
            .critics
            .iter()
            .map(|c| {
                let mut o = Adam::new(&[c.var_store()], config.lr_critic);
                o.max_grad_norm = config.max_grad_norm;
                o
            })
            .collect();
        let alpha_opt = config.fixed_alpha.is_none().then(|| Adam::new(&[&temperature], config.lr_alpha));
        let rng = Xoshiro256PlusPlus::seed_from_u64(config.seed);
        Ok(Self {
            actor,
            ensemble,
            temperature,
            log_alpha,
            config,
            actor_opt,
            critic_opts,
            alpha_opt,
            rng,
            updates: 0,
            episodes: 0,
        })
    }

    pub fn device(&self) -> Device {
        self.actor.device()
    }

    /// The current temperature.
    pub fn alpha(&self) -> f64 {
        match self.config.fixed_alpha {
            Some(a) => a,
            None => self.log_alpha.double_value(&[0]).exp(),
        }
    }

    pub fn target_entropy(&self) -> f64 {
        self.config.target_entropy.unwrap_or_else(|| lab_target_entropy(self.actor.config.act_dim))
    }

    /// The learner's RNG (subset draws; [`Sac::update_from`] samples with it too).
    pub fn rng_mut(&mut self) -> &mut Xoshiro256PlusPlus {
        &mut self.rng
    }

    /// How [`Sac::update_from`] samples: the config's batch, sub-sequence and burn-in.
    pub fn sample_spec(&self) -> SampleSpec {
        SampleSpec { batch: self.config.batch, seq_len: self.config.seq_len, burn_in: self.config.burn_in }
    }

    /// `updates` updates, each on a fresh batch sampled from `replay` with the learner's
    /// RNG onto the learner's device.
    pub fn update_from(&mut self, replay: &ReplayBuffer, updates: usize) -> Result<Vec<UpdateStats>, SacError> {
        let spec = self.sample_spec();
        let device = self.device();
        let mut out = Vec::with_capacity(updates);
        for _ in 0..updates {
            let batch = replay.sample(&spec, &mut self.rng, device)?;
            out.push(self.update(&batch)?);
        }
        Ok(out)
    }

    /// `r̂`: standardised as configured, times the reward scale.
    fn scaled_reward(&self, reward: &Tensor, mask: &Tensor) -> Tensor {
        let r = match self.config.reward_standardisation {
            RewardStandardisation::Off => reward.shallow_clone(),
            RewardStandardisation::Batch => standardised_over_batch(reward, mask),
            RewardStandardisation::PerTimeIndex => standardised_per_time_index(reward, mask),
        };
        r * self.config.reward_scale
    }

    /// One SAC update on `batch` (see the module doc). The batch is moved to the
    /// learner's device if it is elsewhere.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats, SacError> {
        let (obs_dim, act_dim) = (self.actor.config.obs_dim, self.actor.config.act_dim);
        batch.validate(obs_dim, act_dim).map_err(SacError::Batch)?;
        let moved;
        let batch = if batch.device() == self.device() {
            batch
        } else {
            moved = batch.to_device(self.device());
            &moved
        };
        let transitions = batch.mask.sum(Kind::Double).double_value(&[]);
        if transitions < 0.5 {
            return Err(SacError::Batch("no transition has mask 1".into()));
        }
        let alpha = self.alpha();
        let v = self.policy_over(batch);
        let (y, target_critics) = self.target(batch, &v, alpha);
        let (critic_loss, qs) = self.critic_step(batch, &v, &y);
        let actor = self.actor_step(batch, &v, alpha);
        let mean_logp = self.temperature_step(&v);
        // Step 6: the targets.
        self.ensemble.soft_update(self.config.tau);
        self.updates += 1;

        let stack = Tensor::stack(&qs, 0);
        let q_std =
            if qs.len() > 1 { masked_mean(&stack.std_dim(0, false, false), &v.mask).double_value(&[]) } else { 0.0 };
        Ok(UpdateStats {
            update: self.updates,
            critic_loss,
            actor_loss: actor.loss,
            alpha,
            entropy: -mean_logp,
            mean_q: masked_mean(&stack.mean_dim(0, false, Kind::Float), &v.mask).double_value(&[]),
            q_std,
            target_mean: masked_mean(&y, &v.mask).double_value(&[]),
            bc_loss: actor.bc,
            mean_penalty: actor.mean_penalty,
            target_critics,
            transitions: transitions as u64,
        })
    }

    /// Step 1: the policy over all S + 1 positions, and the batch's views the steps share.
    fn policy_over(&self, batch: &Batch) -> Views {
        let (b, s) = batch.dims();
        // The critics see what the actor sees: observations through its normaliser (the
        // actor normalises its raw input itself).
        let obs_all = self.actor.normalise(&batch.obs).detach();
        let (mean, log_std, _) = self.actor.forward(&batch.obs, &batch.prev_action, &self.actor.zero_state(b));
        let eps = mean.randn_like();
        let pi = squashed_from_noise(&mean, &log_std, &eps);
        // Where an advantage head is centred (unused without one).
        let centre = mean.tanh().detach();
        Views {
            s,
            mask: batch.mask.unsqueeze(-1),
            obs_t: obs_all.narrow(1, 0, s),
            prev_t: batch.prev_action.narrow(1, 0, s),
            obs_next: obs_all.narrow(1, 1, s),
            obs_all,
            centre_t: centre.narrow(1, 0, s),
            centre_next: centre.narrow(1, 1, s),
            mean,
            log_std,
            eps,
            pi,
        }
    }

    /// Step 2: the target `y` (no gradient) and which target critics the aggregation chose.
    fn target(&mut self, batch: &Batch, v: &Views, alpha: f64) -> (Tensor, Vec<usize>) {
        let _g = tch::no_grad_guard();
        let s = v.s;
        let reward = self.scaled_reward(&batch.reward, &batch.mask).unsqueeze(-1);
        let not_done = (batch.done.ones_like() - &batch.done).unsqueeze(-1);
        let (a_next, logp_next) = if self.config.mean_target {
            (v.centre_next.shallow_clone(), v.pi.log_prob.narrow(1, 1, s).zeros_like())
        } else {
            (v.pi.action.narrow(1, 1, s).detach(), v.pi.log_prob.narrow(1, 1, s).detach())
        };
        let q: Vec<Tensor> = self
            .ensemble
            .targets
            .iter()
            .map(|t| {
                let ctx = t.context(&v.obs_all, &batch.prev_action).narrow(1, 1, s);
                action_value(t.as_ref(), &v.obs_next, &a_next, &v.centre_next, &ctx)
            })
            .collect();
        let (agg, chosen) = self.config.ensemble.target.aggregate(&q, &v.mask, &mut self.rng);
        (reward + not_done * self.config.gamma * (agg - logp_next * alpha), chosen)
    }

    /// Step 3: the critics, one backward each (their parameters are disjoint, so this is the
    /// gradient of the mean loss, with a peak memory of one critic's graph): the mean
    /// loss and each critic's Q (detached).
    fn critic_step(&mut self, batch: &Batch, v: &Views, y: &Tensor) -> (f64, Vec<Tensor>) {
        let n = self.ensemble.len() as f64;
        let mut critic_loss = 0.0;
        let mut qs = Vec::with_capacity(self.ensemble.len());
        for (critic, opt) in self.ensemble.critics.iter().zip(&mut self.critic_opts) {
            let ctx = critic.context(&v.obs_t, &v.prev_t);
            let q = action_value(critic.as_ref(), &v.obs_t, &batch.action, &v.centre_t, &ctx);
            let loss = masked_mean(&(&q - y).square(), &v.mask);
            opt.zero_grad();
            // Through the fused scans too (scan::fused's doc).
            crate::scan::backward(&(&loss / n));
            opt.step();
            critic_loss += loss.double_value(&[]) / n;
            qs.push(q.detach());
        }
        (critic_loss, qs)
    }

    /// Step 4: the actor against the updated critics.
    fn actor_step(&mut self, batch: &Batch, v: &Views, alpha: f64) -> ActorTerms {
        let s = v.s;
        let contexts: Vec<Tensor> = {
            let _g = tch::no_grad_guard();
            self.ensemble.critics.iter().map(|c| c.context(&v.obs_t, &v.prev_t)).collect()
        };
        let a_pi = v.pi.action.narrow(1, 0, s);
        let logp = v.pi.log_prob.narrow(1, 0, s);
        let min_q = |a: &Tensor| {
            let q: Vec<Tensor> = self
                .ensemble
                .critics
                .iter()
                .zip(&contexts)
                .map(|(c, ctx)| action_value(c.as_ref(), &v.obs_t, a, &v.centre_t, ctx))
                .collect();
            Tensor::stack(&q, 0).amin(0, false)
        };
        let q_term = if self.config.mean_actor {
            q_at_mean(min_q, &v.mean.narrow(1, 0, s), &v.log_std.narrow(1, 0, s), &v.eps.narrow(1, 0, s))
        } else {
            min_q(&a_pi)
        };
        let mut loss = masked_mean(&(&logp * alpha - q_term), &v.mask);
        let bc = (self.config.bc_weight > 0.0).then(|| {
            let bc = masked_mean(&(&a_pi - &batch.action).square(), &v.mask);
            loss = &loss + &bc * self.config.bc_weight;
            bc.double_value(&[])
        });
        let mean_penalty = (self.config.mean_penalty > 0.0).then(|| {
            let m = masked_mean(&v.mean.narrow(1, 0, s).square().sum_dim_intlist(-1, true, Kind::Float), &v.mask);
            loss = &loss + &m * self.config.mean_penalty;
            m.double_value(&[])
        });
        self.actor_opt.zero_grad();
        crate::scan::backward(&loss);
        self.actor_opt.step();
        ActorTerms { loss: loss.double_value(&[]), bc, mean_penalty }
    }

    /// Step 5: the temperature (when not fixed); returns the mean log-probability.
    fn temperature_step(&mut self, v: &Views) -> f64 {
        let mean_logp = masked_mean(&v.pi.log_prob.narrow(1, 0, v.s).detach(), &v.mask);
        let target = self.target_entropy();
        if let Some(opt) = &mut self.alpha_opt {
            let loss = -(&self.log_alpha * (&mean_logp + target)).sum(Kind::Float);
            opt.zero_grad();
            loss.backward();
            opt.step();
        }
        mean_logp.double_value(&[])
    }
}

/// One batch as the update's steps see it: `S` loss positions, the normalised
/// observations, the policy over all `S + 1` positions and where an advantage head is
/// centred.
struct Views {
    s: i64,
    mask: Tensor,
    obs_all: Tensor,
    obs_t: Tensor,
    prev_t: Tensor,
    obs_next: Tensor,
    centre_t: Tensor,
    centre_next: Tensor,
    mean: Tensor,
    log_std: Tensor,
    eps: Tensor,
    pi: Sample,
}

/// What the actor's step reports.
struct ActorTerms {
    loss: f64,
    bc: Option<f64>,
    mean_penalty: Option<f64>,
}

/// The actor's Q term (what its loss subtracts) with [`SacConfig::mean_actor`], from
/// `min_q` (the critics' minimum at an action) and the policy's pre-tanh `mean`,
/// `log_std` and noise `eps`: `min_q(tanh μ)` for the mean, plus `min_q(tanh(μ̄ + σε))`
/// with `μ̄` detached for the spread, which enters the gradient only (its value is
/// subtracted again), so the value is the mean action's. SAC's term is `min_q(tanh(μ +
/// σε))`.
pub fn q_at_mean(min_q: impl Fn(&Tensor) -> Tensor, mean: &Tensor, log_std: &Tensor, eps: &Tensor) -> Tensor {
    let spread = min_q(&squashed_from_noise(&mean.detach(), log_std, eps).action);
    min_q(&mean.tanh()) + &spread - spread.detach()
}

/// `[B, S]` rewards to zero mean, unit variance over the loss positions.
fn standardised_over_batch(reward: &Tensor, mask: &Tensor) -> Tensor {
    let mean = masked_mean(reward, mask);
    let var = masked_mean(&(reward - &mean).square(), mask);
    (reward - mean) / (var.sqrt() + 1e-8)
}

/// `[B, S]` rewards standardised per time index over the sequences that have a loss
/// position there (unbiased std, + 1e-6, as the lab's `torch.std(dim=0)`); where fewer
/// than two do (the tail of a longer episode in a padded batch), over the whole batch.
fn standardised_per_time_index(reward: &Tensor, mask: &Tensor) -> Tensor {
    let count = mask.sum_dim_intlist(0, true, Kind::Float);
    let mean = (reward * mask).sum_dim_intlist(0, true, Kind::Float) / count.clamp_min(1.0);
    let ss = ((reward - &mean).square() * mask).sum_dim_intlist(0, true, Kind::Float);
    let std = (ss / (&count - 1.0).clamp_min(1.0)).sqrt();
    let per_time = (reward - mean) / (std + 1e-6);
    per_time.where_self(&count.ge(2.0), &standardised_over_batch(reward, mask))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The squash's pull: with Q(a) = −Σ(a − 0.9)² and the mean already at the optimum,
    /// SAC's sampled term still has a gradient on μ (the noise shrinks towards the
    /// bound); the mean's term has none, and the spread's gradient is SAC's.
    #[test]
    fn the_mean_actor_term_takes_the_mean_at_tanh_mu_and_the_spread_from_the_sample() {
        tch::manual_seed(3);
        let q = |a: &Tensor| -(a - 0.9).square().sum_dim_intlist(-1, true, Kind::Float);
        let grads = |at_mean: bool, centre: f64| {
            let mean = Tensor::full([4096, 2], centre.atanh(), (Kind::Float, Device::Cpu)).set_requires_grad(true);
            let log_std = Tensor::full([4096, 2], -0.5, (Kind::Float, Device::Cpu)).set_requires_grad(true);
            tch::manual_seed(4);
            let eps = mean.randn_like();
            let term = if at_mean {
                q_at_mean(q, &mean, &log_std, &eps)
            } else {
                q(&squashed_from_noise(&mean, &log_std, &eps).action)
            };
            let value = term.mean(Kind::Double);
            value.backward();
            let g = |t: &Tensor| {
                let g = t.grad();
                if g.defined() {
                    g.sum(Kind::Double).double_value(&[])
                } else {
                    0.0
                }
            };
            (value.double_value(&[]), g(&mean), g(&log_std))
        };
        let (_, sac_mu, sac_sigma) = grads(false, 0.9);
        let (value, mean_mu, mean_sigma) = grads(true, 0.9);
        assert!(sac_mu.abs() > 1e-2, "SAC's sampled term pulls the mean: {sac_mu}");
        assert!(mean_mu.abs() < 1e-6 && value.abs() < 1e-12, "at the optimum: {mean_mu}, {value}");
        assert!(sac_sigma < -1e-2, "noise costs Q: {sac_sigma}");
        assert!((mean_sigma - sac_sigma).abs() < 1e-6 * sac_sigma.abs(), "{mean_sigma} against {sac_sigma}");
        // Away from the optimum the mean follows dQ/da · (1 − tanh²μ): 2 · 0.4 · 0.75 per
        // element, 4096 × 2 elements averaged over 4096 rows.
        let (value, mean_mu, _) = grads(true, 0.5);
        assert!((mean_mu - 2.0 * 0.6).abs() < 1e-4, "{mean_mu}");
        assert!((value + 2.0 * 0.16).abs() < 1e-5, "{value}");
    }

    #[test]
    fn per_time_index_standardisation_is_the_labs_over_episodes() {
        // Three episodes of four ticks; the third has a padded last tick.
        let r = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 10.0, 3.0, 2.0, 5.0, 20.0, 5.0, 8.0, 4.0, 0.0]).reshape([3, 4]);
        let m = Tensor::from_slice(&[1.0f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0]).reshape([3, 4]);
        let out = Vec::<f32>::try_from(standardised_per_time_index(&r, &m).reshape([-1])).unwrap();
        // Tick 0: values 1, 3, 5: mean 3, unbiased std 2.
        for (b, want) in [(0, -1.0), (1, 0.0), (2, 1.0)] {
            assert!((out[4 * b] - want).abs() < 1e-5, "tick 0, episode {b}: {}", out[4 * b]);
        }
        // Tick 1: 2, 2, 8: mean 4, std √12.
        assert!((out[5] - (2.0 - 4.0) / 12f32.sqrt()).abs() < 1e-5, "{}", out[5]);
        // Tick 3: 10 and 20 (the third is padding): mean 15, std √50.
        assert!((out[3] - (10.0 - 15.0) / 50f32.sqrt()).abs() < 1e-5, "{}", out[3]);
        assert!((out[7] - (20.0 - 15.0) / 50f32.sqrt()).abs() < 1e-5, "{}", out[7]);
        // A tick only one episode reaches falls back to the batch's statistics.
        let r1 = Tensor::from_slice(&[1.0f32, 3.0, 5.0, 7.0]).reshape([1, 4]);
        let m1 = r1.ones_like();
        let a = standardised_per_time_index(&r1, &m1);
        let b = standardised_over_batch(&r1, &m1);
        assert_eq!((a - b).abs().max().double_value(&[]), 0.0);
    }
}
