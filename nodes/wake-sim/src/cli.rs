//! The command line of `react-wake-sim`: the simulator node (default), plus its tools (`calibrate`, `headroom`,
//! `advantage`, `bench`, `plot`).

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use react_runtime::NodeArgs;
use react_wake_model::{ModelVersion, WakeModel, WakeParams};
use react_wake_sim::advantage::{self, AdvantageOptions, Axis};
use react_wake_sim::{bench, calibrate, headroom, node};

#[derive(Debug, Parser)]
#[command(name = "react-wake-sim", version, about = "Wake simulator: the stand-in for the tunnel")]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    node: NodeArgs,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Measure every SIMULATOR.md acceptance target and print pass/fail.
    Calibrate(CalibrateArgs),
    /// Tune every baseline (with a symmetric offset), a 64-tap estimator and a privileged
    /// law of the hidden state in-process; evaluate them on fresh seeds; print the table.
    Headroom(HeadroomArgs),
    /// The true advantage of deviating from a held command (Monte Carlo, common random
    /// numbers, the learner's reward): what a critic of that static policy should learn.
    /// Prints a table, or one JSON object per (δ, γ) with --json.
    Advantage(AdvantageArgs),
    /// Print benchmark results as JSON lines.
    Bench(BenchArgs),
    /// Draw the README figure: CoP_z time series, PSD vs St and PDF at two speeds.
    Plot(PlotArgs),
    /// (internal) the zero controller of the closed-loop bench.
    #[command(hide = true)]
    BenchResponder(BenchResponderArgs),
}

#[derive(Debug, clap::Args)]
struct CalibrateArgs {
    #[arg(long, default_value = "v1")]
    model: ModelVersion,
    /// Override a coefficient, e.g. `--param v2.bubble_lag_star=5` (repeatable).
    #[arg(long = "param")]
    params: Vec<String>,
    /// Speeds, m/s (must include 15).
    #[arg(long, value_delimiter = ',', default_value = "6,15,36")]
    u: Vec<f64>,
    /// Simulated seconds per uncontrolled run.
    #[arg(long, default_value_t = 1200.0)]
    seconds: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// One JSON object per check.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct HeadroomArgs {
    #[arg(long, default_value = "v2")]
    model: ModelVersion,
    /// Override a coefficient, e.g. `--param v2.bubble_lag_star=5` (repeatable).
    #[arg(long = "param")]
    params: Vec<String>,
    #[arg(long, default_value_t = 15.0)]
    u: f64,
    #[arg(long, default_value_t = 11)]
    seed: u64,
    /// Seconds per tuning run (2 per candidate).
    #[arg(long, default_value_t = 120.0)]
    tune_seconds: f64,
    /// Seconds and repeats of each evaluation.
    #[arg(long, default_value_t = 600.0)]
    eval_seconds: f64,
    #[arg(long, default_value_t = 3)]
    eval_repeats: u64,
    /// Direct-search evaluations of the privileged law.
    #[arg(long, default_value_t = 120)]
    search_evaluations: usize,
    /// What every row is tuned for: `net-energy` (the learner's reward) or `drag`.
    #[arg(long, default_value = "net-energy")]
    objective: headroom::Objective,
    /// The scenario whose `[grid.*]` tables are searched.
    #[arg(long, default_value = "scenarios/tune-baselines.toml")]
    grid: std::path::PathBuf,
    /// Also write the table (Markdown) here.
    #[arg(long)]
    out: Option<String>,
    /// One JSON object per row after the table.
    #[arg(long)]
    json: bool,
    /// Write the tuned parameters here as a `tuned.toml` (a scenario's `baselines_file`;
    /// `react-learner evaluate --baselines` reads every row of it).
    #[arg(long)]
    tuned_out: Option<std::path::PathBuf>,
    /// Exit 0 when the study ran but a headroom check failed (the checks still print):
    /// for pipelines that use the tuned rows, not the model's verdict.
    #[arg(long)]
    checks_advisory: bool,
}

#[derive(Debug, clap::Args)]
struct AdvantageArgs {
    #[arg(long, default_value = "v1")]
    model: ModelVersion,
    /// Override a coefficient, e.g. `--param v2.bubble_lag_star=5` (repeatable).
    #[arg(long = "param")]
    params: Vec<String>,
    #[arg(long, default_value_t = 15.0)]
    u: f64,
    /// The held symmetric command on both flaps (normalised).
    #[arg(long, default_value_t = 0.5)]
    hold: f64,
    #[arg(long, value_enum, default_value = "symmetric")]
    axis: Axis,
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_value = "-0.3,-0.1,-0.03,0.03,0.1")]
    deltas: Vec<f64>,
    #[arg(long, value_delimiter = ',', default_value = "0.99,0.995,0.999,1")]
    gammas: Vec<f64>,
    #[arg(long, default_value_t = 1)]
    deviation_ticks: usize,
    #[arg(long, default_value_t = 3000)]
    horizon_ticks: usize,
    #[arg(long, default_value_t = 200)]
    states: usize,
    #[arg(long, default_value_t = 97)]
    spacing_ticks: usize,
    #[arg(long, default_value_t = 2000)]
    warmup_ticks: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct BenchArgs {
    #[arg(long, default_value_t = 1_000_000)]
    ticks: u64,
    #[arg(long, default_value_t = 10_000)]
    closed_loop_ticks: u64,
}

#[derive(Debug, clap::Args)]
struct PlotArgs {
    #[arg(long, default_value = "v1")]
    model: ModelVersion,
    #[arg(long, default_value = "docs/wake-sim-copz.png")]
    out: String,
    /// Also draw both models' tap shapes here.
    #[arg(long)]
    shapes: Option<String>,
    #[arg(long, value_delimiter = ',', default_value = "6,36")]
    u: Vec<f64>,
    /// Simulated seconds per speed (the spectra use all of it).
    #[arg(long, default_value_t = 1200.0)]
    seconds: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Debug, clap::Args)]
struct BenchResponderArgs {
    #[arg(long)]
    rig: String,
    #[arg(long)]
    connect: String,
}

fn block_on<F: std::future::Future<Output = anyhow::Result<()>>>(f: F) -> ExitCode {
    react_runtime::block_on_tool("react-wake-sim", 1, async { f.await.map(|()| ExitCode::SUCCESS) })
}

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        None => react_runtime::run_node("wake-sim", cli.node, node::run),
        Some(Cmd::Headroom(a)) => a.run(),
        Some(Cmd::Advantage(a)) => a.run(),
        Some(Cmd::Calibrate(a)) => a.run(),
        Some(Cmd::Bench(a)) => a.run(),
        Some(Cmd::Plot(a)) => a.run(),
        Some(Cmd::BenchResponder(a)) => a.run(),
    }
}

impl HeadroomArgs {
    fn run(self) -> ExitCode {
        let Self {
            model,
            params,
            u,
            seed,
            tune_seconds,
            eval_seconds,
            eval_repeats,
            search_evaluations,
            objective,
            grid,
            out,
            json,
            tuned_out,
            checks_advisory,
        } = self;
        let o = headroom::HeadroomOptions {
            u_mps: u,
            seed,
            tune_seconds,
            eval_seconds,
            eval_repeats,
            search_evaluations,
            objective,
            ..Default::default()
        };
        let checked = o.validate().and_then(|()| params_with(model, &params));
        match checked.and_then(|p| Ok((p, headroom::grids_from_scenario(&grid)?))) {
            Ok((p, grids)) => {
                let outputs = HeadroomOutputs { table: out, json, tuned: tuned_out, checks_advisory };
                run_headroom(p, &o, &grids, &outputs)
            }
            Err(e) => {
                eprintln!("react-wake-sim headroom: {e}");
                ExitCode::from(2)
            }
        }
    }
}

impl AdvantageArgs {
    fn run(self) -> ExitCode {
        let Self {
            model,
            params,
            u,
            hold,
            axis,
            deltas,
            gammas,
            deviation_ticks,
            horizon_ticks,
            states,
            spacing_ticks,
            warmup_ticks,
            seed,
            json,
        } = self;
        let o = AdvantageOptions {
            hold,
            axis,
            deltas,
            deviation_ticks,
            horizon_ticks,
            gammas,
            states,
            spacing_ticks,
            warmup_ticks,
            reward: Default::default(),
        };
        match run_advantage(model, &params, u, seed, &o) {
            Ok(a) => {
                print_advantage(&a, json);
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("react-wake-sim advantage: {e}");
                ExitCode::from(2)
            }
        }
    }
}

impl CalibrateArgs {
    fn run(self) -> ExitCode {
        let Self { model, params, u, seconds, seed, json } = self;
        let params = match params_with(model, &params) {
            Ok(p) => p,
            Err(e) => {
                eprintln!("react-wake-sim calibrate: {e}");
                return ExitCode::from(2);
            }
        };
        if !u.contains(&15.0) {
            eprintln!("react-wake-sim calibrate: --u must include 15 (the paper's reference speed)");
            return ExitCode::from(2);
        }
        let opts = calibrate::CalibrateOptions { speeds: u, seconds, control_seconds: seconds / 2.0, seed };
        let checks = match calibrate::calibrate(&params, &opts) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("react-wake-sim calibrate: {e}");
                return ExitCode::from(2);
            }
        };
        calibrate::print(&checks, json);
        if checks.iter().all(|c| c.pass) {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        }
    }
}

impl BenchArgs {
    fn run(self) -> ExitCode {
        let Self { ticks, closed_loop_ticks } = self;
        react_runtime::init_tracing("wake-sim-bench");
        block_on(bench::bench(ticks, closed_loop_ticks))
    }
}

impl PlotArgs {
    fn run(self) -> ExitCode {
        let Self { model, out, shapes, u, seconds, seed } = self;
        match plot(params_of(model), &out, shapes.as_deref(), &u, seconds, seed) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("react-wake-sim plot: {e:#}");
                ExitCode::FAILURE
            }
        }
    }
}

impl BenchResponderArgs {
    fn run(self) -> ExitCode {
        let Self { rig, connect } = self;
        block_on(async move { bench::responder(&rig, &connect).await })
    }
}

fn plot(p: WakeParams, out: &str, shapes: Option<&str>, u: &[f64], seconds: f64, seed: u64) -> anyhow::Result<()> {
    react_wake_sim::figure::plot(&p, out, u, seconds, seed)?;
    println!("wrote {out}");
    if let Some(path) = shapes {
        react_wake_sim::figure::tap_shapes(path)?;
        println!("wrote {path}");
    }
    Ok(())
}

fn run_advantage(
    model: ModelVersion,
    params: &[String],
    u: f64,
    seed: u64,
    o: &AdvantageOptions,
) -> Result<advantage::Advantage, String> {
    let p = params_with(model, params)?;
    let mut m = WakeModel::new(p, Default::default(), Default::default(), seed).map_err(|e| e.to_string())?;
    m.set_speed(u).map_err(|e| e.to_string())?;
    advantage::advantage(m, o)
}

fn print_advantage(a: &advantage::Advantage, json: bool) {
    if json {
        for r in &a.rows {
            println!("{}", serde_json::json!({ "hold": a.options.hold, "axis": a.options.axis, "row": r }));
        }
        return;
    }
    let o = &a.options;
    println!(
        "hold {} ({:?}), {} states, deviation {} ticks, horizon {} ticks",
        o.hold, o.axis, o.states, o.deviation_ticks, o.horizon_ticks
    );
    println!("| δ | γ | A (mean ± se) | A / δ | slope on CoP_z/σ | std of return |\n|---:|---:|---:|---:|---:|---:|");
    for r in &a.rows {
        let slope = r.cop_slope.map_or(String::new(), |(b, se)| format!("{b:+.3e} ± {se:.1e}"));
        let (d, g, m, se, sd) = (r.delta, r.gamma, r.mean, r.stderr, r.return_std);
        println!("| {d:+} | {g} | {m:+.3e} ± {se:.1e} | {:+.3e} | {slope} | {sd:.3e} |", m / d);
    }
}

fn params_of(model: ModelVersion) -> WakeParams {
    WakeParams { model, ..WakeParams::default() }
}

/// `model` with `--param key=value` overrides (dotted keys, TOML-like values: numbers,
/// booleans), validated: an unknown key or a bad value names itself.
fn params_with(model: ModelVersion, overrides: &[String]) -> Result<WakeParams, String> {
    let mut v = serde_json::to_value(params_of(model)).map_err(|e| e.to_string())?;
    for o in overrides {
        let (key, value) = o.split_once('=').ok_or_else(|| format!("--param {o:?}: expected key=value"))?;
        let parsed: serde_json::Value = serde_json::from_str(value.trim())
            .map_err(|_| format!("--param {key}: {value:?} is not a number or boolean"))?;
        let mut slot = &mut v;
        for part in key.trim().split('.') {
            slot = slot.get_mut(part).ok_or_else(|| format!("--param {key}: no such coefficient"))?;
        }
        *slot = parsed;
    }
    let p: WakeParams = serde_json::from_value(v).map_err(|e| format!("--param: {e}"))?;
    p.validate().map_err(|e| e.to_string())?;
    Ok(p)
}

/// Where a headroom study's results go besides the printed table.
struct HeadroomOutputs {
    table: Option<String>,
    json: bool,
    tuned: Option<std::path::PathBuf>,
    checks_advisory: bool,
}

fn run_headroom(
    params: WakeParams,
    o: &headroom::HeadroomOptions,
    grids: &headroom::Grids,
    outputs: &HeadroomOutputs,
) -> ExitCode {
    let proto = match WakeModel::new(
        params,
        Default::default(),
        react_wake_model::FlowSetting { u_inf_mps: o.u_mps, ..Default::default() },
        o.seed,
    ) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("react-wake-sim headroom: {e}");
            return ExitCode::from(2);
        }
    };
    let plant = react_wake_sim::bench_controllers::Plant::new(proto);
    let h = match headroom::study(&plant, o, grids) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("react-wake-sim headroom: {e}");
            return ExitCode::FAILURE;
        }
    };
    let table = headroom::markdown(&h);
    print!("{table}");
    if outputs.json {
        for r in &h.rows {
            println!("{}", serde_json::to_string(r).unwrap_or_default());
        }
    }
    let checks = calibrate::headroom_checks(&h);
    calibrate::print(&checks, false);
    if let Some(path) = &outputs.table {
        if let Err(e) = std::fs::write(path, &table) {
            eprintln!("react-wake-sim headroom: writing {path}: {e}");
            return ExitCode::FAILURE;
        }
    }
    if let Some(path) = &outputs.tuned {
        let written = headroom::tuned_toml(&h).and_then(|t| std::fs::write(path, t).map_err(|e| e.to_string()));
        if let Err(e) = written {
            eprintln!("react-wake-sim headroom: writing {}: {e}", path.display());
            return ExitCode::FAILURE;
        }
    }
    if outputs.checks_advisory || checks.iter().all(|c| c.pass) {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}
