//! The bridge on the in-memory bus, read by a client that speaks the Foxglove protocol
//! (`foxglove.sdk.v1`): advertisements with inlined JSON Schemas, subscriptions, binary
//! message frames decoded as JSON. A 100 Hz frame stream must arrive whole.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use react_foxglove::client::Client;
use react_foxglove::{run, FoxgloveConfig};
use react_messages::aero::cop_z;
use react_messages::rig::RigGeometry;
use react_messages::*;
use react_runtime::Bus;
use react_testkit::{free_port, spawn_node, NodeTask};

/// A frame whose left half reads lower pressure than the right, changing with `seq`.
fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5);
    for (k, tap) in RigGeometry::default().taps.iter().enumerate() {
        f.pressure_pa[k] = if tap.z_m < 0.0 { -30.0 - (seq % 7) as f32 } else { -10.0 };
    }
    f.drag_n = 1.3;
    f
}

struct Bridge {
    bus: Bus,
    node: NodeTask,
    client: Client,
}

async fn start() -> Bridge {
    let (bus, port) = (Bus::memory(), free_port());
    let node =
        spawn_node(&bus, "foxglove", move |b, s| run(FoxgloveConfig { port, ..FoxgloveConfig::default() }, b, s));
    let client = Client::connect(&format!("ws://127.0.0.1:{port}"), Duration::from_secs(10)).await.unwrap();
    Bridge { bus, node, client }
}

impl Bridge {
    /// Publishes `n` frames 10 ms apart on sim0 in the background.
    async fn feed(&self, n: u64) -> tokio::task::JoinHandle<()> {
        let frames = self.bus.publisher::<SensorFrame>(&topics::sensors(&RigName::new("sim0").unwrap())).await.unwrap();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(10));
            for seq in 0..n {
                tick.tick().await;
                frames.put(&frame(seq)).await.unwrap();
            }
        })
    }

    async fn stop(self) {
        self.node.stop(Duration::from_secs(5)).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foxglove_client_sees_every_frame_and_the_derived_cop_z() {
    let mut b = start().await;
    // Channels appear with their first message.
    let feeder = b.feed(400).await;
    let chans = b.client.channels(&["react/sim0/sensors", "derived/sim0/aero"], Duration::from_secs(10)).await.unwrap();
    for c in &chans {
        assert_eq!((c.encoding.as_str(), c.schema_encoding.as_str()), ("json", "jsonschema"), "{c:?}");
        assert!(!c.schema.contains("$ref"), "{c:?}");
    }
    b.client.subscribe(&[(1, chans[0].id), (2, chans[1].id)]).await.unwrap();

    let (mut raw_seqs, mut aero) = (Vec::new(), Vec::new());
    let until = tokio::time::Instant::now() + Duration::from_millis(1500);
    while let Some(m) = b.client.next_message(until).await.unwrap() {
        match m.subscription {
            1 => raw_seqs.push(m.json["seq"].as_u64().unwrap()),
            2 => aero.push((m.json["seq"].as_u64().unwrap(), m.json["cop_z"].as_f64().unwrap())),
            other => panic!("unknown subscription {other}"),
        }
    }
    feeder.abort();
    assert!(raw_seqs.len() >= 100, "{} frames in 1.5 s of a 100 Hz stream", raw_seqs.len());
    assert!(raw_seqs.windows(2).all(|w| w[1] == w[0] + 1), "a frame was lost: {raw_seqs:?}");
    assert!(aero.len() >= 100, "{}", aero.len());
    let geometry = RigGeometry::default();
    for (seq, c) in &aero {
        let expected = f64::from(cop_z(&frame(*seq).pressure_pa, &geometry).unwrap());
        assert!((c - expected).abs() < 1e-6, "seq {seq}: cop_z {c} vs {expected}");
    }
    assert!(aero.iter().any(|(_, c)| *c != aero[0].1), "CoP_z should vary with seq");
    b.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_payload_that_does_not_decode_is_counted_and_the_stream_goes_on() {
    let mut b = start().await;
    b.bus.put_raw(&topics::sensors(&RigName::new("sim0").unwrap()), vec![0xc1, 0x00, 0x01]).await.unwrap();
    let feeder = b.feed(300).await;
    let chans = b.client.channels(&["react/sim0/sensors"], Duration::from_secs(10)).await.unwrap();
    b.client.subscribe(&[(7, chans[0].id)]).await.unwrap();
    let until = tokio::time::Instant::now() + Duration::from_secs(5);
    let m = b.client.next_message(until).await.unwrap().expect("frames after the bad payload");
    assert_eq!(m.subscription, 7);
    feeder.abort();
    let (_, _, decode_errors, _, _) = b.node.stats.counts();
    assert_eq!(decode_errors, 1, "the malformed payload is counted once");
    b.stop().await;
}
