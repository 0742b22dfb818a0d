//! `react-wake-sim calibrate`: the acceptance targets, measured on the in-process model
//! from the observables a tunnel gives (64 taps, load cell, power), as a table of named
//! checks. v1 keeps SIMULATOR.md's list; v2 drops the targets that hold by construction
//! and adds those of its mechanisms (README, "The wake simulator").

use react_analysis::{moving_mean, psd, switches};
use react_wake_model::model::{FlowSetting, WakeModel};
use react_wake_model::params::{ModelVersion, ParamError, WakeParams};
use serde::Serialize;

use crate::bench_controllers::{Candidate, Plant};
use crate::headroom::Headroom;
use crate::probe::Probe;
use crate::simulate::{driven, probed, RunRecord, Warmup};

/// One acceptance target with its measured value.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// The named check it belongs to (`switching`, `levels`, ...).
    pub group: &'static str,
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
const WARM: u64 = 2_000;
const PROPORTIONAL_GAINS: [f64; 4] = [0.5, 1.0, 2.0, 4.0];

fn ticks(seconds: f64) -> u64 {
    (seconds * FS) as u64
}

/// What every check may use: the model, the options and the shared uncontrolled runs.
#[derive(Debug)]
pub struct Ctx {
    pub plant: Plant,
    pub opts: CalibrateOptions,
    /// Uncontrolled, one per speed.
    pub runs: Vec<RunRecord>,
    /// Uncontrolled without flaps at 15 m/s.
    pub no_flaps: RunRecord,
    /// Uncontrolled at 15 m/s from `seed + 1`: the reference of the controlled checks.
    pub base: RunRecord,
    /// v1's proportional gain sweep, run once for the two checks that use it.
    proportional_sweep: std::sync::OnceLock<Vec<RunRecord>>,
}

impl Ctx {
    fn flow(u: f64, no_flaps: bool) -> FlowSetting {
        FlowSetting { u_inf_mps: u, no_flaps, ..Default::default() }
    }
    fn reference(&self) -> &RunRecord {
        self.runs.iter().find(|r| r.u == 15.0).unwrap_or(&self.runs[0])
    }
    /// A controlled run at 15 m/s from the controlled checks' seed.
    fn controlled(&self, probe: Probe) -> RunRecord {
        probed(
            &self.plant.model,
            Self::flow(15.0, false),
            self.opts.seed + 1,
            WARM,
            ticks(self.opts.control_seconds),
            probe,
        )
    }
    /// Wide-band proportional feedback of CoP_z at gains 0.5, 1, 2, 4 (normalised).
    fn proportional_sweep(&self) -> &[RunRecord] {
        self.proportional_sweep.get_or_init(|| {
            PROPORTIONAL_GAINS.iter().map(|&k| self.controlled(Probe::feedback(k, 0.0, 15.0, W))).collect()
        })
    }
    fn driven(&self, c: &Candidate, u: f64, seed: u64) -> Option<RunRecord> {
        let mut d = c.driver(&self.plant).ok()?;
        let warm = Warmup { ticks: WARM, neutral: false };
        Some(driven(&self.plant.model, Self::flow(u, false), seed, warm, ticks(self.opts.control_seconds), d.as_mut()))
    }
}

mod checks;

use checks::*;

type CheckFn = fn(&Ctx) -> Vec<Check>;

/// v1's targets (SIMULATOR.md), in order.
pub const V1_CHECKS: &[(&str, CheckFn)] = &[
    ("switching", switching),
    ("switching-proportional-to-u", switching_scales_with_u),
    ("bimodality", bimodality),
    ("shedding-peak", shedding_peak),
    ("psd-collapse", psd_collapse),
    ("levels", levels),
    ("cp-invariance", cp_invariance),
    ("static-tilt", static_tilt),
    ("forcing-raises-drag", forcing_raises_drag),
    ("proportional-trade-off", proportional_trade_off),
    ("low-passed-feedback", low_passed_feedback),
];

/// v2's targets: v1's physical ones (less the rate ∝ U, which holds by construction in
/// t*), plus those of the v2 mechanisms. The fair-tuning ordering and the headroom come
/// from [`headroom_checks`] (`react-wake-sim headroom`).
pub const V2_CHECKS: &[(&str, CheckFn)] = &[
    ("switching", switching),
    ("bimodality", bimodality),
    ("shedding-peak", shedding_peak),
    ("psd-collapse", psd_collapse),
    ("levels", levels),
    ("cp-invariance", cp_invariance),
    ("static-tilt", static_tilt),
    ("forcing-raises-drag", forcing_raises_drag),
    ("taps-beat-cop", taps_beat_cop),
    ("symmetrising-suppresses-shedding", symmetrising_suppresses_shedding),
    ("static-symmetric-optimum", static_symmetric_optimum),
    ("holding-power-vs-u", holding_power_vs_u),
];

fn check(group: &'static str, target: &str, u: Option<f64>, value: f64, expected: &str, pass: bool) -> Check {
    Check { group, target: target.into(), u_mps: u, value, expected: expected.into(), pass: pass && value.is_finite() }
}

/// Runs every check of the model's version. Deterministic for `opts.seed`.
pub fn calibrate(params: &WakeParams, opts: &CalibrateOptions) -> Result<Vec<Check>, ParamError> {
    let model = WakeModel::new(params.clone(), Default::default(), FlowSetting::default(), opts.seed)?;
    let n = ticks(opts.seconds);
    let runs: Vec<RunRecord> =
        opts.speeds.iter().map(|&u| probed(&model, Ctx::flow(u, false), opts.seed, WARM, n, Probe::Neutral)).collect();
    let no_flaps = probed(&model, Ctx::flow(15.0, true), opts.seed, WARM, n, Probe::Neutral);
    let base = probed(&model, Ctx::flow(15.0, false), opts.seed + 1, WARM, ticks(opts.control_seconds), Probe::Neutral);
    let ctx = Ctx {
        plant: Plant::new(model),
        opts: opts.clone(),
        runs,
        no_flaps,
        base,
        proportional_sweep: Default::default(),
    };
    let table = match params.model {
        ModelVersion::V1 => V1_CHECKS,
        ModelVersion::V2 => V2_CHECKS,
    };
    Ok(table.iter().flat_map(|(_, f)| f(&ctx)).collect())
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
    let s = psd(&r.cop_z, FS, nperseg).ok()?;
    let st: Vec<f64> = s.freq_hz.iter().map(|f| f * W / r.u).collect();
    let p_st: Vec<f64> = s.psd.iter().map(|p| p * r.u / W).collect();
    Some((st, p_st))
}

fn delta_drag(base: &RunRecord, r: &RunRecord) -> f64 {
    100.0 * (1.0 - r.mean_drag() / base.mean_drag())
}

fn delta_base(base: &RunRecord, r: &RunRecord) -> f64 {
    100.0 * (1.0 - r.mean_base() / base.mean_base())
}

/// The fair-tuning ordering, the headroom and the replay test, from a headroom study.
pub fn headroom_checks(h: &Headroom) -> Vec<Check> {
    let u = Some(h.options.u_mps);
    let dd = |role: &str| h.row(role).map(|r| r.dd()).unwrap_or((f64::NAN, f64::NAN));
    let (p, f, l) = (dd("proportional"), dd("filtered"), dd("loop-shaped"));
    let above = |a: (f64, f64), b: (f64, f64)| a.0 - a.1 - (b.0 + b.1);
    let mut out = vec![
        check(
            "ordering",
            "loop-shaped − filtered ΔD, % (mean − std minus mean + std)",
            u,
            above(l, f),
            "> 0 (paper 2.0 vs 1.6)",
            above(l, f) > 0.0,
        ),
        check(
            "ordering",
            "filtered − proportional ΔD, % (mean − std minus mean + std)",
            u,
            above(f, p),
            "> 0 (paper 1.6 vs 0.9)",
            above(f, p) > 0.0,
        ),
    ];
    for role in ["proportional", "filtered", "loop-shaped"] {
        let share = h.row(role).map(|r| r.power_share().0).unwrap_or(f64::NAN);
        out.push(check(
            "power-share",
            &format!("{role}: P_act/P_saved, %"),
            u,
            share,
            "5 to 50 (paper 11–24)",
            (5.0..=50.0).contains(&share),
        ));
    }
    let best_cop = p.0.max(f.0).max(l.0);
    let privileged = h.row("privileged");
    let (pd, pe) = privileged.map(|r| (r.dd().0, r.e_net().0)).unwrap_or((f64::NAN, f64::NAN));
    out.push(check(
        "headroom",
        "privileged ΔD / best tuned CoP_z baseline",
        u,
        pd / best_cop,
        "≥ 1.5",
        pd / best_cop >= 1.5,
    ));
    out.push(check("headroom", "privileged E_net, J / 10 min", u, pe, "> 0", pe > 0.0));
    let replay = dd("privileged-replay").0;
    out.push(check("replay", "open-loop replay ΔD / privileged ΔD", u, replay / pd, "≤ 0.3", replay / pd <= 0.3));
    out
}

/// Prints checks as a table or JSON lines.
pub fn print(checks: &[Check], json: bool) {
    if json {
        for c in checks {
            println!("{}", serde_json::to_string(c).unwrap_or_default());
        }
        return;
    }
    println!("{:<4} {:<32} {:>5}  {:<66} {:>10}  expected", "", "check", "U", "target", "value");
    for c in checks {
        let u = c.u_mps.map(|u| format!("{u:.0}")).unwrap_or_else(|| "-".into());
        println!(
            "{:<4} {:<32} {:>5}  {:<66} {:>10.4}  {}",
            if c.pass { "PASS" } else { "FAIL" },
            c.group,
            u,
            c.target,
            c.value,
            c.expected
        );
    }
    let failed = checks.iter().filter(|c| !c.pass).count();
    println!("{} passed, {} failed", checks.len() - failed, failed);
}
