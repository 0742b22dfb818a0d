//! PXI emulation: 720-byte observations out, 32-byte actions in, on loopback UDP.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use react_messages::pxi::{self, layout, OutputMap};
use react_runtime::{Bus, Shutdown, StatsRecorder};
use react_wake_sim::node::{run, WakeSimConfig};
use react_wake_sim::pxi::PxiEmulation;

fn free_udp() -> UdpSocket {
    UdpSocket::bind("127.0.0.1:0").unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emulated_pxi_speaks_the_lab_protocol() {
    let host = free_udp();
    host.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let pxi_port = free_udp().local_addr().unwrap().port();
    let pxi_addr = format!("127.0.0.1:{pxi_port}");
    let config = WakeSimConfig {
        rig: "px0".into(),
        max_ticks: 150,
        pxi: Some(PxiEmulation {
            host_addr: host.local_addr().unwrap().to_string(),
            listen_addr: pxi_addr.clone(),
            ..Default::default()
        }),
        ..WakeSimConfig::default()
    };
    let stats = std::sync::Arc::new(StatsRecorder::new("wake-sim"));
    let bus = Bus::memory().for_node(stats.clone());
    let handle = tokio::spawn(run(config, bus, Shutdown::new()));

    let map = OutputMap::default();
    let t0 = Instant::now();
    let mut drags = Vec::new();
    let mut right_power = 0.0;
    let mut buf = [0u8; 2048];
    let mut n = 0;
    while n < 120 && t0.elapsed() < Duration::from_secs(10) {
        let Ok((len, from)) = host.recv_from(&mut buf) else {
            break;
        };
        assert_eq!(len, 720, "observation datagram size");
        let ch = pxi::decode_observation(&buf[..len]).unwrap();
        assert!(ch[layout::TAPS].iter().all(|p| *p < 0.0 && p.is_finite()), "base in suction, Pa");
        drags.push(ch[layout::DRAG]);
        right_power = ch[layout::POWER.start + 1];
        assert!((ch[layout::VOLTAGE.start] - 12.0).abs() < 0.1);
        // One action per observation: full right flap; plus garbage that must be refused.
        host.send_to(&pxi::encode_action(&map.to_outputs([0.0, 1.0])), from).unwrap();
        host.send_to(&[1, 2, 3], &pxi_addr).unwrap();
        host.send_to(&pxi::encode_action(&[f64::NAN, 0.0, 0.0, 0.0]), &pxi_addr).unwrap();
        n += 1;
    }
    handle.await.unwrap().unwrap();
    assert!(n >= 100, "observations received: {n}");
    let mean_drag = drags.iter().sum::<f64>() / drags.len() as f64;
    assert!(mean_drag < -1.0, "the lab's load cell reads drag negative: {mean_drag}");
    // The deflected right flap holds against the load: it draws power.
    assert!(right_power > 0.05, "right flap power {right_power} W");
    let (received, _, decode_errors, _, _) = stats.counts();
    assert!(received >= 90, "actions applied: {received}");
    assert!(decode_errors >= 180, "short and NaN datagrams refused: {decode_errors}");
}

/// Right-flap power over 60 observations answered with a full right flap, then over 60
/// left unanswered (a dead host): (last answered, mean of the last 20 unanswered).
async fn power_when_the_host_goes_silent(watchdog_ms: u64) -> (f64, f64) {
    let host = free_udp();
    host.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let pxi_addr = format!("127.0.0.1:{}", free_udp().local_addr().unwrap().port());
    let config = WakeSimConfig {
        rig: "px1".into(),
        max_ticks: 130,
        pxi: Some(PxiEmulation {
            host_addr: host.local_addr().unwrap().to_string(),
            listen_addr: pxi_addr,
            watchdog_ms,
            ..Default::default()
        }),
        ..WakeSimConfig::default()
    };
    let handle = tokio::spawn(run(config, Bus::memory(), Shutdown::new()));
    let map = OutputMap::default();
    let mut buf = [0u8; 2048];
    let mut powers = Vec::new();
    while powers.len() < 120 {
        let (len, from) = host.recv_from(&mut buf).expect("observation in time");
        let ch = pxi::decode_observation(&buf[..len]).unwrap();
        powers.push(ch[layout::POWER.start + 1]);
        if powers.len() <= 60 {
            host.send_to(&pxi::encode_action(&map.to_outputs([0.0, 1.0])), from).unwrap();
        }
    }
    handle.await.unwrap().unwrap();
    (powers[59], powers[100..].iter().sum::<f64>() / 20.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_emulated_pxi_watchdog_returns_the_flaps_to_neutral_when_actions_stop() {
    let (held, silent) = power_when_the_host_goes_silent(50).await;
    assert!(held > 0.05, "deflected: {held} W");
    assert!(silent < 0.3 * held, "watchdog: {silent} W after the host went silent (held {held} W)");
    // Without the watchdog (10 s) the PXI holds the last action: the check above means something.
    let (held, silent) = power_when_the_host_goes_silent(10_000).await;
    assert!(silent > 0.7 * held, "holding: {silent} W against {held} W");
}
