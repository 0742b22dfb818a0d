//! The Foxglove bridge against a live simulated rig: the simulator and the bridge as real
//! processes over zenoh on loopback, a Foxglove-protocol client reading CoP_z at 100 Hz.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::time::Duration;

use react_foxglove::client::Client;
use react_testkit::free_port;
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_sees_the_simulators_cop_z_at_100_hz() {
    let ep = free_endpoint();
    let _router = router(&ep).await;
    let dir = tempfile::tempdir().unwrap();
    let _sim = node("react-wake-sim", "wake-sim", dir.path(), &ep, "rig = \"sim0\"\n");
    let port = free_port();
    let _bridge = node("react-foxglove", "foxglove", dir.path(), &ep, &format!("port = {port}\n"));

    let mut client = Client::connect(&format!("ws://127.0.0.1:{port}"), Duration::from_secs(30)).await.unwrap();
    let chans = client.channels(&["derived/sim0/aero", "react/sim0/sensors"], Duration::from_secs(30)).await.unwrap();
    assert_eq!(chans[1].schema_name, "SensorFrame");
    client.subscribe(&[(1, chans[0].id)]).await.unwrap();
    // Skip what was queued while subscribing, then count two seconds.
    let _ = client.next_message(tokio::time::Instant::now() + Duration::from_secs(30)).await.unwrap().expect("a frame");
    let (mut seqs, mut cops) = (Vec::new(), Vec::new());
    let until = tokio::time::Instant::now() + Duration::from_secs(2);
    while let Some(m) = client.next_message(until).await.unwrap() {
        seqs.push(m.json["seq"].as_u64().unwrap());
        cops.push(m.json["cop_z"].as_f64().unwrap());
    }
    // 100 Hz real time on a loaded CI machine: 2 s hold about 200 frames, none skipped.
    assert!((150..=250).contains(&seqs.len()), "{} frames in 2 s", seqs.len());
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "frames skipped: {seqs:?}");
    let mean = cops.iter().sum::<f64>() / cops.len() as f64;
    let sd = (cops.iter().map(|c| (c - mean).powi(2)).sum::<f64>() / cops.len() as f64).sqrt();
    assert!(cops.iter().all(|c| c.is_finite()) && sd > 0.0, "CoP_z of a live wake varies: sd {sd}");
}
