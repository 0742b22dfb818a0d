//! The bridge on the in-memory bus, read by a WebSocket client that speaks the Foxglove
//! protocol (`foxglove.sdk.v1`): advertisements with inlined JSON Schemas, subscriptions,
//! binary message frames decoded as JSON. A 100 Hz frame stream must arrive whole.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use react_foxglove::{run, FoxgloveConfig};
use react_messages::aero::cop_z;
use react_messages::rig::RigGeometry;
use react_messages::*;
use react_runtime::{Bus, Shutdown, StatsRecorder};
use serde_json::{json, Value};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message as Ws;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

type Client = WebSocketStream<MaybeTlsStream<TcpStream>>;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

async fn connect(port: u16) -> Client {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    loop {
        let mut req = format!("ws://127.0.0.1:{port}").into_client_request().unwrap();
        req.headers_mut().insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
        match tokio_tungstenite::connect_async(req).await {
            Ok((ws, resp)) => {
                assert_eq!(resp.headers()["sec-websocket-protocol"], "foxglove.sdk.v1");
                return ws;
            }
            Err(e) if tokio::time::Instant::now() > deadline => panic!("no Foxglove server on {port}: {e}"),
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
}

/// A frame whose left half reads lower pressure than the right, changing with `seq`.
fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5);
    for (k, tap) in RigGeometry::default().taps.iter().enumerate() {
        f.pressure_pa[k] = if tap.z_m < 0.0 { -30.0 - (seq % 7) as f32 } else { -10.0 };
    }
    f.drag_n = 1.3;
    f
}

/// Reads text messages until the channels named in `topics` are all advertised.
async fn advertised(ws: &mut Client, topics: &[&str]) -> HashMap<String, Value> {
    let mut found = HashMap::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while topics.iter().any(|t| !found.contains_key(*t)) {
        let m = tokio::time::timeout_at(deadline, ws.next()).await.expect("advertisements in time").unwrap().unwrap();
        let Ws::Text(t) = m else { continue };
        let v: Value = serde_json::from_str(&t).unwrap();
        if v["op"] == "advertise" {
            for c in v["channels"].as_array().unwrap() {
                found.insert(c["topic"].as_str().unwrap().to_string(), c.clone());
            }
        }
    }
    found
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foxglove_client_sees_every_frame_and_the_derived_cop_z() {
    let bus = Bus::memory();
    let stats = Arc::new(StatsRecorder::new("foxglove"));
    let shutdown = Shutdown::new();
    let port = free_port();
    let config = FoxgloveConfig { port, ..FoxgloveConfig::default() };
    let (node_bus, s) = (bus.for_node(stats.clone()), shutdown.clone());
    let node = tokio::spawn(async move { run(config, node_bus, s).await });
    let mut ws = connect(port).await;

    let rig = RigName::new("sim0").unwrap();
    let frames = bus.publisher::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    // Channels appear with their first message: publish until both are advertised.
    let publisher = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        for seq in 0..400u64 {
            tick.tick().await;
            frames.put(&frame(seq)).await.unwrap();
        }
    });
    let chans = advertised(&mut ws, &["react/sim0/sensors", "derived/sim0/aero"]).await;
    let raw = &chans["react/sim0/sensors"];
    let aero = &chans["derived/sim0/aero"];
    for c in [raw, aero] {
        assert_eq!((c["encoding"].as_str(), c["schemaEncoding"].as_str()), (Some("json"), Some("jsonschema")), "{c}");
        assert!(!c["schema"].as_str().unwrap().contains("$ref"), "{c}");
    }
    let sub = json!({"op": "subscribe", "subscriptions": [
        {"id": 1, "channelId": raw["id"]}, {"id": 2, "channelId": aero["id"]}]});
    ws.send(Ws::Text(sub.to_string().into())).await.unwrap();

    // One second of messages: opcode 1, subscription id, log time, JSON payload.
    let (mut raw_seqs, mut aero_seen) = (Vec::new(), Vec::new());
    let until = tokio::time::Instant::now() + Duration::from_millis(1500);
    while let Ok(Some(Ok(m))) = tokio::time::timeout_at(until, ws.next()).await {
        let Ws::Binary(b) = m else { continue };
        assert_eq!(b[0], 1, "message data opcode");
        let sub_id = u32::from_le_bytes(b[1..5].try_into().unwrap());
        let v: Value = serde_json::from_slice(&b[13..]).unwrap();
        match sub_id {
            1 => raw_seqs.push(v["seq"].as_u64().unwrap()),
            2 => aero_seen.push((v["seq"].as_u64().unwrap(), v["cop_z"].as_f64().unwrap())),
            other => panic!("unknown subscription {other}"),
        }
    }
    publisher.abort();
    assert!(raw_seqs.len() >= 100, "{} frames in 1.5 s of a 100 Hz stream", raw_seqs.len());
    assert!(raw_seqs.windows(2).all(|w| w[1] == w[0] + 1), "a frame was lost: {raw_seqs:?}");
    assert!(aero_seen.len() >= 100, "{}", aero_seen.len());
    let geometry = RigGeometry::default();
    for (seq, c) in &aero_seen {
        let expected = f64::from(cop_z(&frame(*seq).pressure_pa, &geometry).unwrap());
        assert!((c - expected).abs() < 1e-6, "seq {seq}: cop_z {c} vs {expected}");
    }
    assert!(aero_seen.iter().any(|(_, c)| *c != aero_seen[0].1), "CoP_z should vary with seq");
    shutdown.trigger();
    tokio::time::timeout(Duration::from_secs(5), node).await.expect("stops").unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_payload_that_does_not_decode_is_counted_and_the_stream_goes_on() {
    let bus = Bus::memory();
    let stats = Arc::new(StatsRecorder::new("foxglove"));
    let shutdown = Shutdown::new();
    let port = free_port();
    let (node_bus, s) = (bus.for_node(stats.clone()), shutdown.clone());
    let node =
        tokio::spawn(async move { run(FoxgloveConfig { port, ..FoxgloveConfig::default() }, node_bus, s).await });
    let mut ws = connect(port).await;
    let rig = RigName::new("sim0").unwrap();
    bus.put_raw(&topics::sensors(&rig), vec![0xc1, 0x00, 0x01]).await.unwrap();
    let frames = bus.publisher::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let publisher = tokio::spawn(async move {
        for seq in 0..300u64 {
            frames.put(&frame(seq)).await.unwrap();
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    let chans = advertised(&mut ws, &["react/sim0/sensors"]).await;
    assert!(chans.contains_key("react/sim0/sensors"));
    publisher.abort();
    let (_, _, decode_errors, _, _) = stats.counts();
    assert_eq!(decode_errors, 1, "the malformed payload is counted once");
    shutdown.trigger();
    tokio::time::timeout(Duration::from_secs(5), node).await.expect("stops").unwrap().unwrap();
}
