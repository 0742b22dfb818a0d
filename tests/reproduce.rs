//! `react reproduce --budget smoke`: the whole pipeline with real child processes (the
//! headroom tuning, in-process training and evaluation, bus runs of real node graphs over
//! zenoh on loopback, ablations, offline training, the sweep), then a rerun that resumes.
//! Checks that every table of REPRODUCTION.md is there, parses and is finite.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use support::*;

fn reproduce(out: &Path, endpoint: &str, extra: &[&str]) -> (std::process::ExitStatus, String) {
    let mut cmd = Command::new(react_bin());
    cmd.arg("reproduce")
        .args(["--budget", "smoke", "--out"])
        .arg(out)
        .arg("--deploy")
        .arg(repo_root().join("deploy/sim.toml"))
        .arg("--scenarios")
        .arg(repo_root().join("scenarios"))
        .args(["--endpoint", endpoint])
        .args(extra)
        .current_dir(repo_root());
    let mut p = Proc::spawn(&mut cmd);
    let status = p.wait_exit(Duration::from_secs(900));
    (status, p.output())
}

/// The numeric cells of a Markdown table row: "1.23", "-4.5 ± 0.1", "0.3 (n=2)", "+0.12".
fn number(cell: &str) -> Option<f64> {
    let head = cell.split(['±', '(']).next()?.trim();
    head.trim_start_matches('+').parse::<f64>().ok()
}

/// Every table under `heading` as rows of cells (header and rule left out).
fn tables_under<'a>(md: &'a str, heading: &str) -> Vec<Vec<&'a str>> {
    let Some(start) = md.find(heading) else { return Vec::new() };
    let body = &md[start + heading.len()..];
    let end = body.find("\n## ").unwrap_or(body.len());
    body[..end]
        .lines()
        .filter(|l| l.starts_with('|'))
        .filter(|l| !l.starts_with("|---") && !l.contains("---:|"))
        .map(|l| l.trim_matches('|').split('|').map(str::trim).collect())
        .collect()
}

/// Rows whose first cell is `label`, with at least `min_numbers` finite numbers.
fn numeric_row(rows: &[Vec<&str>], label: &str, min_numbers: usize) -> Vec<f64> {
    let row = rows.iter().find(|r| r.first() == Some(&label)).unwrap_or_else(|| panic!("no row {label:?} in {rows:?}"));
    let v: Vec<f64> = row.iter().skip(1).filter_map(|c| number(c)).collect();
    assert!(v.len() >= min_numbers, "row {label:?} has {} numbers: {row:?}", v.len());
    assert!(v.iter().all(|x| x.is_finite()), "row {label:?}: {row:?}");
    v
}

#[test]
fn the_smoke_pipeline_writes_every_table_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    let endpoint = free_endpoint();
    let (status, log) = reproduce(&out, &endpoint, &[]);
    assert!(status.success(), "{status}\n{log}");
    let md = std::fs::read_to_string(out.join("REPRODUCTION.md")).unwrap();
    assert!(!md.contains("Not available"), "a section had no input:\n{md}");

    let main = tables_under(&md, "## Benchmark at 15 m/s");
    for label in ["REACT", "filtered", "loop-shaped", "proportional", "static", "estimator", "privileged"] {
        // n, St_max (n/a for static), ΔD, ΔP, E_net at least.
        numeric_row(&main, label, 4);
    }
    assert!(md.contains("## Verdict") && md.contains("against **filtered**"), "{md}");
    let bus = tables_under(&md, "## The paper's protocol on the bus");
    numeric_row(&bus, "policy", 5);
    assert!(bus.iter().any(|r| r[0].starts_with("filtered ")), "{bus:?}");
    let replay = tables_under(&md, "## Open-loop replay");
    numeric_row(&replay, "replay of policy", 4);
    let ablations = tables_under(&md, "## Ablations");
    for label in ["reference", "lstm", "mlp", "n1", "n5", "n10", "redq", "pessimism"] {
        // episodes, ΔD, ΔP, E_net, St_max, four actuation columns, corr.
        numeric_row(&ablations, label, 9);
    }
    let re = tables_under(&md, "## Reynolds number");
    for label in ["REACT-offline ΔD", "REACT-online ΔD", "filtered ΔD", "REACT-offline ΔP"] {
        assert_eq!(numeric_row(&re, label, 8).len(), 8, "one value per speed");
    }
    let map = tables_under(&md, "## Mechanism");
    assert_eq!(map.iter().filter(|r| r.first().and_then(|c| number(c)).is_some()).count(), 10, "ten bins: {map:?}");
    // POD of the uncontrolled wake and of the policy's, each with finite energy shares.
    let pod = &md[md.find("## Mechanism: POD").expect("a POD section")..];
    let lines: Vec<&str> = pod.lines().filter(|l| l.starts_with("- ") && l.contains("modes 1–3 hold")).collect();
    assert_eq!(lines.len(), 2, "uncontrolled and policy: {pod}");
    assert!(lines[0].starts_with("- uncontrolled:") && !lines.iter().any(|l| l.contains("NaN")), "{lines:?}");
    assert!(out.join("baselines/tuned.toml").is_file() && out.join("train/policy.safetensors").is_file());
    // Each finished task's row names the commit its binaries were built at (this build's).
    let built = format!("`{}`", env!("REACT_BUILD_COMMIT"));
    let tasks = tables_under(&md, "# Reproduction of REACT on the simulator");
    let task_rows: Vec<&Vec<&str>> = tasks.iter().filter(|r| r[0] != "task" && !r[0].starts_with("**")).collect();
    assert_eq!(task_rows.len(), 20, "every task but compose: {tasks:?}");
    for r in task_rows {
        assert_eq!(r.get(2), Some(&built.as_str()), "{r:?}");
    }

    // A rerun finds every stamp and only writes the report again.
    let (status, log) = reproduce(&out, &endpoint, &[]);
    assert!(status.success(), "{status}\n{log}");
    let skipped = log.lines().filter(|l| l.contains("done earlier")).count();
    assert_eq!(skipped, 20, "every task but compose skipped:\n{log}");
    // A changed command (here the bus endpoint) reruns the bus runs and what reads them.
    let (status, log) = reproduce(&out, &free_endpoint(), &["--check"]);
    assert!(status.success(), "{status}\n{log}");
    let to_run: Vec<&str> =
        log.lines().filter(|l| l.contains(" to run ")).filter_map(|l| l.split_whitespace().nth(1)).collect();
    let expected =
        ["bus-benchmark", "bus-replay", "record-15-17", "bus-piv", "offline", "evaluate-reynolds", "compose"];
    assert_eq!(to_run, expected, "\n{log}");
}
