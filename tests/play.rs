//! `react play` and `react record` over zenoh on loopback: a recorded run published back
//! with its keys remapped, byte for byte, in order, paced, the flap commands left out
//! unless allowed; a played run re-driving a policy server with no simulator; an ad-hoc
//! recording of what its keys match minus what it excludes.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use react_messages::*;
use react_recording::{RunWriter, WriterOptions};
use react_runtime::SubscribeOptions;
use support::*;

const TICKS: u64 = 100;

fn t_ns(seq: u64) -> u64 {
    1_000_000_000 + seq * 10_000_000
}

fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, t_ns(seq), 15.0, 1.225, 1.5e-5);
    for (k, p) in f.pressure_pa.iter_mut().enumerate() {
        *p = -30.0 - (seq % 13) as f32 - k as f32 * 0.02;
    }
    f
}

/// 100 ticks of sensors and commands of rig t2, 10 ms apart.
fn record(dir: &Path) -> std::path::PathBuf {
    let mut w = RunWriter::create(dir, "r1", WriterOptions::default()).unwrap();
    for seq in 1..=TICKS {
        let (t, f) = (t_ns(seq), frame(seq));
        w.write("react/t2/sensors", &encode(&f).unwrap(), t, t).unwrap();
        let c = FlapCommand {
            seq,
            t_ns: t,
            action: [0.5, -0.5],
            controller: "p".into(),
            policy_version: 0,
            compute_us: 1.0,
        };
        w.write("react/t2/cmd", &encode(&c).unwrap(), t + 1_000_000, t).unwrap();
    }
    w.finish().unwrap();
    dir.join("r1")
}

/// Plays `run` with `args`; returns the frames and the number of commands heard on rig
/// sim7, how long the player took, and the frames' median inter-arrival time.
async fn play(ep: &str, run: &Path, args: &[&str]) -> (Vec<SensorFrame>, usize, Duration, Duration) {
    let listener = router(ep).await;
    let mut sensors =
        listener.subscribe_with::<SensorFrame>("react/sim7/sensors", SubscribeOptions::default()).await.unwrap();
    let mut cmds = listener.subscribe_with::<FlapCommand>("react/*/cmd", SubscribeOptions::default()).await.unwrap();
    let t0 = Instant::now();
    let mut p = Proc::spawn(
        Command::new(react_bin())
            .arg("play")
            .arg(run)
            .args(["--connect", ep, "--remap", "react/t2=react/sim7", "--json"])
            .args(args),
    );
    assert!(p.wait_exit(Duration::from_secs(60)).success(), "{}", p.output());
    let took = t0.elapsed();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (mut frames, mut arrivals) = (Vec::new(), Vec::new());
    while let Some(r) = sensors.try_recv() {
        frames.push(r.msg);
        arrivals.push(r.recv_ns);
    }
    let mut gaps: Vec<u64> = arrivals.windows(2).map(|w| w[1].saturating_sub(w[0])).collect();
    gaps.sort_unstable();
    let median_gap = Duration::from_nanos(gaps.get(gaps.len() / 2).copied().unwrap_or(0));
    let mut n_cmd = 0;
    while cmds.try_recv().is_some() {
        n_cmd += 1;
    }
    listener.close(Duration::from_secs(1)).await.ok();
    (frames, n_cmd, took, median_gap)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_plays_back_remapped_in_order_paced_and_without_commands() {
    let dir = tempfile::tempdir().unwrap();
    let run = record(dir.path());
    let ep = react_runtime::free_loopback_endpoint().unwrap();
    let (frames, n_cmd, took, gap) = play(&ep, &run, &["--rate", "2"]).await;
    assert_eq!(frames, (1..=TICKS).map(frame).collect::<Vec<_>>(), "every frame as recorded, in order, as rig sim7");
    assert_eq!(n_cmd, 0, "flap commands are not played by default");
    // 99 intervals of 10 ms at twice the pace cannot take less than 0.495 s.
    assert!(took >= Duration::from_millis(495), "played too fast: {took:?}");
    // Recorded 10 ms apart: at twice the pace the typical gap is 5 ms (the median, so a
    // stall of the shared machine does not decide it).
    assert!((4..=7).contains(&gap.as_millis()), "median gap {gap:?} at --rate 2 (recorded: 10 ms)");

    let ep = react_runtime::free_loopback_endpoint().unwrap();
    let (frames, n_cmd, _, _) = play(&ep, &run, &["--rate", "20", "--allow-actuation", "--start", "0.5"]).await;
    let seqs: Vec<u64> = frames.iter().map(|f| f.seq).collect();
    // The first frame is 10 ms into the run: 0.5 s later is frame 51.
    assert_eq!(seqs, (51..=TICKS).collect::<Vec<_>>(), "from 0.5 s into the run");
    assert_eq!(n_cmd, 50, "with --allow-actuation the commands are played too");
}

/// A bus with only a policy server on rig sim7 (proportional), and a subscriber to its
/// commands.
struct ServerGraph {
    ep: String,
    bus: react_runtime::Bus,
    cmds: Option<react_runtime::Subscriber<FlapCommand>>,
    _server: Proc,
}

impl ServerGraph {
    async fn start(dir: &Path) -> Self {
        let ep = react_runtime::free_loopback_endpoint().unwrap();
        let bus = router(&ep).await;
        let cmds = bus.subscribe_with::<FlapCommand>("react/sim7/cmd", SubscribeOptions::default()).await.unwrap();
        let config = "rig = \"sim7\"\ncontroller = \"proportional\"\n";
        let _server = node("react-policy-server", "policy-server", dir, &ep, config);
        bus.wait_for_node("policy-server", Duration::from_secs(60)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        Self { ep, bus, cmds: Some(cmds), _server }
    }

    /// `react play run` onto this bus as rig sim7, with `args`.
    fn player(&self, run: &Path, args: &[&str]) -> Proc {
        let mut c = Command::new(react_bin());
        c.arg("play").arg(run).args(["--connect", &self.ep, "--remap", "react/t2=react/sim7"]).args(args);
        Proc::spawn(&mut c)
    }
}

/// A recorded run re-drives a policy server with no simulator on the bus: it answers the
/// played frames as live ones. (A loaded host may make it skip to the newest frame, so
/// 95 of 100 are required; every answer must be to a played frame, in order.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_played_run_drives_a_policy_server_that_answers_its_frames() {
    let dir = tempfile::tempdir().unwrap();
    let run = record(dir.path());
    let mut g = ServerGraph::start(dir.path()).await;
    let mut cmds = g.cmds.take().unwrap();
    let mut p = g.player(&run, &["--topics", "react/*/sensors"]);
    assert!(p.wait_exit(Duration::from_secs(60)).success(), "{}", p.output());
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut answered = Vec::new();
    while let Some(c) = cmds.try_recv() {
        answered.push(c.msg.seq);
    }
    assert!(answered.len() >= 95, "{} of {TICKS} frames answered: {answered:?}", answered.len());
    assert!(
        answered.windows(2).all(|w| w[0] < w[1]) && answered.iter().all(|s| (1..=TICKS).contains(s)),
        "{answered:?}"
    );
    g.bus.close(Duration::from_secs(1)).await.ok();
}

/// In lockstep the graph sets the pace: every frame waits for its command, so the policy
/// server answers all 100, in order, none skipped (played at the recorded pace it may skip
/// to the newest frame on a loaded host), and the player's account says the same.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_lockstep_every_played_frame_is_answered_before_the_next() {
    let dir = tempfile::tempdir().unwrap();
    let run = record(dir.path());
    let mut g = ServerGraph::start(dir.path()).await;
    let mut cmds = g.cmds.take().unwrap();
    let mut p = g.player(&run, &["--exclude", "react/*/cmd", "--lockstep", "--lockstep-timeout-ms", "5000", "--json"]);
    assert!(p.wait_exit(Duration::from_secs(120)).success(), "{}", p.output());
    let summary: serde_json::Value = p.seen.iter().find_map(|l| serde_json::from_str(l).ok()).unwrap();
    assert_eq!(
        summary["lockstep"],
        serde_json::json!({"answered": 100, "unanswered": 0, "undecodable": 0}),
        "{summary}"
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut answered = Vec::new();
    while let Some(c) = cmds.try_recv() {
        answered.push(c.msg.seq);
    }
    assert_eq!(answered, (1..=TICKS).collect::<Vec<_>>(), "the server answered every frame once, in order");
    g.bus.close(Duration::from_secs(1)).await.ok();
}

#[test]
fn bad_options_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let run = record(dir.path());
    for (args, needle) in [
        (vec!["--rate", "0"], "--rate"),
        (vec!["--remap", "react/*=x"], "wildcards"),
        (vec!["--topics", "react/none/**"], "nothing to play"),
        (vec!["--lockstep", "--allow-actuation"], "leave the recorded ones out"),
        (vec!["--lockstep", "--topics", "react/*/cmd", "--allow-actuation"], "none is selected"),
        (vec!["--lockstep", "--exclude", "react/*/cmd", "--lockstep-timeout-ms", "0"], "at least 1"),
        (vec!["--lockstep", "--rate", "2"], "--rate"),
    ] {
        let out = Command::new(react_bin())
            .arg("play")
            .arg(&run)
            .args(["--connect", "tcp/127.0.0.1:9"])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(needle), "{args:?}: {err}");
    }
}

/// `react record` without a manifest: what the keys match, minus what --exclude matches,
/// without a hole, stopped by --duration, readable as a run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ad_hoc_recording_keeps_what_its_keys_match_minus_the_excluded() {
    let dir = tempfile::tempdir().unwrap();
    let ep = react_runtime::free_loopback_endpoint().unwrap();
    let bus = router(&ep).await;
    let mut rec = Proc::spawn(Command::new(react_bin()).current_dir(dir.path()).args([
        "record",
        "--connect",
        &ep,
        "--keys",
        "react/t5/**",
        "--exclude",
        "react/*/cmd",
        "--run",
        "adhoc",
        "--duration",
        "2",
    ]));
    let frames = bus.publisher::<SensorFrame>("react/t5/sensors").await.unwrap();
    let cmds = bus.publisher::<FlapCommand>("react/t5/cmd").await.unwrap();
    let other = bus.publisher::<SensorFrame>("react/t6/sensors").await.unwrap();
    let mut seq = 0;
    let until = Instant::now() + Duration::from_secs(4);
    while Instant::now() < until && rec.running() {
        seq += 1;
        frames.put(&frame(seq)).await.unwrap();
        other.put(&frame(seq)).await.unwrap();
        let c = FlapCommand {
            seq,
            t_ns: t_ns(seq),
            action: [0.1, 0.1],
            controller: "p".into(),
            policy_version: 0,
            compute_us: 0.0,
        };
        cmds.put(&c).await.unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(rec.wait_exit(Duration::from_secs(30)).success(), "{}", rec.output());
    let c = react_recording::read_run(&dir.path().join("runs/adhoc")).unwrap();
    let (got, bad) = c.typed::<SensorFrame>("react/t5/sensors");
    assert_eq!(bad, 0);
    assert!(got.len() >= 100, "{} frames in 2 s", got.len());
    assert!(got.windows(2).all(|w| w[1].seq == w[0].seq + 1), "a hole in the recorded frames");
    let keys: std::collections::BTreeSet<&str> = c.messages.iter().map(|m| &*m.topic).collect();
    assert_eq!(keys.into_iter().collect::<Vec<_>>(), ["react/t5/sensors"], "only what --keys match, minus --exclude");
    assert_eq!(c.metadata("run").and_then(|m| m.get("exclude")).map(String::as_str), Some("react/*/cmd"));
    bus.close(Duration::from_secs(1)).await.ok();
}
