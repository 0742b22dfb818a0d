//! `react play` over zenoh on loopback: a recorded run published back with its keys
//! remapped, in order, paced, the flap commands left out unless allowed.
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

/// 100 ticks of sensors and commands of rig t2, 10 ms apart.
fn record(dir: &Path) -> std::path::PathBuf {
    let mut w = RunWriter::create(dir, "r1", WriterOptions::default()).unwrap();
    for seq in 1..=TICKS {
        let t = 1_000_000_000 + seq * 10_000_000;
        let f = SensorFrame::zeroed(seq, t, 15.0, 1.225, 1.5e-5);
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

/// Plays `run` with `args`; returns the sensor seqs and command count heard on rig sim7,
/// and how long the player took.
async fn play(ep: &str, run: &Path, args: &[&str]) -> (Vec<u64>, usize, Duration) {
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
    let mut seqs = Vec::new();
    while let Some(r) = sensors.try_recv() {
        seqs.push(r.msg.seq);
    }
    let mut n_cmd = 0;
    while cmds.try_recv().is_some() {
        n_cmd += 1;
    }
    listener.close(Duration::from_secs(1)).await.ok();
    (seqs, n_cmd, took)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_plays_back_remapped_in_order_paced_and_without_commands() {
    let dir = tempfile::tempdir().unwrap();
    let run = record(dir.path());
    let ep = react_runtime::free_loopback_endpoint().unwrap();
    let (seqs, n_cmd, took) = play(&ep, &run, &["--rate", "2"]).await;
    assert_eq!(seqs, (1..=TICKS).collect::<Vec<_>>(), "every frame, in order, under the new rig");
    assert_eq!(n_cmd, 0, "flap commands are not played by default");
    // 99 intervals of 10 ms at twice the pace cannot take less than 0.495 s.
    assert!(took >= Duration::from_millis(495), "played too fast: {took:?}");

    let ep = react_runtime::free_loopback_endpoint().unwrap();
    let (seqs, n_cmd, _) = play(&ep, &run, &["--rate", "20", "--allow-actuation", "--start", "0.5"]).await;
    // The first frame is 10 ms into the run: 0.5 s later is frame 51.
    assert_eq!(seqs, (51..=TICKS).collect::<Vec<_>>(), "from 0.5 s into the run");
    assert_eq!(n_cmd, 50, "with --allow-actuation the commands are played too");
}

#[test]
fn bad_options_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let run = record(dir.path());
    for (args, needle) in [
        (vec!["--rate", "0"], "--rate"),
        (vec!["--remap", "react/*=x"], "wildcards"),
        (vec!["--topics", "react/none/**"], "nothing to play"),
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
