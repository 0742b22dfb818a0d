//! Turbulence statistics of planar two-component PIV (Methods, "Flow analysis"): the x–z
//! grid, mean field, Reynolds stresses, planar TKE ½(⟨u'u'⟩+⟨w'w'⟩), turbulence production
//! with central differences on the grid, and spanwise integrals per streamwise station.
//!
//! Layout matches `react_messages::piv::PivFrame`: values row-major with
//! `index = ix·nz + iz`, x streamwise and z spanwise, coordinates in m, velocities in m/s.
//! Time averages ⟨·⟩ divide by the number of snapshots N (population statistics, the
//! same normalisation as the POD energies).

use serde::{Deserialize, Serialize};

use crate::AnalysisError;

/// The measurement grid: strictly increasing station coordinates (not necessarily uniform).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Streamwise stations x, m (nx of them).
    pub x_m: Vec<f64>,
    /// Spanwise stations z, m (nz of them).
    pub z_m: Vec<f64>,
}

fn check_axis(what: &str, a: &[f64]) -> Result<(), AnalysisError> {
    AnalysisError::check_all_finite(what, a)?;
    if let Some(i) = a.windows(2).position(|w| w[1] <= w[0]) {
        return Err(AnalysisError::invalid(what, format!("not strictly increasing at index {}", i + 1)));
    }
    Ok(())
}

impl Grid {
    /// A grid from its station coordinates (m). Errors: an empty, non-finite or not strictly
    /// increasing axis.
    pub fn new(x_m: Vec<f64>, z_m: Vec<f64>) -> Result<Self, AnalysisError> {
        check_axis("grid x_m", &x_m)?;
        check_axis("grid z_m", &z_m)?;
        Ok(Self { x_m, z_m })
    }

    /// A uniform grid of `nx × nz` stations from `(x0, z0)` with spacings `dx`, `dz` (m).
    pub fn uniform(nx: usize, nz: usize, x0_m: f64, z0_m: f64, dx_m: f64, dz_m: f64) -> Result<Self, AnalysisError> {
        AnalysisError::check_positive("grid dx_m", dx_m)?;
        AnalysisError::check_positive("grid dz_m", dz_m)?;
        Self::new((0..nx).map(|i| x0_m + i as f64 * dx_m).collect(), (0..nz).map(|k| z0_m + k as f64 * dz_m).collect())
    }

    /// Streamwise stations.
    pub fn nx(&self) -> usize {
        self.x_m.len()
    }

    /// Spanwise stations.
    pub fn nz(&self) -> usize {
        self.z_m.len()
    }

    /// Grid points, nx·nz.
    pub fn cells(&self) -> usize {
        self.nx() * self.nz()
    }

    /// Flat index of station `(ix, iz)`: `ix·nz + iz`.
    pub fn index(&self, ix: usize, iz: usize) -> usize {
        ix * self.nz() + iz
    }

    /// Checks that `values` has one value per grid point.
    pub fn check(&self, what: &str, values: &[f64]) -> Result<(), AnalysisError> {
        if values.len() == self.cells() {
            Ok(())
        } else {
            Err(AnalysisError::length(what, values.len(), self.cells()))
        }
    }
}

/// A two-component velocity field on a [`Grid`] (or a POD mode, then dimensionless).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VectorField {
    /// Streamwise component u, m/s, `index = ix·nz + iz`.
    pub u_mps: Vec<f64>,
    /// Spanwise component w, m/s.
    pub w_mps: Vec<f64>,
}

impl VectorField {
    /// A zero field on `grid`.
    pub fn zeros(grid: &Grid) -> Self {
        Self { u_mps: vec![0.0; grid.cells()], w_mps: vec![0.0; grid.cells()] }
    }

    /// Velocity magnitude √(u²+w²) per point, m/s.
    pub fn magnitude(&self) -> Vec<f64> {
        self.u_mps.iter().zip(&self.w_mps).map(|(u, w)| u.hypot(*w)).collect()
    }
}

/// Checks that there are snapshots and each has finite values on `grid`.
pub(crate) fn check_snapshots(grid: &Grid, snapshots: &[VectorField], min: usize) -> Result<(), AnalysisError> {
    if snapshots.is_empty() {
        return Err(AnalysisError::empty("PIV snapshots"));
    }
    if snapshots.len() < min {
        return Err(AnalysisError::invalid(
            "PIV snapshots",
            format!("{} snapshots, need at least {min}", snapshots.len()),
        ));
    }
    for (i, s) in snapshots.iter().enumerate() {
        for (c, v) in [("u_mps", &s.u_mps), ("w_mps", &s.w_mps)] {
            let what = format!("PIV snapshot {i} {c}");
            grid.check(&what, v)?;
            AnalysisError::check_all_finite(&what, v)?;
        }
    }
    Ok(())
}

/// Time-averaged field ⟨u⟩, ⟨w⟩ over the snapshots, m/s.
pub fn mean_field(grid: &Grid, snapshots: &[VectorField]) -> Result<VectorField, AnalysisError> {
    check_snapshots(grid, snapshots, 1)?;
    let mut m = VectorField::zeros(grid);
    let n = snapshots.len() as f64;
    for s in snapshots {
        for k in 0..grid.cells() {
            m.u_mps[k] += s.u_mps[k] / n;
            m.w_mps[k] += s.w_mps[k] / n;
        }
    }
    Ok(m)
}

/// The planar Reynolds stresses per grid point, m²/s².
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReynoldsStresses {
    /// ⟨u'u'⟩.
    pub uu: Vec<f64>,
    /// ⟨u'w'⟩.
    pub uw: Vec<f64>,
    /// ⟨w'w'⟩.
    pub ww: Vec<f64>,
}

/// Reynolds stresses of the snapshots about `mean` (from [`mean_field`]).
pub fn reynolds_stresses(
    grid: &Grid,
    snapshots: &[VectorField],
    mean: &VectorField,
) -> Result<ReynoldsStresses, AnalysisError> {
    check_snapshots(grid, snapshots, 1)?;
    grid.check("mean field u_mps", &mean.u_mps)?;
    grid.check("mean field w_mps", &mean.w_mps)?;
    let cells = grid.cells();
    let mut r = ReynoldsStresses { uu: vec![0.0; cells], uw: vec![0.0; cells], ww: vec![0.0; cells] };
    let n = snapshots.len() as f64;
    for s in snapshots {
        for k in 0..cells {
            let (u, w) = (s.u_mps[k] - mean.u_mps[k], s.w_mps[k] - mean.w_mps[k]);
            r.uu[k] += u * u / n;
            r.uw[k] += u * w / n;
            r.ww[k] += w * w / n;
        }
    }
    Ok(r)
}

/// Planar turbulent kinetic energy ½(⟨u'u'⟩ + ⟨w'w'⟩) per point, m²/s².
pub fn tke(stresses: &ReynoldsStresses) -> Vec<f64> {
    stresses.uu.iter().zip(&stresses.ww).map(|(a, b)| 0.5 * (a + b)).collect()
}

fn derivative(coord: &[f64], value: impl Fn(usize) -> f64, i: usize) -> f64 {
    let n = coord.len();
    if n < 2 {
        return 0.0;
    }
    let (a, b) = if i == 0 {
        (0, 1)
    } else if i == n - 1 {
        (n - 2, n - 1)
    } else {
        (i - 1, i + 1)
    };
    (value(b) - value(a)) / (coord[b] - coord[a])
}

/// ∂f/∂x per point: central differences inside, one-sided at the first and last stations
/// (exact for fields linear in x; 0 on a single-station axis). Units of f per m.
pub fn gradient_x(grid: &Grid, f: &[f64]) -> Result<Vec<f64>, AnalysisError> {
    grid.check("field to differentiate", f)?;
    let mut out = vec![0.0; grid.cells()];
    for ix in 0..grid.nx() {
        for iz in 0..grid.nz() {
            out[grid.index(ix, iz)] = derivative(&grid.x_m, |j| f[grid.index(j, iz)], ix);
        }
    }
    Ok(out)
}

/// ∂f/∂z per point, as [`gradient_x`].
pub fn gradient_z(grid: &Grid, f: &[f64]) -> Result<Vec<f64>, AnalysisError> {
    grid.check("field to differentiate", f)?;
    let mut out = vec![0.0; grid.cells()];
    for ix in 0..grid.nx() {
        for iz in 0..grid.nz() {
            out[grid.index(ix, iz)] = derivative(&grid.z_m, |k| f[grid.index(ix, k)], iz);
        }
    }
    Ok(out)
}

/// Planar turbulence production
/// `P = −(⟨u'u'⟩ ∂U/∂x + ⟨u'w'⟩ (∂U/∂z + ∂W/∂x) + ⟨w'w'⟩ ∂W/∂z)` per point, m²/s³, with
/// `U, W` the mean field and derivatives from [`gradient_x`]/[`gradient_z`].
pub fn production(grid: &Grid, mean: &VectorField, s: &ReynoldsStresses) -> Result<Vec<f64>, AnalysisError> {
    for (what, v) in [("Reynolds stress uu", &s.uu), ("Reynolds stress uw", &s.uw), ("Reynolds stress ww", &s.ww)] {
        grid.check(what, v)?;
    }
    let (dudx, dudz) = (gradient_x(grid, &mean.u_mps)?, gradient_z(grid, &mean.u_mps)?);
    let (dwdx, dwdz) = (gradient_x(grid, &mean.w_mps)?, gradient_z(grid, &mean.w_mps)?);
    Ok((0..grid.cells()).map(|k| -(s.uu[k] * dudx[k] + s.uw[k] * (dudz[k] + dwdx[k]) + s.ww[k] * dwdz[k])).collect())
}

/// The shear term alone, `−⟨u'w'⟩ ∂U/∂z`, m²/s³: the production the paper maps
/// (it writes ⟨u'w'⟩∂⟨u⟩/∂z, whose sign is opposite to P's).
pub fn shear_production(grid: &Grid, mean: &VectorField, s: &ReynoldsStresses) -> Result<Vec<f64>, AnalysisError> {
    grid.check("Reynolds stress uw", &s.uw)?;
    let dudz = gradient_z(grid, &mean.u_mps)?;
    Ok(s.uw.iter().zip(&dudz).map(|(a, b)| -a * b).collect())
}

/// Spanwise integral ∫ f dz at each streamwise station (trapezoidal rule), units of f·m;
/// one value per x station (the paper's Fig. 4c–e curves).
pub fn integrate_z(grid: &Grid, f: &[f64]) -> Result<Vec<f64>, AnalysisError> {
    grid.check("field to integrate", f)?;
    Ok((0..grid.nx())
        .map(|ix| {
            grid.z_m
                .windows(2)
                .enumerate()
                .map(|(k, z)| 0.5 * (z[1] - z[0]) * (f[grid.index(ix, k)] + f[grid.index(ix, k + 1)]))
                .sum()
        })
        .collect())
}

/// Everything [`flow_stats`] computes from one set of snapshots.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlowStats {
    /// Mean field, m/s.
    pub mean: VectorField,
    /// Reynolds stresses, m²/s².
    pub stresses: ReynoldsStresses,
    /// Planar TKE ½(⟨u'u'⟩+⟨w'w'⟩), m²/s².
    pub tke: Vec<f64>,
    /// Planar production (see [`production`]), m²/s³.
    pub production: Vec<f64>,
}

/// Mean, stresses, TKE and production of the snapshots (at least one; errors name the
/// snapshot and component with the wrong length or a non-finite value).
pub fn flow_stats(grid: &Grid, snapshots: &[VectorField]) -> Result<FlowStats, AnalysisError> {
    let mean = mean_field(grid, snapshots)?;
    let stresses = reynolds_stresses(grid, snapshots, &mean)?;
    let production = production(grid, &mean, &stresses)?;
    Ok(FlowStats { tke: tke(&stresses), production, mean, stresses })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn production_of_a_linear_shear_flow_with_known_stresses_is_analytic() {
        // Non-uniform stations: central differences are still exact on linear fields.
        let grid =
            Grid::new(vec![0.0, 0.01, 0.03, 0.06, 0.1], vec![-0.05, -0.02, 0.0, 0.01, 0.04, 0.08]).expect("grid");
        let (u0, a, c, d, e) = (12.0, 150.0, -20.0, 8.0, 5.0); // U = u0 + a z + c x, W = d x + e z
                                                               // Snapshots: the mean field plus ±(α, β) and ±(α, −β)·γ fluctuations with known stresses.
        let (alpha, beta, gamma) = (0.9, 0.4, 0.5);
        let mut snaps = Vec::new();
        for (su, sw) in [(1.0, 1.0), (-1.0, -1.0), (gamma, -gamma), (-gamma, gamma)] {
            let mut f = VectorField::zeros(&grid);
            for ix in 0..grid.nx() {
                for iz in 0..grid.nz() {
                    let (x, z) = (grid.x_m[ix], grid.z_m[iz]);
                    let k = grid.index(ix, iz);
                    f.u_mps[k] = u0 + a * z + c * x + su * alpha;
                    f.w_mps[k] = d * x + e * z + sw * beta;
                }
            }
            snaps.push(f);
        }
        let st = flow_stats(&grid, &snaps).expect("valid");
        let g2 = gamma * gamma;
        let (uu, uw, ww) =
            (alpha * alpha * (1.0 + g2) / 2.0, alpha * beta * (1.0 - g2) / 2.0, beta * beta * (1.0 + g2) / 2.0);
        let expected = -(uu * c + uw * (a + d) + ww * e);
        for k in 0..grid.cells() {
            assert!((st.stresses.uu[k] - uu).abs() < 1e-12 && (st.stresses.uw[k] - uw).abs() < 1e-12);
            assert!((st.stresses.ww[k] - ww).abs() < 1e-12);
            assert!((st.tke[k] - 0.5 * (uu + ww)).abs() < 1e-12);
            assert!((st.production[k] - expected).abs() < 1e-9, "{} vs {expected}", st.production[k]);
        }
        let shear = shear_production(&grid, &st.mean, &st.stresses).expect("valid");
        assert!((shear[7] + uw * a).abs() < 1e-9);
        // ∫ dz of a constant over z ∈ [−0.05, 0.08] is 0.13 × the constant.
        let int = integrate_z(&grid, &st.tke).expect("valid");
        assert_eq!(int.len(), grid.nx());
        assert!((int[2] - 0.13 * 0.5 * (uu + ww)).abs() < 1e-12);
    }

    #[test]
    fn bad_grids_and_snapshots_are_named_errors() {
        assert!(Grid::new(vec![0.0, 0.0], vec![1.0]).is_err());
        assert!(Grid::new(vec![], vec![1.0]).is_err());
        assert!(Grid::uniform(3, 3, 0.0, 0.0, 0.0, 1.0).is_err());
        let grid = Grid::uniform(3, 2, 0.0, 0.0, 0.01, 0.01).expect("grid");
        assert!(matches!(flow_stats(&grid, &[]), Err(AnalysisError::Empty { .. })));
        let short = VectorField { u_mps: vec![0.0; 5], w_mps: vec![0.0; 6] };
        let err = flow_stats(&grid, &[short]).expect_err("short");
        assert!(err.to_string().contains("snapshot 0 u_mps"), "{err}");
        let mut nan = VectorField::zeros(&grid);
        nan.w_mps[2] = f64::NAN;
        assert!(flow_stats(&grid, &[nan]).is_err());
        assert_eq!(
            gradient_x(&Grid::uniform(1, 2, 0.0, 0.0, 1.0, 1.0).expect("grid"), &[1.0, 2.0]).expect("ok"),
            vec![0.0, 0.0]
        );
    }
}
