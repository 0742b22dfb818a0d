//! The behaviour policy's noise over time: how ε of `a = tanh(μ + σ·ε)` is drawn from one
//! tick to the next while collecting data (the update still samples ε independently).
//!
//! SAC's default draws ε independently every tick (white). At 100 Hz the flaps (a 15 Hz
//! servo) and the wake behind them (a bubble lag of a few W/U) low-pass it, so tick-to-tick
//! noise barely moves the wake and says little about what a sustained deflection does.
//! Temporally correlated noise keeps the same per-tick distribution, N(0, 1), but puts its
//! power at the low frequencies the plant passes: pink noise (power ∝ 1/f) is the default
//! that Eberhard et al. (ICLR 2023, "Pink noise is all you need") found best across
//! continuous-control tasks; red is an Ornstein–Uhlenbeck (AR(1)) process with a chosen
//! correlation time. Either is a tuning choice of the collector, reported with its curve.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

/// Octaves of the pink approximation: AR(1) components with correlation times 1, 2, 4, …,
/// 4096 ticks (the lab's interaction length), so the spectrum is ∝ 1/f from about 0.04 Hz
/// to the loop's Nyquist frequency.
const PINK_OCTAVES: usize = 13;

/// How ε is correlated in time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Exploration {
    /// Independent every tick (SAC's default).
    #[default]
    White,
    /// AR(1) with correlation time `ticks` (ρ = exp(−1/ticks) per tick).
    Red { ticks: f64 },
    /// Power ∝ 1/f: a sum of equal-variance AR(1) processes one octave apart.
    Pink,
}

impl fmt::Display for Exploration {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Exploration::White => write!(f, "white"),
            Exploration::Red { ticks } => write!(f, "red:{ticks}"),
            Exploration::Pink => write!(f, "pink"),
        }
    }
}

impl FromStr for Exploration {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "white" => Ok(Exploration::White),
            "pink" => Ok(Exploration::Pink),
            other => {
                let ticks = other
                    .strip_prefix("red:")
                    .and_then(|t| t.parse::<f64>().ok())
                    .ok_or_else(|| format!("exploration {other:?}: expected white, pink or red:<ticks>"))?;
                if !(ticks.is_finite() && (1.0..=100_000.0).contains(&ticks)) {
                    return Err(format!("exploration red:{ticks}: the correlation time must be 1 to 100000 ticks"));
                }
                Ok(Exploration::Red { ticks })
            }
        }
    }
}

impl TryFrom<String> for Exploration {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<Exploration> for String {
    fn from(e: Exploration) -> String {
        e.to_string()
    }
}

impl Exploration {
    /// Per-tick decay of each AR(1) component.
    fn decays(self) -> Vec<f64> {
        match self {
            Exploration::White => Vec::new(),
            Exploration::Red { ticks } => vec![(-1.0 / ticks).exp()],
            Exploration::Pink => (0..PINK_OCTAVES).map(|k| (-1.0 / f64::from(1u32 << k)).exp()).collect(),
        }
    }
}

/// ε for `dims` independent channels (envs × flaps), one draw per tick, each N(0, 1).
#[derive(Debug, Clone)]
pub struct NoiseProcess {
    kind: Exploration,
    dims: usize,
    /// Per component: ρ and sqrt(1 − ρ²).
    coeffs: Vec<(f64, f64)>,
    /// `state[c * dims + d]`: component c of channel d.
    state: Vec<f64>,
    rng: Xoshiro256PlusPlus,
}

impl NoiseProcess {
    pub fn new(kind: Exploration, dims: usize, seed: u64) -> Self {
        let coeffs: Vec<(f64, f64)> = kind.decays().into_iter().map(|r| (r, (1.0 - r * r).sqrt())).collect();
        let mut p = Self {
            kind,
            dims,
            state: vec![0.0; coeffs.len() * dims],
            coeffs,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
        };
        p.reset();
        p
    }

    pub fn kind(&self) -> Exploration {
        self.kind
    }

    /// A new episode: every component drawn from its stationary N(0, 1), so the first
    /// tick is distributed like any other.
    pub fn reset(&mut self) {
        for s in &mut self.state {
            *s = StandardNormal.sample(&mut self.rng);
        }
    }

    /// The next tick's ε for every channel.
    pub fn next_into(&mut self, out: &mut [f32]) {
        assert_eq!(out.len(), self.dims, "noise for {} channels asked of a {}-channel process", out.len(), self.dims);
        if self.coeffs.is_empty() {
            for o in out.iter_mut() {
                *o = StandardNormal.sample(&mut self.rng);
            }
            return;
        }
        // Equal-variance components: the sum over K has variance K.
        let scale = 1.0 / (self.coeffs.len() as f64).sqrt();
        out.fill(0.0);
        for (c, &(rho, innovation)) in self.coeffs.iter().enumerate() {
            for (d, o) in out.iter_mut().enumerate() {
                let s = &mut self.state[c * self.dims + d];
                let xi: f64 = StandardNormal.sample(&mut self.rng);
                *s = rho * *s + innovation * xi;
                *o += (*s * scale) as f32;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// One channel's series of `n` ticks (channel 1 of 3, so channels must not mix).
    fn series(kind: Exploration, n: usize, seed: u64) -> Vec<f64> {
        let mut p = NoiseProcess::new(kind, 3, seed);
        let mut buf = [0.0f32; 3];
        (0..n)
            .map(|_| {
                p.next_into(&mut buf);
                f64::from(buf[1])
            })
            .collect()
    }

    fn autocorrelation(x: &[f64], lag: usize) -> f64 {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        let v = x.iter().map(|a| (a - m).powi(2)).sum::<f64>();
        x.windows(lag + 1).map(|w| (w[0] - m) * (w[lag] - m)).sum::<f64>() / v
    }

    fn variance(x: &[f64]) -> f64 {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / x.len() as f64
    }

    #[test]
    fn every_kind_has_unit_variance_per_tick() {
        // Averaged over independent episodes: a single pink series wanders too slowly for
        // its own sample variance to settle.
        for kind in [Exploration::White, Exploration::Red { ticks: 20.0 }, Exploration::Pink] {
            let vars: Vec<f64> = (0..40).map(|s| variance(&series(kind, 4096, s))).collect();
            let v = vars.iter().sum::<f64>() / vars.len() as f64;
            // The sample variance of a correlated series is biased low by about the
            // variance of its mean; pink loses the most (its slowest octave is 4096 ticks).
            let lo = if kind == Exploration::Pink { 0.8 } else { 0.93 };
            assert!(v > lo && v < 1.07, "{kind}: variance {v:.3}");
        }
    }

    #[test]
    fn red_noise_decays_at_its_correlation_time_and_white_not_at_all() {
        let red = series(Exploration::Red { ticks: 20.0 }, 200_000, 1);
        let r1 = autocorrelation(&red, 1);
        let r20 = autocorrelation(&red, 20);
        assert!((r1 - (-1.0f64 / 20.0).exp()).abs() < 0.01, "lag 1: {r1:.3}");
        assert!((r20 - (-1.0f64).exp()).abs() < 0.03, "lag 20: {r20:.3}");
        let white = series(Exploration::White, 200_000, 1);
        assert!(autocorrelation(&white, 1).abs() < 0.01);
    }

    #[test]
    fn pink_noise_has_a_one_over_f_spectrum_across_the_octaves() {
        // Power in octave bands of a periodogram, averaged over episodes: ∝ 1/f means the
        // same power in every octave (white doubles per octave).
        let n = 4096;
        let band_power = |kind: Exploration| -> Vec<f64> {
            let mut bands = vec![0.0; 8];
            for s in 0..20 {
                let x = series(kind, n, 100 + s);
                for (b, band) in bands.iter_mut().enumerate() {
                    // Frequencies k/n for k in [2^(b+2), 2^(b+3)).
                    for k in (1usize << (b + 2))..(1usize << (b + 3)) {
                        let w = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                        let (re, im) = x.iter().enumerate().fold((0.0, 0.0), |(re, im), (t, v)| {
                            (re + v * (w * t as f64).cos(), im - v * (w * t as f64).sin())
                        });
                        *band += re * re + im * im;
                    }
                }
            }
            bands
        };
        let slope = |bands: &[f64]| {
            // Least-squares slope of log2(band power) against the octave index.
            let n = bands.len() as f64;
            let xs: Vec<f64> = (0..bands.len()).map(|b| b as f64).collect();
            let ys: Vec<f64> = bands.iter().map(|p| p.log2()).collect();
            let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
            let cov: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
            cov / xs.iter().map(|x| (x - mx).powi(2)).sum::<f64>()
        };
        let pink = slope(&band_power(Exploration::Pink));
        let white = slope(&band_power(Exploration::White));
        assert!(pink.abs() < 0.25, "pink: octave power slope {pink:.2} (1/f: 0)");
        assert!((white - 1.0).abs() < 0.15, "white: octave power slope {white:.2} (flat: 1)");
    }

    #[test]
    fn the_same_seed_gives_the_same_noise_and_names_round_trip() {
        assert_eq!(series(Exploration::Pink, 100, 7), series(Exploration::Pink, 100, 7));
        assert_ne!(series(Exploration::Pink, 100, 7), series(Exploration::Pink, 100, 8));
        for s in ["white", "pink", "red:25"] {
            assert_eq!(s.parse::<Exploration>().unwrap().to_string(), s);
        }
        for bad in ["brown", "red:", "red:0", "red:nan", "red:1e9"] {
            let e = bad.parse::<Exploration>().unwrap_err();
            assert!(e.contains("exploration"), "{bad}: {e}");
        }
    }
}
