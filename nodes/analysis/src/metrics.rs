//! The paper's benchmark metrics (Table 1 and Methods "Reward functions", "Accumulative
//! energy saving") from a paired uncontrolled and controlled phase, and their summary over
//! repeats (mean ± sample standard deviation).
//!
//! Sign conventions: ΔD is the *change* of mean drag (negative = drag reduction; the
//! paper's table prints the reduction as a positive number); ΔP is the change of mean base
//! pressure relative to |uncontrolled mean| (positive = recovery, less suction).

use serde::{Deserialize, Serialize};

use crate::actuation::Actuation;
use crate::phase::PhaseSeries;
use crate::signal::{finite_mean, sample_std};
use crate::spectra::DEFAULT_MAX_SEGMENT;
use crate::AnalysisError;

/// Seconds in the paper's reference run for E_net (ten minutes).
pub const TEN_MINUTES_S: f64 = 600.0;

/// Choices of [`compare_with`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CompareOptions {
    /// Strouhal band `[lo, hi]` searched for St_max (default 0.005–1.0: above the lowest
    /// resolvable bins, below St of the 50 Hz Nyquist limit at 6 m/s).
    pub st_band: (f64, f64),
    /// Longest Welch segment for St_max, samples (default 4096).
    pub max_segment: usize,
    /// Largest relative difference of U between the two phases accepted as a pair
    /// (default 0.05).
    pub max_speed_mismatch: f64,
}

impl Default for CompareOptions {
    fn default() -> Self {
        Self { st_band: (0.005, 1.0), max_segment: DEFAULT_MAX_SEGMENT, max_speed_mismatch: 0.05 }
    }
}

/// Cumulative energies over a phase, one value per tick (after that tick), J.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EnergySeries {
    /// Tick interval, s.
    pub dt_s: f64,
    /// Σ P_saved·Δt with P_saved = (⟨|F_x0|⟩ − |F_x(t)|)·U, J (negative where drag rose).
    pub saved_j: Vec<f64>,
    /// Σ P_consumed·Δt with P_consumed = |P_flap(t)|, J.
    pub consumed_j: Vec<f64>,
}

impl EnergySeries {
    /// E(t) = saved − consumed per tick, J.
    pub fn net_j(&self) -> Vec<f64> {
        self.saved_j.iter().zip(&self.consumed_j).map(|(s, c)| s - c).collect()
    }

    /// Final E_net over the phase, J (0 for an empty series).
    pub fn final_net_j(&self) -> f64 {
        self.saved_j.last().copied().unwrap_or(0.0) - self.consumed_j.last().copied().unwrap_or(0.0)
    }
}

/// Cumulative energy saved and consumed (Methods, "Accumulative energy saving"):
/// `E(t_n) = Σᵢ₌₁ⁿ (P_saved(tᵢ) − P_consumed(tᵢ))·Δt`, `P_saved = (⟨|F_x0|⟩ − |F_x|)·U`.
/// `baseline_abs_drag_n` ⟨|F_x0|⟩ (N), `drag_n` and `flap_power_w` per tick (N, W; the
/// absolute power is used), `u_mps` U, `dt_s` Δt. A tick with a non-finite drag or power
/// adds nothing (the sums hold), as `react_messages::reward::CumulativeEnergy` does.
pub fn cumulative_energy(
    baseline_abs_drag_n: f64,
    drag_n: &[f64],
    flap_power_w: &[f64],
    u_mps: f64,
    dt_s: f64,
) -> Result<EnergySeries, AnalysisError> {
    if !baseline_abs_drag_n.is_finite() {
        return Err(AnalysisError::not_finite("baseline drag ⟨|F_x0|⟩"));
    }
    AnalysisError::check_positive("free-stream speed U (m/s)", u_mps)?;
    AnalysisError::check_positive("tick interval dt (s)", dt_s)?;
    if flap_power_w.len() != drag_n.len() {
        return Err(AnalysisError::length("flap power", flap_power_w.len(), drag_n.len()));
    }
    let (mut saved, mut consumed) = (0.0, 0.0);
    let mut out =
        EnergySeries { dt_s, saved_j: Vec::with_capacity(drag_n.len()), consumed_j: Vec::with_capacity(drag_n.len()) };
    for (d, p) in drag_n.iter().zip(flap_power_w) {
        let s = (baseline_abs_drag_n - d.abs()) * u_mps;
        let c = p.abs();
        if s.is_finite() && c.is_finite() {
            saved += s * dt_s;
            consumed += c * dt_s;
        }
        out.saved_j.push(saved);
        out.consumed_j.push(consumed);
    }
    Ok(out)
}

/// One controlled phase against its paired uncontrolled phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// Mean drag of the uncontrolled phase, N.
    pub drag_uncontrolled_n: f64,
    /// Mean drag of the controlled phase, N.
    pub drag_controlled_n: f64,
    /// Mean base pressure of the uncontrolled phase, Pa.
    pub base_pressure_uncontrolled_pa: f64,
    /// Mean base pressure of the controlled phase, Pa.
    pub base_pressure_controlled_pa: f64,
    /// ΔD = (⟨D_c⟩ − ⟨D_u⟩)/⟨D_u⟩·100, %: negative is drag reduction.
    pub delta_drag_pct: f64,
    /// ΔP = (⟨p_c⟩ − ⟨p_u⟩)/|⟨p_u⟩|·100, %: positive is base-pressure recovery.
    pub delta_pressure_pct: f64,
    /// Dominant actuation Strouhal number: the premultiplied peak of the summed PSDs of the
    /// two flap commands (= twice the sum of the symmetric and antisymmetric parts' PSDs,
    /// so it does not depend on how a controller splits its motion). `None` when the
    /// command carries no power in the band (flaps held).
    pub st_max: Option<f64>,
    /// Mean actuation power of the controlled phase ⟨|P_flap|⟩, W.
    pub actuation_power_w: f64,
    /// Mean aerodynamic power saved (⟨|F_x0|⟩ − ⟨|F_x|⟩)·U, W (negative when drag rose).
    pub saved_power_w: f64,
    /// P_act/P_saved·100, %, the table's "actuation power as % of the aerodynamic power
    /// saved". `None` when nothing is saved (`saved_power_w ≤ 0`): the ratio has no meaning.
    pub actuation_pct_of_saved: Option<f64>,
    /// Duration T of the controlled phase, s.
    pub duration_s: f64,
    /// Net energy E_net = final E(t) over the controlled phase, J.
    pub e_net_j: f64,
    /// E_net normalised to ten minutes, E_net·600 s/T, J (the table's E_net).
    pub e_net_10min_j: f64,
    /// The controlled phase's symmetric and antisymmetric actuation.
    pub actuation: Actuation,
    /// Cumulative energy per tick of the controlled phase (for the time-series figure).
    /// Not serialised: tens of thousands of points.
    #[serde(skip)]
    pub energy: EnergySeries,
}

/// [`compare_with`] with the default options.
pub fn compare(uncontrolled: &PhaseSeries, controlled: &PhaseSeries) -> Result<Comparison, AnalysisError> {
    compare_with(uncontrolled, controlled, &CompareOptions::default())
}

fn mean_of(what: &str, x: &[f64]) -> Result<f64, AnalysisError> {
    finite_mean(x).ok_or_else(|| AnalysisError::not_finite(what))
}

/// Benchmark metrics of `controlled` against `uncontrolled` (same rig and speed). Means
/// skip non-finite ticks. Errors: a phase fails [`PhaseSeries::validate`], a series has no
/// finite value, the speeds differ by more than `max_speed_mismatch`, the uncontrolled
/// mean drag or base pressure is zero, the command has a non-finite value or fewer than 8
/// ticks.
pub fn compare_with(
    uncontrolled: &PhaseSeries,
    controlled: &PhaseSeries,
    options: &CompareOptions,
) -> Result<Comparison, AnalysisError> {
    uncontrolled.validate("uncontrolled phase")?;
    controlled.validate("controlled phase")?;
    let (uu, uc) = (uncontrolled.u_inf_mps, controlled.u_inf_mps);
    if (uc - uu).abs() > options.max_speed_mismatch * uu {
        return Err(AnalysisError::invalid(
            "controlled phase: u_inf_mps",
            format!("{uc} m/s is not paired with the uncontrolled phase's {uu} m/s"),
        ));
    }
    let drag_u = mean_of("uncontrolled phase: drag_n", &uncontrolled.drag_n)?;
    let drag_c = mean_of("controlled phase: drag_n", &controlled.drag_n)?;
    let p_u = mean_of("uncontrolled phase: base_pressure_pa", &uncontrolled.base_pressure_pa)?;
    let p_c = mean_of("controlled phase: base_pressure_pa", &controlled.base_pressure_pa)?;
    if drag_u == 0.0 || p_u == 0.0 {
        return Err(AnalysisError::invalid("uncontrolled phase", "mean drag or base pressure is zero"));
    }
    let abs_u: Vec<f64> = uncontrolled.drag_n.iter().map(|d| d.abs()).collect();
    let abs_c: Vec<f64> = controlled.drag_n.iter().map(|d| d.abs()).collect();
    let baseline_abs = mean_of("uncontrolled phase: drag_n", &abs_u)?;
    let abs_drag_c = mean_of("controlled phase: drag_n", &abs_c)?;
    let power: Vec<f64> = controlled.flap_power_w.iter().map(|p| p.abs()).collect();
    let actuation_power_w = mean_of("controlled phase: flap_power_w", &power)?;
    let saved_power_w = (baseline_abs - abs_drag_c) * uc;
    let energy = cumulative_energy(baseline_abs, &controlled.drag_n, &controlled.flap_power_w, uc, controlled.dt_s)?;
    let e_net_j = energy.final_net_j();
    let duration_s = controlled.duration_s();
    Ok(Comparison {
        drag_uncontrolled_n: drag_u,
        drag_controlled_n: drag_c,
        base_pressure_uncontrolled_pa: p_u,
        base_pressure_controlled_pa: p_c,
        delta_drag_pct: (drag_c - drag_u) / drag_u.abs() * 100.0,
        delta_pressure_pct: (p_c - p_u) / p_u.abs() * 100.0,
        st_max: actuation_strouhal(controlled, options)?,
        actuation_power_w,
        saved_power_w,
        actuation_pct_of_saved: (saved_power_w > 0.0).then(|| actuation_power_w / saved_power_w * 100.0),
        duration_s,
        e_net_j,
        e_net_10min_j: e_net_j * TEN_MINUTES_S / duration_s,
        actuation: Actuation::of(controlled)?,
        energy,
    })
}

/// St_max of a phase's command (see [`Comparison::st_max`]); a non-finite command sample
/// (a lost tick) holds the previous value. Errors: fewer than 8 ticks, a flap with no
/// finite command.
pub fn actuation_strouhal(phase: &PhaseSeries, options: &CompareOptions) -> Result<Option<f64>, AnalysisError> {
    let flap = |k: usize, what: &str| {
        crate::signal::hold_gaps(&phase.command.iter().map(|c| c[k]).collect::<Vec<_>>())
            .ok_or_else(|| AnalysisError::not_finite(what))
    };
    let left = flap(0, "command[0] (left flap)")?;
    let right = flap(1, "command[1] (right flap)")?;
    let fs = 1.0 / phase.dt_s;
    let n = left.len();
    if n < 8 {
        return Err(AnalysisError::invalid("command", format!("{n} ticks, need at least 8 for a spectrum")));
    }
    let seg = crate::spectra::segment_length(n, options.max_segment);
    let mut s = crate::spectra::psd(&left, fs, seg)
        .map_err(|e| AnalysisError::invalid("command[0] (left flap)", e.to_string()))?;
    let r = crate::spectra::psd(&right, fs, seg)
        .map_err(|e| AnalysisError::invalid("command[1] (right flap)", e.to_string()))?;
    if crate::spectra::is_flat(&left) && crate::spectra::is_flat(&right) {
        return Ok(None);
    }
    s.add(&r)?;
    crate::spectra::dominant_strouhal_of(&s, phase.width_m, phase.u_inf_mps, options.st_band)
}

/// Mean and spread of one metric over repeats.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stat {
    /// Mean over repeats, units of the metric.
    pub mean: f64,
    /// Sample standard deviation (n − 1); 0 for a single repeat.
    pub std: f64,
    /// Repeats that had the metric.
    pub n: usize,
}

impl Stat {
    /// Mean ± sample std of the finite values; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Stat> {
        let v: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
        (!v.is_empty()).then(|| Stat { mean: crate::mean(&v), std: sample_std(&v), n: v.len() })
    }
}

/// The benchmark table's metrics over the repeats of one controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Repeats summarised.
    pub n: usize,
    /// St_max over the repeats that actuated (`None`: none did).
    pub st_max: Option<Stat>,
    /// ΔD, % (negative = drag reduction).
    pub delta_drag_pct: Option<Stat>,
    /// ΔP, % (positive = recovery).
    pub delta_pressure_pct: Option<Stat>,
    /// P_act/P_saved, %, over the repeats that saved power (`None`: none did).
    pub actuation_pct_of_saved: Option<Stat>,
    /// E_net per ten minutes, J.
    pub e_net_10min_j: Option<Stat>,
}

/// Mean ± sample std of each metric over repeats of one controller. Errors on an empty
/// slice. A metric that is `None` in some repeats (St_max, P_act/P_saved) is summarised
/// over the others, with its own `n`.
pub fn summarise(repeats: &[Comparison]) -> Result<Summary, AnalysisError> {
    if repeats.is_empty() {
        return Err(AnalysisError::empty("repeats to summarise"));
    }
    let col = |f: &dyn Fn(&Comparison) -> Option<f64>| Stat::of(&repeats.iter().filter_map(f).collect::<Vec<_>>());
    Ok(Summary {
        n: repeats.len(),
        st_max: col(&|c| c.st_max),
        delta_drag_pct: col(&|c| Some(c.delta_drag_pct)),
        delta_pressure_pct: col(&|c| Some(c.delta_pressure_pct)),
        actuation_pct_of_saved: col(&|c| c.actuation_pct_of_saved),
        e_net_10min_j: col(&|c| Some(c.e_net_10min_j)),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::phase::PhaseSetup;
    use std::f64::consts::PI;

    fn phase(
        n: usize,
        drag: impl Fn(usize) -> f64,
        p: f64,
        power: f64,
        cmd: impl Fn(usize) -> [f64; 2],
    ) -> PhaseSeries {
        let setup =
            PhaseSetup { dt_s: 0.01, u_inf_mps: 15.0, rho_kgm3: 1.225, area_m2: 0.03456, width_m: 0.216, n_taps: 1 };
        let mut s = PhaseSeries::new(setup);
        for i in 0..n {
            s.drag_n.push(drag(i));
            s.base_pressure_pa.push(p);
            s.cop_z.push(0.0);
            s.command.push(cmd(i));
            s.flap_power_w.push(power);
        }
        s
    }

    #[test]
    fn constant_power_energy_integral_is_exact() {
        // 1.45 N baseline, 1.40 N controlled at 15 m/s: saved 0.75 W; 0.12 W consumed.
        let n = 6000;
        let e = cumulative_energy(1.45, &vec![1.40; n], &vec![-0.12; n], 15.0, 0.01).expect("valid");
        assert!((e.saved_j[n - 1] - 0.75 * 60.0).abs() < 1e-9);
        assert!((e.consumed_j[n - 1] - 0.12 * 60.0).abs() < 1e-9);
        assert!((e.final_net_j() - 0.63 * 60.0).abs() < 1e-9);
        assert!((e.net_j()[99] - 0.63 * 1.0).abs() < 1e-12);
        // A non-finite tick adds nothing.
        let e = cumulative_energy(1.45, &[1.40, f64::NAN, 1.40], &[0.0; 3], 15.0, 0.01).expect("valid");
        assert_eq!(e.saved_j[1], e.saved_j[0]);
        assert!(cumulative_energy(1.45, &[1.0], &[], 15.0, 0.01).is_err());
    }

    #[test]
    fn compare_gives_the_paper_metrics_on_a_constructed_pair() {
        let n = 30_000; // 5 minutes
        let unc = phase(n, |i| 1.45 + 0.01 * (i as f64).sin(), -15.97, 0.0, |_| [0.0, 0.0]);
        let f0 = 0.02 * 15.0 / 0.216;
        let con = phase(
            n,
            |_| 1.45 * (1.0 - 0.0364),
            -15.97 * (1.0 - 0.072),
            0.1,
            |i| {
                let a = (2.0 * PI * f0 * i as f64 * 0.01).sin();
                [-a, a]
            },
        );
        let mut con = con;
        con.command[1234] = [f64::NAN, f64::NAN]; // a lost command tick is held over
        let c = compare(&unc, &con).expect("valid pair");
        assert!((c.delta_drag_pct + 3.64).abs() < 1e-3, "{}", c.delta_drag_pct);
        assert!((c.delta_pressure_pct - 7.2).abs() < 1e-9, "{}", c.delta_pressure_pct);
        let st = c.st_max.expect("actuated");
        assert!((st - 0.02).abs() <= 100.0 / 4096.0 * 0.216 / 15.0, "{st}");
        let saved = 1.45 * 0.0364 * 15.0;
        assert!((c.saved_power_w - saved).abs() < 1e-3);
        assert!((c.actuation_pct_of_saved.expect("saved") - 0.1 / saved * 100.0).abs() < 0.01);
        assert!((c.e_net_j - (saved - 0.1) * 300.0).abs() < 0.1);
        assert!((c.e_net_10min_j - 2.0 * c.e_net_j).abs() < 1e-9);
        assert_eq!(c.energy.saved_j.len(), n);

        // Nothing saved: the actuation ratio is undefined, E_net negative; flaps held: no St_max.
        let worse = phase(n, |_| 1.5, -16.0, 0.1, |_| [0.2, 0.2]);
        let c = compare(&unc, &worse).expect("valid pair");
        assert_eq!(c.actuation_pct_of_saved, None);
        assert_eq!(c.st_max, None);
        assert!(c.e_net_j < 0.0 && c.delta_drag_pct > 0.0 && c.delta_pressure_pct < 0.0);

        // Unpaired speeds and broken phases are errors, not panics.
        let mut fast = worse.clone();
        fast.u_inf_mps = 20.0;
        assert!(compare(&unc, &fast).is_err());
        let mut broken = worse.clone();
        broken.flap_power_w.pop();
        assert!(matches!(compare(&unc, &broken), Err(AnalysisError::Length { .. })));
        let nan = phase(100, |_| f64::NAN, -16.0, 0.1, |_| [0.0, 0.0]);
        assert!(matches!(compare(&nan, &worse), Err(AnalysisError::NotFinite { .. })));
    }

    #[test]
    fn summarise_gives_mean_and_sample_std_per_metric() {
        let n = 2000;
        let unc = phase(n, |_| 1.45, -16.0, 0.0, |_| [0.0, 0.0]);
        let reps: Vec<Comparison> = [1.40, 1.41, 1.42]
            .iter()
            .map(|d| compare(&unc, &phase(n, |_| *d, -15.0, 0.1, |_| [0.0, 0.0])).expect("valid"))
            .collect();
        let s = summarise(&reps).expect("non-empty");
        assert_eq!(s.n, 3);
        let dd = s.delta_drag_pct.expect("present");
        assert!((dd.mean - (1.41 - 1.45) / 1.45 * 100.0).abs() < 1e-9);
        assert!((dd.std - 0.01 / 1.45 * 100.0).abs() < 1e-9, "{}", dd.std);
        assert_eq!(s.st_max, None);
        assert_eq!(s.actuation_pct_of_saved.expect("saved").n, 3);
        assert!(summarise(&[]).is_err());
    }
}
