//! The online training loop on the bus, end to end: `react run scenarios/train-online.toml
//! --deploy deploy/sim-learn.toml` with real node processes (simulator in lockstep, policy
//! server, actuator bridge, learner, logger). The learner releases versions, the policy
//! server swaps them in between ticks, and the report draws the learning curve.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::Duration;

use support::*;

#[test]
fn online_training_releases_versions_that_reach_the_policy_server() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut cmd = Command::new(react_bin());
    cmd.arg("run")
        .arg(repo_root().join("scenarios/train-online.toml"))
        .arg("--deploy")
        .arg(repo_root().join("deploy/sim-learn.toml"))
        .arg("--endpoint")
        .arg(free_endpoint())
        .arg("--out")
        .arg(&out)
        .args(["--set", "episodes=3", "--set", "interaction_ticks=300", "--set", "baseline_seconds=1"])
        // The learner's checkpoint_dir is relative to where the graph runs.
        .current_dir(dir.path())
        .env("RUST_LOG", "info");
    let mut p = Proc::spawn(&mut cmd);
    let status = p.wait_exit(Duration::from_secs(300));
    let log = std::fs::read_to_string(out.join("graph.log")).unwrap_or_default();
    assert!(status.success(), "{status}\n{}\n{log}", p.output());

    let phases: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("phases.json")).unwrap()).unwrap();
    let interactions: Vec<&serde_json::Value> =
        phases["phases"].as_array().unwrap().iter().filter(|p| p["kind"] == "interaction").collect();
    assert_eq!(interactions.len(), 3);
    // Episode e runs the version released after episode e-1's update.
    for (i, ph) in interactions.iter().enumerate() {
        assert_eq!(ph["policy_version"].as_u64(), Some(i as u64), "{ph}");
        assert!(ph["switched_seq"].is_u64(), "{ph}");
    }
    assert!(log.contains("policy version swapped in version=2"), "{log}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("## Learning curve") && report.contains("learning-curve-train-online.png"), "{report}");
    let rows = report.lines().filter(|l| l.starts_with("| ") && l.split('|').count() == 6).count();
    assert!(rows >= 3, "{report}");
    // The learner saved its whole state on shutdown, resumable.
    let state = dir.path().join("runs/learner/learner");
    for f in ["learner.json", "trainer.json", "replay.safetensors"] {
        assert!(state.join(f).is_file(), "{f} missing in {}", state.display());
    }

    // Offline: the same recording becomes training data for the offline update.
    let offline = dir.path().join("offline");
    let o = Command::new(workspace_bin("react-learner"))
        .args(["train", "--from"])
        .arg(&out)
        .args(["--updates", "3", "--out"])
        .arg(&offline)
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{text}");
    assert!(text.contains("3 episodes, 3 updates"), "{text}");
    assert!(offline.join("policy.safetensors").is_file() && offline.join("policy.json").is_file());
    let sidecar = std::fs::read_to_string(offline.join("policy.json")).unwrap();
    assert!(sidecar.contains("\"offline\""), "{sidecar}");
}
