//! The closed loop as real processes over zenoh: simulator (lockstep) → policy server →
//! actuator bridge → simulator, through every baseline and the REACT policy, with a policy
//! release mid-run. Every frame must be answered: no missed tick anywhere.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use react_messages::*;
use sha2::Digest;
use support::*;

/// Ticks per controller phase (the issue: 10 000 ticks with each controller).
const PHASE: u64 = 10_000;

fn init_checkpoint(dir: &Path, seed: i64, version: u64) -> std::path::PathBuf {
    let out = dir.join(format!("actor-v{version}.safetensors"));
    let st = Command::new(workspace_bin("react-policy-server"))
        .args(["init-checkpoint", "--preset", "small", "--seed", &seed.to_string(), "--version", &version.to_string()])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    out
}

fn mode(controller: &str, params: &[(&str, f64)], source: &str) -> ControlMode {
    ControlMode {
        t_ns: now_ns(),
        controller: controller.into(),
        deterministic: true,
        params: params.iter().map(|(k, v)| (k.to_string(), *v)).collect::<BTreeMap<_, _>>(),
        source: source.into(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_controller_answers_every_lockstep_tick_and_a_release_swaps_in_between_ticks() {
    let ep = free_endpoint();
    let bus = router(&ep).await;
    let rig = RigName::new("cl0").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let v1 = init_checkpoint(dir.path(), 1, 1);
    let v2 = init_checkpoint(dir.path(), 2, 2);
    let replay: Vec<[f32; 2]> =
        (0..PHASE).map(|i| [(i as f32 * 0.05).sin() * 0.5, (i as f32 * 0.05).cos() * -0.5]).collect();
    let replay_path = dir.path().join("replay.csv");
    let mut csv = String::from("tick,left,right\n");
    for (i, a) in replay.iter().enumerate() {
        csv.push_str(&format!("{i},{},{}\n", a[0], a[1]));
    }
    std::fs::write(&replay_path, csv).unwrap();

    let mut cmds = bus.subscribe::<FlapCommand>(&topics::cmd(&rig)).await.unwrap();
    let mut setpoints = bus.subscribe::<FlapSetpoint>(&topics::setpoint(&rig)).await.unwrap();
    let mut stats = bus.subscribe::<NodeStats>(&topics::stats_all()).await.unwrap();
    let modes = bus.publisher::<ControlMode>(&topics::mode(&rig)).await.unwrap();
    let releases = bus.publisher::<PolicyRelease>(&topics::learner_policy()).await.unwrap();

    let total = 6 * PHASE;
    let mut server = node(
        "react-policy-server",
        "policy-server",
        dir.path(),
        &ep,
        &format!(
            "rig = \"cl0\"\ncheckpoint = {:?}\n[baselines.replay]\ndir = {:?}\n",
            v1.display().to_string(),
            dir.path().display().to_string()
        ),
    );
    let mut bridge = node(
        "react-actuator-bridge",
        "actuator-bridge",
        dir.path(),
        &ep,
        "rig = \"cl0\"\ndeadline_ms = 5000\nsource_timeout_ms = 60000\n[envelope]\nneutral_within_ms = 0\n",
    );
    server.wait_for_line("policy server ready", Duration::from_secs(60));
    bridge.wait_for_line("actuator bridge ready", Duration::from_secs(60));
    // Both must be subscribed before the simulator's first frame.
    bus.wait_for_node("policy-server", Duration::from_secs(30)).await.unwrap();
    bus.wait_for_node("actuator-bridge", Duration::from_secs(30)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut sim = node(
        "react-wake-sim",
        "wake-sim",
        dir.path(),
        &ep,
        &format!("rig = \"cl0\"\nclock = \"lockstep\"\nmax_ticks = {}\nlockstep_timeout_ms = 5000\n", total + 1),
    );

    // Checkpoint v2 served like the learner does.
    let weights = std::fs::read(v2.with_extension("safetensors")).unwrap();
    let sidecar = std::fs::read_to_string(v2.with_extension("json")).unwrap();
    let sha: String = sha2::Sha256::digest(&weights).iter().map(|b| format!("{b:02x}")).collect();
    let ck = PolicyCheckpoint { version: 2, sidecar_json: sidecar, weights: weights.clone() };
    let mut q = bus.queryable(&topics::learner_checkpoint(2)).await.unwrap();
    let server_task = tokio::spawn(async move {
        while let Some(query) = q.recv().await {
            let _ = query.reply_message(&ck).await;
        }
    });

    let phases = [
        ("neutral", mode("neutral", &[], "")),
        ("proportional", mode("proportional", &[("gain", 20.0)], "")),
        ("filtered", mode("filtered", &[("gain", 20.0), ("corner_hz", 2.0), ("order", 2.0)], "")),
        ("loop-shaped", mode("loop-shaped", &[("gain", 20.0)], "")),
        ("replay", mode("replay", &[], &replay_path.display().to_string())),
        ("policy", mode("policy", &[], "")),
    ];
    let mut by_seq: BTreeMap<u64, FlapCommand> = BTreeMap::new();
    let mut sp_count = 0u64;
    let mut phase = 0usize;
    let mut released = false;
    modes.put(&phases[0].1).await.unwrap();
    while (by_seq.len() as u64) < total {
        tokio::select! {
            c = cmds.recv() => {
                let c = c.unwrap().msg;
                assert!(by_seq.insert(c.seq, c.clone()).is_none(), "one command per tick (seq {})", c.seq);
                // The next phase is announced mid-phase boundary: it applies between two ticks.
                let next = (c.seq / PHASE) as usize;
                if next > phase && next < phases.len() {
                    phase = next;
                    modes.put(&phases[phase].1).await.unwrap();
                }
                if phase == 5 && !released && c.seq >= 5 * PHASE + PHASE / 2 {
                    released = true;
                    let r = PolicyRelease {
                        t_ns: now_ns(), version: 2, checkpoint_key: topics::learner_checkpoint(2), sha256: sha.clone(),
                        bytes: weights.len() as u64, episode: 1, config: "small".into(),
                    };
                    releases.put(&r).await.unwrap();
                }
            }
            s = setpoints.recv() => { let s = s.unwrap().msg; assert!(s.action.iter().all(|a| a.is_finite())); sp_count += 1; }
            _ = tokio::time::sleep(Duration::from_secs(30)) => panic!(
                "no command for 30 s after {} ticks; sim:\n{}\nserver:\n{}", by_seq.len(), sim.output(), server.output()),
        }
    }
    // The last ticks' setpoints may still be on their way when the last command arrives.
    let drain_until = tokio::time::Instant::now() + Duration::from_secs(5);
    while sp_count < total - 1 && tokio::time::Instant::now() < drain_until {
        if let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(500), setpoints.recv()).await {
            assert!(s.msg.action.iter().all(|a| a.is_finite()));
            sp_count += 1;
        }
    }
    let seqs: Vec<u64> = by_seq.keys().copied().collect();
    assert_eq!(seqs, (1..=total).collect::<Vec<_>>(), "every frame answered, in order, none twice");
    // Each controller ran (a switch lands within a few ticks of its announcement).
    let label_at = |s: u64| by_seq[&s].controller.clone();
    for (k, (name, _)) in phases.iter().enumerate() {
        let mid = k as u64 * PHASE + PHASE / 4;
        let expected = if *name == "policy" { "react:v1".to_string() } else { name.to_string() };
        assert_eq!(label_at(mid), expected, "phase {k}");
    }
    // Replay: a run of commands equal to the file, in order, from the switch on.
    let start = (4 * PHASE..5 * PHASE).find(|s| by_seq[s].controller == "replay").unwrap();
    for (i, s) in (start..start + 500).enumerate() {
        assert_eq!(by_seq[&s].action, replay[i], "replay tick {i}");
    }
    // The release swapped v2 in between two ticks and stayed.
    let versions: Vec<u64> = (5 * PHASE + PHASE / 4..=total).map(|s| by_seq[&s].policy_version).collect();
    assert_eq!(versions.first(), Some(&1));
    assert_eq!(versions.last(), Some(&2), "v2 in use by the end");
    assert!(versions.windows(2).all(|w| w[0] <= w[1]));

    // No missed tick in the simulator or the bridge.
    let _ = tokio::task::spawn_blocking(move || sim.wait_exit(Duration::from_secs(60))).await;
    let mut last: BTreeMap<String, NodeStats> = BTreeMap::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while last.len() < 3 && tokio::time::Instant::now() < deadline {
        if let Ok(Some(s)) = tokio::time::timeout(Duration::from_secs(2), stats.recv()).await {
            last.insert(s.msg.node.clone(), s.msg);
        }
    }
    for n in ["wake-sim", "actuator-bridge", "policy-server"] {
        let s = last.get(n).unwrap_or_else(|| panic!("stats of {n}: {last:?}"));
        assert_eq!(s.deadline_misses, 0, "{n}: {s:?}");
    }
    assert!(sp_count >= total - 1, "a setpoint per tick: {sp_count}");
    server_task.abort();
    eprintln!("{}", serde_json::json!({"closed_loop_ticks": total}));
    bus.close(Duration::from_secs(2)).await.unwrap();
}
