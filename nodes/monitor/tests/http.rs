//! The monitor on the in-memory bus, read over plain HTTP: the page and its script are
//! served, server-sent updates carry every frame of a 100 Hz stream in order, and the
//! e-stop endpoint publishes a stop (and says when no bridge confirms it) but takes only
//! JSON.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use react_messages::*;
use react_monitor::{run, MonitorConfig};
use react_runtime::Bus;
use react_testkit::{eventually, free_port, spawn_node, NodeTask};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

struct Monitor {
    bus: Bus,
    port: u16,
    node: NodeTask,
}

async fn start() -> Monitor {
    let (bus, port) = (Bus::memory(), free_port());
    let config = MonitorConfig { port, batch_ms: 50, poll_ms: 500, ..MonitorConfig::default() };
    let node = spawn_node(&bus, "monitor", move |b, s| run(config, b, s));
    let what = format!("the monitor to listen on {port}");
    eventually(Duration::from_secs(5), &what, || async { TcpStream::connect(("127.0.0.1", port)).await.ok() }).await;
    Monitor { bus, port, node }
}

/// One HTTP/1.1 request; returns the status and the body.
async fn request(port: u16, method: &str, path: &str, content_type: &str, body: &str) -> (u16, String) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).await.unwrap();
    let req = format!(
        "{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    tokio::time::timeout(Duration::from_secs(10), s.read_to_string(&mut out)).await.unwrap().unwrap();
    let status = out.split(' ').nth(1).unwrap().parse().unwrap();
    let body = out.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    (status, body)
}

fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, now_ns(), 15.0, 1.225, 1.5e-5);
    f.pressure_pa.iter_mut().enumerate().for_each(|(k, p)| *p = -10.0 - (k as u64 * seq % 5) as f32);
    f.drag_n = 1.3;
    f
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn updates_carry_every_frame_and_the_page_is_served() {
    let m = start().await;
    let (status, html) = request(m.port, "GET", "/", "text/plain", "").await;
    assert!(status == 200 && html.contains("monitor.js") && html.contains("estop-button"), "{status}");
    assert_eq!(request(m.port, "GET", "/monitor.js", "text/plain", "").await.0, 200);
    assert_eq!(request(m.port, "GET", "/api/state", "text/plain", "").await.0, 503, "nothing received yet");

    let mut events = TcpStream::connect(("127.0.0.1", m.port)).await.unwrap();
    events.write_all(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut lines = BufReader::new(events).lines();
    let frames = m.bus.publisher::<SensorFrame>(&topics::sensors(&RigName::new("sim0").unwrap())).await.unwrap();
    let feed = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        for seq in 1..=150 {
            tick.tick().await;
            frames.put(&frame(seq)).await.unwrap();
        }
    });
    let mut seqs = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while seqs.last() != Some(&150) {
        let line = tokio::time::timeout_at(deadline, lines.next_line()).await.expect("updates").unwrap().unwrap();
        let Some(data) = line.strip_prefix("data: ") else { continue };
        let u: serde_json::Value = serde_json::from_str(data).unwrap();
        seqs.extend(u["batch"]["seq"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()));
        assert_eq!(u["batch"]["seq"].as_array().unwrap().len(), u["batch"]["cop_z"].as_array().unwrap().len());
    }
    feed.await.unwrap();
    assert_eq!(seqs, (1..=150).collect::<Vec<_>>(), "every frame, in order, once");
    let (status, state) = request(m.port, "GET", "/api/state", "text/plain", "").await;
    assert!(status == 200 && state.contains("\"rig\":\"sim0\""), "{status} {state}");
    m.node.stop(Duration::from_secs(5)).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_estop_endpoint_publishes_a_stop_and_takes_only_json() {
    let m = start().await;
    let mut stops = m.bus.subscribe::<EStop>(&topics::estop(&RigName::new("sim0").unwrap())).await.unwrap();

    // Another site's form post (no JSON content type) is refused and sends nothing.
    let (status, _) = request(m.port, "POST", "/api/estop", "application/x-www-form-urlencoded", "operator=x").await;
    assert_eq!(status, 415);
    let (status, body) = request(m.port, "POST", "/api/estop", "application/json", "{\"operator\": 3}").await;
    assert!((400..500).contains(&status), "{status} {body}");
    assert!(stops.try_recv().is_none(), "a refused request published a stop");

    // No bridge on this bus: the stop goes out, and the answer says nobody confirmed it.
    let (status, body) = request(m.port, "POST", "/api/estop", "application/json", "{\"operator\": \" ada \"}").await;
    assert_eq!(status, 503, "{body}");
    assert!(body.contains("\"latched\":false") && body.contains("no actuator bridge answered"), "{body}");
    let stop = tokio::time::timeout(Duration::from_secs(2), stops.recv()).await.unwrap().unwrap().msg;
    assert!(stop.engage);
    assert_eq!(
        (stop.source.as_str(), stop.reason.as_str()),
        ("monitor page (ada)", "e-stop button on the monitoring page")
    );

    // An unnamed operator still stops the rig.
    request(m.port, "POST", "/api/estop", "application/json", "{}").await;
    let stop = tokio::time::timeout(Duration::from_secs(2), stops.recv()).await.unwrap().unwrap().msg;
    assert_eq!(stop.source, "monitor page (no operator named)");
    m.node.stop(Duration::from_secs(5)).await.unwrap();
}
