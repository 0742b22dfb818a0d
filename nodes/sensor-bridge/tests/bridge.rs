//! The sensor bridge on real UDP (loopback) and the in-memory bus: good datagrams become
//! frames, bad ones are counted and never forwarded, gaps are counted, U follows the
//! flow topic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::UdpSocket;
use std::time::Duration;

use react_messages::pxi::{encode_observation, OBS_BYTES, OBS_DOUBLES};
use react_messages::*;
use react_runtime::{Bus, Subscriber};
use react_sensor_bridge::{run, FlowConfig, FlowSource, SensorBridgeConfig};
use react_testkit::{free_udp_addr, spawn_node, NodeTask};

const WAIT: Duration = Duration::from_secs(10);

struct Harness {
    bus: Bus,
    port: String,
    pxi: UdpSocket,
    frames: Subscriber<SensorFrame>,
    node: NodeTask,
}

async fn start(mut config: SensorBridgeConfig) -> Harness {
    let port = free_udp_addr();
    config.bind_addr = port.clone();
    let rig = RigName::new("t0").unwrap();
    let bus = Bus::memory();
    let frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let flow_topic = config.flow.source == FlowSource::Topic;
    let node = spawn_node(&bus, "sensor-bridge", move |b, s| run(config, b, s));
    // The port is bound before the frame publisher is declared, the flow subscriber after.
    node.publishing(&[topics::sensors(&rig)], WAIT).await;
    if flow_topic {
        node.subscribed(&[topics::tunnel_flow(&rig)], WAIT).await;
    }
    let pxi = UdpSocket::bind("127.0.0.1:0").unwrap();
    Harness { bus, port, pxi, frames, node }
}

fn config() -> SensorBridgeConfig {
    SensorBridgeConfig { rig: "t0".into(), ..SensorBridgeConfig::default() }
}

fn datagram(k: f64) -> [u8; OBS_BYTES] {
    let ch: [f64; OBS_DOUBLES] = std::array::from_fn(|i| match i {
        0..=63 => -30.0 - k - i as f64 * 0.01,
        71 => -1.5, // the lab's load cell reads drag negative
        74 | 75 => 0.2,
        78 | 79 => 24.0,
        _ => 0.0,
    });
    let mut b = [0u8; OBS_BYTES];
    encode_observation(&ch, &mut b);
    b
}

impl Harness {
    fn send(&self, bytes: &[u8]) {
        self.pxi.send_to(bytes, &self.port).unwrap();
    }
    async fn frame(&mut self) -> SensorFrame {
        tokio::time::timeout(WAIT, self.frames.recv()).await.expect("frame in time").unwrap().msg
    }
    async fn stop(self) {
        self.node.stop(WAIT).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn datagrams_become_stamped_frames_in_order() {
    let mut h = start(config()).await;
    for k in 0..100 {
        h.send(&datagram(k as f64));
        let f = h.frame().await;
        assert_eq!(f.seq, k + 1);
        assert_eq!(f.pressure_pa[0], -30.0 - k as f32);
        assert_eq!(f.drag_n, 1.5, "drag positive");
        assert_eq!(f.u_inf_mps, 15.0);
        assert!(f.t_ns > 0);
    }
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_datagrams_are_counted_never_forwarded_and_the_stream_goes_on() {
    let mut h = start(config()).await;
    let good = datagram(1.0);
    let nan = {
        let mut ch = [1.0f64; OBS_DOUBLES];
        ch[17] = f64::NAN;
        let mut b = [0u8; OBS_BYTES];
        encode_observation(&ch, &mut b);
        b
    };
    let inf = {
        let mut ch = [1.0f64; OBS_DOUBLES];
        ch[71] = f64::INFINITY;
        let mut b = [0u8; OBS_BYTES];
        encode_observation(&ch, &mut b);
        b
    };
    let random: Vec<u8> = (0..720u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8 | 0x7f).collect();
    let bad: Vec<Vec<u8>> =
        vec![good[..100].to_vec(), [good.to_vec(), vec![0; 8]].concat(), nan.to_vec(), inf.to_vec(), random, vec![]];
    for b in &bad {
        h.send(b);
    }
    h.send(&good);
    let f = h.frame().await;
    assert_eq!(f.seq, 1, "only the good datagram became a frame");
    assert!(h.frames.try_recv().is_none());
    let (_, _, decode_errors, _, _) = h.node.stats.counts();
    assert_eq!(decode_errors, bad.len() as u64, "every bad datagram counted");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn senders_outside_the_allow_list_are_refused() {
    let pxi_addr = UdpSocket::bind("127.0.0.1:0").unwrap();
    let allowed = pxi_addr.local_addr().unwrap().to_string();
    let mut h = start(SensorBridgeConfig { allow_from: vec![allowed.clone()], ..config() }).await;
    h.send(&datagram(0.0)); // from another port: refused
    pxi_addr.send_to(&datagram(0.0), &h.port).unwrap();
    let f = h.frame().await;
    assert_eq!(f.seq, 1);
    assert!(h.frames.try_recv().is_none());
    assert_eq!(h.node.stats.rejected_count(), 1);
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gaps_in_the_stream_are_counted_in_ticks() {
    let mut h = start(config()).await;
    for _ in 0..5 {
        h.send(&datagram(0.0));
        h.frame().await;
    }
    assert_eq!(h.node.stats.counts().4, 0, "no gap within a period");
    tokio::time::sleep(Duration::from_millis(60)).await;
    h.send(&datagram(0.0));
    h.frame().await;
    let missed = h.node.stats.counts().4;
    // 60 ms of silence is ≈5 missing ticks; a loaded machine only sleeps longer.
    assert!((5..=15).contains(&missed), "≈5 ticks of 10 ms missing, counted {missed}");
    h.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_freestream_speed_follows_the_flow_topic() {
    let cfg =
        SensorBridgeConfig { flow: FlowConfig { source: FlowSource::Topic, ..FlowConfig::default() }, ..config() };
    let mut h = start(cfg).await;
    h.send(&datagram(0.0));
    assert_eq!(h.frame().await.u_inf_mps, 15.0, "configured value until the first update");
    let flow = h.bus.publisher::<FlowConditions>(&topics::tunnel_flow(&RigName::new("t0").unwrap())).await.unwrap();
    flow.put(&FlowConditions { t_ns: now_ns(), u_inf_mps: 21.5, rho_kgm3: 1.19, nu_m2s: 1.55e-5 }).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    h.send(&datagram(0.0));
    let f = h.frame().await;
    assert_eq!((f.u_inf_mps, f.rho_kgm3, f.nu_m2s), (21.5, 1.19, 1.55e-5));
    h.stop().await;
}

#[test]
fn config_errors_name_the_field() {
    use react_runtime::NodeConfig;
    let c: SensorBridgeConfig = toml::from_str("allow_from = [\"pxi.lab\"]\n").unwrap();
    assert_eq!(c.validate().unwrap_err().field, "allow_from[0]");
    let c: SensorBridgeConfig = toml::from_str("[channels]\ndrag = 200\n").unwrap();
    assert_eq!(c.validate().unwrap_err().field, "channels.drag");
    let c: SensorBridgeConfig = toml::from_str("[flow]\nu_inf_mps = -3.0\n").unwrap();
    assert_eq!(c.validate().unwrap_err().field, "flow");
    assert!(toml::from_str::<SensorBridgeConfig>("port = 1\n").is_err());
}
