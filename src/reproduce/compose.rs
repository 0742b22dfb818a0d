//! REPRODUCTION.md: every table of the pipeline from the files its tasks wrote (nothing is
//! typed in but the paper's own numbers, which are labelled as such), with verdicts
//! computed from those numbers.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use react_analysis::actuation::{render_actuation_table, render_state_action_table, ActuationSummary, StateActionMap};
use react_analysis::evaluation::EvalRow;
use react_analysis::metrics::Stat;
use react_analysis::table::{cell, render_table, TableRow};
use serde::Deserialize;

use super::runner::Stamp;
use super::stages::{Layout, ABLATIONS, SWEEP_SPEEDS};
use react_conductor::report::ReportJson;

/// The paper's Table "Benchmark of REACT against model-based baselines" (15 m/s, tunnel):
/// controller, St_max, ΔD %, ΔP %, P_act % of the power saved, E_net J per 10 min.
const PAPER: [(&str, &str, &str, &str, &str, &str); 4] = [
    ("REACT RL controller", "0.02", "3.64 ± 0.09", "7.20 ± 0.26", "15.8", "372"),
    ("Loop-shaped", "0.13", "2.00", "3.90", "24.0", "185"),
    ("Filtered", "0.19", "1.60", "3.70", "15.0", "165"),
    ("Proportional", "0.22", "0.90", "1.70", "11.0", "108"),
];

/// The baselines "every tuned baseline" means: the policy server's laws and the constant
/// symmetric deflection (the estimator and the privileged law are references the policy
/// server cannot run).
const BASELINES: [&str; 4] = ["filtered", "loop-shaped", "proportional", "static"];

#[derive(Debug, Deserialize)]
struct Evaluation {
    rows: Vec<EvalRow>,
}

/// One line of a training run's `curve.jsonl`.
#[derive(Debug, Clone, Deserialize)]
struct CurvePoint {
    episode: usize,
    wall_s: f64,
    episode_return: f64,
    drag_change_pct: f64,
    alpha: f64,
    updates: u64,
}

/// Writes `<out>/REPRODUCTION.md`; returns its path.
pub fn write(l: &Layout) -> anyhow::Result<PathBuf> {
    let mut md = String::new();
    header(&mut md, l);
    let main = load_eval(&l.path("evaluate/main.json"));
    let best = main.as_ref().ok().and_then(|e| verdict(&mut md, e));
    main_tables(&mut md, &main);
    training(&mut md, l, best.as_ref());
    bus_benchmark(&mut md, l);
    replay(&mut md, l);
    ablations(&mut md, l);
    reynolds(&mut md, l);
    mechanism(&mut md, l, &main);
    pod(&mut md, l);
    files(&mut md, l);
    let path = l.path("REPRODUCTION.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

fn load_eval(path: &Path) -> anyhow::Result<Evaluation> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn load_report(path: &Path) -> anyhow::Result<ReportJson> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn missing(md: &mut String, e: &anyhow::Error) {
    let _ = writeln!(md, "*Not available: {e:#}.*\n");
}

fn git(args: &[&str]) -> Option<String> {
    let out = std::process::Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn header(md: &mut String, l: &Layout) {
    let commit = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown (no git)".into());
    let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let _ = writeln!(md, "# Reproduction of REACT on the simulator\n");
    let _ = writeln!(
        md,
        "Written by `react reproduce --budget {}` from the files in this folder, composed at commit `{commit}`{}; {cores} CPU cores; \
         wake model v1 (what in-process training runs). Each task's binaries were built at the commit in the table below. \
         Every number below comes from this run's files; the paper's \
         numbers are its Table \"Benchmark of REACT against model-based baselines\" (wind tunnel, 15 m/s).\n",
        l.budget,
        if dirty { " with uncommitted changes" } else { "" }
    );
    let _ = writeln!(md, "| task | wall | built at |\n|---|---:|---|");
    let mut total = 0.0;
    for (name, s) in stamps(l) {
        total += s.wall_s;
        let built = s.built_at.as_deref().unwrap_or("not recorded");
        let _ = writeln!(md, "| {name} | {:.1} min | `{built}` |", s.wall_s / 60.0);
    }
    let _ = writeln!(md, "| **total** | **{:.1} min** | |\n", total / 60.0);
}

/// Task names and stamps, oldest first.
fn stamps(l: &Layout) -> Vec<(String, Stamp)> {
    let Ok(dir) = std::fs::read_dir(l.path(".state")) else { return Vec::new() };
    let mut v: Vec<(String, Stamp)> = dir
        .filter_map(Result::ok)
        .filter_map(|e| {
            let s: Stamp = serde_json::from_str(&std::fs::read_to_string(e.path()).ok()?).ok()?;
            Some((e.path().file_stem()?.to_string_lossy().into_owned(), s))
        })
        .collect();
    v.sort_by(|a, b| a.1.finished_unix_s.cmp(&b.1.finished_unix_s).then(a.0.cmp(&b.0)));
    v
}

fn mean(s: Option<Stat>) -> f64 {
    s.map_or(f64::NAN, |s| s.mean)
}

fn spread(s: Option<Stat>) -> f64 {
    s.map_or(f64::NAN, |s| s.std)
}

/// The best tuned baseline by ΔD, and the verdict lines against every baseline.
fn verdict(md: &mut String, e: &Evaluation) -> Option<(String, f64)> {
    let at15: Vec<&EvalRow> = e.rows.iter().filter(|r| r.u_mps == 15.0).collect();
    let react = at15.iter().find(|r| r.role == "REACT")?;
    let baselines: Vec<&&EvalRow> = at15.iter().filter(|r| BASELINES.contains(&r.role.as_str())).collect();
    let best =
        baselines.iter().min_by(|a, b| mean(a.summary.delta_drag_pct).total_cmp(&mean(b.summary.delta_drag_pct)))?;
    md.push_str("## Verdict\n\n");
    let mut wins = 0;
    for b in &baselines {
        let (dd, ds) = (
            mean(react.summary.delta_drag_pct) - mean(b.summary.delta_drag_pct),
            spread(react.summary.delta_drag_pct) + spread(b.summary.delta_drag_pct),
        );
        let (de, es) = (
            mean(react.summary.e_net_10min_j) - mean(b.summary.e_net_10min_j),
            spread(react.summary.e_net_10min_j) + spread(b.summary.e_net_10min_j),
        );
        let beats = dd < -ds && de > es;
        wins += usize::from(beats);
        let _ = writeln!(
            md,
            "- against **{}** (`{}`): ΔD {:+.2} points ({}; spread {:.2}), E_net {:+.1} J per 10 min ({}; spread {:.1}) → {}",
            b.role,
            b.source,
            dd,
            if dd < 0.0 { "REACT reduces more" } else { "REACT reduces less" },
            ds,
            de,
            if de > 0.0 { "REACT saves more" } else { "REACT saves less" },
            es,
            if beats { "**REACT beats it** (both differences beyond the summed spreads)" } else { "REACT does not beat it" }
        );
    }
    let all = wins == baselines.len();
    let _ = writeln!(
        md,
        "\n**{}** (in-process evaluation at 15 m/s, deterministic policy; \"beats\" means a larger drag reduction and a larger net energy, each difference larger than the two rows' standard deviations summed). The best tuned baseline by ΔD is `{}` at {:.2} %; REACT has {:.2} %.\n",
        if all { "REACT beats every tuned baseline" } else { "REACT does not beat every tuned baseline" },
        best.role,
        mean(best.summary.delta_drag_pct),
        mean(react.summary.delta_drag_pct),
    );
    Some((best.role.clone(), mean(best.summary.delta_drag_pct)))
}

fn main_tables(md: &mut String, main: &anyhow::Result<Evaluation>) {
    md.push_str("## Benchmark at 15 m/s (in-process, every controller on the same seeds)\n\n");
    let e = match main {
        Ok(e) => e,
        Err(err) => return missing(md, err),
    };
    let rows: Vec<&EvalRow> = e.rows.iter().filter(|r| r.u_mps == 15.0).collect();
    let table: Vec<TableRow> =
        rows.iter().map(|r| TableRow { controller: r.role.clone(), summary: r.summary }).collect();
    md.push_str(&render_table(&table));
    md.push_str("\nΔD negative = less drag. `estimator` (the filtered law on a 64-tap estimate) and `privileged` (a law of the model's hidden state) are references the policy server cannot run.\n\n");
    let act: Vec<(String, ActuationSummary)> = rows.iter().map(|r| (r.role.clone(), r.actuation)).collect();
    md.push_str(&render_actuation_table(&act));
    md.push_str("\nThe paper's table (tunnel; ΔD as a reduction, positive = less drag):\n\n| Controller | St_max | ΔD (%) | ΔP (%) | P_act (%) | E_net (J) |\n|---|---:|---:|---:|---:|---:|\n");
    for (c, st, dd, dp, pa, e) in PAPER {
        let _ = writeln!(md, "| {c} | {st} | {dd} | {dp} | {pa} | {e} |");
    }
    md.push('\n');
    for r in rows.iter().filter(|r| r.neutral_ticks > 0) {
        let _ =
            writeln!(md, "- {}: {} ticks held at neutral (the policy gave no finite action)", r.role, r.neutral_ticks);
    }
}

fn load_curve(path: &Path) -> anyhow::Result<Vec<CurvePoint>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{}: line {}", path.display(), i + 1)))
        .collect()
}

/// Mean of the last `n` points' field.
fn moving(curve: &[CurvePoint], end: usize, n: usize, f: fn(&CurvePoint) -> f64) -> f64 {
    let w = &curve[end.saturating_sub(n - 1)..=end];
    w.iter().map(f).sum::<f64>() / w.len() as f64
}

fn training(md: &mut String, l: &Layout, best: Option<&(String, f64)>) {
    md.push_str("## Training\n\n");
    let curve = match load_curve(&l.path("train/curve.jsonl")) {
        Ok(c) if !c.is_empty() => c,
        Ok(_) => return missing(md, &anyhow::anyhow!("train/curve.jsonl is empty")),
        Err(e) => return missing(md, &e),
    };
    let last = &curve[curve.len() - 1];
    let window = 10.min(curve.len());
    let dd = |p: &CurvePoint| p.drag_change_pct;
    let (best_i, best_dd) = (0..curve.len())
        .map(|i| (i, moving(&curve, i, window, dd)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, f64::NAN));
    let _ = writeln!(
        md,
        "{} loops (one episode on each in-process simulator per loop), {} updates in {:.1} min; mean of the last {window} loops: \
         return {:.1}, ΔD {:+.2} % (stochastic policy); α {:.3} at the end. Best {window}-loop mean ΔD {:+.2} % at {:.1} min \
         (time to best).",
        curve.len(),
        last.updates,
        last.wall_s / 60.0,
        moving(&curve, curve.len() - 1, window, |p| p.episode_return),
        moving(&curve, curve.len() - 1, window, dd),
        last.alpha,
        best_dd,
        curve[best_i].wall_s / 60.0,
    );
    if let Some((role, target)) = best {
        let parity = (0..curve.len()).find(|&i| moving(&curve, i, window, dd) <= *target);
        let _ = match parity {
            Some(i) => writeln!(
                md,
                "Time to parity with `{role}` ({target:+.2} %): {:.1} min (episode {}).",
                curve[i].wall_s / 60.0,
                curve[i].episode
            ),
            None => writeln!(md, "Time to parity with `{role}` ({target:+.2} %): **not reached** within the budget."),
        };
    }
    md.push_str("\n![learning curve](train/learning-curve.png)\n\n");
}

fn bus_benchmark(md: &mut String, l: &Layout) {
    md.push_str("## The paper's protocol on the bus\n\n");
    match load_report(&l.path("bus-benchmark/report.json")) {
        Ok(r) => {
            let rows: Vec<TableRow> =
                r.groups.iter().map(|g| TableRow { controller: g.label.clone(), summary: g.summary }).collect();
            md.push_str("`react run scenarios/reproduce-benchmark.toml` on the graph of the deploy manifest (wake simulator, policy server, actuator bridge, logger over zenoh, lockstep): the deterministic policy (`policy`) and the tuned filtered baseline, each against its own uncontrolled phase. Figures and spectra: [bus-benchmark/report.md](bus-benchmark/report.md).\n\n");
            md.push_str(&render_table(&rows));
            md.push('\n');
            let act: Vec<(String, ActuationSummary)> =
                r.groups.iter().map(|g| (g.label.clone(), g.actuation)).collect();
            md.push_str(&render_actuation_table(&act));
            md.push('\n');
        }
        Err(e) => missing(md, &e),
    }
}

fn replay(md: &mut String, l: &Layout) {
    md.push_str("## Open-loop replay\n\n");
    let r = match load_report(&l.path("bus-replay/report.json")) {
        Ok(r) => r,
        Err(e) => return missing(md, &e),
    };
    let dd = |label: &str| r.groups.iter().find(|g| g.label == label).map(|g| mean(g.summary.delta_drag_pct));
    let rows: Vec<TableRow> =
        r.groups.iter().map(|g| TableRow { controller: g.label.clone(), summary: g.summary }).collect();
    md.push_str(&render_table(&rows));
    match (dd("policy"), dd("replay of policy")) {
        (Some(c), Some(p)) if c < 0.0 => {
            let kept = 100.0 * p / c;
            let _ = writeln!(
                md,
                "\nThe replayed commands keep **{kept:.0} %** of the closed loop's drag reduction ({p:+.2} % against {c:+.2} %): {}. (The paper's REACT loses most of its gain when replayed.) [bus-replay/report.md](bus-replay/report.md)\n",
                if kept < 50.0 { "the feedback does most of the work" } else { "most of the effect is open-loop forcing, not feedback" }
            );
        }
        (Some(c), _) => {
            let _ =
                writeln!(md, "\nThe closed loop did not reduce drag ({c:+.2} %), so the replay cannot validate it.\n");
        }
        _ => md.push_str("\nThe report has no closed-loop and replay rows.\n\n"),
    }
}

fn ablations(md: &mut String, l: &Layout) {
    md.push_str("## Ablations (each variant trained for the same wall time, evaluated on the same seeds)\n\n");
    let e = match load_eval(&l.path("evaluate/ablations.json")) {
        Ok(e) => e,
        Err(err) => return missing(md, &err),
    };
    md.push_str("| variant | episodes | ΔD (%) | ΔP (%) | E_net (J/10 min) | St_max | ⟨u_s⟩ | std u_s | ⟨u_a⟩ | std u_a | corr(u_a, CoP_z) | regime |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n");
    for (label, _) in ABLATIONS {
        let Some(r) = e.rows.iter().find(|r| r.role == label) else { continue };
        let episodes = load_curve(&l.path(&format!("ablations/{label}/curve.jsonl")))
            .map_or(0, |c| c.last().map_or(0, |p| p.episode));
        let (s, a, n) = (&r.summary, &r.actuation, r.summary.n);
        let _ = writeln!(
            md,
            "| {label} | {episodes} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            cell(s.delta_drag_pct, n, 2),
            cell(s.delta_pressure_pct, n, 2),
            cell(s.e_net_10min_j, n, 1),
            cell(s.st_max, n, 3),
            cell(a.sym_mean, n, 3),
            cell(a.sym_std, n, 3),
            cell(a.anti_mean, n, 3),
            cell(a.anti_std, n, 3),
            cell(a.anti_cop_corr, n, 2),
            regime(a)
        );
    }
    md.push_str("\nRegime: *mean-flow* = a steady symmetric deflection (⟨u_s⟩ > 0.3) with an antisymmetric command too small or too uncorrelated to be feedback (std u_a < 0.05 or |corr| < 0.3), the paper's finding for vanilla SAC; *feedback* otherwise. Learning curves: `ablations/<variant>/learning-curve.png`.\n\n");
    if let Some(mlp) = e.rows.iter().find(|r| r.role == "mlp") {
        let _ = writeln!(md, "Vanilla SAC (MLP critic) lands in the **{}** regime.\n", regime(&mlp.actuation));
    }
}

fn regime(a: &ActuationSummary) -> &'static str {
    let us = mean(a.sym_mean);
    let sa = mean(a.anti_std);
    let corr = mean(a.anti_cop_corr).abs();
    if us > 0.3 && (sa < 0.05 || corr.is_nan() || corr < 0.3) {
        "mean-flow"
    } else {
        "feedback"
    }
}

fn reynolds(md: &mut String, l: &Layout) {
    md.push_str("## Reynolds number: one offline policy from 6 to 36 m/s\n\n");
    let e = match load_eval(&l.path("evaluate/reynolds.json")) {
        Ok(e) => e,
        Err(err) => return missing(md, &err),
    };
    md.push_str("`REACT-offline` learned from the recordings at 15 and 17 m/s only (`react-learner train --from record-15-17 --evaluation`); `REACT-online` is the in-process policy trained at 15 m/s; the baselines keep their 15 m/s tuning. ΔD (%) against U, mean ± std:\n\n");
    let roles: Vec<&str> = {
        let mut v: Vec<&str> = Vec::new();
        for r in &e.rows {
            if !v.contains(&r.role.as_str()) {
                v.push(&r.role);
            }
        }
        v
    };
    let _ = write!(md, "| controller |");
    for u in SWEEP_SPEEDS {
        let _ = write!(md, " {u} m/s |");
    }
    md.push_str("\n|---|");
    md.push_str(&"---:|".repeat(SWEEP_SPEEDS.len()));
    md.push('\n');
    for metric in ["ΔD", "ΔP"] {
        for role in &roles {
            let _ = write!(md, "| {role} {metric} |");
            for u in SWEEP_SPEEDS {
                let r = e.rows.iter().find(|r| r.role == *role && r.u_mps == u);
                let stat =
                    r.and_then(
                        |r| if metric == "ΔD" { r.summary.delta_drag_pct } else { r.summary.delta_pressure_pct },
                    );
                let _ = write!(md, " {} |", cell(stat, r.map_or(0, |r| r.summary.n), 2));
            }
            md.push('\n');
        }
    }
    md.push('\n');
}

fn mechanism(md: &mut String, l: &Layout, main: &anyhow::Result<Evaluation>) {
    md.push_str("## Mechanism: the state–action map\n\n");
    let Ok(e) = main else { return md.push_str("*Not available: no in-process evaluation.*\n\n") };
    let maps: Vec<(String, StateActionMap)> = e
        .rows
        .iter()
        .filter(|r| r.u_mps == 15.0 && (r.role == "REACT" || r.role == "filtered" || r.role == "privileged"))
        .filter_map(|r| r.state_action.clone().map(|m| (r.role.clone(), m)))
        .collect();
    md.push_str("Mean symmetric (u_s) and antisymmetric (u_a) command against CoP_z in units of its standard deviation (the symmetry-breaking measure), over every evaluation run at 15 m/s. Opposition feedback shows u_a falling through zero across the bins; a held deflection shows flat columns.\n\n");
    md.push_str(&render_state_action_table(&maps));
    let _ = writeln!(
        md,
        "\nSpectra of CoP_z and of the commands, the tap maps and the time series of the bus runs are in [bus-benchmark/report.md](bus-benchmark/report.md){}.\n",
        if l.path("bus-benchmark/report.md").exists() { "" } else { " (not written)" }
    );
}

/// The PIV section of the `bus-piv` run's report (POD of the synthetic PIV snapshots, the
/// uncontrolled wake against REACT), its figure links made relative to this folder.
fn pod(md: &mut String, l: &Layout) {
    md.push_str("## Mechanism: POD of the wake before and after control\n\n");
    let path = l.path("bus-piv/report.md");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) => return missing(md, &anyhow::anyhow!("reading {}: {e}", path.display())),
    };
    let Some(start) = text.find("## PIV") else {
        return missing(md, &anyhow::anyhow!("{} has no PIV section (no PIV frames recorded)", path.display()));
    };
    let body = &text[start..];
    let body = body.split_once('\n').map_or("", |(_, rest)| rest);
    let end = body.find("\n## ").map_or(body.len(), |i| i + 1);
    md.push_str("Synthetic PIV (the simulator's modal velocity field at 15 Hz) during the uncontrolled phase and under the deterministic policy, on the bus (`react run scenarios/paired-benchmark.toml` with `piv`); from its report ([bus-piv/report.md](bus-piv/report.md)):\n\n");
    md.push_str(body[..end].trim_start_matches('\n').replace("](", "](bus-piv/").trim_end());
    md.push('\n');
    md.push('\n');
}

fn files(md: &mut String, l: &Layout) {
    md.push_str("## Files\n\n");
    for (what, rel) in [
        ("tuned baselines (a scenario's `baselines_file`)", "baselines/tuned.toml"),
        ("the in-process tuning study", "baselines/headroom.md"),
        ("the trained policy", "train/policy.safetensors"),
        ("the offline policy", "offline/policy.safetensors"),
        ("in-process evaluations (JSON and Markdown)", "evaluate/"),
        ("deploy manifests with the policy", "deploy/"),
        ("each task's log (on the machine that ran it; not kept in git)", "logs/"),
    ] {
        let there = if l.path(rel).exists() { "" } else { " (missing)" };
        let _ = writeln!(md, "- {what}: [`{rel}`]({rel}){there}");
    }
    md.push('\n');
}
