//! Synthetic PIV: two-component velocity fields on an x–z grid behind the base, built
//! from mode shapes driven by the model's states (y, A, b) plus noise.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use react_messages::PivFrame;
use serde::{Deserialize, Serialize};

use react_wake_model::model::ModalState;

/// The PIV field of view, in base widths W behind the base (x) and across it (z).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PivConfig {
    pub nx: u32,
    pub nz: u32,
    pub x_max_w: f64,
    pub z_half_w: f64,
    /// Measurement noise, fraction of U.
    pub noise_rel: f64,
    /// Largest burst accepted (frames).
    pub max_frames: u32,
}

impl Default for PivConfig {
    fn default() -> Self {
        Self { nx: 24, nz: 16, x_max_w: 2.0, z_half_w: 0.75, noise_rel: 0.03, max_frames: 10_000 }
    }
}

/// Builds frames from modal states.
#[derive(Debug, Clone)]
pub struct PivSynth {
    cfg: PivConfig,
    x: Vec<f32>,
    z: Vec<f32>,
    rng: Xoshiro256PlusPlus,
}

impl PivSynth {
    pub fn new(cfg: PivConfig, width_m: f64, seed: u64) -> Self {
        let x = (0..cfg.nx).map(|i| ((i as f64 + 0.5) / cfg.nx as f64 * cfg.x_max_w * width_m) as f32).collect();
        let z = (0..cfg.nz)
            .map(|j| (((j as f64 + 0.5) / cfg.nz as f64 * 2.0 - 1.0) * cfg.z_half_w * width_m) as f32)
            .collect();
        Self { cfg, x, z, rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x9e37_79b9) }
    }

    pub fn config(&self) -> &PivConfig {
        &self.cfg
    }

    /// One frame for the state `m` at speed `u`, base width `w`, stamped with its tick.
    #[allow(clippy::too_many_arguments)]
    pub fn frame(&mut self, m: &ModalState, u: f64, w: f64, seq: u64, t_ns: u64, burst: u64, index: u32) -> PivFrame {
        let (nx, nz) = (self.cfg.nx as usize, self.cfg.nz as usize);
        let mut u_f = Vec::with_capacity(nx * nz);
        let mut w_f = Vec::with_capacity(nx * nz);
        let k = 2.0 * std::f64::consts::PI * 0.10 / 0.8; // shedding wavenumber: St 0.1 convected at 0.8 U
        for ix in 0..nx {
            let xs = f64::from(self.x[ix]) / w;
            for iz in 0..nz {
                let zs = f64::from(self.z[iz]) / w;
                // Mean recirculation bubble (length ≈ 1.4 W), deflected by y, pulsed by b.
                let bubble = (-((xs - 0.7) / 0.6).powi(2) - ((zs - 0.12 * m.y) / 0.45).powi(2)).exp();
                let mean_u = 1.0 - (1.0 + 0.08 * m.b) * 1.3 * bubble;
                // Shedding: a travelling antisymmetric wave growing downstream.
                let envelope = (1.0 - (-xs / 0.8).exp()) * (-(zs / 0.5).powi(2)).exp();
                let phase_re = (k * xs).cos() * m.a_re + (k * xs).sin() * m.a_im;
                let shed_w = 0.15 * envelope * phase_re;
                let shed_u = 0.06 * envelope * zs * phase_re;
                let asym_w = -0.05 * m.y * bubble;
                let n1: f64 = StandardNormal.sample(&mut self.rng);
                let n2: f64 = StandardNormal.sample(&mut self.rng);
                u_f.push((u * (mean_u + shed_u + self.cfg.noise_rel * n1)) as f32);
                w_f.push((u * (shed_w + asym_w + self.cfg.noise_rel * n2)) as f32);
            }
        }
        PivFrame {
            t_ns,
            seq,
            burst,
            index,
            nx: self.cfg.nx,
            nz: self.cfg.nz,
            x_m: self.x.clone(),
            z_m: self.z.clone(),
            u_mps: u_f,
            w_mps: w_f,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use react_messages::{decode, encode};

    #[test]
    fn frames_have_the_grid_and_respond_to_the_asymmetry() {
        let mut s = PivSynth::new(PivConfig::default(), 0.216, 1);
        let left = ModalState { y: -1.0, ..Default::default() };
        let f = s.frame(&left, 15.0, 0.216, 7, 0, 0, 0);
        let f = decode::<PivFrame>(&encode(&f).unwrap()).expect("valid frame");
        assert_eq!(f.u_mps.len(), 24 * 16);
        assert_eq!(f.seq, 7);
        assert!(f.u_mps.iter().all(|v| v.is_finite()));
        // Reverse flow inside the bubble, freestream far downstream.
        let min_u = f.u_mps.iter().cloned().fold(f32::MAX, f32::min);
        assert!(min_u < 0.0, "recirculation present: {min_u}");
        let mut s2 = PivSynth::new(PivConfig { noise_rel: 0.0, ..Default::default() }, 0.216, 1);
        let right = ModalState { y: 1.0, ..Default::default() };
        let (a, b) = (s2.frame(&left, 15.0, 0.216, 0, 0, 0, 0), s2.frame(&right, 15.0, 0.216, 0, 0, 0, 0));
        assert_ne!(a.u_mps, b.u_mps, "the bubble follows y");
    }
}
