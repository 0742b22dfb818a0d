//! The simulator node as a real process over zenoh: lockstep against a scripted
//! responder for 10 000 ticks with no miss, and real time for 5 s with measured jitter.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::Duration;

use react_messages::*;
use support::*;

fn sim(dir: &std::path::Path, ep: &str, config: &str) -> Proc {
    let cfg = dir.join("sim.toml");
    std::fs::write(&cfg, config).unwrap();
    Proc::spawn(Command::new(workspace_bin("react-wake-sim")).arg("--node-config").arg(&cfg).args([
        "--connect",
        ep,
        "--node-name",
        "wake-sim",
    ]))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_runs_10000_ticks_against_a_scripted_responder_without_a_miss() {
    let ep = free_endpoint();
    let bus = router(&ep).await;
    let rig = RigName::new("ls0").unwrap();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let mut stats = bus.subscribe::<NodeStats>(&topics::stats_all()).await.unwrap();
    let setpoints = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig)).await.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut node =
        sim(dir.path(), &ep, "rig = \"ls0\"\nclock = \"lockstep\"\nmax_ticks = 10000\nlockstep_timeout_ms = 5000\n");

    let mut expected = 1;
    while expected <= 10_000 {
        let f =
            tokio::time::timeout(Duration::from_secs(30), frames.recv()).await.expect("frame within 30 s").unwrap().msg;
        assert_eq!(f.seq, expected, "frames in order, none lost");
        // A scripted slow antisymmetric sweep.
        let a = (f.seq as f32 * 0.01).sin() * 0.3;
        let sp = FlapSetpoint {
            seq: f.seq,
            t_ns: now_ns(),
            action: [-a, a],
            angle_rad: [0.0; 2],
            limited: false,
            reason: SetpointReason::Ok,
        };
        setpoints.put(&sp).await.unwrap();
        expected += 1;
    }
    let status = tokio::task::spawn_blocking(move || {
        let s = node.wait_exit(Duration::from_secs(30));
        (s, node.output())
    })
    .await
    .unwrap();
    assert!(status.0.success(), "{}", status.1);
    // The node's final stats: no missed tick, nothing refused.
    let final_stats = loop {
        let s = tokio::time::timeout(Duration::from_secs(10), stats.recv()).await.expect("final stats").unwrap().msg;
        if s.node == "wake-sim" && s.published >= 10_000 {
            break s;
        }
    };
    assert_eq!(final_stats.deadline_misses, 0, "{final_stats:?}");
    assert_eq!(final_stats.rejected, 0);
    // The answer to the last frame may or may not be read before the node stops.
    assert!(final_stats.received >= 9_999, "every answer that had a next tick was received: {final_stats:?}");
    bus.close(Duration::from_secs(2)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn realtime_ticks_at_100_hz_for_5_s() {
    let ep = free_endpoint();
    let bus = router(&ep).await;
    let rig = RigName::new("rt0").unwrap();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut node = sim(dir.path(), &ep, "rig = \"rt0\"\nclock = \"realtime\"\nmax_ticks = 500\n");
    let mut got: Vec<SensorFrame> = Vec::new();
    while got.len() < 500 {
        match tokio::time::timeout(Duration::from_secs(20), frames.recv()).await {
            Ok(Some(f)) => got.push(f.msg),
            _ => break,
        }
    }
    let _ = tokio::task::spawn_blocking(move || node.wait_exit(Duration::from_secs(20))).await;
    // The first frames may precede the subscription's arrival at the node; after that,
    // every tick arrives in order.
    assert!(got.len() >= 450, "frames received: {}", got.len());
    assert!(got.windows(2).all(|w| w[1].seq == w[0].seq + 1), "consecutive seqs");
    let periods: Vec<f64> = got.windows(2).map(|w| (w[1].t_ns - w[0].t_ns) as f64 / 1e6).collect();
    let mean = periods.iter().sum::<f64>() / periods.len() as f64;
    let mut dev: Vec<f64> = periods.iter().map(|p| (p - 10.0).abs()).collect();
    dev.sort_by(f64::total_cmp);
    let p99 = dev[(dev.len() - 1) * 99 / 100];
    let max = dev[dev.len() - 1];
    eprintln!(
        "{}",
        serde_json::json!({"realtime_ticks": got.len(), "mean_period_ms": mean, "jitter_p99_ms": p99, "jitter_max_ms": max})
    );
    // Absolute deadlines: the mean period is 10 ms whatever the jitter.
    assert!((mean - 10.0).abs() < 0.5, "mean period {mean} ms");
    bus.close(Duration::from_secs(2)).await.unwrap();
}
