//! The bridge node on the in-memory bus (and real UDP on loopback for the PXI backend):
//! one setpoint per frame, watchdog, e-stop, NaN, lost source. No zenoh.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::UdpSocket;
use std::time::Duration;

use react_actuator_bridge::{run, ActuatorBridgeConfig, BackendKind, EnvelopeConfig, PxiOutput};
use react_messages::*;
use react_runtime::{Bus, NodeConfig, Publisher, Subscriber};
use react_testkit::{eventually, spawn_node, NodeTask};

const WAIT: Duration = Duration::from_secs(10);

fn rig() -> RigName {
    RigName::new("sim0").unwrap()
}

struct Harness {
    bus: Bus,
    frames: Publisher<SensorFrame>,
    cmds: Publisher<FlapCommand>,
    estop: Publisher<EStop>,
    resets: Publisher<EStopReset>,
    setpoints: Subscriber<FlapSetpoint>,
    node: NodeTask,
    /// Holds the latch file unless the test named its own.
    _dir: Option<tempfile::TempDir>,
}

async fn start(mut config: ActuatorBridgeConfig) -> Harness {
    let mut dir = None;
    if config.latch_file.as_os_str().is_empty() {
        let d = tempfile::tempdir().unwrap();
        config.latch_file = d.path().join("estop.json");
        dir = Some(d);
    }
    let bus = Bus::memory();
    let setpoints = bus.subscribe::<FlapSetpoint>(&topics::setpoint(&rig())).await.unwrap();
    let frames = bus.publisher::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    let cmds = bus.publisher::<FlapCommand>(&topics::cmd(&rig())).await.unwrap();
    let estop = bus.publisher::<EStop>(&topics::estop(&rig())).await.unwrap();
    let resets = bus.publisher::<EStopReset>(&topics::estop_reset(&rig())).await.unwrap();
    let node = spawn_node(&bus, "actuator-bridge", move |b, s| run(config, b, s));
    // Ready once its status queryable, declared after its subscribers, answers.
    let status = topics::actuator_status(&rig());
    eventually(WAIT, "the bridge's status", || async {
        bus.query(&status, None, Duration::from_millis(200)).await.ok().filter(|r| !r.is_empty())
    })
    .await;
    Harness { bus, frames, cmds, estop, resets, setpoints, node, _dir: dir }
}

impl Harness {
    async fn frame(&self, seq: u64) {
        self.frames.put(&SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5)).await.unwrap();
    }
    async fn cmd(&self, seq: u64, action: [f32; 2]) {
        let c =
            FlapCommand { seq, t_ns: now_ns(), action, controller: "test".into(), policy_version: 0, compute_us: 1.0 };
        self.cmds.put(&c).await.unwrap();
    }
    async fn status(&self) -> ActuatorStatus {
        let replies = self.bus.query(&topics::actuator_status(&rig()), None, WAIT).await.unwrap();
        decode(replies[0].result.as_ref().unwrap()).unwrap()
    }
    /// Sends an e-stop. The bridge reads e-stops before frames and status queries (and the
    /// memory bus delivers on put), so the next tick and status already see it.
    async fn engage(&self, engage: bool) {
        let e = EStop { t_ns: now_ns(), engage, source: "test".into(), reason: "drill".into() };
        self.estop.put(&e).await.unwrap();
    }
    /// Sends a reset and waits until the bridge has refused it or released its latch (a
    /// release waits for the latch file's write).
    async fn reset(&self, operator: &str, latch_id: u64) {
        let refused = self.status().await.resets_refused;
        let r = EStopReset { t_ns: now_ns(), operator: operator.into(), latch_id, reason: String::new() };
        self.resets.put(&r).await.unwrap();
        eventually(WAIT, "the reset refused or the latch released", || async {
            let s = self.status().await;
            (s.resets_refused > refused || s.latch.is_none()).then_some(())
        })
        .await;
    }
    /// One tick commanding [0.7, 0.7]: the setpoint's reason.
    async fn tick(&mut self, seq: u64) -> SetpointReason {
        self.frame(seq).await;
        self.cmd(seq, [0.7, 0.7]).await;
        let sp = self.setpoint().await;
        assert_eq!(sp.seq, seq);
        if sp.reason == SetpointReason::Estop {
            assert_eq!(sp.action, [0.0, 0.0]);
        }
        sp.reason
    }
    async fn setpoint(&mut self) -> FlapSetpoint {
        tokio::time::timeout(WAIT, self.setpoints.recv()).await.expect("setpoint in time").unwrap().msg
    }
    async fn stop(self) {
        self.node.stop(WAIT).await.unwrap();
    }
}

/// Slow ticks driven by the test, as the conductor configures lockstep: long deadlines and
/// the envelope on ticks alone (rig time is the tick count).
fn lockstep_like() -> ActuatorBridgeConfig {
    ActuatorBridgeConfig {
        deadline_ms: 200,
        source_timeout_ms: 5_000,
        envelope: ticks_only(),
        ..ActuatorBridgeConfig::default()
    }
}

fn ticks_only() -> EnvelopeConfig {
    EnvelopeConfig { neutral_within_ms: 0, ..EnvelopeConfig::default() }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_frame_gets_exactly_one_setpoint_with_the_commanded_action() {
    let mut h = start(lockstep_like()).await;
    for seq in 1..=200u64 {
        h.frame(seq).await;
        let a = (seq as f32 * 0.05).sin() * 0.5;
        h.cmd(seq, [a, -a]).await;
        let sp = h.setpoint().await;
        assert_eq!(sp.seq, seq);
        assert_eq!(sp.action, [a, -a]);
        assert_eq!(sp.reason, SetpointReason::Ok);
        assert!(!sp.limited);
        assert!((sp.angle_rad[0] - a * 15f32.to_radians()).abs() < 1e-6);
    }
    assert!(h.setpoints.try_recv().is_none(), "no second setpoint for any tick");
    let replies = h.bus.query(&topics::actuator_status(&rig()), None, WAIT).await.unwrap();
    let status: ActuatorStatus = decode(replies[0].result.as_ref().unwrap()).unwrap();
    assert_eq!((status.writes, status.write_errors, status.ticks_to_neutral), (200, 0, 6));
    assert!(status.envelope_json.contains("max_step"));
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_controller_ends_at_neutral_within_the_watchdog_bound() {
    let cfg = ActuatorBridgeConfig { deadline_ms: 5, source_timeout_ms: 5_000, ..ActuatorBridgeConfig::default() };
    let bound = cfg.envelope.ticks_to_neutral() as u64;
    let mut h = start(cfg).await;
    for seq in 1..=10 {
        h.frame(seq).await;
        h.cmd(seq, [0.9, -0.9]).await;
        assert_eq!(h.setpoint().await.reason, SetpointReason::Ok);
    }
    // The controller dies: frames go on, nothing answers.
    let mut neutral_after = None;
    for k in 1..=20u64 {
        h.frame(10 + k).await;
        let sp = h.setpoint().await;
        assert_eq!(sp.seq, 10 + k);
        assert_eq!(sp.reason, SetpointReason::Stale);
        if sp.action == [0.0, 0.0] && neutral_after.is_none() {
            neutral_after = Some(k);
        }
    }
    let k = neutral_after.expect("reached neutral");
    assert!(k <= bound, "neutral after {k} ticks, bound {bound}");
    assert_eq!(h.node.stats.counts().4, 20, "every unanswered tick is a deadline miss");
    // A late answer for a closed tick is refused, not applied.
    h.cmd(12, [1.0, 1.0]).await;
    h.frame(31).await;
    assert_eq!(h.setpoint().await.action, [0.0, 0.0]);
    assert!(h.node.stats.rejected_count() >= 1);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_is_neutral_on_the_next_tick_and_only_an_operator_reset_naming_the_latch_releases_it() {
    let cfg = ActuatorBridgeConfig { operators: vec!["ada".into()], ..lockstep_like() };
    let mut h = start(cfg).await;
    assert_eq!(h.tick(1).await, SetpointReason::Ok);
    h.engage(true).await;
    assert_eq!(h.tick(2).await, SetpointReason::Estop);
    let latch = h.status().await.latch.expect("latched");
    assert_eq!((latch.id, latch.source.as_str()), (1, "test"));
    // What used to be the reset, a stranger, a stale latch id: none releases it.
    h.engage(false).await;
    h.reset("eve", latch.id).await;
    h.reset("ada", latch.id + 1).await;
    for seq in 3..=6 {
        assert_eq!(h.tick(seq).await, SetpointReason::Estop, "tick {seq}");
    }
    assert_eq!(h.status().await.resets_refused, 2);
    h.reset("ada", latch.id).await;
    assert_eq!(h.tick(7).await, SetpointReason::Ok);
    let s = h.status().await;
    assert!(s.latch.is_none() && !s.estopped);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_bridge_starts_stopped_and_an_unreadable_latch_file_stops_it_too() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ActuatorBridgeConfig { latch_file: dir.path().join("estop.json"), ..lockstep_like() };
    let mut h = start(cfg.clone()).await;
    h.engage(true).await;
    assert_eq!(h.tick(1).await, SetpointReason::Estop);
    h.stop().await;

    let mut h = start(cfg.clone()).await;
    assert_eq!(h.tick(1).await, SetpointReason::Estop, "the restart remembers the latch");
    assert_eq!(h.status().await.latch.map(|l| l.id), Some(1));
    h.reset("ada", 1).await;
    assert_eq!(h.tick(2).await, SetpointReason::Ok);
    h.stop().await;

    let mut h = start(cfg.clone()).await;
    assert_eq!(h.tick(1).await, SetpointReason::Ok, "a recorded reset stays reset");
    h.stop().await;

    std::fs::write(&cfg.latch_file, "{ torn").unwrap();
    let mut h = start(cfg.clone()).await;
    assert_eq!(h.tick(1).await, SetpointReason::Estop);
    let latch = h.status().await.latch.unwrap();
    assert!(latch.reason.contains("estop.json"), "{latch:?}");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nan_commands_never_reach_a_setpoint() {
    let mut h = start(lockstep_like()).await;
    h.frame(1).await;
    h.cmd(1, [0.2, 0.3]).await;
    h.setpoint().await;
    for (k, bad) in [[f32::NAN, 0.0], [0.0, f32::INFINITY], [f32::NAN, f32::NEG_INFINITY]].iter().enumerate() {
        let seq = 2 + k as u64;
        h.frame(seq).await;
        h.cmd(seq, *bad).await;
        let sp = h.setpoint().await;
        assert_eq!(sp.reason, SetpointReason::Nan);
        assert_eq!(sp.action, [0.2, 0.3], "held");
    }
    assert_eq!(h.node.stats.rejected_count(), 3);
    assert_eq!(h.node.stats.counts().2, 0, "nothing undecodable was published");
    h.stop().await;
}

fn pxi_config(pxi_addr: String) -> ActuatorBridgeConfig {
    ActuatorBridgeConfig {
        backend: BackendKind::PxiUdp,
        deadline_ms: 200,
        source_timeout_ms: 300,
        pxi: PxiOutput { pxi_addr, bind_addr: "127.0.0.1:0".into(), ..PxiOutput::default() },
        envelope: ticks_only(),
        ..ActuatorBridgeConfig::default()
    }
}

fn recv_action(pxi: &UdpSocket) -> [f64; 4] {
    let mut buf = [0u8; 64];
    let n = pxi.recv(&mut buf).expect("action datagram in time");
    pxi::decode_action(&buf[..n]).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pxi_backend_sends_one_mapped_datagram_per_tick_and_repeats_neutral_while_the_source_is_lost() {
    let pxi = UdpSocket::bind("127.0.0.1:0").unwrap();
    pxi.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut h = start(pxi_config(pxi.local_addr().unwrap().to_string())).await;
    // Start-up: neutral before anything else, repeated at the tick rate while no source runs.
    let t0 = std::time::Instant::now();
    for _ in 0..5 {
        assert_eq!(recv_action(&pxi), [-2.5, -2.5, 0.0, 0.0]);
    }
    assert!(t0.elapsed() < Duration::from_millis(500), "five neutrals took {:?}", t0.elapsed());
    h.frame(1).await;
    h.cmd(1, [1.0, -0.5]).await;
    h.setpoint().await;
    // Lab mapping: out = −2.5 + 2.5·a for flaps 0–1, zero for 2–3 (neutrals in flight first).
    let mut first = recv_action(&pxi);
    while first == [-2.5, -2.5, 0.0, 0.0] {
        first = recv_action(&pxi);
    }
    assert_eq!(first, [0.0, -3.75, 0.0, 0.0]);
    for seq in 2..=50u64 {
        h.frame(seq).await;
        h.cmd(seq, [1.0, -0.5]).await;
        h.setpoint().await;
        assert_eq!(recv_action(&pxi), [0.0, -3.75, 0.0, 0.0], "tick {seq}: exactly one datagram per tick");
    }
    // A NaN command never reaches the PXI: the datagram holds the last good output.
    h.frame(51).await;
    h.cmd(51, [f32::NAN, 0.0]).await;
    assert_eq!(h.setpoint().await.reason, SetpointReason::Nan);
    assert_eq!(recv_action(&pxi), [0.0, -3.75, 0.0, 0.0]);
    // No more frames: after source_timeout the bridge sends neutral on its own.
    let t0 = std::time::Instant::now();
    assert_eq!(recv_action(&pxi), [-2.5, -2.5, 0.0, 0.0]);
    let waited = t0.elapsed();
    assert!(waited >= Duration::from_millis(200), "not before the timeout: {waited:?}");
    // And again every tick while the source stays lost.
    let t1 = std::time::Instant::now();
    for _ in 0..10 {
        assert_eq!(recv_action(&pxi), [-2.5, -2.5, 0.0, 0.0]);
    }
    assert!(t1.elapsed() < Duration::from_millis(500), "ten repeats took {:?}", t1.elapsed());
    h.stop().await;
    // Shutdown also ends at neutral.
    assert_eq!(recv_action(&pxi), [-2.5, -2.5, 0.0, 0.0]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_controller_whose_next_tick_is_late_is_driven_to_neutral_at_the_wall_clock_bound() {
    let pxi = UdpSocket::bind("127.0.0.1:0").unwrap();
    pxi.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    let mut cfg = pxi_config(pxi.local_addr().unwrap().to_string());
    // The source stays "alive" far longer than this test waits: only the bound can act.
    cfg.source_timeout_ms = 30_000;
    cfg.envelope = EnvelopeConfig { neutral_within_ms: 40, ..EnvelopeConfig::default() };
    let mut h = start(cfg).await;
    h.frame(1).await;
    h.cmd(1, [1.0, -0.5]).await;
    h.setpoint().await;
    // The start-up neutrals in flight, then the command's datagram.
    while recv_action(&pxi) == [-2.5, -2.5, 0.0, 0.0] {}
    // The controller goes silent and no frame comes: neutral from the bound, not from a tick.
    assert_eq!(recv_action(&pxi), [-2.5, -2.5, 0.0, 0.0], "neutral within the 1 s read timeout");
    assert_eq!(h.status().await.neutral_between_ticks, 1);
    assert!(h.setpoints.try_recv().is_none(), "no setpoint without a tick");
    h.frame(2).await;
    let sp = h.setpoint().await;
    assert_eq!((sp.seq, sp.action, sp.reason), (2, [0.0, 0.0], SetpointReason::Stale), "the next tick records it");
    h.stop().await;
}

#[test]
fn config_errors_name_the_field() {
    let bad: ActuatorBridgeConfig = toml::from_str("backend = \"pxi-udp\"\n[pxi]\npxi_addr = \"nowhere\"\n").unwrap();
    assert_eq!(bad.validate().unwrap_err().field, "pxi.pxi_addr");
    let bad: ActuatorBridgeConfig = toml::from_str("[envelope]\nmax = [2.0, 1.0]\n").unwrap();
    assert!(bad.validate().unwrap_err().field.starts_with("envelope."));
    assert!(toml::from_str::<ActuatorBridgeConfig>("deadline = 3\n").is_err(), "unknown fields are refused");
    assert!(toml::from_str::<ActuatorBridgeConfig>("backend = \"serial\"\n").is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_of_a_second_clock_source_open_no_tick_and_are_counted() {
    let mut h = start(lockstep_like()).await;
    for seq in 1000..1010u64 {
        assert_eq!(h.tick(seq).await, SetpointReason::Ok);
    }
    // A second source with its own count, interleaved with the live one.
    for k in 0..5u64 {
        h.frame(3 + k).await;
        assert_eq!(h.tick(1010 + k).await, SetpointReason::Ok);
    }
    let status = h.status().await;
    assert_eq!(status.frames_refused, 5, "{status:?}");
    assert_eq!(status.writes, 15, "one setpoint per tick of the live source only");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stray_publisher_at_1_khz_gets_no_more_ticks_than_the_rate_limit() {
    let cfg = ActuatorBridgeConfig { max_frame_rate_hz: 150, ..lockstep_like() };
    let mut h = start(cfg).await;
    let started = tokio::time::Instant::now();
    let mut seq = 0;
    while started.elapsed() < Duration::from_millis(700) {
        seq += 1;
        h.frame(seq).await;
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut ticks = 0;
    while h.setpoints.try_recv().is_some() {
        ticks += 1;
    }
    let status = h.status().await;
    // Every frame of the 0.7 s counts against one window: at most 150 of them open a tick.
    assert!(ticks <= 150, "{ticks} ticks from {seq} frames in 0.7 s");
    assert!(status.frames_refused > 0, "{status:?} ticks {ticks} frames {seq}");
    h.stop().await;
}

/// The shipped tunnel manifest puts faults and the e-stop where the lab's rig rests: 0 V on
/// every output (motors de-energised, flaps at zero angle), and allows no outward command.
#[test]
fn the_tunnel_manifests_neutral_is_zero_volts() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/tunnel.toml");
    let manifest: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let nodes = manifest["node"].as_array().unwrap();
    let bridge = nodes.iter().find(|n| n["bin"].as_str() == Some("react-actuator-bridge")).expect("a bridge");
    let config: ActuatorBridgeConfig = bridge["config"].clone().try_into().unwrap();
    config.validate().unwrap();
    let neutral = config.envelope.neutral;
    assert_eq!(config.pxi.outputs.to_outputs(neutral), [0.0; 4], "neutral {neutral:?}");
    assert_eq!(config.envelope.min, [0.0; 2], "no command beyond rest");
    let full = config.pxi.outputs.to_outputs(config.envelope.max);
    assert_eq!(&full[..2], &[-5.0, -5.0], "full travel is the lab's -5 V");
}
