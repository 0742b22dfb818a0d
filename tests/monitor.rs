//! `react nodes` and `react topics` see a live node and its stats.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::Duration;

use react_messages::NodeName;
use react_runtime::{Bus, BusArgs, Mode, Node};
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_and_topics_report_a_live_node() {
    let ep = free_endpoint();
    let router =
        Bus::open(&BusArgs { mode: Some(Mode::Router), listen: vec![ep.clone()], ..Default::default() }).await.unwrap();
    let node_bus = Bus::open(&BusArgs::connect_to(ep.clone(), Mode::Peer)).await.unwrap();
    let node = Node::join(NodeName::new("probe-node").unwrap(), &node_bus).await.unwrap();
    // A publisher that never publishes and a wildcard subscriber: graph tokens only.
    let _quiet = node.bus().publisher::<react_messages::EStop>("react/probe9/estop").await.unwrap();
    let _listen = node.bus().subscribe_raw("react/probe9/**", Default::default()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1200)).await;

    let ep1 = ep.clone();
    let run = move |args: &[&str]| {
        let out = Command::new(react_bin()).args(args).args(["--connect", &ep1]).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let ep2 = ep.clone();
    let nodes = tokio::task::spawn_blocking(move || {
        let out = Command::new(react_bin()).args(["nodes", "--json", "--connect", &ep2]).output().unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    })
    .await
    .unwrap();
    let entry: serde_json::Value = nodes
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .find(|v: &serde_json::Value| v["node"] == "probe-node")
        .unwrap_or_else(|| panic!("probe-node not listed: {nodes}"));
    assert_eq!(entry["alive"], true);
    assert_eq!(entry["stats"]["node"], "probe-node");
    assert!(entry["stats"]["published"].as_u64().unwrap() >= 1, "{entry}");

    let topics = tokio::task::spawn_blocking(move || run(&["topics", "--json", "--seconds", "2.5"])).await.unwrap();
    let stats: serde_json::Value = topics
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .find(|v: &serde_json::Value| v["key"] == "react/stats/probe-node")
        .unwrap_or_else(|| panic!("stats topic not seen: {topics}"));
    assert_eq!(stats["type"], "NodeStats");
    let hz = stats["rate_hz"].as_f64().unwrap();
    assert!((0.3..=2.0).contains(&hz), "stats at about 1 Hz, got {hz}");
    assert_eq!(stats["decode_errors"], 0);
    // About 1 s between two stats messages (several gaps in 2.5 s).
    let (lo, hi) = (stats["gap_min_ms"].as_f64().unwrap(), stats["gap_max_ms"].as_f64().unwrap());
    assert!(300.0 < lo && lo <= hi && hi < 3000.0, "stats gaps {lo}..{hi} ms: {stats}");

    // The silent declared topic is listed with its publisher and the matching subscriber;
    // the live stats key counts this node as publisher and no subscriber of its own.
    let quiet: serde_json::Value = topics
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .find(|v: &serde_json::Value| v["key"] == "react/probe9/estop")
        .unwrap_or_else(|| panic!("the declared, silent topic is not listed: {topics}"));
    assert_eq!((quiet["silent"].clone(), quiet["count"].clone()), (serde_json::json!(true), serde_json::json!(0)));
    assert_eq!(quiet["publishers"], serde_json::json!(["probe-node"]));
    assert_eq!(quiet["subscribers"], serde_json::json!(["probe-node"]));
    assert_eq!(stats["publishers"], serde_json::json!(["probe-node"]));
    assert_eq!(stats["subscribers"], serde_json::json!([]), "{stats}");

    node.finish(Duration::from_secs(2)).await.unwrap();
    router.close(Duration::from_secs(2)).await.unwrap();
}

#[test]
fn schema_prints_a_types_json_schema_and_names_the_types_when_it_does_not_know_one() {
    let out = Command::new(react_bin()).args(["schema", "sensorframe"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let schema: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(schema["title"], "SensorFrame");
    assert_eq!(schema["properties"]["pressure_pa"]["maxItems"], 64, "{schema}");
    let list = Command::new(react_bin()).arg("schema").output().unwrap();
    let names = String::from_utf8_lossy(&list.stdout);
    assert_eq!(names.lines().count(), 17, "{names}");
    assert!(names.lines().any(|l| l == "FlapSetpoint") && names.lines().any(|l| l == "PivStatus"), "{names}");
    let bad = Command::new(react_bin()).args(["schema", "Frame"]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("unknown message type \"Frame\"") && err.contains("EStopReset"),
        "{err}"
    );
}
