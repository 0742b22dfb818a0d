//! What the critics believe along the symmetric command: `min_i Q_i(s_t, (u, u))` at
//! replayed states for a grid of `u` in [−1, 1], beside where the actor holds the flaps.
//! The diagnostic for a policy that settles where the reward says it should not: if the
//! critics' curve rises to where the policy sits, the critics are wrong (the actor only
//! follows them); if it peaks elsewhere, the actor does not follow them.

use serde::Serialize;
use tch::{Kind, Tensor};

use super::{Sac, SacError};
use crate::critic::action_value;
use crate::ensemble::masked_mean;
use crate::replay::ReplayBuffer;

/// One grid point of [`Sac::probe_symmetric`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbePoint {
    /// The symmetric command `u` given to both flaps.
    pub u_s: f64,
    /// Mean over states of the ensemble minimum (what the actor's loss uses).
    pub q_min: f64,
    /// Mean over states of the ensemble mean.
    pub q_mean: f64,
}

/// The critics' curve and the actor's deterministic symmetric command at the same states.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Probe {
    pub points: Vec<ProbePoint>,
    /// Mean of `(tanh μ_l + tanh μ_r)/2` over the probed states.
    pub policy_u_s: f64,
    /// Loss positions probed.
    pub states: u64,
}

impl Probe {
    /// The grid point of the highest `q_min`.
    pub fn best(&self) -> Option<&ProbePoint> {
        self.points.iter().filter(|p| p.q_min.is_finite()).max_by(|a, b| a.q_min.total_cmp(&b.q_min))
    }
}

impl Sac {
    /// `batches` batches sampled from `replay` as the update samples them (the learner's
    /// RNG), the critics evaluated at `points` symmetric commands evenly spaced over
    /// [−1, 1] with the recorded previous actions and contexts. No gradient, no update.
    pub fn probe_symmetric(&mut self, replay: &ReplayBuffer, batches: usize, points: usize) -> Result<Probe, SacError> {
        if points < 2 || batches == 0 {
            return Err(SacError::Batch(format!("probe needs ≥ 2 points and ≥ 1 batch, got {points} and {batches}")));
        }
        let _g = tch::no_grad_guard();
        let grid: Vec<f64> = (0..points).map(|i| -1.0 + 2.0 * i as f64 / (points - 1) as f64).collect();
        let mut sums = vec![(0.0, 0.0); points];
        let (mut policy, mut states) = (0.0, 0.0);
        let (spec, device) = (self.sample_spec(), self.device());
        for _ in 0..batches {
            let batch = replay.sample(&spec, &mut self.rng, device)?;
            let (b, s) = batch.dims();
            let mask = batch.mask.unsqueeze(-1);
            let obs = self.actor.normalise(&batch.obs).narrow(1, 0, s);
            let prev = batch.prev_action.narrow(1, 0, s);
            let contexts: Vec<Tensor> = self.ensemble.critics.iter().map(|c| c.context(&obs, &prev)).collect();
            let (mean, _, _) = self.actor.forward(&batch.obs, &batch.prev_action, &self.actor.zero_state(b));
            let centre = mean.narrow(1, 0, s).tanh();
            for (sum, u) in sums.iter_mut().zip(&grid) {
                let a = batch.action.full_like(*u);
                let q: Vec<Tensor> = self
                    .ensemble
                    .critics
                    .iter()
                    .zip(&contexts)
                    .map(|(c, ctx)| action_value(c.as_ref(), &obs, &a, &centre, ctx))
                    .collect();
                let q = Tensor::stack(&q, 0);
                sum.0 += masked_mean(&q.amin(0, false), &mask).double_value(&[]);
                sum.1 += masked_mean(&q.mean_dim(0, false, Kind::Float), &mask).double_value(&[]);
            }
            let sym = centre.mean_dim(-1, true, Kind::Float);
            policy += masked_mean(&sym, &mask).double_value(&[]);
            states += batch.mask.sum(Kind::Double).double_value(&[]);
        }
        let n = batches as f64;
        let points = grid
            .iter()
            .zip(&sums)
            .map(|(u, (qmin, qmean))| ProbePoint { u_s: *u, q_min: qmin / n, q_mean: qmean / n })
            .collect();
        Ok(Probe { points, policy_u_s: policy / n, states: states as u64 })
    }
}
