//! What the replay says about the held deflection: each episode's mean reward against
//! its mean symmetric command u_s = (l + r)/2, by least squares, with and without the
//! episode's dither (the mean squared tick-to-tick change of the commands) as a covariate.
//!
//! Why both: near the command's bounds the tanh squash and the clamp shrink the applied
//! exploration noise, and the noise costs servo power, so in a replay the held level and
//! the dither are correlated. A fit without the dither then credits the held level with
//! what the smaller dither saves; the fit with it separates the two. Training progress
//! (the episode's position in the replay) is a covariate in both.

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use crate::{correlation, AnalysisError};

/// One episode, reduced.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EpisodeLevel {
    /// Mean of (l + r)/2 over the episode.
    pub held: f64,
    /// Mean over ticks of |a(t) − a(t−1)|² (both flaps).
    pub dither: f64,
    /// Mean reward per tick.
    pub reward: f64,
}

/// Reduces one episode's commands (left, right per tick) and rewards.
pub fn episode_level(actions: &[[f32; 2]], rewards: &[f32]) -> Result<EpisodeLevel, AnalysisError> {
    if actions.len() < 2 || rewards.is_empty() {
        return Err(AnalysisError::Empty { what: "episode (needs two ticks and a reward)".into() });
    }
    let n = actions.len() as f64;
    let held = actions.iter().map(|a| f64::from(a[0] + a[1]) / 2.0).sum::<f64>() / n;
    let dither =
        actions.windows(2).map(|w| (0..2).map(|i| f64::from(w[1][i] - w[0][i]).powi(2)).sum::<f64>()).sum::<f64>()
            / (n - 1.0);
    let reward = rewards.iter().map(|r| f64::from(*r)).sum::<f64>() / rewards.len() as f64;
    if !(held.is_finite() && dither.is_finite() && reward.is_finite()) {
        return Err(AnalysisError::NotFinite { what: "episode".into() });
    }
    Ok(EpisodeLevel { held, dither, reward })
}

/// A quadratic in the held level, reward = b0 + b_u u + b_uu u² + b_t t (+ b_d dither).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HoldFit {
    /// Linear coefficient of the held level.
    pub b_u: f64,
    /// Quadratic coefficient of the held level.
    pub b_uu: f64,
    /// Standard error of `b_uu`.
    pub b_uu_se: f64,
    /// The level of the quadratic's extremum, −b_u / (2 b_uu) (a maximum when b_uu < 0).
    pub vertex: f64,
    /// The slope d reward / d u at the episodes' median level.
    pub slope_at_median: f64,
    /// Its standard error.
    pub slope_se: f64,
    /// The dither's coefficient and its standard error (fit with the dither only).
    pub b_dither: Option<(f64, f64)>,
}

/// Both fits over a set of episodes (in replay order).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HoldCurve {
    /// Episodes fitted.
    pub episodes: usize,
    /// Smallest held level.
    pub held_min: f64,
    /// Median held level.
    pub held_median: f64,
    /// Largest held level.
    pub held_max: f64,
    /// Correlation of the held level with the dither.
    pub corr_held_dither: f64,
    /// Reward on the held level and training progress.
    pub without_dither: HoldFit,
    /// The same with the dither as a covariate.
    pub with_dither: HoldFit,
}

/// Fits both curves; needs at least 8 episodes and some spread in the held level.
pub fn hold_curve(episodes: &[EpisodeLevel]) -> Result<HoldCurve, AnalysisError> {
    if episodes.len() < 8 {
        return Err(AnalysisError::Invalid {
            what: "hold curve".into(),
            why: format!("{} episodes, need 8", episodes.len()),
        });
    }
    let mut held: Vec<f64> = episodes.iter().map(|e| e.held).collect();
    let dither: Vec<f64> = episodes.iter().map(|e| e.dither).collect();
    let corr = correlation(&held, &dither);
    let without_dither = fit(episodes, false)?;
    let with_dither = fit(episodes, true)?;
    held.sort_by(f64::total_cmp);
    Ok(HoldCurve {
        episodes: episodes.len(),
        held_min: held[0],
        held_median: held[held.len() / 2],
        held_max: held[held.len() - 1],
        corr_held_dither: corr,
        without_dither,
        with_dither,
    })
}

fn fit(episodes: &[EpisodeLevel], with_dither: bool) -> Result<HoldFit, AnalysisError> {
    let n = episodes.len();
    let cols = if with_dither { 5 } else { 4 };
    let x = DMatrix::from_fn(n, cols, |i, j| {
        let e = &episodes[i];
        [1.0, e.held, e.held * e.held, i as f64 / n as f64, e.dither][j]
    });
    let y = DVector::from_iterator(n, episodes.iter().map(|e| e.reward));
    let xtx_inv = (x.transpose() * &x).try_inverse().ok_or_else(|| AnalysisError::Invalid {
        what: "hold curve".into(),
        why: "the held levels (or dithers) do not vary enough to fit".into(),
    })?;
    let beta = &xtx_inv * x.transpose() * &y;
    let resid = &y - &x * &beta;
    let dof = n.saturating_sub(cols).max(1) as f64;
    let cov = xtx_inv * (resid.dot(&resid) / dof);
    let mut sorted: Vec<f64> = episodes.iter().map(|e| e.held).collect();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[n / 2];
    // d/du of the quadratic at the median: b_u + 2 b_uu u.
    let (slope, var) = (
        beta[1] + 2.0 * beta[2] * median,
        cov[(1, 1)] + 4.0 * median * cov[(1, 2)] + 4.0 * median * median * cov[(2, 2)],
    );
    Ok(HoldFit {
        b_u: beta[1],
        b_uu: beta[2],
        b_uu_se: cov[(2, 2)].sqrt(),
        vertex: -beta[1] / (2.0 * beta[2]),
        slope_at_median: slope,
        slope_se: var.max(0.0).sqrt(),
        b_dither: with_dither.then(|| (beta[4], cov[(4, 4)].sqrt())),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    use super::*;

    /// Episodes whose reward peaks at u = 0.5 and falls with the dither, where the dither
    /// shrinks towards u = 1 as a squashed exploration's does.
    fn squashed(seed: u64) -> Vec<EpisodeLevel> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..200)
            .map(|_| {
                let held: f64 = rng.gen_range(-0.3..1.0);
                let dither = 0.1 * (1.0 - held * held) + rng.gen_range(0.0..0.01);
                let reward = -0.01 * (held - 0.5).powi(2) - 0.1 * dither + rng.gen_range(-1e-4..1e-4);
                EpisodeLevel { held, dither, reward }
            })
            .collect()
    }

    #[test]
    fn the_dither_covariate_recovers_the_optimum_that_the_plain_fit_pushes_outward() {
        let c = hold_curve(&squashed(7)).unwrap();
        assert!(c.corr_held_dither < -0.5, "{c:?}");
        assert!(c.without_dither.vertex > 0.9 || c.without_dither.b_uu > 0.0, "plain fit: {:?}", c.without_dither);
        assert!((c.with_dither.vertex - 0.5).abs() < 0.05, "with dither: {:?}", c.with_dither);
        let (b_d, se) = c.with_dither.b_dither.unwrap();
        assert!((b_d + 0.1).abs() < 3.0 * se.max(1e-3), "{b_d} ± {se}");
    }

    #[test]
    fn an_episode_reduces_to_its_held_level_dither_and_mean_reward() {
        let e = episode_level(&[[0.2, 0.4], [0.4, 0.4], [0.4, 0.2]], &[1.0, 2.0, 3.0]).unwrap();
        assert!((e.held - (0.3 + 0.4 + 0.3) / 3.0).abs() < 1e-6, "{e:?}");
        assert!((e.dither - (0.04 + 0.04) / 2.0).abs() < 1e-6, "{e:?}");
        assert!((e.reward - 2.0).abs() < 1e-12);
        assert!(episode_level(&[[0.0, 0.0]], &[1.0]).is_err());
        assert!(hold_curve(&squashed(1)[..5]).is_err());
    }
}
