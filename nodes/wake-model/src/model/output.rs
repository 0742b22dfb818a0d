//! What the sensors see of a tick: the mean base pressure, the load cell's drag and the
//! 64 tap pressures (modal shapes, spatially correlated noise, scanner noise).

use react_messages::rig::RigGeometry;
use react_messages::{SensorFrame, N_TAPS};

use super::{dynamics::TickConstants, normal, ModalState, WakeModel, TICK_S};
use crate::params::{ModelVersion, WakeParams};

impl WakeModel {
    /// Mean base-pressure coefficient of the tick and the load cell's drag, N.
    pub(super) fn base_and_drag(&mut self, m: &ModalState, t: &TickConstants) -> (f64, f64) {
        let p = &self.p;
        let no_flaps = self.flow.no_flaps;
        let cb0 = if no_flaps { p.cb0_no_flaps } else { p.cb0_flaps };
        let (common, y2_term) = match p.model {
            ModelVersion::V1 => {
                let x = m.u_s / p.boat_tail_opt_rad;
                let boat_tail = p.boat_tail_gain * (2.0 * x - x * x);
                (cb0 + boat_tail - p.alpha_a * (m.a2 - p.a2_ref) + p.c_b * m.b, p.y2_ref)
            }
            ModelVersion::V2 => {
                let q2 = &p.v2;
                let x = m.u_s / p.boat_tail_opt_rad;
                let boat_tail = q2.boat_tail_gain * (2.0 * x - x * x);
                let sym = if no_flaps { q2.cb_sym_no_flaps } else { q2.cb_sym_flaps };
                (sym + boat_tail - p.alpha_a * m.a2 - q2.alpha_b * (m.b2 - 1.0) + p.c_b * m.b, 0.0)
            }
        };
        let cb = common - p.alpha_y * (m.y2 - y2_term);
        let cb_drag = if p.lagged_asymmetry { common - p.alpha_y * (self.lag_y2 - y2_term) } else { cb };
        let area = f64::from(self.rig.frontal_area_m2());
        let cd0 = if no_flaps { p.cd0_no_flaps } else { p.cd0_flaps };
        let d0 = cd0 * t.q * area;
        // Slow drift: exact OU over one tick.
        let rho_drift = (-TICK_S / p.drift_tau_s).exp();
        let drift_noise = normal(&mut self.rng);
        self.drift = rho_drift * self.drift + p.drift_rel * (1.0 - rho_drift * rho_drift).sqrt() * drift_noise;
        let load_noise = normal(&mut self.rng);
        let drag = d0 * (1.0 - p.drag_base_sensitivity * (cb_drag - cb0) / cb0.abs()) * (1.0 + self.drift)
            + p.load_cell_noise_rel * d0 * load_noise;
        (cb, drag)
    }

    /// The 64 tap pressures, Pa: modal shapes, correlated OU noise, scanner noise.
    pub(super) fn synthesize_taps(&mut self, m: &ModalState, cb: f64, t: &TickConstants, out: &mut SensorFrame) {
        let (q, dt_star) = (t.q, t.dt_star);
        let p = &self.p;
        let rho_eps = (-dt_star / p.eps_tau_star).exp();
        let kick = (1.0 - rho_eps * rho_eps).sqrt();
        for k in 0..N_TAPS {
            let n = normal(&mut self.rng);
            self.eps_raw[k] = rho_eps * self.eps_raw[k] + kick * n;
        }
        let asym_gain = if self.flow.no_flaps { p.no_flaps_asymmetry_gain } else { 1.0 };
        let (g_y, g_s, g_v, eps_std, noise_pa) = (p.g_y * asym_gain, p.g_shedding, p.g_v, p.eps_std, p.sensor_noise_pa);
        // v1: shedding on the asymmetry's shape, no pumping shape (phi_a = phi_z, psi_b = 0).
        let pump = if p.model == ModelVersion::V2 { p.c_b * m.b } else { 0.0 };
        for k in 0..N_TAPS {
            let row = &self.eps_chol[k * N_TAPS..k * N_TAPS + k + 1];
            let eps = dot(row, &self.eps_raw[..=k]);
            // y > 0: the right half (z > 0) in stronger suction, so CoP_z > 0.
            let cp = cb * self.psi0[k] - g_y * m.y * self.phi_z[k] - g_s * m.a_re * self.shapes.shedding[k]
                + g_v * m.v * self.phi_h[k]
                + pump * self.shapes.pumping[k]
                + eps_std * eps;
            let n = normal(&mut self.rng);
            out.pressure_pa[k] = (q * cp + noise_pa * n) as f32;
        }
    }
}

/// Tap shapes that differ between the models.
#[derive(Debug, Clone)]
pub(super) struct TapShapes {
    /// Shedding (Re A): φ_z in v1, edge- and top-weighted in v2 (same projection on φ_z).
    pub(super) shedding: [f64; N_TAPS],
    /// Pumping b beyond the uniform part: zero in v1, centre minus edge in v2.
    pub(super) pumping: [f64; N_TAPS],
}

impl TapShapes {
    pub(super) fn new(p: &WakeParams, phi_z: &[f64; N_TAPS], phi_h: &[f64; N_TAPS]) -> Self {
        let mut shedding = *phi_z;
        let mut pumping = [0.0; N_TAPS];
        if p.model == ModelVersion::V2 {
            let q2 = &p.v2;
            for k in 0..N_TAPS {
                shedding[k] = phi_z[k]
                    * phi_z[k].abs().powf(q2.shedding_edge_exponent)
                    * (1.0 + q2.shedding_upper_weight * phi_h[k]);
            }
            // Same least-squares projection on φ_z as v1's shape, so G_A keeps its meaning.
            let num: f64 = shedding.iter().zip(phi_z).map(|(a, z)| a * z).sum();
            let den: f64 = phi_z.iter().map(|z| z * z).sum();
            let scale = if num.abs() > 1e-12 { den / num } else { 1.0 };
            shedding.iter_mut().for_each(|s| *s *= scale);
            if q2.pumping_shape {
                for k in 0..N_TAPS {
                    pumping[k] = 1.0 - (phi_z[k].powi(2) + phi_h[k].powi(2));
                }
                let mean = pumping.iter().sum::<f64>() / N_TAPS as f64;
                pumping.iter_mut().for_each(|v| *v -= mean);
            }
        }
        Self { shedding, pumping }
    }
}

/// Dot product with eight independent partial sums, which the compiler keeps in vector
/// registers: one running sum is a chain of dependent adds, and the tap field's 2 080
/// multiply-adds per tick were most of a tick's time.
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let (chunks_a, chunks_b) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = chunks_a.remainder().iter().zip(chunks_b.remainder()).map(|(x, y)| x * y).sum();
    let mut acc = [0.0f64; 8];
    for (x, y) in chunks_a.zip(chunks_b) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Cholesky factor of exp(−d²/2ℓ²) over the taps (with a small nugget for definiteness).
pub(super) fn spatial_cholesky(rig: &RigGeometry, length_m: f64) -> Vec<f64> {
    let n = N_TAPS;
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let dz = f64::from(rig.taps[i].z_m - rig.taps[j].z_m);
            let dh = f64::from(rig.taps[i].h_m - rig.taps[j].h_m);
            c[i * n + j] = (-(dz * dz + dh * dh) / (2.0 * length_m * length_m)).exp();
        }
        c[i * n + i] += 1e-3;
    }
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum();
            if i == j {
                l[i * n + i] = (c[i * n + i] - s).max(1e-12).sqrt();
            } else {
                l[i * n + j] = (c[i * n + j] - s) / l[j * n + j];
            }
        }
    }
    // Normalise rows so every tap's ε has unit variance (the nugget added a little).
    for i in 0..n {
        let norm: f64 = (0..=i).map(|k| l[i * n + k] * l[i * n + k]).sum::<f64>().sqrt();
        for k in 0..=i {
            l[i * n + k] /= norm;
        }
    }
    l
}
