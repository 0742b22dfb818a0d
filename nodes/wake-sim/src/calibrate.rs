//! `react-wake-sim calibrate`: every acceptance target of SIMULATOR.md, measured on the
//! in-process model from the observables a tunnel gives (64 taps, load cell, power).

use react_analysis::{band_means, density, mean, moving_mean, peak_frequency, std_dev, switches, welch_psd};
use serde::Serialize;

use crate::model::{FlowSetting, WakeModel};
use crate::params::{ParamError, WakeParams};
use crate::probe::Probe;
use crate::run::{run, RunRecord};

/// One acceptance target with its measured value.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub target: String,
    /// Speed the check refers to, m/s (None: across speeds).
    pub u_mps: Option<f64>,
    pub value: f64,
    pub expected: String,
    pub pass: bool,
}

#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    pub speeds: Vec<f64>,
    /// Simulated seconds per uncontrolled run.
    pub seconds: f64,
    /// Simulated seconds per controlled run (gain sweeps, forcing).
    pub control_seconds: f64,
    pub seed: u64,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self { speeds: vec![6.0, 15.0, 36.0], seconds: 1200.0, control_seconds: 600.0, seed: 1 }
    }
}

const W: f64 = 0.216;
const FS: f64 = 100.0;

fn ticks(seconds: f64) -> u64 {
    (seconds * FS) as u64
}

fn check(target: &str, u: Option<f64>, value: f64, expected: &str, pass: bool) -> Check {
    Check { target: target.into(), u_mps: u, value, expected: expected.into(), pass: pass && value.is_finite() }
}

/// Smoothed CoP_z and the state level (median |smoothed|). The window is 0.2 s at
/// 15 m/s (13.9 convective times W/U), the same number of convective times at every
/// speed: a fixed 0.2 s cannot remove shedding at 6 m/s, whose period is 0.36 s.
fn smoothed(r: &RunRecord) -> (Vec<f64>, f64) {
    let window = ((20.0 * 15.0 / r.u).round() as usize).max(1);
    let s = moving_mean(&r.cop_z, window);
    let mut a: Vec<f64> = s.iter().map(|v| v.abs()).collect();
    a.sort_by(f64::total_cmp);
    let level = a.get(a.len() / 2).copied().unwrap_or(0.0);
    (s, level)
}

/// Switches per second of the smoothed CoP_z, with hysteresis at half the state level.
pub fn switching_rate(r: &RunRecord) -> (f64, Vec<usize>) {
    let (s, level) = smoothed(r);
    let sw = switches(&s, 0.5 * level);
    (sw.len() as f64 / (r.cop_z.len() as f64 / FS), sw)
}

/// PSD of CoP_z against St (PSD in St units: per unit St).
fn cop_psd_st(r: &RunRecord) -> Option<(Vec<f64>, Vec<f64>)> {
    // The same St resolution at every speed: segment length ∝ 1/U.
    let nperseg = ((4096.0 * 15.0 / r.u) as usize).max(256);
    let (f, p) = welch_psd(&r.cop_z, FS, nperseg)?;
    let st: Vec<f64> = f.iter().map(|f| f * W / r.u).collect();
    let p_st: Vec<f64> = p.iter().map(|p| p * r.u / W).collect();
    Some((st, p_st))
}

fn delta_drag(base: &RunRecord, r: &RunRecord) -> f64 {
    100.0 * (1.0 - r.mean_drag() / base.mean_drag())
}

fn delta_base(base: &RunRecord, r: &RunRecord) -> f64 {
    100.0 * (1.0 - r.mean_base() / base.mean_base())
}

/// Runs every check. Deterministic for `opts.seed`.
pub fn calibrate(params: &WakeParams, opts: &CalibrateOptions) -> Result<Vec<Check>, ParamError> {
    let proto = WakeModel::new(params.clone(), Default::default(), FlowSetting::default(), opts.seed)?;
    let params = &proto;
    let mut out = Vec::new();
    let flow = |u: f64, no_flaps: bool| FlowSetting { u_inf_mps: u, no_flaps, ..Default::default() };
    let n = ticks(opts.seconds);
    let warm = 2_000;
    let runs: Vec<RunRecord> =
        opts.speeds.iter().map(|&u| run(params, flow(u, false), opts.seed, warm, n, Probe::Neutral)).collect();
    let reference = runs.iter().find(|r| r.u == 15.0).unwrap_or(&runs[0]).clone();

    // 1. Switching rate: 0.1–0.2 Hz at 15 m/s, proportional to U.
    let (rate_ref, _) = switching_rate(&reference);
    for r in &runs {
        let (rate, sw) = switching_rate(r);
        if r.u == 15.0 {
            out.push(check("switching rate, Hz", Some(r.u), rate, "0.10 to 0.20", (0.1..=0.2).contains(&rate)));
        }
        let ratio = (rate / r.u) / (rate_ref / reference.u);
        out.push(check(
            "switching rate / U, relative to 15 m/s",
            Some(r.u),
            ratio,
            "0.67 to 1.5 (proportional to U)",
            (0.67..=1.5).contains(&ratio),
        ));
        // Residence times roughly exponential: coefficient of variation near 1.
        let gaps: Vec<f64> = sw.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
        let cv = if gaps.len() >= 8 { std_dev(&gaps) / mean(&gaps) } else { f64::NAN };
        out.push(check(
            "residence-time coefficient of variation",
            Some(r.u),
            cv,
            "0.6 to 1.4 (exponential: 1)",
            (0.6..=1.4).contains(&cv),
        ));
    }

    // 2. CoP_z bimodality: raw PDF with two maxima, smoothed density at zero < 10 % of peak.
    for r in &runs {
        let (s, level) = smoothed(r);
        let span = 3.0 * level;
        let raw = density(&r.cop_z, -span, span, 31);
        let centre = raw[15];
        let (left, right) =
            (raw[..15].iter().cloned().fold(0.0, f64::max), raw[16..].iter().cloned().fold(0.0, f64::max));
        let dip = centre / left.min(right);
        out.push(check(
            "raw CoP_z PDF: density at 0 / lower maximum",
            Some(r.u),
            dip,
            "< 0.8 (two clear maxima)",
            dip < 0.8,
        ));
        let smooth = density(&s, -span, span, 31);
        let peak = smooth.iter().cloned().fold(0.0, f64::max);
        let at_zero = smooth[15] / peak;
        out.push(check(
            "smoothed CoP_z PDF (0.2 s at 15 m/s, 13.9 W/U): density at 0 / peak",
            Some(r.u),
            at_zero,
            "< 0.10",
            at_zero < 0.10,
        ));
    }

    // 3. Spectra: shedding peak in the antisymmetric tap combination; CoP_z PSD collapse in St.
    for r in &runs {
        let st_peak = welch_psd(&r.antisym_cp, FS, 2048)
            .and_then(|(f, p)| peak_frequency(&f, &p, 0.05 * r.u / W, (0.2 * r.u / W).min(FS / 2.0)))
            .map(|f| f * W / r.u)
            .unwrap_or(f64::NAN);
        out.push(check(
            "shedding peak St_W (left − right Cp)",
            Some(r.u),
            st_peak,
            "0.086 to 0.115",
            (0.086..=0.115).contains(&st_peak),
        ));
    }
    let edges: Vec<f64> = (0..=10).map(|i| 0.005 * (40.0f64).powf(i as f64 / 10.0)).collect();
    let bands = |r: &RunRecord| cop_psd_st(r).map(|(st, p)| band_means(&st, &p, &edges)).unwrap_or_default();
    let ref_bands = bands(&reference);
    for r in runs.iter().filter(|r| r.u != 15.0) {
        let b = bands(r);
        let diffs: Vec<f64> = b
            .iter()
            .zip(&ref_bands)
            .filter(|(a, c)| a.is_finite() && c.is_finite() && **a > 0.0 && **c > 0.0)
            .map(|(a, c)| (a / c).log10().abs())
            .collect();
        let d = if diffs.is_empty() { f64::NAN } else { mean(&diffs) };
        out.push(check(
            "CoP_z PSD vs St: mean |log10 ratio| to 15 m/s, St 0.005–0.2",
            Some(r.u),
            d,
            "< 0.15 (collapse)",
            d < 0.15,
        ));
    }

    // 4. Levels at 15 m/s with and without flaps (paper).
    let nf = run(params, flow(15.0, true), opts.seed, warm, n, Probe::Neutral);
    let pct = |v: f64, t: f64| 100.0 * (v / t - 1.0);
    let levels = [
        ("drag with flaps, N", reference.mean_drag(), 1.357),
        ("drag without flaps, N", nf.mean_drag(), 1.45),
        ("mean base pressure with flaps, Pa", reference.mean_base(), -13.72),
        ("mean base pressure without flaps, Pa", nf.mean_base(), -15.97),
    ];
    for (name, v, t) in levels {
        out.push(check(name, Some(15.0), v, &format!("{t} ± 2 %"), pct(v, t).abs() < 2.0));
    }

    // 5. Cp mean and std per tap invariant across speeds.
    for r in runs.iter().filter(|r| r.u != 15.0) {
        let dm = r.cp_mean.iter().zip(&reference.cp_mean).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
        let ds = r.cp_std.iter().zip(&reference.cp_std).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
        out.push(check("max over taps |ΔCp mean| / Cp mean vs 15 m/s", Some(r.u), dm, "< 0.03", dm < 0.03));
        out.push(check("max over taps |ΔCp std| / Cp std vs 15 m/s", Some(r.u), ds, "< 0.06", ds < 0.06));
    }

    // 6. Responses at 15 m/s: static antisymmetric deflection biases the state; forcing at
    // the shedding St raises drag; symmetrising lowers it.
    let nc = ticks(opts.control_seconds);
    let base = run(params, flow(15.0, false), opts.seed + 1, warm, nc, Probe::Neutral);
    let tilted = run(params, flow(15.0, false), opts.seed + 1, warm, nc, Probe::Static { sym: 0.0, anti: 0.33 });
    let share = tilted.cop_z.iter().filter(|c| **c > 0.0).count() as f64 / tilted.cop_z.len() as f64;
    out.push(check(
        "share of time with CoP_z > 0 under +5° antisymmetric flaps",
        Some(15.0),
        share,
        "> 0.7",
        share > 0.7,
    ));
    let forced = run(params, flow(15.0, false), opts.seed + 1, warm, nc, Probe::sine(0.10, 0.33, 15.0, W));
    let dd_forced = delta_drag(&base, &forced);
    out.push(check(
        "ΔD % under ±5° forcing at St 0.10 (negative = drag up)",
        Some(15.0),
        dd_forced,
        "< −0.5",
        dd_forced < -0.5,
    ));

    // 7. The control trade-off: wide-band proportional feedback vs a low-passed one.
    let gains = [0.5, 1.0, 2.0, 4.0];
    let mut p_runs = Vec::new();
    for &k in &gains {
        p_runs.push(run(params, flow(15.0, false), opts.seed + 1, warm, nc, Probe::feedback(k, 0.0, 15.0, W)));
    }
    let dd_p: Vec<f64> = p_runs.iter().map(|r| delta_drag(&base, r)).collect();
    let best_p = dd_p.iter().cloned().fold(f64::MIN, f64::max);
    let last_p = dd_p[dd_p.len() - 1];
    out.push(check(
        "best ΔD % of proportional feedback (gain sweep)",
        Some(15.0),
        best_p,
        "> 0.5 (symmetrising lowers drag)",
        best_p > 0.5,
    ));
    out.push(check(
        "ΔD % at the highest proportional gain / best",
        Some(15.0),
        last_p / best_p,
        "< 0.9 (drag reduction falls at high gain)",
        last_p / best_p < 0.9,
    ));
    let a2_rise = p_runs[p_runs.len() - 1].a2 / base.a2;
    out.push(check(
        "|A|² at the highest gain / uncontrolled",
        Some(15.0),
        a2_rise,
        "> 1.2 (wide-band feedback amplifies shedding)",
        a2_rise > 1.2,
    ));
    let y2_drop = p_runs[p_runs.len() - 1].y2 / base.y2;
    out.push(check(
        "⟨y²⟩ at the highest gain / uncontrolled",
        Some(15.0),
        y2_drop,
        "< 0.5 (asymmetry suppressed)",
        y2_drop < 0.5,
    ));
    let lp = run(params, flow(15.0, false), opts.seed + 1, warm, nc, Probe::feedback(1.0, 0.02, 15.0, W));
    let dd_lp = delta_drag(&base, &lp);
    out.push(check(
        "ΔD % of low-passed proportional (gain 1, St 0.02)",
        Some(15.0),
        dd_lp,
        "> best proportional",
        dd_lp > best_p,
    ));
    let dp_lp = delta_base(&base, &lp);
    out.push(check(
        "ΔP % (base pressure) of low-passed proportional",
        Some(15.0),
        dp_lp,
        "1.5 to 8 (paper RL 7.2, loop-shaped 3.9)",
        (1.5..=8.0).contains(&dp_lp),
    ));
    let saved_w = (base.mean_drag() - lp.mean_drag()) * 15.0;
    let share_pow = 100.0 * lp.mean_power() / saved_w;
    out.push(check(
        "actuation power as % of aerodynamic power saved (low-passed)",
        Some(15.0),
        share_pow,
        "5 to 50 (paper RL 15.8)",
        (5.0..=50.0).contains(&share_pow),
    ));

    // Open-loop replay of the closed loop's actions, from another initial condition.
    let replay =
        run(params, flow(15.0, false), opts.seed + 7, warm, nc, Probe::Replay { actions: lp.actions.clone(), next: 0 });
    let base_replay = run(params, flow(15.0, false), opts.seed + 7, warm, nc, Probe::Neutral);
    let dd_replay = delta_drag(&base_replay, &replay);
    out.push(check(
        "ΔD % of open-loop replay of the low-passed controller",
        Some(15.0),
        dd_replay,
        "< closed-loop ΔD",
        dd_replay < dd_lp,
    ));
    Ok(out)
}

/// Prints checks as a table or JSON lines.
pub fn print(checks: &[Check], json: bool) {
    if json {
        for c in checks {
            println!("{}", serde_json::to_string(c).unwrap_or_default());
        }
        return;
    }
    println!("{:<4} {:>5}  {:<66} {:>10}  expected", "", "U", "target", "value");
    for c in checks {
        let u = c.u_mps.map(|u| format!("{u:.0}")).unwrap_or_else(|| "-".into());
        println!(
            "{:<4} {:>5}  {:<66} {:>10.4}  {}",
            if c.pass { "PASS" } else { "FAIL" },
            u,
            c.target,
            c.value,
            c.expected
        );
    }
    let failed = checks.iter().filter(|c| !c.pass).count();
    println!("{} passed, {} failed", checks.len() - failed, failed);
}
