//! The PIV trigger on the in-memory bus against a fake TCP delay generator: the command
//! sent, the bursts' alignment to ticks, the error paths. No zenoh.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use react_messages::*;
use react_piv_trigger::backend::{BackendKind, TcpConfig};
use react_piv_trigger::node::PhaseAcquisition;
use react_piv_trigger::{run, PivTriggerConfig};
use react_runtime::Bus;
use react_testkit::{eventually, spawn_node, NodeTask, WAIT};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpListener;

type Log = Arc<Mutex<Vec<(String, Instant)>>>;

/// A DG645-like instrument: records every line; answers `*OPC?` with `1` when `answer`.
async fn fake_generator(answer: bool) -> (String, Log) {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let log: Log = Arc::default();
    let l = log.clone();
    tokio::spawn(async move {
        while let Ok((sock, _)) = listener.accept().await {
            let l = l.clone();
            tokio::spawn(async move {
                let (r, mut w) = sock.into_split();
                let mut lines = BufReader::new(r).lines();
                while let Ok(Some(line)) = lines.next_line().await {
                    l.lock().unwrap().push((line.clone(), Instant::now()));
                    if answer && line == "*OPC?" {
                        let _ = w.write_all(b"1\n").await;
                    }
                }
            });
        }
    });
    (addr, log)
}

struct Harness {
    bus: Bus,
    node: NodeTask,
}

async fn start(config: PivTriggerConfig) -> Harness {
    let bus = Bus::memory();
    let node = spawn_node(&bus, "piv-trigger", move |b, s| run(config, b, s));
    // Ready once its status queryable, declared after everything else, answers.
    let key = topics::piv_status(&rig());
    eventually(WAIT, "the PIV trigger's status", || async {
        bus.query(&key, None, Duration::from_millis(200)).await.ok().filter(|r| !r.is_empty())
    })
    .await;
    Harness { bus, node }
}

impl Harness {
    /// The node's status. It polls its status queries after everything else, so the
    /// answer comes once every command, phase and frame sent before has been handled.
    async fn status(&self) -> PivStatus {
        let replies = self.bus.query(&topics::piv_status(&rig()), None, WAIT).await.unwrap();
        decode(replies[0].result.as_ref().unwrap()).unwrap()
    }
}

fn rig() -> RigName {
    RigName::new("sim0").unwrap()
}

fn tcp(addr: String, timeout_ms: u64) -> PivTriggerConfig {
    PivTriggerConfig {
        backend: BackendKind::Tcp,
        tcp: TcpConfig { addr, timeout_ms, ..TcpConfig::default() },
        ..PivTriggerConfig::default()
    }
}

/// Publishes frames `seqs`, 2 ms apart; returns when each was sent.
async fn feed(bus: &Bus, seqs: std::ops::RangeInclusive<u64>) -> Vec<(u64, Instant)> {
    let p = bus.publisher::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let mut sent = Vec::new();
    for s in seqs {
        p.put(&SensorFrame::zeroed(s, now_ns(), 15.0, 1.225, 1.5e-5)).await.unwrap();
        sent.push((s, Instant::now()));
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    sent
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bursts_are_sent_to_the_instrument_at_their_ticks() {
    let (addr, log) = fake_generator(true).await;
    let h = start(tcp(addr, 1000)).await;
    let mut trig = h.bus.subscribe::<PivTrigger>(&topics::piv_trigger(&rig())).await.unwrap();
    feed(&h.bus, 1..=5).await;
    let idle = h.status().await;
    assert_eq!((idle.bursts_left, idle.acquisitions, idle.instrument_answers), (0, 0, Some(true)), "{idle:?}");
    let cmd = h.bus.publisher::<PivCommand>(&topics::piv_command(&rig())).await.unwrap();
    // 3 frames at 30 Hz last 10 ticks; bursts 0.2 s = 20 ticks apart.
    cmd.put(&PivCommand { t_ns: now_ns(), frames: 3, rate_hz: 30.0, bursts: 2, interval_s: 0.2 }).await.unwrap();
    let armed = h.status().await;
    assert_eq!((armed.bursts_left, armed.acquisitions), (2, 1), "armed before the next frame: {armed:?}");
    let sent = feed(&h.bus, 6..=60).await;
    let mut got = Vec::new();
    while got.len() < 2 {
        got.push(tokio::time::timeout(Duration::from_secs(5), trig.recv()).await.expect("trigger").unwrap().msg);
    }
    assert_eq!(got[0].seq, 6, "the first burst at the first tick after the command");
    assert_eq!(got[1].seq, 26, "then 20 ticks later");
    assert_eq!((got[0].frames, got[0].rate_hz, got[0].burst, got[1].burst), (3, 30.0, 1, 2));
    let lines: Vec<(String, Instant)> = log.lock().unwrap().clone();
    let names: Vec<&str> = lines.iter().map(|(l, _)| l.as_str()).collect();
    assert_eq!(names, ["*OPC?", "*TRG", "*OPC?", "*TRG", "*OPC?"], "connect check, then trigger + confirm per burst");
    let done = h.status().await;
    assert_eq!((done.bursts_left, done.bursts_triggered, done.bursts_failed), (0, 2, 0), "{done:?}");
    // The instrument got each trigger within a few ms of its tick's frame.
    let trg: Vec<Instant> = lines.iter().filter(|(l, _)| l == "*TRG").map(|(_, t)| *t).collect();
    for (t, s) in trg.iter().zip([6u64, 26]) {
        let frame_at = sent.iter().find(|(q, _)| *q == s).unwrap().1;
        let lag = t.saturating_duration_since(frame_at);
        assert!(lag < Duration::from_millis(50), "trigger {lag:?} after its tick");
    }
    h.node.stop(WAIT).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_or_absent_instrument_is_a_clear_error_and_no_burst_is_announced() {
    for answer_port in [true, false] {
        let addr = if answer_port {
            fake_generator(false).await.0 // accepts, never answers
        } else {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            let a = l.local_addr().unwrap().to_string();
            drop(l); // nothing listens
            a
        };
        let h = start(tcp(addr, 100)).await;
        let mut trig = h.bus.subscribe::<PivTrigger>(&topics::piv_trigger(&rig())).await.unwrap();
        let cmd = h.bus.publisher::<PivCommand>(&topics::piv_command(&rig())).await.unwrap();
        cmd.put(&PivCommand { t_ns: now_ns(), frames: 1, rate_hz: 10.0, bursts: 1, interval_s: 0.0 }).await.unwrap();
        feed(&h.bus, 1..=5).await;
        let s = h.status().await;
        assert!(trig.try_recv().is_none(), "no trigger announced for a burst the instrument did not take");
        assert_eq!(h.node.stats.rejected_count(), 1);
        assert_eq!((s.bursts_triggered, s.bursts_failed, s.instrument_answers), (0, 1, Some(false)), "{s:?}");
        assert!(s.last_error.contains("127.0.0.1"), "the error names the instrument: {s:?}");
        h.node.stop(WAIT).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scenario_phase_starts_an_acquisition_on_the_bus_backend() {
    let cfg = PivTriggerConfig {
        on_phase: PhaseAcquisition {
            phases: vec![EpisodePhase::Evaluation],
            frames: 5,
            rate_hz: 15.0,
            bursts: 1,
            interval_s: 0.0,
        },
        ..PivTriggerConfig::default()
    };
    let h = start(cfg).await;
    let mut trig = h.bus.subscribe::<PivTrigger>(&topics::piv_trigger(&rig())).await.unwrap();
    let ep = h.bus.publisher::<EpisodeEvent>(&topics::episode(&rig())).await.unwrap();
    let ev = |phase| EpisodeEvent {
        t_ns: now_ns(),
        seq: 0,
        episode: 1,
        phase,
        event: PhaseEvent::Start,
        phase_ticks: 0,
        label: String::new(),
    };
    ep.put(&ev(EpisodePhase::Baseline)).await.unwrap();
    feed(&h.bus, 1..=3).await;
    let s = h.status().await;
    assert_eq!((s.acquisitions, s.bursts_triggered, s.instrument_answers), (0, 0, None), "not on other phases: {s:?}");
    assert!(trig.try_recv().is_none(), "not on other phases");
    ep.put(&ev(EpisodePhase::Evaluation)).await.unwrap();
    feed(&h.bus, 4..=8).await;
    let t = tokio::time::timeout(Duration::from_secs(5), trig.recv()).await.unwrap().unwrap().msg;
    assert_eq!((t.seq, t.frames), (4, 5));
    h.node.stop(WAIT).await.unwrap();
}

#[test]
fn config_errors_name_the_field() {
    use react_runtime::NodeConfig;
    let c: PivTriggerConfig = toml::from_str("backend = \"tcp\"\n[tcp]\naddr = \"dg645\"\n").unwrap();
    assert_eq!(c.validate().unwrap_err().field, "tcp.addr");
    let c: PivTriggerConfig = toml::from_str("[on_phase]\nrate_hz = 0.0\n").unwrap();
    assert_eq!(c.validate().unwrap_err().field, "on_phase");
}
