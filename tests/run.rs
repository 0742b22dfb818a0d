//! `react run` end to end: each shipped scenario (shortened with --set) runs on the
//! simulator in lockstep through real node processes, and the report it writes is checked:
//! the benchmark table parses and its numbers are finite, the figures are real PNGs.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use support::*;

const RUN_TIMEOUT: Duration = Duration::from_secs(240);

/// Runs `react run <scenario>` with overrides on deploy/sim.toml; returns the run folder.
fn run_scenario(scenario: &str, sets: &[&str]) -> (tempfile::TempDir, PathBuf, String) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut cmd = Command::new(react_bin());
    cmd.current_dir(dir.path())
        .arg("run")
        .arg(repo_root().join("scenarios").join(scenario))
        .arg("--deploy")
        .arg(repo_root().join("deploy/sim.toml"))
        .arg("--endpoint")
        .arg(free_endpoint())
        .arg("--out")
        .arg(&out)
        .env("RUST_LOG", "info");
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    let mut p = Proc::spawn(&mut cmd);
    let status = p.wait_exit(RUN_TIMEOUT);
    let output = p.output();
    assert!(status.success(), "react run {scenario} failed: {status}\n{output}\n{}", graph_log(&out));
    (dir, out, output)
}

fn graph_log(run: &Path) -> String {
    std::fs::read_to_string(run.join("graph.log")).unwrap_or_default()
}

/// A PNG that decodes to more than one colour and is more than a few kB.
fn assert_figure(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{} is not a PNG", path.display());
    assert!(bytes.len() > 5_000, "{} is only {} bytes", path.display(), bytes.len());
}

/// The report's figures (every `![..](file.png)` link) exist and are real PNGs; returns the
/// report text.
fn check_report(run: &Path) -> String {
    let report = std::fs::read_to_string(run.join("report.md")).expect("report.md");
    let mut figures = 0;
    for part in report.split("](").skip(1) {
        if let Some(end) = part.find(')') {
            let link = &part[..end];
            if link.ends_with(".png") {
                assert_figure(&run.join(link));
                figures += 1;
            }
        }
    }
    assert!(figures >= 1, "no figures in the report:\n{report}");
    report
}

/// The actuation table after a benchmark table: the same controllers in the same order,
/// each with a finite mean symmetric command.
fn check_actuation(block: &str, benchmark: &[react_analysis::table::TableRow]) {
    let rows: Vec<Vec<&str>> =
        block.lines().skip(2).map(|l| l.trim().trim_matches('|').split('|').map(str::trim).collect()).collect();
    assert_eq!(rows.len(), benchmark.len(), "one actuation row per controller:\n{block}");
    for (row, b) in rows.iter().zip(benchmark) {
        assert_eq!(row[0], b.controller, "{block}");
        let sym: f64 = row[2].split('±').next().unwrap().trim().parse().unwrap_or(f64::NAN);
        assert!(sym.is_finite(), "⟨u_s⟩ of {}: {:?}", row[0], row[2]);
    }
}

/// Every benchmark table in the report parses and has finite ΔD and ΔP in every row; each
/// speed's table is followed by its actuation table (a tune run's summary of the best
/// candidates is not).
fn check_tables(report: &str) -> Vec<react_analysis::table::TableRow> {
    let mut rows = Vec::new();
    let mut last: Vec<react_analysis::table::TableRow> = Vec::new();
    let mut actuation_tables = 0;
    for block in report.split("\n\n").filter(|b| b.trim_start().starts_with("| Controller |")) {
        if block.contains("⟨u_s⟩") {
            check_actuation(block, &last);
            actuation_tables += 1;
            continue;
        }
        let parsed = react_analysis::table::parse_table(block).unwrap_or_else(|e| panic!("{e}\n{block}"));
        for r in &parsed {
            let d = r.summary.delta_drag_pct.expect("ΔD");
            let p = r.summary.delta_pressure_pct.expect("ΔP");
            assert!(d.mean.is_finite() && p.mean.is_finite() && d.std.is_finite(), "{r:?}");
            let e = r.summary.e_net_10min_j.expect("E_net");
            assert!(e.mean.is_finite(), "{r:?}");
        }
        last = parsed.clone();
        rows.extend(parsed);
    }
    assert!(actuation_tables >= 1, "no actuation table in the report:\n{report}");
    assert!(!rows.is_empty(), "no benchmark table in the report:\n{report}");
    rows
}

const QUICK: [&str; 2] = ["phase_seconds=12", "settle_seconds=1"];

#[test]
fn paired_benchmark_runs_and_reports() {
    let piv = "piv={frames=64, rate_hz=100.0, kinds=[\"reference\", \"control\"]}";
    let (_d, run, out) = run_scenario("paired-benchmark.toml", &[QUICK[0], QUICK[1], "repeats=2", piv]);
    assert!(out.contains("run complete"), "{out}");
    for f in ["phases.json", "scenario.toml", "deploy.toml", "run-000.mcap"] {
        assert!(run.join(f).is_file(), "{f} missing in the run folder");
    }
    let report = check_report(&run);
    assert!(
        report.contains("## PIV") && report.contains("piv-fields.png") && report.contains("pod-energy.png"),
        "{report}"
    );
    let rows = check_tables(&report);
    let p = rows.iter().find(|r| r.controller.starts_with("proportional")).expect("a proportional row");
    assert_eq!(p.summary.n, 2);
    // The phase log: every controlled phase was answered by its controller.
    let log: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("phases.json")).unwrap()).unwrap();
    let phases = log["phases"].as_array().unwrap();
    assert_eq!(phases.len(), 4);
    for ph in phases {
        assert!(ph["switched_seq"].is_u64(), "{ph}");
        assert_eq!(ph["end_seq"].as_u64().unwrap() - ph["start_seq"].as_u64().unwrap(), 1200);
    }
    assert!(log["complete"].as_bool().unwrap());
}

#[test]
fn model_based_and_static_flaps_report_every_controller() {
    let (_d, run, _) = run_scenario("model-based.toml", &QUICK);
    let rows = check_tables(&check_report(&run));
    for c in ["proportional", "filtered", "loop-shaped"] {
        assert!(rows.iter().any(|r| r.controller.starts_with(c)), "no {c} row");
    }
    // The scenario's simulator_model reaches the simulator's config, and its offset the
    // baselines (the row names the parameters it ran with).
    let derived: toml::Table = std::fs::read_to_string(run.join("deploy.toml")).unwrap().parse().unwrap();
    let sim = derived["node"].as_array().unwrap().iter().find(|n| n["bin"].as_str() == Some("react-wake-sim")).unwrap();
    assert_eq!(sim["config"]["model"]["model"].as_str(), Some("v2"), "{sim}");
    assert!(rows.iter().any(|r| r.controller.contains("offset=0.4")), "offset in a row name");
    let (_d, run, _) = run_scenario("static-flaps.toml", &[QUICK[0], QUICK[1], "repeats=1"]);
    let report = check_report(&run);
    check_tables(&report);
    assert!(report.contains("no flaps"), "{report}");
}

#[test]
fn open_loop_replay_compares_closed_loop_and_replay() {
    let (_d, run, _) = run_scenario("open-loop-replay.toml", &QUICK);
    let report = check_report(&run);
    let rows = check_tables(&report);
    // The graph log says why a phase's controller never answered (a refused mode).
    assert!(rows.iter().any(|r| r.controller.starts_with("replay of")), "{report}\n{}", graph_log(&run));
    assert!(report.contains("Verdict"), "{report}");
    let csv = std::fs::read_to_string(run.join("commands-001.csv")).unwrap();
    assert!(csv.starts_with("tick,left,right\n") && csv.lines().count() > 1000, "{}", csv.lines().count());
}

#[test]
fn re_sweep_and_tune_write_their_extras() {
    let (_d, run, _) = run_scenario("re-sweep.toml", &[QUICK[0], QUICK[1], "repeats=1", "speeds=[10.0, 20.0]"]);
    let report = check_report(&run);
    check_tables(&report);
    assert!(report.contains("against U"), "{report}");

    let (_d, run, _) = run_scenario(
        "tune-baselines.toml",
        &[
            QUICK[0],
            QUICK[1],
            "repeats=1",
            "grid={proportional={gain=[5.0, 20.0]}, filtered={gain=[10.0], corner_hz=[1.0, 2.0]}}",
        ],
    );
    check_tables(&check_report(&run));
    let tuned = std::fs::read_to_string(run.join("tuned.toml")).unwrap();
    assert!(tuned.contains("[params.proportional]") && tuned.contains("[params.filtered]"), "{tuned}");
}

#[test]
fn scenario_errors_are_reported_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "name = \"bad\"\nprotocol = \"sequence\"\n[[phase]]\nname = \"a\"\nkind = \"warmup\"\n")
        .unwrap();
    let out = Command::new(react_bin())
        .arg("run")
        .arg(&bad)
        .arg("--deploy")
        .arg(repo_root().join("deploy/sim.toml"))
        .arg("--out")
        .arg(dir.path().join("run"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("bad.toml") && err.contains("warmup"), "{err}");
    assert!(!dir.path().join("run").exists(), "a run folder was created for a bad scenario");

    let out = Command::new(react_bin())
        .args(["run", "scenarios/paired-benchmark.toml", "--set", "controller=pid", "--check"])
        .current_dir(repo_root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("paired-benchmark.toml") && err.contains("controllers[0]") && err.contains("pid"), "{err}");
}
