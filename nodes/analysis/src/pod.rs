//! Proper orthogonal decomposition of PIV snapshots by the method of snapshots (Sirovich):
//! the N×N temporal correlation matrix of the fluctuations is diagonalised (nalgebra's
//! symmetric eigensolver), giving spatial modes orthonormal over the grid, their energies
//! (eigenvalues, descending) and temporal coefficients; with the premultiplied spectra of
//! the coefficients and the TKE spectrum Φ = Σ Φ_{aᵢ} of Methods "Flow analysis".
//!
//! Inner product: the plain sum over grid points of u·u + w·w (no cell-area weights), so
//! `Σᵢ λᵢ = Σ_points (⟨u'u'⟩ + ⟨w'w'⟩)` with the population averages of [`crate::flow`].

use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

use crate::flow::{check_snapshots, mean_field, Grid, VectorField};
use crate::spectra::{psd_records, segment_length, Spectrum};
use crate::AnalysisError;

/// Eigenvalues below this fraction of the largest are discarded (numerical rank).
pub const RANK_TOLERANCE: f64 = 1e-12;

/// The decomposition `u(x, z, t_j) = ⟨u⟩ + Σᵢ aᵢ(t_j) ψᵢ(x, z)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pod {
    /// Time-averaged field, m/s.
    pub mean: VectorField,
    /// Spatial modes ψᵢ, orthonormal (Σ u² + w² = 1 over the grid), dimensionless;
    /// signs fixed so that each mode's largest-magnitude component is positive.
    pub modes: Vec<VectorField>,
    /// Mode energies λᵢ = ⟨aᵢ²⟩, m²/s², descending.
    pub energies: Vec<f64>,
    /// Temporal coefficients aᵢ(t_j) = ⟨u'(t_j), ψᵢ⟩, m/s: `coefficients[mode][snapshot]`.
    pub coefficients: Vec<Vec<f64>>,
}

/// POD of `snapshots` (at least two) on `grid`. Keeps every mode above the numerical rank
/// ([`RANK_TOLERANCE`]), at most N − 1 (the mean is removed). Errors: fewer than two
/// snapshots, a snapshot of the wrong size or with a non-finite value, or fluctuations
/// that are all zero.
pub fn pod(grid: &Grid, snapshots: &[VectorField]) -> Result<Pod, AnalysisError> {
    check_snapshots(grid, snapshots, 2)?;
    let mean = mean_field(grid, snapshots)?;
    let (cells, n) = (grid.cells(), snapshots.len());
    // X': 2·cells × N, column j = snapshot j's fluctuation [u'; w'].
    let x = DMatrix::from_fn(2 * cells, n, |r, j| {
        if r < cells {
            snapshots[j].u_mps[r] - mean.u_mps[r]
        } else {
            snapshots[j].w_mps[r - cells] - mean.w_mps[r - cells]
        }
    });
    let c = (x.transpose() * &x) / n as f64;
    let eig = SymmetricEigen::new(c);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
    let lambda_max = eig.eigenvalues[order[0]];
    if lambda_max.is_nan() || lambda_max <= 0.0 {
        return Err(AnalysisError::invalid("PIV snapshots", "no fluctuation about the mean: nothing to decompose"));
    }
    let (mut modes, mut energies, mut coefficients) = (Vec::new(), Vec::new(), Vec::new());
    for &i in order.iter().take(n - 1) {
        let lambda = eig.eigenvalues[i];
        if lambda.is_nan() || lambda <= RANK_TOLERANCE * lambda_max {
            break;
        }
        let v = eig.eigenvectors.column(i);
        let scale = (n as f64 * lambda).sqrt();
        let mut phi: Vec<f64> = (&x * v).iter().map(|p| p / scale).collect();
        let mut a: Vec<f64> = v.iter().map(|vj| vj * scale).collect();
        let peak = phi.iter().copied().max_by(|p, q| p.abs().total_cmp(&q.abs())).unwrap_or(0.0);
        if peak < 0.0 {
            phi.iter_mut().for_each(|p| *p = -*p);
            a.iter_mut().for_each(|p| *p = -*p);
        }
        let w_mps = phi.split_off(cells);
        modes.push(VectorField { u_mps: phi, w_mps });
        energies.push(lambda);
        coefficients.push(a);
    }
    Ok(Pod { mean, modes, energies, coefficients })
}

impl Pod {
    /// Number of modes kept.
    pub fn n_modes(&self) -> usize {
        self.modes.len()
    }

    /// Fraction of the resolved fluctuation energy in each mode, λᵢ/Σλ (sums to 1).
    pub fn energy_fractions(&self) -> Vec<f64> {
        let total: f64 = self.energies.iter().sum();
        self.energies.iter().map(|l| l / total).collect()
    }

    /// The fewest leading modes whose energy reaches `fraction` of the total (the paper's
    /// denoising keeps the modes holding 80 %: `modes_for_energy(0.8)`); all modes when
    /// `fraction ≥ 1`.
    pub fn modes_for_energy(&self, fraction: f64) -> usize {
        let mut cum = 0.0;
        for (i, f) in self.energy_fractions().iter().enumerate() {
            cum += f;
            if cum >= fraction - 1e-12 {
                return i + 1;
            }
        }
        self.n_modes()
    }

    /// Snapshot `snapshot` rebuilt from the mean and the first `n_modes` modes, m/s.
    /// Errors: snapshot index out of range (n_modes is capped at the modes kept).
    pub fn reconstruct(&self, snapshot: usize, n_modes: usize) -> Result<VectorField, AnalysisError> {
        let n = self.coefficients.first().map_or(0, |a| a.len());
        if snapshot >= n {
            return Err(AnalysisError::invalid("snapshot index", format!("{snapshot} is not below {n}")));
        }
        let mut f = self.mean.clone();
        for (mode, a) in self.modes.iter().zip(&self.coefficients).take(n_modes) {
            let c = a[snapshot];
            f.u_mps.iter_mut().zip(&mode.u_mps).for_each(|(v, p)| *v += c * p);
            f.w_mps.iter_mut().zip(&mode.w_mps).for_each(|(v, p)| *v += c * p);
        }
        Ok(f)
    }

    /// PSD of the first `n_modes` temporal coefficients (m²/s²/Hz; take
    /// [`Spectrum::premultiplied`] for f·Φ). The snapshots were taken at `rate_hz` in
    /// consecutive bursts of `burst_frames` frames (0: one continuous record); Welch
    /// segments stay inside a burst, of [`segment_length`]`(burst_frames, max_segment)`.
    pub fn coefficient_spectra(
        &self,
        n_modes: usize,
        rate_hz: f64,
        burst_frames: usize,
        max_segment: usize,
    ) -> Result<Vec<Spectrum>, AnalysisError> {
        let n = self.coefficients.first().map_or(0, |a| a.len());
        let burst = if burst_frames == 0 || burst_frames > n { n } else { burst_frames };
        if burst < 8 {
            return Err(AnalysisError::invalid(
                "burst_frames",
                format!("bursts of {burst} frames are too short for a spectrum"),
            ));
        }
        let seg = segment_length(burst, max_segment);
        self.coefficients
            .iter()
            .take(n_modes.max(1))
            .map(|a| psd_records(&a.chunks(burst).collect::<Vec<_>>(), rate_hz, seg))
            .collect()
    }

    /// TKE spectrum Φ_{u,w}(f) = Σᵢ Φ_{aᵢ}(f) over the first `n_modes` modes (m²/s²/Hz),
    /// e.g. with `n_modes = modes_for_energy(0.8)` for the paper's denoised spectrum.
    pub fn tke_spectrum(
        &self,
        n_modes: usize,
        rate_hz: f64,
        burst_frames: usize,
        max_segment: usize,
    ) -> Result<Spectrum, AnalysisError> {
        let spectra = self.coefficient_spectra(n_modes, rate_hz, burst_frames, max_segment)?;
        let mut iter = spectra.into_iter();
        let mut total = iter.next().ok_or_else(|| AnalysisError::empty("POD modes"))?;
        for s in iter {
            total.add(&s)?;
        }
        Ok(total)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::flow::reynolds_stresses;
    use std::f64::consts::PI;

    fn dot(a: &VectorField, b: &VectorField) -> f64 {
        a.u_mps.iter().zip(&b.u_mps).map(|(x, y)| x * y).sum::<f64>()
            + a.w_mps.iter().zip(&b.w_mps).map(|(x, y)| x * y).sum::<f64>()
    }

    /// Two orthonormal spatial modes with amplitudes A1 > A2, zero-mean orthogonal
    /// coefficients, plus a mean flow; `n` snapshots at 1 kHz, mode 1 at `k1` cycles.
    fn synthetic(n: usize, k1: f64) -> (Grid, Vec<VectorField>, [VectorField; 2], [f64; 2], VectorField) {
        let grid = Grid::uniform(12, 9, 0.0, -0.1, 0.01, 0.025).expect("grid");
        let cells = grid.cells();
        let mut m1 = VectorField::zeros(&grid);
        let mut m2 = VectorField::zeros(&grid);
        let mut mean = VectorField::zeros(&grid);
        for ix in 0..grid.nx() {
            for iz in 0..grid.nz() {
                let k = grid.index(ix, iz);
                let (x, z) = (ix as f64 / 11.0, iz as f64 / 8.0);
                m1.u_mps[k] = (PI * x).sin() * (2.0 * PI * z).cos();
                m1.w_mps[k] = 0.5 * (PI * z).sin();
                m2.u_mps[k] = (2.0 * PI * x).cos() * z;
                m2.w_mps[k] = (PI * x).sin() * (3.0 * PI * z).sin();
                mean.u_mps[k] = 15.0 * (1.0 - (-(z - 0.5) * (z - 0.5) * 8.0).exp() * (1.0 - x));
                mean.w_mps[k] = 0.5 * (z - 0.5);
            }
        }
        // Gram–Schmidt to an exactly orthonormal pair.
        let n1 = dot(&m1, &m1).sqrt();
        m1.u_mps.iter_mut().chain(m1.w_mps.iter_mut()).for_each(|v| *v /= n1);
        let p = dot(&m1, &m2);
        for k in 0..cells {
            m2.u_mps[k] -= p * m1.u_mps[k];
            m2.w_mps[k] -= p * m1.w_mps[k];
        }
        let n2 = dot(&m2, &m2).sqrt();
        m2.u_mps.iter_mut().chain(m2.w_mps.iter_mut()).for_each(|v| *v /= n2);
        let amp = [3.0, 1.2];
        let snaps = (0..n)
            .map(|j| {
                let t = j as f64 / n as f64;
                let a1 = 2f64.sqrt() * amp[0] * (2.0 * PI * k1 * t).cos();
                let a2 = 2f64.sqrt() * amp[1] * (2.0 * PI * 5.0 * t).sin();
                VectorField {
                    u_mps: (0..cells).map(|k| mean.u_mps[k] + a1 * m1.u_mps[k] + a2 * m2.u_mps[k]).collect(),
                    w_mps: (0..cells).map(|k| mean.w_mps[k] + a1 * m1.w_mps[k] + a2 * m2.w_mps[k]).collect(),
                }
            })
            .collect();
        (grid, snaps, [m1, m2], amp, mean)
    }

    #[test]
    fn recovers_two_known_modes_and_energies_and_reconstructs_exactly() {
        let (grid, snaps, modes, amp, mean) = synthetic(64, 3.0);
        let p = pod(&grid, &snaps).expect("valid");
        assert_eq!(p.n_modes(), 2, "rank 2: {:?}", p.energies);
        for i in 0..2 {
            assert!((p.energies[i] - amp[i] * amp[i]).abs() < 1e-9 * amp[0] * amp[0], "{:?}", p.energies);
            assert!((dot(&p.modes[i], &modes[i]).abs() - 1.0).abs() < 1e-9, "mode {i} up to sign");
            let ms = crate::mean(&p.coefficients[i].iter().map(|a| a * a).collect::<Vec<_>>());
            assert!((ms - p.energies[i]).abs() < 1e-9);
        }
        assert!(dot(&p.modes[0], &p.modes[1]).abs() < 1e-9);
        let f = p.energy_fractions();
        assert!((f[0] - 9.0 / (9.0 + 1.44)).abs() < 1e-9 && (f.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert_eq!(p.modes_for_energy(0.8), 1);
        assert_eq!(p.modes_for_energy(1.0), 2);
        for k in 0..grid.cells() {
            assert!((p.mean.u_mps[k] - mean.u_mps[k]).abs() < 1e-9);
        }
        for j in [0, 17, 63] {
            let r = p.reconstruct(j, p.n_modes()).expect("in range");
            let err = r.u_mps.iter().zip(&snaps[j].u_mps).chain(r.w_mps.iter().zip(&snaps[j].w_mps));
            assert!(err.map(|(a, b)| (a - b).abs()).fold(0.0, f64::max) < 1e-9);
        }
        assert!(p.reconstruct(64, 2).is_err());
        // Σλ = Σ (⟨u'u'⟩ + ⟨w'w'⟩) over the grid.
        let r = reynolds_stresses(&grid, &snaps, &p.mean).expect("valid");
        let total: f64 = r.uu.iter().chain(&r.ww).sum();
        assert!((p.energies.iter().sum::<f64>() - total).abs() < 1e-9);
    }

    #[test]
    fn coefficient_spectra_peak_at_the_mode_frequency() {
        let rate = 1000.0;
        let (grid, snaps, _, _, _) = synthetic(512, 32.0); // mode 1 at 32 cycles / 512 frames = 62.5 Hz
        let p = pod(&grid, &snaps).expect("valid");
        let s = p.coefficient_spectra(2, rate, 256, 4096).expect("valid");
        assert_eq!(s.len(), 2);
        let pre = s[0].premultiplied();
        let k = pre.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(k, _)| k).expect("bins");
        assert!((s[0].freq_hz[k] - 62.5).abs() <= s[0].df_hz());
        let total = p.tke_spectrum(2, rate, 256, 4096).expect("valid");
        assert!((total.power() - (s[0].power() + s[1].power())).abs() < 1e-9);
        assert!(p.coefficient_spectra(1, rate, 4, 4096).is_err());
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let (grid, snaps, _, _, _) = synthetic(4, 1.0);
        assert!(pod(&grid, &snaps[..1]).is_err());
        assert!(pod(&grid, &[snaps[0].clone(), snaps[0].clone()]).is_err());
        let mut bad = snaps.clone();
        bad[2].u_mps[3] = f64::INFINITY;
        assert!(pod(&grid, &bad).is_err());
    }
}
