//! A process group under `react up`: one rig's simulator, policy server and actuator
//! bridge as tasks of one `react-process`. The policy server panics by drill, twice: the
//! rest of the process and the graph stay up, the bridge's watchdog takes the flaps to
//! neutral within its hold-and-ramp, the server is restarted once by its policy and then
//! fails for good, and the flaps stay neutral while the simulator keeps ticking.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::{Duration, Instant};

use react_messages::{topics, FlapSetpoint, RigName, SensorFrame};
use support::*;

const DRILL_MS: u64 = 4_000;

fn manifest(ep: &str) -> String {
    format!(
        r#"
name = "group-test"
[bus]
connect = ["{ep}"]
[supervisor]
grace_ms = 5000

[[node]]
name = "wake-sim"
bin = "react-wake-sim"
process = "loop"
config = {{ rig = "pg0", seed = 4 }}

[[node]]
name = "policy-server"
bin = "react-policy-server"
process = "loop"
required = false
restart = "on-failure"
max_restarts = 1
backoff_ms = 1000
[node.config]
rig = "pg0"
controller = "proportional"
baselines = {{ proportional = {{ gain = 0.0, offset = 0.5 }} }}
[node.drill]
panic_after_ms = {DRILL_MS}

[[node]]
name = "actuator-bridge"
bin = "react-actuator-bridge"
process = "loop"
config = {{ rig = "pg0", backend = "bus" }}
"#
    )
}

/// What the flaps did, in order: runs of (fresh at the server's 0.5 | held or ramped |
/// neutral without a command), with their lengths.
fn runs(setpoints: &[FlapSetpoint]) -> Vec<(&'static str, usize)> {
    let mut out: Vec<(&'static str, usize)> = Vec::new();
    for s in setpoints {
        let kind = match (s.reason.fresh(), s.action.iter().all(|a| a.abs() < 1e-6)) {
            (true, _) if s.action.iter().all(|a| (a - 0.5).abs() < 1e-3) => "commanded",
            (true, _) => "other",
            (false, true) => "neutral",
            (false, false) => "held",
        };
        match out.last_mut() {
            Some((k, n)) if *k == kind => *n += 1,
            _ => out.push((kind, 1)),
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_member_that_panics_leaves_the_rest_of_its_process_and_the_flaps_safe() {
    let ep = free_endpoint();
    let bus = router(&ep).await;
    let rig = RigName::new("pg0").unwrap();
    let mut setpoints = bus.subscribe::<FlapSetpoint>(&topics::setpoint(&rig)).await.unwrap();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let m = write_manifest(dir.path(), &manifest(&ep));
    let mut graph =
        Proc::spawn(Command::new(react_bin()).arg("up").arg(&m).current_dir(dir.path()).env("RUST_LOG", "info"));
    for n in ["wake-sim", "policy-server", "actuator-bridge"] {
        bus.wait_for_node(n, Duration::from_secs(60)).await.unwrap_or_else(|e| panic!("{n}: {e}\n{}", graph.output()));
    }
    // One process holds the three nodes.
    assert_eq!(node_pids("loop", &ep).len(), 1, "{}", graph.output());
    for n in ["wake-sim", "policy-server", "actuator-bridge"] {
        assert!(node_pids(n, &ep).is_empty(), "{n} runs in the group, not alone");
    }

    // Two drills 4 s after each start, 1 s back-off: done by ≈ 9 s; then 3 s of aftermath.
    let t0 = Instant::now();
    let (mut seen, mut late_frames, mut server_gone) = (Vec::new(), 0, false);
    while t0.elapsed() < Duration::from_secs(13) {
        tokio::select! {
            Some(s) = setpoints.recv() => seen.push(s.msg),
            Some(_) = frames.recv() => late_frames += u32::from(t0.elapsed() > Duration::from_secs(11)),
            _ = tokio::time::sleep(Duration::from_millis(500)) => {}
        }
        if t0.elapsed() > Duration::from_secs(11) && !server_gone {
            let alive = bus.alive_nodes(Duration::from_secs(1)).await.unwrap();
            server_gone = !alive.contains(&"policy-server".to_string());
            assert!(
                alive.contains(&"wake-sim".to_string()) && alive.contains(&"actuator-bridge".to_string()),
                "{alive:?}"
            );
        }
    }
    // From the first command on (before it, the bridge holds neutral for want of one).
    let first = seen.iter().position(|s| s.reason.fresh()).expect("a command reached the flaps");
    let r = runs(&seen[first..]);
    let kinds: Vec<&str> = r.iter().map(|(k, _)| *k).filter(|k| *k != "held").collect();
    assert_eq!(
        kinds,
        ["commanded", "neutral", "commanded", "neutral"],
        "commanded, safe after the crash, commanded after the restart, safe for good: {r:?}"
    );
    // From the last command to neutral: the bridge's hold (3 ticks) and ramp (3 ticks).
    let last_commanded = r.iter().rposition(|(k, _)| *k == "commanded").unwrap();
    let to_neutral: usize = r[last_commanded + 1..].iter().take_while(|(k, _)| *k == "held").map(|(_, n)| n).sum();
    assert!(to_neutral <= 6, "neutral within hold and ramp: {to_neutral} ticks ({r:?})");
    assert!(r.last().unwrap().1 > 150, "neutral while the simulator ticks on: {r:?}");
    assert!(late_frames > 100, "the simulator in the same process kept ticking: {late_frames}");
    assert!(server_gone, "the failed server's token is gone");
    assert!(graph.running(), "the graph stays up\n{}", graph.output());
    graph.wait_for_line("optional member failed", Duration::from_secs(10));
    let log = graph.output();
    assert_eq!(log.matches("panicked: fault drill").count(), 2, "the restart and the final failure say why\n{log}");

    graph.signal(nix::sys::signal::Signal::SIGINT);
    let status = graph.wait_exit(Duration::from_secs(20));
    assert!(status.success(), "{status}\n{}", graph.output());
}
