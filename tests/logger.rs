//! The logger as a real process in a real graph: 60 s of rig time (lockstep) recorded and
//! read back complete, by this project's reader and by the Python `mcap` package; the JSON
//! export validates against its schemas; SIGKILL loses at most the last second.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use nix::sys::signal::Signal;
use react_messages::*;
use support::*;

const TICKS: u64 = 6_000; // 60 s of rig time

/// The graphs of this file take turns: the lockstep one runs flat out, and the real-time
/// ones measure "loses at most the last second" and "the loop runs on in time".
static ONE_GRAPH_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn manifest(dir: &Path, ep: &str, clock: &str, max_ticks: u64) -> std::path::PathBuf {
    let text = format!(
        r#"
name = "logger-test"
[bus]
connect = ["{ep}"]
zenoh_config = {zc:?}
router = {{ host = "local" }}
[supervisor]
grace_ms = 10000
[hosts.local]
[[node]]
name = "logger"
bin = "react-logger"
[node.config]
dir = {runs:?}
run = "test-run"
flush_ms = 200
[[node]]
name = "policy-server"
bin = "react-policy-server"
[node.config]
rig = "lg0"
controller = "proportional"
[[node]]
name = "actuator-bridge"
bin = "react-actuator-bridge"
[node.config]
rig = "lg0"
deadline_ms = 5000
source_timeout_ms = 600000
envelope = {{ neutral_within_ms = 0 }}
[[node]]
name = "wake-sim"
bin = "react-wake-sim"
required = false
[node.config]
rig = "lg0"
clock = "{clock}"
seed = 3
max_ticks = {max_ticks}
lockstep_timeout_ms = 10000
start_after = ["logger", "policy-server", "actuator-bridge"]
"#,
        zc = repo_root().join("deploy/zenoh-local.json5").display().to_string(),
        runs = dir.join("runs").display().to_string(),
    );
    write_manifest(dir, &text)
}

fn python_read(path: &Path, validate: bool) -> serde_json::Value {
    let mut cmd = Command::new(python());
    cmd.arg(repo_root().join("tests/python/read_mcap.py")).arg(path);
    if validate {
        cmd.arg("--validate");
    }
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn sixty_seconds_of_rig_time_are_recorded_complete_and_readable_by_other_tools() {
    let _turn = ONE_GRAPH_AT_A_TIME.blocking_lock();
    let dir = tempfile::tempdir().unwrap();
    let ep = free_endpoint();
    let m = manifest(dir.path(), &ep, "lockstep", TICKS);
    let mut up = Proc::spawn(Command::new(react_bin()).current_dir(dir.path()).arg("up").arg(&m));
    up.wait_for_line("recording", Duration::from_secs(60));
    // The simulator stops after its ticks; then the graph is stopped cleanly.
    up.wait_for_line("wake simulator stopped", Duration::from_secs(180));
    std::thread::sleep(Duration::from_millis(1500));
    up.signal(Signal::SIGINT);
    assert!(up.wait_exit(Duration::from_secs(60)).success(), "{}", up.output());
    let line = up.wait_for_line("recording closed", Duration::from_secs(1));
    assert!(line.contains("dropped=0"), "{line}");

    let run = dir.path().join("runs/test-run");
    let c = react_recording::read_run(&run).unwrap();
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
    let rig = RigName::new("lg0").unwrap();
    let (frames, bad_f) = c.typed::<SensorFrame>(&topics::sensors(&rig));
    let (cmds, bad_c) = c.typed::<FlapCommand>(&topics::cmd(&rig));
    let (sps, bad_s) = c.typed::<FlapSetpoint>(&topics::setpoint(&rig));
    assert_eq!((bad_f, bad_c, bad_s), (0, 0, 0), "everything decodes");
    let complete = |what: &str, seqs: Vec<u64>| {
        let missing: Vec<u64> = (1..=TICKS).filter(|s| !seqs.contains(s)).take(10).collect();
        assert!(
            missing.is_empty() && seqs.len() as u64 == TICKS,
            "{what}: {} recorded, missing {missing:?}",
            seqs.len()
        );
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{what} in order");
    };
    complete("frames", frames.iter().map(|f| f.seq).collect());
    complete("commands", cmds.iter().map(|f| f.seq).collect());
    complete("setpoints", sps.iter().map(|f| f.seq).collect());
    // Counts match the publishers' own final stats (recorded too).
    let (stats, _) = c.typed::<NodeStats>("react/stats/policy-server");
    let last = stats.iter().max_by_key(|s| s.t_ns).unwrap();
    assert_eq!(last.received, TICKS, "the policy server saw every frame");
    // Metadata: the run, the manifest it was started from, the simulator's seed.
    assert_eq!(c.metadata("run").unwrap()["run"], "test-run");
    assert!(c.metadata("deploy_manifest").unwrap()["toml"].contains("logger-test"));
    assert!(c.messages.windows(2).all(|w| w[0].log_time <= w[1].log_time + 50_000_000), "in receive order");

    // An independent reader agrees.
    let file = react_recording::segments(&run).unwrap().remove(0);
    let py = python_read(&file, false);
    assert_eq!(py["counts"][topics::sensors(&rig)], TICKS);
    assert_eq!(py["counts"][topics::cmd(&rig)], TICKS);
    assert_eq!(py["encodings"], serde_json::json!(["msgpack"]));
    assert!(py["metadata"].as_array().unwrap().iter().any(|m| m == "deploy_manifest"));

    // `react info` and the JSON export, validated by Python's jsonschema.
    let info = Command::new(react_bin()).args(["info", "--json"]).arg(&run).output().unwrap();
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert!(info["topics"]
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["topic"] == topics::setpoint(&rig) && t["count"] == TICKS));
    let out = dir.path().join("export.json.mcap");
    let st = Command::new(react_bin()).args(["export", "-o"]).arg(&out).arg(&run).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let py = python_read(&out, true);
    assert_eq!(py["encodings"], serde_json::json!(["json"]));
    assert_eq!(py["invalid"], 0, "every exported message validates against its schema");
    assert!(py["checked"].as_u64().unwrap() >= 3 * TICKS);
    for s in ["SensorFrame", "FlapCommand", "FlapSetpoint", "NodeStats"] {
        assert!(py["schemas"].as_array().unwrap().iter().any(|x| x == s), "{s}");
    }
}

#[test]
fn a_killed_logger_loses_at_most_the_last_second() {
    let _turn = ONE_GRAPH_AT_A_TIME.blocking_lock();
    let dir = tempfile::tempdir().unwrap();
    let ep = free_endpoint();
    // Real time: wall clock and rig time agree, so "the last second" is 100 ticks.
    let m = manifest(dir.path(), &ep, "realtime", 0);
    let mut up = Proc::spawn(Command::new(react_bin()).current_dir(dir.path()).arg("up").arg(&m));
    up.wait_for_line("recording", Duration::from_secs(60));
    up.wait_for_line("policy server ready", Duration::from_secs(60));
    std::thread::sleep(Duration::from_secs(4));
    // SIGKILL the logger alone, then note how far the simulator had got.
    let pid_line = Command::new("pgrep").args(["-f", "react-logger"]).output().unwrap();
    let pids: Vec<i32> =
        String::from_utf8_lossy(&pid_line.stdout).lines().filter_map(|l| l.trim().parse().ok()).collect();
    let mine: Vec<i32> = pids
        .into_iter()
        .filter(|p| std::fs::read_to_string(format!("/proc/{p}/environ")).map(|e| e.contains(&ep)).unwrap_or(false))
        .collect();
    assert_eq!(mine.len(), 1, "one logger in this graph");
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(mine[0]), Signal::SIGKILL).unwrap();
    let killed_at = now_ns();
    std::thread::sleep(Duration::from_millis(300));
    up.signal(Signal::SIGINT);
    let _ = up.wait_exit(Duration::from_secs(60));

    let run = dir.path().join("runs/test-run");
    let c = react_recording::read_run(&run).unwrap();
    let rig = RigName::new("lg0").unwrap();
    let (frames, bad) = c.typed::<SensorFrame>(&topics::sensors(&rig));
    assert_eq!(bad, 0);
    assert!(frames.len() > 200, "frames recovered: {}", frames.len());
    let last = frames.last().unwrap().t_ns;
    let lost_ms = (killed_at.saturating_sub(last)) as f64 / 1e6;
    eprintln!(
        "{}",
        serde_json::json!({"kill9_recovered_frames": frames.len(), "lost_ms": lost_ms, "warnings": c.warnings})
    );
    assert!(lost_ms <= 1000.0, "lost {lost_ms} ms before the kill");
    assert!(frames.windows(2).all(|w| w[1].seq == w[0].seq + 1), "no hole in what was recovered");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_triggered_piv_burst_arrives_from_the_simulator_and_is_recorded() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let ep = free_endpoint();
    let text = format!(
        r#"
name = "piv-test"
[bus]
connect = ["{ep}"]
zenoh_config = {zc:?}
router = {{ host = "local" }}
[hosts.local]
[[node]]
name = "logger"
bin = "react-logger"
[node.config]
dir = {runs:?}
run = "piv-run"
[[node]]
name = "piv-trigger"
bin = "react-piv-trigger"
[node.config]
rig = "pv0"
[[node]]
name = "wake-sim"
bin = "react-wake-sim"
[node.config]
rig = "pv0"
clock = "realtime"
start_after = ["logger", "piv-trigger"]
"#,
        zc = repo_root().join("deploy/zenoh-local.json5").display().to_string(),
        runs = dir.path().join("runs").display().to_string(),
    );
    let m = write_manifest(dir.path(), &text);
    let mut up = Proc::spawn(Command::new(react_bin()).current_dir(dir.path()).arg("up").arg(&m));
    up.wait_for_line("wake simulator ready", Duration::from_secs(60));
    let bus = react_runtime::Bus::open(&react_runtime::BusArgs {
        mode: Some(react_runtime::Mode::Client),
        connect: vec![ep.clone()],
        ..Default::default()
    })
    .await
    .unwrap();
    let rig = RigName::new("pv0").unwrap();
    let cmd = bus.publisher::<PivCommand>(&topics::piv_command(&rig)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    cmd.put(&PivCommand { t_ns: now_ns(), frames: 10, rate_hz: 15.0, bursts: 1, interval_s: 0.0 }).await.unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    bus.close(Duration::from_secs(2)).await.unwrap();
    up.signal(Signal::SIGINT);
    assert!(tokio::task::spawn_blocking(move || up.wait_exit(Duration::from_secs(60)).success()).await.unwrap());

    let c = react_recording::read_run(&dir.path().join("runs/piv-run")).unwrap();
    let (triggers, _) = c.typed::<PivTrigger>(&topics::piv_trigger(&rig));
    let (frames, bad) = c.typed::<PivFrame>(&topics::piv_frame(&rig));
    assert_eq!(triggers.len(), 1, "one burst triggered");
    assert_eq!((frames.len(), bad), (10, 0), "the whole burst recorded");
    let t = &triggers[0];
    assert!(frames.iter().all(|f| f.burst == t.burst && f.seq >= t.seq && f.seq <= t.seq + 70));
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), (0..10).collect::<Vec<_>>());
}

/// A tmpfs of `bytes` mounted on `path` for the test's lifetime (root only).
struct TinyDisk(std::path::PathBuf);

impl TinyDisk {
    fn mount(path: &Path, bytes: u64) -> Result<TinyDisk, String> {
        std::fs::create_dir_all(path).map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(path)
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        Ok(TinyDisk(path.to_path_buf()))
    }
}

impl Drop for TinyDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_stops_the_recording_loudly_and_the_loop_runs_on() {
    let _turn = ONE_GRAPH_AT_A_TIME.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let disk = match TinyDisk::mount(&dir.path().join("runs"), 96 * 1024) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("SKIPPED a_full_disk_stops_the_recording_loudly_and_the_loop_runs_on: cannot mount a tmpfs ({e}); needs root");
            return;
        }
    };
    let ep = free_endpoint();
    let m = manifest(dir.path(), &ep, "realtime", 0);
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace("bin = \"react-logger\"\n", "bin = \"react-logger\"\nrequired = false\nrestart = \"never\"\n");
    std::fs::write(&m, text).unwrap();
    let mut up = Proc::spawn(Command::new(react_bin()).current_dir(dir.path()).arg("up").arg(&m));
    up.wait_for_line("policy server ready", Duration::from_secs(60));
    let line = up.wait_for_line("RECORDING STOPPED", Duration::from_secs(60));
    assert!(line.contains("No space left") || line.contains("os error 28"), "{line}");
    // The loop is not the logger's: setpoints keep coming, answered in time.
    let bus = react_runtime::Bus::open(&react_runtime::BusArgs {
        mode: Some(react_runtime::Mode::Client),
        connect: vec![ep.clone()],
        ..Default::default()
    })
    .await
    .unwrap();
    let rig = RigName::new("lg0").unwrap();
    let mut sp = bus.subscribe::<FlapSetpoint>(&topics::setpoint(&rig)).await.unwrap();
    let (mut n, mut ok) = (0, 0);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        if let Ok(Some(s)) = tokio::time::timeout(Duration::from_secs(1), sp.recv()).await {
            n += 1;
            ok += u32::from(s.msg.reason != SetpointReason::Stale);
        }
    }
    // check-rig's real-time bar is ≤ 1 % stale; 2 % here leaves room for the logger's exit.
    assert!(n >= 180 && ok * 50 >= n * 49, "after the disk filled: {n} setpoints in 2 s, {ok} in time");
    bus.close(Duration::from_secs(2)).await.unwrap();
    up.signal(Signal::SIGINT);
    let _ = up.wait_exit(Duration::from_secs(60));
    // What was flushed before the disk filled is readable.
    let c = react_recording::read_run(&dir.path().join("runs/test-run")).unwrap();
    let (frames, bad) = c.typed::<SensorFrame>(&topics::sensors(&rig));
    eprintln!("{}", serde_json::json!({"full_disk_recovered_frames": frames.len(), "warnings": c.warnings.len()}));
    assert_eq!(bad, 0);
    assert!(frames.len() > 50, "frames before the fault: {}", frames.len());
    assert!(frames.windows(2).all(|w| w[1].seq == w[0].seq + 1), "no hole in what was recorded");
    drop(disk);
}
