//! The online training loop on the bus, end to end: `react run scenarios/train-online.toml
//! --deploy deploy/sim-learn.toml` with real node processes (simulator in lockstep, policy
//! server, actuator bridge, learner, logger). The learner releases versions, the policy
//! server swaps them in between ticks, and the report draws the learning curve.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::Duration;

use react_messages::ProgressLine;

use support::*;

/// `react run scenarios/train-online.toml` on `deploy` (relative to the repository) with
/// short episodes and `sets`, in `cwd` (the learner's checkpoint_dir is relative to it).
fn train_online(
    deploy: &std::path::Path,
    endpoint: &str,
    out: &std::path::Path,
    cwd: &std::path::Path,
    sets: &[&str],
) -> Command {
    let mut cmd = Command::new(react_bin());
    cmd.arg("run")
        .arg(repo_root().join("scenarios/train-online.toml"))
        .arg("--deploy")
        .arg(repo_root().join(deploy))
        .arg("--endpoint")
        .arg(endpoint)
        .arg("--out")
        .arg(out)
        .args(["--set", "interaction_ticks=300", "--set", "baseline_seconds=1"])
        .current_dir(cwd)
        .env("RUST_LOG", "info");
    for s in sets {
        cmd.args(["--set", s]);
    }
    cmd
}

#[test]
fn online_training_releases_versions_that_reach_the_policy_server() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut cmd = train_online("deploy/sim-learn.toml".as_ref(), &free_endpoint(), &out, dir.path(), &["episodes=3"]);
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

/// The policy version each interaction phase of a phase log ran.
fn interaction_versions(phases: &serde_json::Value) -> Vec<u64> {
    let interactions = phases["phases"].as_array().unwrap().iter().filter(|p| p["kind"] == "interaction");
    interactions.map(|p| p["policy_version"].as_u64().unwrap()).collect()
}

/// The drag of `rig`'s first `n` frames from tick `from` in a run's recording.
fn drag_from(run: &std::path::Path, rig: &str, from: u64, n: usize) -> Vec<f32> {
    let contents = react_recording::read_run(run).unwrap();
    let key = format!("react/{rig}/sensors");
    let mut frames: Vec<(u64, f32)> = contents
        .messages
        .iter()
        .filter(|m| *m.topic == key)
        .filter_map(|m| m.decode::<react_messages::SensorFrame>().ok())
        .filter(|f| f.seq >= from)
        .map(|f| (f.seq, f.drag_n))
        .collect();
    frames.sort_by_key(|f| f.0);
    frames.dedup_by_key(|f| f.0);
    frames.into_iter().take(n).map(|f| f.1).collect()
}

#[test]
fn two_rigs_feed_one_learner_that_releases_to_both() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut cmd =
        train_online("deploy/farm.toml".as_ref(), &free_endpoint(), &out, dir.path(), &["rigs=2", "episodes=3"]);
    let mut p = Proc::spawn(&mut cmd);
    let status = p.wait_exit(Duration::from_secs(300));
    let log = std::fs::read_to_string(out.join("graph.log")).unwrap_or_default();
    assert!(status.success(), "{status}\n{}\n{log}", p.output());

    let mut newest = 0;
    for (rig, file) in [("sim0", "phases.json"), ("sim1", "phases-sim1.json")] {
        let phases: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join(file)).unwrap()).unwrap();
        assert_eq!(phases["rig"], rig);
        assert_eq!(phases["complete"], true);
        let versions = interaction_versions(&phases);
        assert_eq!(versions.len(), 3, "{rig}: {phases}");
        // Each episode after the first runs a version released after the rig's last update.
        assert!(versions[0] == 0 && versions[1] >= 1 && versions[2] > versions[1], "{rig}: {versions:?}");
        newest = newest.max(versions[2]);
        let recorded = log.matches(&format!("episode recorded rig={rig} ")).count();
        assert_eq!(recorded, 3, "{rig}'s episodes reach the learner\n{log}");
        let swapped =
            log.lines().filter(|l| l.contains(&format!("policy-server-{rig} ")) && l.contains("swapped in")).count();
        assert!(swapped >= 2, "{rig}'s server swaps in released versions\n{log}");
    }
    assert!(newest >= 3, "one learner's versions for both rigs: {newest}");
    // The learner's progress log: every episode of both rigs, each update's release.
    let text = std::fs::read_to_string(dir.path().join("runs/learner/progress.jsonl")).unwrap();
    let lines = react_messages::parse_progress(&text).unwrap();
    for rig in ["sim0", "sim1"] {
        let eps = lines.iter().filter(|l| matches!(l, ProgressLine::Episode { rig: r, .. } if r == rig)).count();
        assert_eq!(eps, 3, "{rig}'s episodes in the progress log\n{text}");
    }
    let versions: Vec<u64> = lines
        .iter()
        .filter_map(|l| if let ProgressLine::Update { version, .. } = l { Some(*version) } else { None })
        .collect();
    assert!(versions.windows(2).all(|w| w[0] < w[1]) && versions.last() >= Some(&newest), "{versions:?}");
    // Each rig's simulator is reset to its own seed: the rigs' uncontrolled first ticks differ.
    let start = |file: &str| -> u64 {
        let phases: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join(file)).unwrap()).unwrap();
        phases["phases"][0]["start_seq"].as_u64().unwrap()
    };
    let (a, b) =
        (drag_from(&out, "sim0", start("phases.json"), 50), drag_from(&out, "sim1", start("phases-sim1.json"), 50));
    assert_eq!((a.len(), b.len()), (50, 50));
    assert!(a.iter().zip(&b).filter(|(x, y)| x != y).count() > 40, "{a:?}\n{b:?}");

    // Offline, a farm's recording gives each rig's episodes, assembled apart.
    let o = Command::new(workspace_bin("react-learner"))
        .args(["train", "--from"])
        .arg(&out)
        .args(["--updates", "2", "--out"])
        .arg(dir.path().join("offline"))
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success() && text.contains("6 episodes, 2 updates"), "{text}");
}

#[test]
fn a_rig_that_drops_out_is_reported_and_the_others_keep_training() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let ep = free_endpoint();
    let mut cmd = train_online("deploy/farm.toml".as_ref(), &ep, &out, dir.path(), &["rigs=2", "episodes=5"]);
    let mut p = Proc::spawn(&mut cmd);
    let log = || std::fs::read_to_string(out.join("graph.log")).unwrap_or_default();
    let t0 = std::time::Instant::now();
    while !log().contains("episode recorded rig=sim1 episode=1 ") {
        assert!(t0.elapsed() < Duration::from_secs(180) && p.running(), "sim1 never contributed\n{}", log());
        std::thread::sleep(Duration::from_millis(100));
    }
    let pids = node_pids("wake-sim-sim1", &ep);
    assert_eq!(pids.len(), 1, "one simulator of rig sim1: {pids:?}");
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pids[0]), nix::sys::signal::Signal::SIGKILL).unwrap();

    let status = p.wait_exit(Duration::from_secs(300));
    let log = log();
    assert_eq!(status.code(), Some(1), "a rig stopped: the run fails at the end\n{}\n{log}", p.output());
    assert!(p.output().contains("rig sim1 stopped"), "{}", p.output());
    let read = |f: &str| -> serde_json::Value { serde_json::from_slice(&std::fs::read(out.join(f)).unwrap()).unwrap() };
    let (sim0, sim1) = (read("phases.json"), read("phases-sim1.json"));
    assert_eq!((sim0["complete"].as_bool(), sim1["complete"].as_bool()), (Some(true), Some(false)));
    let versions = interaction_versions(&sim0);
    assert_eq!(versions.len(), 5, "{sim0}");
    assert!(versions.windows(2).all(|w| w[1] > w[0]), "the learner kept releasing to sim0: {versions:?}");
    assert_eq!(log.matches("episode recorded rig=sim0 ").count(), 5, "{log}");
    assert!(out.join("report.md").is_file(), "the first rig's report is written");
}

/// A learner service (`rigs = ["*"]`, its own graph: the GPU host's) and two rigs' runs
/// in graphs of their own on its bus: rig sim1 joins after sim0's first episode and leaves
/// before sim0 is done; the learner learns from both and releases to both.
#[test]
fn rigs_join_and_leave_a_learner_service_in_another_graph() {
    let dir = tempfile::tempdir().unwrap();
    let ep = free_endpoint();
    let service = write_manifest(
        dir.path(),
        "name = \"learner-service\"\n[bus]\nrouter = { host = \"local\" }\n[hosts.local]\n\
         [[node]]\nname = \"learner\"\nbin = \"react-learner\"\n[node.config]\nrigs = [\"*\"]\nupdates_per_episode = 4\n\
         checkpoint_dir = \"service\"\n[node.config.trainer]\npreset = \"small\"\nseed = 1\n",
    );
    let mut learner = Proc::spawn(
        Command::new(react_bin()).arg("up").arg(&service).arg("--endpoint").arg(&ep).current_dir(dir.path()),
    );
    learner.wait_for_line("learner ready", Duration::from_secs(240));
    // One rig's loop, no learner of its own: the farm's nodes for one named rig.
    let farm = std::fs::read_to_string(repo_root().join("deploy/farm.toml")).unwrap();
    let rig_manifest = |rig: &str| {
        let mut t: toml::Table = toml::from_str(&farm).unwrap();
        t.insert("rigs".into(), toml::Table::from_iter([("names".to_string(), toml::Value::from(vec![rig]))]).into());
        let bus = t["bus"].as_table_mut().unwrap();
        bus.remove("router");
        bus.insert("zenoh_config".into(), repo_root().join("deploy/zenoh-local.json5").display().to_string().into());
        let nodes = t["node"].as_array_mut().unwrap();
        nodes.retain(|n| n["bin"].as_str() != Some("react-learner"));
        let p = dir.path().join(format!("{rig}.toml"));
        std::fs::write(&p, toml::to_string(&t).unwrap()).unwrap();
        p
    };
    let run = |rig: &str, episodes: u32| {
        let sets = ["learner=learner", &format!("episodes={episodes}"), "update_timeout_s=120"];
        Proc::spawn(&mut train_online(&rig_manifest(rig), &ep, &dir.path().join(rig), dir.path(), &sets))
    };
    let mut a = run("sim0", 6);
    learner.wait_for_line("episode recorded rig=sim0 episode=1 ", Duration::from_secs(300));
    let mut b = run("sim1", 3);
    let (sb, sa) = (b.wait_exit(Duration::from_secs(300)), a.wait_exit(Duration::from_secs(300)));
    assert!(sa.success() && sb.success(), "{sa} {sb}\n{}\n{}", a.output(), b.output());
    let versions = |rig: &str| -> Vec<u64> {
        let phases: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(rig).join("phases.json")).unwrap()).unwrap();
        assert_eq!(phases["complete"], true, "{phases}");
        interaction_versions(&phases)
    };
    let (va, vb) = (versions("sim0"), versions("sim1"));
    assert_eq!((va.len(), vb.len()), (6, 3));
    assert!(vb[0] >= 1, "sim1 joined a learner that had trained already: {vb:?}");
    assert!(va.windows(2).all(|w| w[1] > w[0]) && vb.windows(2).all(|w| w[1] > w[0]), "{va:?} {vb:?}");
    assert!(va[5] > vb[2], "the learner went on for sim0 after sim1 left: {va:?} {vb:?}");
    learner.signal(nix::sys::signal::Signal::SIGINT);
    assert!(learner.wait_exit(Duration::from_secs(60)).success(), "{}", learner.output());
    let log = learner.output();
    assert_eq!(log.matches("a new rig on the bus").count(), 2, "{log}");
    // Every episode of both rigs reached the learner (one with too many gaps on a loaded
    // machine is dropped by name; each rig's first is recorded).
    let heard = |rig: &str| {
        let of_rig = |l: &&str| l.contains(&format!("rig={rig}"));
        log.lines().filter(of_rig).filter(|l| l.contains("episode recorded") || l.contains("episode dropped")).count()
    };
    assert_eq!((heard("sim0"), heard("sim1")), (6, 3), "{log}");
    assert!(log.contains("episode recorded rig=sim1 episode=1 "), "{log}");
}
