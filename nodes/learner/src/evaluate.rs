//! `react-learner evaluate`: learned policies and tuned baselines on the same seeds, in
//! process. Every controller runs on a copy of the wake model from the same initial
//! conditions as the uncontrolled run it is paired with (`react_wake_sim::headroom`'s
//! harness: 2000 warm-up ticks with the controller running, then the measured ticks), so
//! the policy and the baselines differ only in what they command. The policy is the
//! policy server's own `policy` controller (its observation pipeline, LSTM step and
//! deterministic action), the baselines the policy server's own laws with the parameters
//! of a `tuned.toml`. This is the fast evaluation the reproduction pipeline uses for every
//! speed and ablation; the bus run of `scenarios/paired-benchmark.toml` is the paper's
//! protocol end to end, for the final policy.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::Context;
use react_analysis::actuation::{render_actuation_table, Actuation, ActuationSummary, StateActionMap};
use react_analysis::evaluation::EvalRow;
use react_analysis::metrics::{Stat, Summary};
use react_analysis::table::{render_table, TableRow};
use react_messages::rig::RigGeometry;
use react_messages::SensorFrame;
use react_policy_server::policy::{load_file, PolicyController};
use react_policy_server::Controller;
use react_rl::{Exploration, Precision};
use react_wake_model::{FlowSetting, ModalState, ModelVersion, WakeModel, WakeParams};
use react_wake_sim::bench_controllers::{Candidate, Plant};
use react_wake_sim::headroom::{candidates_from_tuned, run_paired, uncontrolled, Paired};
use react_wake_sim::simulate::Driver;
use serde::Serialize;

/// Bins of the state–action map over ±2.5 standard deviations of CoP_z.
const MAP_BINS: usize = 10;
const MAP_HALF_WIDTH: f64 = 2.5;

/// What to evaluate, where and for how long.
#[derive(Debug, Clone, Serialize)]
pub struct EvaluateOptions {
    /// `(label, checkpoint)` pairs.
    pub policies: Vec<(String, PathBuf)>,
    /// A `tuned.toml` (`react-wake-sim headroom --tuned-out`): every row of it is evaluated.
    pub baselines: Option<PathBuf>,
    pub model: ModelVersion,
    pub speeds: Vec<f64>,
    /// Measured seconds of each run (after the warm-up).
    pub seconds: f64,
    /// Runs per controller and speed, from seeds `seed..seed + repeats`.
    pub repeats: u64,
    pub seed: u64,
    pub threads: usize,
}

impl EvaluateOptions {
    /// The error names the option at fault.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.policies.is_empty() && self.baselines.is_none() {
            anyhow::bail!("nothing to evaluate: give --policy LABEL=CHECKPOINT and/or --baselines tuned.toml");
        }
        if !(self.seconds.is_finite() && self.seconds >= 1.0) {
            anyhow::bail!("--seconds: expected at least 1 s of rig time, got {}", self.seconds);
        }
        if self.repeats == 0 || self.repeats > 100 {
            anyhow::bail!("--repeats: expected 1 to 100, got {}", self.repeats);
        }
        if self.speeds.is_empty() || self.speeds.iter().any(|u| !(u.is_finite() && *u > 0.0 && *u <= 60.0)) {
            anyhow::bail!("--speeds: expected speeds in (0, 60] m/s, got {:?}", self.speeds);
        }
        for (label, _) in &self.policies {
            if label.is_empty() || label.contains('|') {
                anyhow::bail!("--policy: label {label:?} must be non-empty and contain no '|'");
            }
        }
        Ok(())
    }
}

/// Everything one evaluation measured.
#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    pub options: EvaluateOptions,
    pub rows: Vec<EvalRow>,
}

/// Runs the evaluation; rows are ordered by speed, then policies, then baselines.
pub fn evaluate(o: &EvaluateOptions) -> anyhow::Result<Evaluation> {
    o.validate()?;
    tch::set_num_threads(1);
    let baselines = match &o.baselines {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            candidates_from_tuned(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => Vec::new(),
    };
    // A checkpoint that does not load fails here, before any run.
    for (label, path) in &o.policies {
        load_file(path, Precision::F32, 0, 1)
            .map_err(|e| anyhow::anyhow!("--policy {label}={}: {e}", path.display()))?;
    }
    let seeds: Vec<u64> = (0..o.repeats).map(|r| o.seed + r).collect();
    let mut rows = Vec::new();
    for &u in &o.speeds {
        let params = WakeParams { model: o.model, ..WakeParams::default() };
        let flow = FlowSetting { u_inf_mps: u, ..Default::default() };
        let model = WakeModel::new(params, RigGeometry::default(), flow, o.seed).map_err(|e| anyhow::anyhow!("{e}"))?;
        let plant = Plant::new(model);
        let refs = uncontrolled(&plant.model, u, o.seconds, &seeds);
        for (label, path) in &o.policies {
            let failures = Arc::new(AtomicUsize::new(0));
            let make = |_: usize| -> Result<Box<dyn Driver>, String> {
                let p = load_file(path, Precision::F32, 0, 1)?;
                Ok(Box::new(PolicyDriver {
                    c: PolicyController::new(p, true, Exploration::White),
                    failures: Arc::clone(&failures),
                }))
            };
            let runs =
                run_paired(&plant.model, u, o.seconds, o.threads, &seeds, &make, &refs).map_err(anyhow::Error::msg)?;
            let source = path.display().to_string();
            rows.push(row(label, "policy", source, u, runs, failures.load(Ordering::Relaxed))?);
        }
        for (role, candidate) in &baselines {
            let make =
                |_: usize| -> Result<Box<dyn Driver>, String> { Ok(candidate.driver(&plant)? as Box<dyn Driver>) };
            let runs =
                run_paired(&plant.model, u, o.seconds, o.threads, &seeds, &make, &refs).map_err(anyhow::Error::msg)?;
            rows.push(row(role, &candidate.controller, describe(candidate), u, runs, 0)?);
        }
    }
    Ok(Evaluation { options: o.clone(), rows })
}

/// The policy server's `policy` controller as an in-process driver: an error or a
/// non-finite action holds the flaps at neutral (what the actuator bridge would do) and
/// is counted.
struct PolicyDriver {
    c: PolicyController,
    failures: Arc<AtomicUsize>,
}

impl Driver for PolicyDriver {
    fn act(&mut self, frame: &SensorFrame, _: &ModalState, _: &RigGeometry) -> [f32; 2] {
        match self.c.act(frame) {
            Ok(a) if a.iter().all(|x| x.is_finite()) => a.map(|x| x.clamp(-1.0, 1.0)),
            _ => {
                self.failures.fetch_add(1, Ordering::Relaxed);
                [0.0; 2]
            }
        }
    }
}

fn describe(c: &Candidate) -> String {
    let p: Vec<String> = c.params.iter().map(|(k, v)| format!("{k}={v:.3}")).collect();
    format!("{} {}", c.controller, p.join(" "))
}

fn row(
    role: &str,
    controller: &str,
    source: String,
    u: f64,
    runs: Vec<Paired>,
    neutral: usize,
) -> anyhow::Result<EvalRow> {
    let stat = |f: &dyn Fn(&Paired) -> f64| Stat::of(&runs.iter().map(f).collect::<Vec<_>>());
    let summary = Summary {
        n: runs.len(),
        st_max: stat(&|p| p.st_max),
        delta_drag_pct: stat(&|p| -p.dd),
        delta_pressure_pct: stat(&|p| p.dp),
        actuation_pct_of_saved: stat(&|p| p.power_share),
        e_net_10min_j: stat(&|p| p.e_net),
    };
    let commands = |p: &Paired| p.actions.iter().map(|a| [f64::from(a[0]), f64::from(a[1])]).collect::<Vec<_>>();
    let per_run = runs
        .iter()
        .map(|p| Actuation::of_series(&p.cop_z, &commands(p)))
        .collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{role} at {u} m/s: actuation"))?;
    let actuation = ActuationSummary::of(&per_run)?;
    let cop: Vec<f64> = runs.iter().flat_map(|p| p.cop_z.iter().copied()).collect();
    let cmd: Vec<[f64; 2]> = runs.iter().flat_map(commands).collect();
    let state_action = StateActionMap::of(&cop, &cmd, MAP_BINS, MAP_HALF_WIDTH).ok();
    Ok(EvalRow {
        role: role.into(),
        controller: controller.into(),
        source,
        u_mps: u,
        summary,
        actuation,
        state_action,
        neutral_ticks: neutral,
    })
}

/// The benchmark and actuation tables per speed, Markdown.
pub fn markdown(e: &Evaluation) -> String {
    let o = &e.options;
    let mut s = format!(
        "In-process evaluation (model {:?}, {} × {} s per controller and speed, seeds {}..{}, deterministic policies).\n\n",
        o.model,
        o.repeats,
        o.seconds,
        o.seed,
        o.seed + o.repeats - 1
    );
    for &u in &o.speeds {
        let rows: Vec<&EvalRow> = e.rows.iter().filter(|r| r.u_mps == u).collect();
        s.push_str(&format!("### U = {u} m/s\n\n"));
        let table: Vec<TableRow> =
            rows.iter().map(|r| TableRow { controller: r.role.clone(), summary: r.summary }).collect();
        s.push_str(&render_table(&table));
        s.push('\n');
        let act: Vec<(String, ActuationSummary)> = rows.iter().map(|r| (r.role.clone(), r.actuation)).collect();
        s.push_str(&render_actuation_table(&act));
        s.push('\n');
        for r in rows.iter().filter(|r| r.neutral_ticks > 0) {
            s.push_str(&format!("- {}: {} ticks held at neutral (no finite action)\n", r.role, r.neutral_ticks));
        }
    }
    s
}

/// Writes `<out>.json` (every row, runs included) and `<out>.md`.
pub fn write(e: &Evaluation, out: &Path) -> anyhow::Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let json = out.with_extension("json");
    std::fs::write(&json, serde_json::to_vec_pretty(e)?).with_context(|| format!("writing {}", json.display()))?;
    let md = out.with_extension("md");
    std::fs::write(&md, markdown(e)).with_context(|| format!("writing {}", md.display()))?;
    Ok(())
}
