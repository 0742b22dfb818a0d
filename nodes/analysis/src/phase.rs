//! One benchmark phase as plain per-tick series, the streaming per-tap statistics that go
//! with it, and the base-pressure integrals of a tap frame (mean base pressure, spanwise
//! centre of pressure CoP_z, matching `react_messages::aero::cop_z` on `f64` slices).
//!
//! A 10-minute phase at 100 Hz is 60 000 ticks: the scalar series are stored (a few MB),
//! the 64 tap values are not; [`TapStats`] keeps their running mean and variance instead
//! (Welford's algorithm).

use serde::{Deserialize, Serialize};

use crate::AnalysisError;

/// Running mean and standard deviation of each tap's value (Cp, or Pa), fed one frame at
/// a time (Welford's algorithm: numerically stable, O(taps) memory).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TapStats {
    count: u64,
    skipped: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl TapStats {
    /// Statistics for `n_taps` taps (64 on the rig), with nothing pushed.
    pub fn new(n_taps: usize) -> Self {
        Self { count: 0, skipped: 0, mean: vec![0.0; n_taps], m2: vec![0.0; n_taps] }
    }

    /// Number of taps.
    pub fn n_taps(&self) -> usize {
        self.mean.len()
    }

    /// Adds one frame of tap values. A frame with any non-finite value is not counted
    /// (see [`TapStats::skipped`]); a frame of the wrong length is an error.
    pub fn push(&mut self, values: &[f64]) -> Result<(), AnalysisError> {
        if values.len() != self.mean.len() {
            return Err(AnalysisError::length("tap frame", values.len(), self.mean.len()));
        }
        if values.iter().any(|v| !v.is_finite()) {
            self.skipped += 1;
            return Ok(());
        }
        self.count += 1;
        let n = self.count as f64;
        for ((m, m2), v) in self.mean.iter_mut().zip(&mut self.m2).zip(values) {
            let d = v - *m;
            *m += d / n;
            *m2 += d * (v - *m);
        }
        Ok(())
    }

    /// Combines the statistics of another stream of the same taps (Chan et al.), as if all
    /// its frames had been pushed here.
    pub fn merge(&mut self, other: &TapStats) -> Result<(), AnalysisError> {
        if other.n_taps() != self.n_taps() {
            return Err(AnalysisError::length("tap statistics to merge", other.n_taps(), self.n_taps()));
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        if nb > 0.0 {
            for i in 0..self.mean.len() {
                let d = other.mean[i] - self.mean[i];
                self.mean[i] += d * nb / n;
                self.m2[i] += other.m2[i] + d * d * na * nb / n;
            }
        }
        self.count += other.count;
        self.skipped += other.skipped;
        Ok(())
    }

    /// Frames counted.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Frames left out because a value was not finite.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// Mean of each tap, units of the values pushed (zeros before the first frame).
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Sample standard deviation of each tap (divides by n − 1), units of the values;
    /// NaN with fewer than two frames.
    pub fn std(&self) -> Vec<f64> {
        let n = self.count;
        self.m2.iter().map(|m2| if n < 2 { f64::NAN } else { (m2 / (n - 1) as f64).max(0.0).sqrt() }).collect()
    }
}

/// Per-tap change from an uncontrolled to a controlled phase, the contour maps of the
/// paper's Fig. 2h–i.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TapChanges {
    /// `(mean_c − mean_u)/|mean_u|·100`, %: positive is pressure recovery (less suction)
    /// on a base in suction.
    pub mean_change_pct: Vec<f64>,
    /// `(std_c − std_u)/std_u·100`, %: negative is weaker fluctuations.
    pub std_change_pct: Vec<f64>,
}

/// Percentage change of each tap's mean and standard deviation (NaN at a tap whose
/// uncontrolled mean or std is zero). Errors: tap counts differ, or either side has
/// fewer than two frames.
pub fn tap_changes(uncontrolled: &TapStats, controlled: &TapStats) -> Result<TapChanges, AnalysisError> {
    if controlled.n_taps() != uncontrolled.n_taps() {
        return Err(AnalysisError::length("controlled tap statistics", controlled.n_taps(), uncontrolled.n_taps()));
    }
    for (what, s) in [("uncontrolled tap statistics", uncontrolled), ("controlled tap statistics", controlled)] {
        if s.count() < 2 {
            return Err(AnalysisError::invalid(what, format!("{} frames, need at least 2", s.count())));
        }
    }
    let pct = |c: f64, u: f64| if u == 0.0 { f64::NAN } else { (c - u) / u.abs() * 100.0 };
    let (su, sc) = (uncontrolled.std(), controlled.std());
    Ok(TapChanges {
        mean_change_pct: controlled.mean().iter().zip(uncontrolled.mean()).map(|(c, u)| pct(*c, *u)).collect(),
        std_change_pct: sc.iter().zip(&su).map(|(c, u)| pct(*c, *u)).collect(),
    })
}

/// The constants of a phase: its sampling and flow conditions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhaseSetup {
    /// Tick interval, s (0.01 at 100 Hz).
    pub dt_s: f64,
    /// Free-stream speed U, m/s.
    pub u_inf_mps: f64,
    /// Air density, kg/m³.
    pub rho_kgm3: f64,
    /// Frontal area A = W·H, m² (0.03456 on the rig).
    pub area_m2: f64,
    /// Base width W, m (0.216 on the rig): the length of St = f·W/U.
    pub width_m: f64,
    /// Taps per frame (64 on the rig).
    pub n_taps: usize,
}

/// One tick of a phase, as the report extracts it from a sensor frame and a command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick<'a> {
    /// Drag (load cell), N.
    pub drag_n: f64,
    /// Mean base pressure (area-weighted over the taps), Pa.
    pub base_pressure_pa: f64,
    /// Spanwise centre of pressure, dimensionless (see [`cop_z`]).
    pub cop_z: f64,
    /// Flap command `[left, right]` as sent (the policy's action units).
    pub command: [f64; 2],
    /// Electrical power of both flaps together, W.
    pub flap_power_w: f64,
    /// The tap values of this tick (Cp), for [`TapStats`].
    pub taps: &'a [f64],
}

/// The per-tick series of one phase (uncontrolled baseline or a controller) and its
/// per-tap statistics. All series have one value per tick; non-finite values are allowed
/// and left out of means and energy sums.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseSeries {
    /// Tick interval, s.
    pub dt_s: f64,
    /// Free-stream speed U, m/s.
    pub u_inf_mps: f64,
    /// Air density, kg/m³.
    pub rho_kgm3: f64,
    /// Frontal area, m².
    pub area_m2: f64,
    /// Base width W, m.
    pub width_m: f64,
    /// Drag per tick, N.
    pub drag_n: Vec<f64>,
    /// Mean base pressure per tick, Pa.
    pub base_pressure_pa: Vec<f64>,
    /// CoP_z per tick, dimensionless.
    pub cop_z: Vec<f64>,
    /// Flap command `[left, right]` per tick.
    pub command: Vec<[f64; 2]>,
    /// Electrical power of both flaps per tick, W.
    pub flap_power_w: Vec<f64>,
    /// Running per-tap statistics (Cp).
    pub taps: TapStats,
}

impl PhaseSeries {
    /// An empty phase.
    pub fn new(setup: PhaseSetup) -> Self {
        Self {
            dt_s: setup.dt_s,
            u_inf_mps: setup.u_inf_mps,
            rho_kgm3: setup.rho_kgm3,
            area_m2: setup.area_m2,
            width_m: setup.width_m,
            drag_n: Vec::new(),
            base_pressure_pa: Vec::new(),
            cop_z: Vec::new(),
            command: Vec::new(),
            flap_power_w: Vec::new(),
            taps: TapStats::new(setup.n_taps),
        }
    }

    /// Appends one tick. Errors (and appends nothing) when the tap frame has the wrong length.
    pub fn push(&mut self, tick: &Tick<'_>) -> Result<(), AnalysisError> {
        self.taps.push(tick.taps)?;
        self.drag_n.push(tick.drag_n);
        self.base_pressure_pa.push(tick.base_pressure_pa);
        self.cop_z.push(tick.cop_z);
        self.command.push(tick.command);
        self.flap_power_w.push(tick.flap_power_w);
        Ok(())
    }

    /// Ticks in the phase.
    pub fn len(&self) -> usize {
        self.drag_n.len()
    }

    /// Whether the phase has no tick.
    pub fn is_empty(&self) -> bool {
        self.drag_n.is_empty()
    }

    /// Duration `len · dt`, s.
    pub fn duration_s(&self) -> f64 {
        self.len() as f64 * self.dt_s
    }

    /// Tick times `i · dt` from the phase start, s.
    pub fn times_s(&self) -> Vec<f64> {
        (0..self.len()).map(|i| i as f64 * self.dt_s).collect()
    }

    /// Dynamic pressure q = ½ρU², Pa.
    pub fn dynamic_pressure_pa(&self) -> f64 {
        0.5 * self.rho_kgm3 * self.u_inf_mps * self.u_inf_mps
    }

    /// Checks the constants are positive and finite and every series has one value per tick.
    /// `what` names the phase in the error ("uncontrolled phase").
    pub fn validate(&self, what: &str) -> Result<(), AnalysisError> {
        let f = |field: &str| format!("{what}: {field}");
        AnalysisError::check_positive(&f("dt_s"), self.dt_s)?;
        AnalysisError::check_positive(&f("u_inf_mps"), self.u_inf_mps)?;
        AnalysisError::check_positive(&f("width_m"), self.width_m)?;
        if self.is_empty() {
            return Err(AnalysisError::empty(f("drag_n")));
        }
        let n = self.len();
        for (field, len) in [
            ("base_pressure_pa", self.base_pressure_pa.len()),
            ("cop_z", self.cop_z.len()),
            ("command", self.command.len()),
            ("flap_power_w", self.flap_power_w.len()),
        ] {
            if len != n {
                return Err(AnalysisError::length(f(field), len, n));
            }
        }
        Ok(())
    }
}

fn check_taps(p_pa: &[f64], coord: &[f64], weights: Option<&[f64]>, coord_name: &str) -> Result<(), AnalysisError> {
    if p_pa.is_empty() {
        return Err(AnalysisError::empty("tap pressures"));
    }
    if coord.len() != p_pa.len() {
        return Err(AnalysisError::length(coord_name, coord.len(), p_pa.len()));
    }
    if let Some(w) = weights {
        if w.len() != p_pa.len() {
            return Err(AnalysisError::length("tap weights", w.len(), p_pa.len()));
        }
    }
    AnalysisError::check_all_finite("tap pressures", p_pa)?;
    AnalysisError::check_all_finite(coord_name, coord)
}

/// Spanwise centre of pressure (paper, Section 2; `react_messages::aero::cop_z`):
/// `CoP_z = Σ wₖ pₖ zₖ / (W Σ wₖ pₖ)`, the base integrals as area-weighted tap sums.
/// `p_pa` tap pressures (Pa, or Cp: the ratio is the same), `z_m` spanwise tap positions
/// from the base centre (m, + towards the right flap), `weights` relative tap areas (`None`:
/// equal), `width_m` base width W (m). Dimensionless, in [−½, ½] when all pressures have one
/// sign. Errors: length mismatch, a non-finite value, W ≤ 0, or pressures that cancel
/// (|Σ wp| < 10⁻⁶ Σ |wp|: a base with no centre of pressure).
pub fn cop_z(p_pa: &[f64], z_m: &[f64], weights: Option<&[f64]>, width_m: f64) -> Result<f64, AnalysisError> {
    check_taps(p_pa, z_m, weights, "tap z positions")?;
    AnalysisError::check_positive("base width W (m)", width_m)?;
    let (mut sum_p, mut sum_pz, mut sum_abs) = (0.0, 0.0, 0.0);
    for (k, (p, z)) in p_pa.iter().zip(z_m).enumerate() {
        let wp = weights.map_or(1.0, |w| w[k]) * p;
        sum_p += wp;
        sum_abs += wp.abs();
        sum_pz += wp * z;
    }
    if sum_abs == 0.0 || sum_p.abs() < 1e-6 * sum_abs {
        return Err(AnalysisError::invalid("tap pressures", "they cancel: the base has no centre of pressure"));
    }
    Ok(sum_pz / (width_m * sum_p))
}

/// Area-weighted mean base pressure `Σ wₖ pₖ / Σ wₖ`, units of `p` (Pa). `weights` `None`:
/// equal. Errors: empty, length mismatch, non-finite values, non-positive total weight.
pub fn mean_base_pressure(p_pa: &[f64], weights: Option<&[f64]>) -> Result<f64, AnalysisError> {
    check_taps(p_pa, p_pa, weights, "tap pressures")?;
    let (mut num, mut den) = (0.0, 0.0);
    for (k, p) in p_pa.iter().enumerate() {
        let w = weights.map_or(1.0, |w| w[k]);
        num += w * p;
        den += w;
    }
    if !(den > 0.0 && den.is_finite()) {
        return Err(AnalysisError::invalid("tap weights", format!("total must be finite and > 0, got {den}")));
    }
    Ok(num / den)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    /// The rig's default 8 × 8 grid (messages::rig::uniform_grid): (z, h) of each tap.
    fn grid(width: f64, height: f64) -> (Vec<f64>, Vec<f64>) {
        let (mut z, mut h) = (Vec::new(), Vec::new());
        for row in 0..8 {
            for col in 0..8 {
                z.push(((col as f64 + 0.5) / 8.0 - 0.5) * width);
                h.push((0.5 - (row as f64 + 0.5) / 8.0) * height);
            }
        }
        (z, h)
    }

    #[test]
    fn cop_z_of_known_pressure_fields() {
        let w = 0.216;
        let (z, _) = grid(w, 0.16);
        assert!(cop_z(&[-14.0; 64], &z, None, w).expect("defined").abs() < 1e-12);
        // More suction on the right half (messages::aero's test): exactly 1/60.
        let p: Vec<f64> = z.iter().map(|z| if *z > 0.0 { -16.0 } else { -14.0 }).collect();
        assert!((cop_z(&p, &z, None, w).expect("defined") - 1.0 / 60.0).abs() < 1e-12);
        // A linear field p = p0 + g·z: CoP_z = g⟨z²⟩/(W p0).
        let (p0, g) = (-14.0, 20.0);
        let p: Vec<f64> = z.iter().map(|z| p0 + g * z).collect();
        let z2 = z.iter().map(|z| z * z).sum::<f64>() / 64.0;
        assert!((cop_z(&p, &z, None, w).expect("defined") - g * z2 / (w * p0)).abs() < 1e-12);
        // Weights: doubling the left half's area pulls the centre towards it (analytic).
        let weights: Vec<f64> = z.iter().map(|z| if *z < 0.0 { 2.0 } else { 1.0 }).collect();
        let c = cop_z(&[-10.0; 64], &z, Some(&weights), w).expect("defined");
        // Σ w z = 32·(2·(−W/4) + 1·(W/4)) = −8W; Σ w = 96 → CoP = (−8W·p)/(W·96 p) = −1/12.
        assert!((c + 1.0 / 12.0).abs() < 1e-12, "{c}");
        // Cancelling, wrong-length and non-finite inputs are errors.
        let cancel: Vec<f64> = (0..64).map(|k| if k < 32 { -1.0 } else { 1.0 }).collect();
        assert!(cop_z(&cancel, &z, None, w).is_err());
        assert!(cop_z(&[-1.0; 63], &z, None, w).is_err());
        let mut bad = vec![-1.0; 64];
        bad[5] = f64::NAN;
        assert!(cop_z(&bad, &z, None, w).is_err());
        assert!(mean_base_pressure(&bad, None).is_err());
        assert!((mean_base_pressure(&p, None).expect("defined") - p0).abs() < 1e-12);
        assert!((mean_base_pressure(&[-1.0, -4.0], Some(&[2.0, 1.0])).expect("defined") + 2.0).abs() < 1e-12);
    }

    #[test]
    fn welford_tap_statistics_match_the_two_pass_values_and_merge() {
        let frames: Vec<Vec<f64>> =
            (0..1000).map(|i| vec![(i as f64 * 0.37).sin() - 0.1, 1e3 + (i % 7) as f64]).collect();
        let mut s = TapStats::new(2);
        let (mut a, mut b) = (TapStats::new(2), TapStats::new(2));
        for (i, f) in frames.iter().enumerate() {
            s.push(f).expect("length");
            let half = if i < 400 { &mut a } else { &mut b };
            half.push(f).expect("length");
        }
        s.push(&[f64::NAN, 1.0]).expect("length");
        assert_eq!((s.count(), s.skipped()), (1000, 1));
        assert!(s.push(&[1.0]).is_err());
        a.merge(&b).expect("same taps");
        for tap in 0..2 {
            let col: Vec<f64> = frames.iter().map(|f| f[tap]).collect();
            let (m, sd) = (crate::mean(&col), crate::sample_std(&col));
            assert!((s.mean()[tap] - m).abs() < 1e-9 && (s.std()[tap] - sd).abs() < 1e-9);
            assert!((a.mean()[tap] - m).abs() < 1e-9 && (a.std()[tap] - sd).abs() < 1e-9);
        }
        assert!(TapStats::new(2).std()[0].is_nan());
    }

    #[test]
    fn tap_changes_are_signed_percentages() {
        let (mut u, mut c) = (TapStats::new(1), TapStats::new(1));
        for v in [-0.1, -0.12, -0.08] {
            u.push(&[v]).expect("len");
        }
        for v in [-0.09, -0.1, -0.08] {
            c.push(&[v]).expect("len");
        }
        let d = tap_changes(&u, &c).expect("valid");
        assert!((d.mean_change_pct[0] - 10.0).abs() < 1e-9, "{:?}", d);
        assert!((d.std_change_pct[0] + 50.0).abs() < 1e-9, "{:?}", d);
        assert!(tap_changes(&TapStats::new(1), &c).is_err());
    }

    #[test]
    fn phase_series_pushes_and_validates() {
        let setup =
            PhaseSetup { dt_s: 0.01, u_inf_mps: 15.0, rho_kgm3: 1.225, area_m2: 0.03456, width_m: 0.216, n_taps: 2 };
        let mut p = PhaseSeries::new(setup);
        assert!(p.validate("phase").is_err());
        let tick = Tick {
            drag_n: 1.4,
            base_pressure_pa: -14.0,
            cop_z: 0.01,
            command: [0.0, 0.1],
            flap_power_w: 0.1,
            taps: &[-0.1, -0.1],
        };
        p.push(&tick).expect("ok");
        assert!(p.push(&Tick { taps: &[1.0], ..tick }).is_err());
        assert_eq!(p.len(), 1);
        p.validate("phase").expect("valid");
        p.cop_z.push(0.0);
        assert!(matches!(p.validate("phase"), Err(AnalysisError::Length { .. })));
        assert!((p.dynamic_pressure_pa() - 137.8125).abs() < 1e-9);
    }
}
