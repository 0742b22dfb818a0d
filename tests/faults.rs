//! `react faults` end to end (real `react up`, real kills, this test only reads the table):
//! every row is there and no judged row fails. The millisecond rows are shown, not judged
//! (`--no-timing`): a loaded CI runner with debug builds is not the rig PC; the command
//! on the rig PC judges them, and the README's table comes from such a run.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::Duration;

use support::*;

#[test]
fn every_fault_ends_at_neutral_or_in_control_and_the_table_says_so() {
    let _ = workspace_bin("react-actuator-bridge");
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("soak-worst.jsonl");
    let mut run = Proc::spawn(
        Command::new(react_bin())
            .args(["faults", "--soak-seconds", "12", "--no-timing", "--json"])
            .arg("--trace")
            .arg(&trace),
    );
    let status = run.wait_exit(Duration::from_secs(300));
    let rows: Vec<serde_json::Value> = run
        .seen
        .iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["suite"] == "faults")
        .collect();
    let table =
        rows.iter().map(|r| format!("{} {} {}", r["result"], r["check"], r["measured"])).collect::<Vec<_>>().join("\n");
    assert!(status.success(), "react faults failed:\n{table}\n{}", run.output());
    // Without root there is no tmpfs for the logger: its three rows become one skipped.
    let tiny_disk = !rows.iter().any(|r| r["check"] == "logger disk full" && r["result"] == "skip");
    let (judged_rows, logger_skip) = if tiny_disk { (16, 0) } else { (13, 1) };
    assert_eq!(rows.len(), judged_rows + 12 + logger_skip, "one row per check:\n{table}");
    let judged = rows.iter().filter(|r| r["result"] == "pass").count();
    let shown = rows.iter().filter(|r| r["result"] == "skip").count();
    assert_eq!((judged, shown), (judged_rows, 12 + logger_skip), "judged rows pass, timed rows are shown:\n{table}");
    for must in [
        "supervisor SIGKILL: every node stops (parent-death signal)",
        "e-stop: engage=false and a non-operator's reset refused",
        "router restarted: every node rejoins it, none restarted",
        "soak: control resumes after every kill",
        "lossy PXI link (5 %): never two answers to one observation",
    ] {
        assert!(rows.iter().any(|r| r["check"] == must && r["result"] == "pass"), "{must}:\n{table}");
    }
    // The soak's worst hold comes with its surroundings: the datagrams the PXI got and
    // the setpoints behind them, each line naming what it was.
    let events: Vec<serde_json::Value> =
        std::fs::read_to_string(&trace).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for kind in ["datagram", "setpoint"] {
        assert!(events.iter().any(|e| e["event"] == kind), "no {kind} in the soak's trace: {events:?}");
    }
}
