//! The tunnel path over real UDP on loopback: PXI → sensor-bridge → policy server →
//! actuator-bridge → PXI, with the test as the PXI (10 000 ticks, one action datagram per
//! observation, the lab's mapping), and with the simulator's PXI emulation from the
//! shipped deploy/tunnel-loopback.toml (`react check-rig` passes; the frames equal the bus
//! simulator's for the same seed).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use react_messages::pxi::{decode_action, encode_observation, OutputMap, OBS_BYTES, OBS_DOUBLES};
use react_messages::*;
use react_runtime::{Bus, BusArgs, Mode, SubscribeOptions};
use support::*;
use tokio::net::UdpSocket;

/// Even a rehearsal's bar (a command for 95 % of the frames) wants a machine that runs one
/// rig, not three graphs of processes on two cores at once: the tests of this file take
/// turns.
static ONE_GRAPH_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn free_udp() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// `react check-rig --no-timing` on `manifest` for 3 s windows until one passes every
/// check (at most three); returns that run, or the last. A test host is not the rig PC:
/// on a loaded two-core CI runner with debug builds the loop's p99 was 13-17 ms and 2 % of
/// the ticks stale, so the real-time rows are shown, not judged (`react bench tunnel`
/// measures them), and one stall of the VM can still cost a window. Failed windows are
/// printed.
fn check_rig(manifest: &Path, endpoint: &str, extra: &[&str]) -> std::process::Output {
    const WINDOWS: usize = 3;
    let mut window = 1;
    loop {
        let out = Command::new(react_bin())
            .arg("check-rig")
            .arg(manifest)
            .args(["--endpoint", endpoint, "--seconds", "3", "--no-timing"])
            .args(extra)
            .output()
            .unwrap();
        if out.status.success() || window == WINDOWS {
            return out;
        }
        eprintln!("check-rig window {window} of {WINDOWS} failed:\n{}", String::from_utf8_lossy(&out.stdout));
        window += 1;
    }
}

/// An observation whose spanwise skew varies slowly, so the proportional controller's
/// commands sweep the range.
fn observation(k: u64) -> [u8; OBS_BYTES] {
    let skew = (k as f64 * 0.013).sin() * 0.8;
    let ch: [f64; OBS_DOUBLES] = std::array::from_fn(|i| match i {
        0..=63 => -40.0 * (1.0 + skew * ((i % 8) as f64 / 7.0 - 0.5)),
        71 => -1.4,
        74 | 75 => 0.1,
        78 | 79 => 24.0,
        _ => 0.0,
    });
    let mut b = [0u8; OBS_BYTES];
    encode_observation(&ch, &mut b);
    b
}

async fn recv_action(pxi: &UdpSocket, timeout: Duration) -> Option<[f64; 4]> {
    let mut buf = [0u8; 64];
    match tokio::time::timeout(timeout, pxi.recv(&mut buf)).await {
        Ok(Ok(n)) => Some(decode_action(&buf[..n]).expect("a valid action datagram")),
        _ => None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_thousand_ticks_through_the_tunnel_path_one_mapped_action_per_observation() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    const TICKS: u64 = 10_000;
    let ep = free_endpoint();
    let bus = router(&ep).await;
    let rig = RigName::new("tp0").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let pxi = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let pxi_addr = pxi.local_addr().unwrap();
    let obs_port = free_udp();
    // Read after the run: room for all of them.
    let opts = SubscribeOptions { capacity: 2 * TICKS as usize };
    let mut setpoints = bus.subscribe_with::<FlapSetpoint>(&topics::setpoint(&rig), opts).await.unwrap();

    let _server = node(
        "react-policy-server",
        "policy-server",
        dir.path(),
        &ep,
        "rig = \"tp0\"\ncontroller = \"proportional\"\n[baselines.proportional]\ngain = 40.0\n",
    );
    let _bridge = node(
        "react-actuator-bridge",
        "actuator-bridge",
        dir.path(),
        &ep,
        &format!(
            "rig = \"tp0\"\nbackend = \"pxi-udp\"\ndeadline_ms = 2000\nsource_timeout_ms = 60000\n[pxi]\npxi_addr = \"{pxi_addr}\"\nbind_addr = \"127.0.0.1:0\"\n[envelope]\nneutral_within_ms = 0\n"
        ),
    );
    let mut sensor = node(
        "react-sensor-bridge",
        "sensor-bridge",
        dir.path(),
        &ep,
        &format!("rig = \"tp0\"\nbind_addr = \"127.0.0.1:{obs_port}\"\nallow_from = [\"{pxi_addr}\"]\n"),
    );
    sensor.wait_for_line("sensor bridge listening", Duration::from_secs(60));
    for n in ["policy-server", "actuator-bridge", "sensor-bridge"] {
        bus.wait_for_node(n, Duration::from_secs(60)).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    // The actuator bridge drives neutral at start-up, before any tick, and repeats it at
    // the tick rate until a source runs.
    for _ in 0..3 {
        assert_eq!(recv_action(&pxi, Duration::from_secs(5)).await, Some([-2.5, -2.5, 0.0, 0.0]));
    }

    // The PXI's cycle: send the observation, wait for the action, next tick.
    let obs_to = format!("127.0.0.1:{obs_port}");
    let mut outputs = Vec::with_capacity(TICKS as usize);
    let mut latency_us = Vec::with_capacity(TICKS as usize);
    for k in 1..=TICKS {
        let t0 = std::time::Instant::now();
        pxi.send_to(&observation(k), &obs_to).await.unwrap();
        let mut out =
            recv_action(&pxi, Duration::from_secs(5)).await.unwrap_or_else(|| panic!("no action for tick {k}"));
        latency_us.push(t0.elapsed().as_secs_f64() * 1e6);
        if k == 1 {
            // Neutral repeats sent before the first frame arrived may still be in flight:
            // tick 1's action is the last datagram before the bridge falls silent (it
            // sends nothing more until the next observation).
            while let Some(later) = recv_action(&pxi, Duration::from_millis(100)).await {
                out = later;
            }
        }
        outputs.push(out);
    }
    // Exactly one datagram per observation: nothing else arrives.
    assert_eq!(recv_action(&pxi, Duration::from_millis(300)).await, None, "an extra action datagram");

    // The setpoint topic is the bridge's telemetry, published with Drop congestion like
    // every real-time type: a stalled host may drop some on this tap (the PXI got every
    // action above). Read until it falls silent; most must arrive, each must match.
    let mut by_seq: BTreeMap<u64, FlapSetpoint> = BTreeMap::new();
    while (by_seq.len() as u64) < TICKS {
        match tokio::time::timeout(Duration::from_secs(3), setpoints.recv()).await {
            Ok(Some(s)) => by_seq.insert(s.msg.seq, s.msg),
            _ => break,
        };
    }
    assert!(by_seq.len() as f64 >= 0.99 * TICKS as f64, "setpoints on the tap: {} of {TICKS}", by_seq.len());
    let map = OutputMap::default();
    let mut moved = 0;
    for (k, out) in outputs.iter().enumerate() {
        let Some(sp) = by_seq.get(&(k as u64 + 1)) else { continue };
        assert_eq!(sp.reason, SetpointReason::Ok, "tick {}: {sp:?}", k + 1);
        assert_eq!(*out, map.to_outputs(sp.action), "tick {}: lab mapping of {:?}", k + 1, sp.action);
        moved += usize::from(sp.action[0].abs() > 0.3);
    }
    assert!(moved > 1000, "the controller actually moved the flaps ({moved} ticks beyond 0.3)");
    latency_us.sort_by(f64::total_cmp);
    let q = |p: f64| latency_us[((latency_us.len() - 1) as f64 * p) as usize];
    eprintln!(
        "{}",
        serde_json::json!({"tunnel_loop_ticks": TICKS, "setpoints_on_tap": by_seq.len(), "obs_to_action_p50_us": q(0.5), "p99_us": q(0.99), "max_us": q(1.0)})
    );
    bus.close(Duration::from_secs(2)).await.unwrap();
}

/// The shipped loopback manifest with its fixed ports moved to free ones (tests run in
/// parallel) and the neutral controller (so the flaps rest and the frames are comparable).
fn loopback_manifest(dir: &Path) -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo_root().join("deploy/tunnel-loopback.toml")).unwrap();
    let text = text
        .replace("16388", &free_udp().to_string())
        .replace("16385", &free_udp().to_string())
        .replace("controller = \"proportional\"", "controller = \"neutral\"")
        .replace(
            "zenoh_config = \"zenoh-local.json5\"",
            &format!("zenoh_config = {:?}", repo_root().join("deploy/zenoh-local.json5").display().to_string()),
        );
    let p = dir.join("tunnel-loopback.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_emulated_pxi_passes_check_rig_and_gives_the_bus_simulators_frames() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let manifest = loopback_manifest(dir.path());
    let ep = free_endpoint();
    let mut up = Proc::spawn(
        Command::new(react_bin()).current_dir(dir.path()).arg("up").arg(&manifest).args(["--endpoint", &ep]),
    );
    up.wait_for_line("policy server ready", Duration::from_secs(60));
    let bus = Bus::open(&BusArgs { mode: Some(Mode::Client), connect: vec![ep.clone()], ..Default::default() })
        .await
        .unwrap();
    let rig = RigName::new("t2").unwrap();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let mut pxi_stats = bus.subscribe::<NodeStats>("react/stats/emulated-pxi").await.unwrap();
    let mut via_pxi = Vec::new();
    while via_pxi.len() < 400 {
        let f =
            tokio::time::timeout(Duration::from_secs(10), frames.recv()).await.expect("frames via the PXI").unwrap();
        via_pxi.push(f.msg);
    }
    let check = check_rig(&manifest, &ep, &[]);
    let table = String::from_utf8_lossy(&check.stdout);
    assert!(
        check.status.success(),
        "check-rig failed on the emulated tunnel:\n{table}\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    assert!(table.contains("all checks passed"));
    // The emulated PXI's own counters: every observation it sent was answered by one valid
    // action datagram (the lab mapping inverted to a command in [-1, 1]), none refused.
    let mut last = None;
    while let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(1500), pxi_stats.recv()).await {
        last = Some(s.msg);
        if last.as_ref().is_some_and(|s: &NodeStats| s.uptime_s > 4.0) {
            break;
        }
    }
    let st = last.expect("stats of the emulated PXI");
    // `published` also counts its 1 Hz stats messages.
    let observations = st.published.saturating_sub(st.uptime_s.ceil() as u64 + 1);
    eprintln!("{}", serde_json::json!({"emulated_pxi_observations": observations, "actions": st.received}));
    assert_eq!(st.decode_errors, 0, "no invalid action datagram: {st:?}");
    assert!(st.received as f64 >= 0.98 * observations as f64, "one action per observation: {st:?}");
    assert!(st.received <= st.published + 2, "never more actions than observations (+ start/stop neutral): {st:?}");
    up.signal(nix::sys::signal::Signal::SIGINT);
    let st = up.wait_exit(Duration::from_secs(30));
    assert!(st.success(), "{}", up.output());
    bus.close(Duration::from_secs(2)).await.unwrap();

    // The simulator on the bus, same seed, flaps at rest, in lockstep.
    let ep2 = free_endpoint();
    let bus2 = router(&ep2).await;
    let rig2 = RigName::new("t2b").unwrap();
    let mut frames2 = bus2.subscribe::<SensorFrame>(&topics::sensors(&rig2)).await.unwrap();
    let sp = bus2.publisher::<FlapSetpoint>(&topics::setpoint(&rig2)).await.unwrap();
    let _sim = node(
        "react-wake-sim",
        "wake-sim",
        dir.path(),
        &ep2,
        "rig = \"t2b\"\nclock = \"lockstep\"\nseed = 1\nmax_ticks = 600\n",
    );
    let mut via_bus = Vec::new();
    while via_bus.len() < 600 {
        let f = tokio::time::timeout(Duration::from_secs(20), frames2.recv()).await.expect("bus frames").unwrap().msg;
        let s = FlapSetpoint {
            seq: f.seq,
            t_ns: now_ns(),
            action: [0.0; 2],
            angle_rad: [0.0; 2],
            limited: false,
            reason: SetpointReason::Ok,
        };
        sp.put(&s).await.unwrap();
        via_bus.push(f);
    }
    // The sensor bridge numbers what it receives: find the PXI's first datagram in the bus
    // run (one sent before the bridge bound its port would be lost), then frame by frame.
    let same = |a: &SensorFrame, b: &SensorFrame| {
        a.pressure_pa == b.pressure_pa
            && a.drag_n == b.drag_n
            && a.flap_power_w == b.flap_power_w
            && a.flap_voltage_v == b.flap_voltage_v
    };
    let offset = (0..200).find(|&o| same(&via_pxi[0], &via_bus[o])).expect("the PXI frames appear in the bus run");
    for (k, f) in via_pxi.iter().enumerate().take(300) {
        assert!(same(f, &via_bus[k + offset]), "frame {k} (bus seq {}) differs", via_bus[k + offset].seq);
        assert_eq!((f.u_inf_mps, f.rho_kgm3, f.nu_m2s), (15.0, 1.225, 1.5e-5));
    }
    eprintln!("{}", serde_json::json!({"pxi_vs_bus_frames_equal": 300, "offset": offset}));
    bus2.close(Duration::from_secs(2)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn check_rig_passes_on_the_simulated_tunnel() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    let ep = free_endpoint();
    let dir = tempfile::tempdir().unwrap();
    let mut up = Proc::spawn(
        Command::new(react_bin())
            .current_dir(dir.path())
            .arg("up")
            .arg(repo_root().join("deploy/sim.toml"))
            .args(["--endpoint", &ep]),
    );
    up.wait_for_line("policy server ready", Duration::from_secs(60));
    tokio::time::sleep(Duration::from_millis(500)).await;
    let check = check_rig(&repo_root().join("deploy/sim.toml"), &ep, &["--json"]);
    let text = String::from_utf8_lossy(&check.stdout);
    let rows: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(rows.len() >= 15, "{text}");
    assert!(rows.iter().any(|r| r["check"] == "PIV instrument answers"), "sim.toml runs a PIV trigger: {text}");
    let shown_only = ["commands in time (not stale)", "frame → setpoint latency"];
    for r in &rows {
        let expected = if shown_only.contains(&r["check"].as_str().unwrap()) { "skip" } else { "pass" };
        assert_eq!(r["result"], expected, "real time: every other row applies and passes: {r}");
    }
    assert!(check.status.success());
    up.signal(nix::sys::signal::Signal::SIGINT);
    assert!(up.wait_exit(Duration::from_secs(30)).success());
}

/// `react bench tunnel` ends and times answers (it hung for good once the bridge began
/// repeating neutral while its source is lost: its drain waited for a silence that never
/// came). Figures are the bench's business; this only needs it to finish and measure.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tunnel_bench_ends_and_times_its_answers() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    let _ = workspace_bin("react-actuator-bridge");
    let _ = workspace_bin("react-process");
    let mut bench = Proc::spawn(Command::new(react_bin()).args(["bench", "tunnel", "--ticks", "200", "--rounds", "1"]));
    // Three processes, then the same nodes as one process group.
    for layout in ["processes", "group"] {
        let line = bench.wait_for_line(&format!("\"layout\":\"{layout}\""), Duration::from_secs(120));
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        let missing = v["answers_missing_within_tick"].as_u64().unwrap();
        assert!(missing < 200 && v["p50_us"].as_f64().unwrap() > 0.0, "{line}");
    }
    let line = bench.wait_for_line("tunnel_loop_group_vs_processes", Duration::from_secs(30));
    assert!(bench.wait_exit(Duration::from_secs(30)).success(), "{}", bench.output());
    let v: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert!(v["p50_group_over_processes"].as_f64().is_some_and(|r| r.is_finite() && r > 0.0), "{line}");
}
