//! The physical acceptance targets, one function per named check (tables in the parent).

use react_analysis::{band_means, correlation, density, mean, peak_frequency, psd, std_dev};

use super::{check, cop_psd_st, delta_base, delta_drag, smoothed, switching_rate, ticks, Check, Ctx, FS, W, WARM};
use crate::bench_controllers::{estimate_y, regression_weights_of, Candidate};
use crate::probe::Probe;
use crate::simulate::{probed, RunRecord};

/// Switching 0.1–0.2 Hz at 15 m/s (paper), residence times roughly exponential.
pub(super) fn switching(c: &Ctx) -> Vec<Check> {
    let mut out = Vec::new();
    for r in &c.runs {
        let (rate, sw) = switching_rate(r);
        if r.u == 15.0 {
            out.push(check(
                "switching",
                "switching rate, Hz",
                Some(r.u),
                rate,
                "0.10 to 0.20",
                (0.1..=0.2).contains(&rate),
            ));
        }
        let gaps: Vec<f64> = sw.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
        let cv = if gaps.len() >= 8 { std_dev(&gaps) / mean(&gaps) } else { f64::NAN };
        out.push(check(
            "switching",
            "residence-time coefficient of variation",
            Some(r.u),
            cv,
            "0.6 to 1.4 (exponential: 1)",
            (0.6..=1.4).contains(&cv),
        ));
    }
    out
}

/// v1 only: the rate ∝ U (in t* every uncontrolled rate is, by construction).
pub(super) fn switching_scales_with_u(c: &Ctx) -> Vec<Check> {
    let reference = c.reference();
    let (rate_ref, _) = switching_rate(reference);
    c.runs
        .iter()
        .map(|r| {
            let ratio = (switching_rate(r).0 / r.u) / (rate_ref / reference.u);
            check(
                "switching-proportional-to-u",
                "switching rate / U, relative to 15 m/s",
                Some(r.u),
                ratio,
                "0.67 to 1.5 (proportional to U)",
                (0.67..=1.5).contains(&ratio),
            )
        })
        .collect()
}

/// CoP_z bimodal: raw PDF with two maxima, smoothed density at zero < 10 % of the peak.
pub(super) fn bimodality(c: &Ctx) -> Vec<Check> {
    let mut out = Vec::new();
    for r in &c.runs {
        let (s, level) = smoothed(r);
        let span = 3.0 * level;
        let raw = density(&r.cop_z, -span, span, 31);
        let (left, right) =
            (raw[..15].iter().cloned().fold(0.0, f64::max), raw[16..].iter().cloned().fold(0.0, f64::max));
        let dip = raw[15] / left.min(right);
        out.push(check(
            "bimodality",
            "raw CoP_z PDF: density at 0 / lower maximum",
            Some(r.u),
            dip,
            "< 0.8 (two clear maxima)",
            dip < 0.8,
        ));
        let smooth = density(&s, -span, span, 31);
        let at_zero = smooth[15] / smooth.iter().cloned().fold(0.0, f64::max);
        out.push(check(
            "bimodality",
            "smoothed CoP_z PDF (0.2 s at 15 m/s, 13.9 W/U): density at 0 / peak",
            Some(r.u),
            at_zero,
            "< 0.10",
            at_zero < 0.10,
        ));
    }
    out
}

/// A shedding peak at St_W 0.086–0.115 (6–8 Hz at 15 m/s, paper) in left − right Cp.
pub(super) fn shedding_peak(c: &Ctx) -> Vec<Check> {
    c.runs
        .iter()
        .map(|r| {
            let st_peak = psd(&r.antisym_cp, FS, 2048)
                .ok()
                .and_then(|s| peak_frequency(&s.freq_hz, &s.psd, 0.05 * r.u / W, (0.2 * r.u / W).min(FS / 2.0)))
                .map(|f| f * W / r.u)
                .unwrap_or(f64::NAN);
            check(
                "shedding-peak",
                "shedding peak St_W (left − right Cp)",
                Some(r.u),
                st_peak,
                "0.086 to 0.115",
                (0.086..=0.115).contains(&st_peak),
            )
        })
        .collect()
}

/// The CoP_z PSD collapses against St (paper); fails through what does not scale: the
/// scanner's noise in Pa and the fixed 100 Hz sampling.
pub(super) fn psd_collapse(c: &Ctx) -> Vec<Check> {
    let edges: Vec<f64> = (0..=10).map(|i| 0.005 * (40.0f64).powf(f64::from(i) / 10.0)).collect();
    let bands = |r: &RunRecord| cop_psd_st(r).map(|(st, p)| band_means(&st, &p, &edges)).unwrap_or_default();
    let ref_bands = bands(c.reference());
    c.runs
        .iter()
        .filter(|r| r.u != 15.0)
        .map(|r| {
            let diffs: Vec<f64> = bands(r)
                .iter()
                .zip(&ref_bands)
                .filter(|(a, b)| a.is_finite() && b.is_finite() && **a > 0.0 && **b > 0.0)
                .map(|(a, b)| (a / b).log10().abs())
                .collect();
            let d = if diffs.is_empty() { f64::NAN } else { mean(&diffs) };
            check(
                "psd-collapse",
                "CoP_z PSD vs St: mean |log10 ratio| to 15 m/s, St 0.005–0.2",
                Some(r.u),
                d,
                "< 0.15 (collapse)",
                d < 0.15,
            )
        })
        .collect()
}

/// Levels at 15 m/s with and without flaps (paper). In v2 they follow from the
/// dynamics' ⟨y²⟩ and ⟨|A|²⟩ below a fitted symmetric-wake base pressure.
pub(super) fn levels(c: &Ctx) -> Vec<Check> {
    let pct = |v: f64, t: f64| 100.0 * (v / t - 1.0);
    let reference = c.reference();
    [
        ("drag with flaps, N", reference.mean_drag(), 1.357),
        ("drag without flaps, N", c.no_flaps.mean_drag(), 1.45),
        ("mean base pressure with flaps, Pa", reference.mean_base(), -13.72),
        ("mean base pressure without flaps, Pa", c.no_flaps.mean_base(), -15.97),
    ]
    .into_iter()
    .map(|(name, v, t)| check("levels", name, Some(15.0), v, &format!("{t} ± 2 %"), pct(v, t).abs() < 2.0))
    .collect()
}

/// Per-tap Cp mean and std invariant across speeds (paper); fails through the scanner
/// noise in Pa.
pub(super) fn cp_invariance(c: &Ctx) -> Vec<Check> {
    let reference = c.reference();
    let mut out = Vec::new();
    for r in c.runs.iter().filter(|r| r.u != 15.0) {
        let rel = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
        let dm = rel(&r.cp_mean, &reference.cp_mean);
        let ds = rel(&r.cp_std, &reference.cp_std);
        out.push(check(
            "cp-invariance",
            "max over taps |ΔCp mean| / Cp mean vs 15 m/s",
            Some(r.u),
            dm,
            "< 0.03",
            dm < 0.03,
        ));
        out.push(check(
            "cp-invariance",
            "max over taps |ΔCp std| / Cp std vs 15 m/s",
            Some(r.u),
            ds,
            "< 0.06",
            ds < 0.06,
        ));
    }
    out
}

/// A static antisymmetric deflection holds the wake in one state.
pub(super) fn static_tilt(c: &Ctx) -> Vec<Check> {
    let tilted = c.controlled(Probe::Static { sym: 0.0, anti: 0.33 });
    let share = tilted.cop_z.iter().filter(|v| **v > 0.0).count() as f64 / tilted.cop_z.len() as f64;
    vec![check(
        "static-tilt",
        "share of time with CoP_z > 0 under +5° antisymmetric flaps",
        Some(15.0),
        share,
        "> 0.7",
        share > 0.7,
    )]
}

/// Forcing at the shedding frequency raises drag (Barros et al. 2015).
pub(super) fn forcing_raises_drag(c: &Ctx) -> Vec<Check> {
    let forced = c.controlled(Probe::sine(0.10, 0.33, 15.0, W));
    let dd = delta_drag(&c.base, &forced);
    vec![check(
        "forcing-raises-drag",
        "ΔD % under ±5° forcing at St 0.10 (negative = drag up)",
        Some(15.0),
        dd,
        "< −0.5",
        dd < -0.5,
    )]
}

/// v1's control trade-off: wide-band proportional feedback suppresses y, amplifies
/// shedding and falls off at high gain.
pub(super) fn proportional_trade_off(c: &Ctx) -> Vec<Check> {
    let g = "proportional-trade-off";
    let p_runs = c.proportional_sweep();
    let dd: Vec<f64> = p_runs.iter().map(|r| delta_drag(&c.base, r)).collect();
    let best = dd.iter().cloned().fold(f64::MIN, f64::max);
    let high = &p_runs[p_runs.len() - 1];
    let last = dd[dd.len() - 1];
    vec![
        check(
            g,
            "best ΔD % of proportional feedback (gain sweep)",
            Some(15.0),
            best,
            "> 0.5 (symmetrising lowers drag)",
            best > 0.5,
        ),
        check(
            g,
            "ΔD % at the highest proportional gain / best",
            Some(15.0),
            last / best,
            "< 0.9 (drag reduction falls at high gain)",
            last / best < 0.9,
        ),
        check(
            g,
            "|A|² at the highest gain / uncontrolled",
            Some(15.0),
            high.a2 / c.base.a2,
            "> 1.2 (wide-band feedback amplifies shedding)",
            high.a2 / c.base.a2 > 1.2,
        ),
        check(
            g,
            "⟨y²⟩ at the highest gain / uncontrolled",
            Some(15.0),
            high.y2 / c.base.y2,
            "< 0.5 (asymmetry suppressed)",
            high.y2 / c.base.y2 < 0.5,
        ),
    ]
}

/// v1: a low-passed proportional beats the best wide-band one; its replay does not.
pub(super) fn low_passed_feedback(c: &Ctx) -> Vec<Check> {
    let g = "low-passed-feedback";
    let best_p = c.proportional_sweep().iter().map(|r| delta_drag(&c.base, r)).fold(f64::MIN, f64::max);
    let lp = c.controlled(Probe::feedback(1.0, 0.02, 15.0, W));
    let dd_lp = delta_drag(&c.base, &lp);
    let dp_lp = delta_base(&c.base, &lp);
    let share = 100.0 * lp.mean_power() / ((c.base.mean_drag() - lp.mean_drag()) * 15.0);
    let flow = Ctx::flow(15.0, false);
    let nc = ticks(c.opts.control_seconds);
    let replay =
        probed(&c.plant.model, flow, c.opts.seed + 7, WARM, nc, Probe::Replay { actions: lp.actions.clone(), next: 0 });
    let dd_replay = delta_drag(&probed(&c.plant.model, flow, c.opts.seed + 7, WARM, nc, Probe::Neutral), &replay);
    vec![
        check(
            g,
            "ΔD % of low-passed proportional (gain 1, St 0.02)",
            Some(15.0),
            dd_lp,
            "> best proportional",
            dd_lp > best_p,
        ),
        check(
            g,
            "ΔP % (base pressure) of low-passed proportional",
            Some(15.0),
            dp_lp,
            "1.5 to 8 (paper RL 7.2, loop-shaped 3.9)",
            (1.5..=8.0).contains(&dp_lp),
        ),
        check(
            g,
            "actuation power as % of aerodynamic power saved (low-passed)",
            Some(15.0),
            share,
            "5 to 50 (paper RL 15.8)",
            (5.0..=50.0).contains(&share),
        ),
        check(
            g,
            "ΔD % of open-loop replay of the low-passed controller",
            Some(15.0),
            dd_replay,
            "< closed-loop ΔD",
            dd_replay < dd_lp,
        ),
    ]
}

/// The tap field holds what CoP_z does not. Regressions on the 64 taps (fitted on one
/// run, tested on another): the asymmetry's estimate explains more of the hidden y than
/// CoP_z does, and the shedding amplitude is recoverable at all (with v1's shared shape
/// it is not: y's variance swamps it).
pub(super) fn taps_beat_cop(c: &Ctx) -> Vec<Check> {
    let g = "taps-beat-cop";
    let n = ticks(c.opts.control_seconds);
    let mut m = c.plant.model.clone();
    m.set_flow(Ctx::flow(15.0, false));
    let w_y = regression_weights_of(&m, c.opts.seed + 3, n, |s| s.y);
    let w_a = regression_weights_of(&m, c.opts.seed + 3, n, |s| s.a_re);
    m.reset(c.opts.seed + 4);
    let rig = m.rig().clone();
    let (mut y, mut a, mut est_y, mut est_a, mut cop) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let f = m.step([0.0; 2]);
        y.push(m.modal().y);
        a.push(m.modal().a_re);
        est_y.push(estimate_y(&w_y, &f));
        est_a.push(estimate_y(&w_a, &f));
        cop.push(react_messages::aero::cop_z(&f.pressure_pa, &rig).map(f64::from).unwrap_or(0.0));
    }
    // Explained variance of the best linear fit on each signal (squared correlation).
    let gain = correlation(&y, &est_y).powi(2) - correlation(&y, &cop).powi(2);
    let r2_a = correlation(&a, &est_a).powi(2);
    vec![
        check(g, "R² of hidden y from the 64-tap estimate minus from CoP_z", Some(15.0), gain, "> 0.02", gain > 0.02),
        check(
            g,
            "R² of hidden Re A from the 64-tap estimate",
            Some(15.0),
            r2_a,
            "> 0.3 (shedding separable)",
            r2_a > 0.3,
        ),
    ]
}

/// Holding the wake symmetric by slow feedback of the true asymmetry partly suppresses
/// shedding (paper: under RL, M1 loses 61 % and shedding is partly suppressed).
pub(super) fn symmetrising_suppresses_shedding(c: &Ctx) -> Vec<Check> {
    let g = "symmetrising-suppresses-shedding";
    let law = Candidate::new("privileged", &[("k_y", 1.0), ("k_f", 0.0), ("sat", 1.0)]);
    let Some(r) = c.driven(&law, 15.0, c.opts.seed + 1) else {
        return vec![check(g, "privileged run", Some(15.0), f64::NAN, "runs", false)];
    };
    vec![
        check(
            g,
            "⟨y²⟩ under true-state opposition / uncontrolled",
            Some(15.0),
            r.y2 / c.base.y2,
            "< 0.5",
            r.y2 / c.base.y2 < 0.5,
        ),
        check(
            g,
            "⟨|A|²⟩ under true-state opposition / uncontrolled",
            Some(15.0),
            r.a2 / c.base.a2,
            "0.5 to 0.95 (partial suppression)",
            (0.5..=0.95).contains(&(r.a2 / c.base.a2)),
        ),
    ]
}

/// The best constant symmetric deflection saves drag, but less than the paper's policy
/// (vanilla SAC settled on "nearly symmetric steady deflections" with a positive but
/// suboptimal reduction; REACT 3.64 %). Boat-tail optimum near 9–10° (Hsu et al.).
pub(super) fn static_symmetric_optimum(c: &Ctx) -> Vec<Check> {
    let g = "static-symmetric-optimum";
    let mut best = (f64::NAN, f64::MIN);
    for i in 0..=10 {
        let o = f64::from(i) * 0.1;
        let r = c.controlled(Probe::Static { sym: o, anti: 0.0 });
        let dd = delta_drag(&c.base, &r);
        if dd > best.1 {
            best = (o * 15.0, dd);
        }
    }
    vec![
        check(
            g,
            "best static symmetric ΔD, %",
            Some(15.0),
            best.1,
            "0.5 to 3.64 (below REACT)",
            (0.5..3.64).contains(&best.1),
        ),
        check(
            g,
            "its deflection, degrees inward",
            Some(15.0),
            best.0,
            "4.5 to 13.5 (optimum near 9–10°)",
            (4.5..=13.5).contains(&best.0),
        ),
    ]
}

/// Holding a deflection costs power ∝ q² (aerodynamic hinge moment, paper's P ≈ 0.12 W at
/// 15 m/s): a speed-dependent cost a policy trained at 15 m/s must adapt to.
pub(super) fn holding_power_vs_u(c: &Ctx) -> Vec<Check> {
    let hold = |u: f64| {
        let r = probed(
            &c.plant.model,
            Ctx::flow(u, false),
            c.opts.seed,
            WARM,
            3_000,
            Probe::Static { sym: 0.0, anti: 0.33 },
        );
        r.mean_power()
    };
    let (p15, p36) = (hold(15.0), hold(36.0));
    let ratio = p36 / p15;
    let u4 = (36.0f64 / 15.0).powi(4);
    vec![
        check(
            "holding-power-vs-u",
            "holding power of ±5° at 15 m/s, W",
            Some(15.0),
            p15,
            "0.01 to 0.1",
            (0.01..=0.1).contains(&p15),
        ),
        check(
            "holding-power-vs-u",
            "holding power 36 / 15 m/s",
            None,
            ratio,
            &format!("within 30 % of (36/15)⁴ = {u4:.1}"),
            (ratio / u4 - 1.0).abs() < 0.3,
        ),
    ]
}
