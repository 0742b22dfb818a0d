//! The bus interface, on the in-memory backend and on zenoh over loopback.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use react_messages::{encode, topics, FlapCommand, NodeName, RigName, SensorFrame, SimControlReply, SimControlRequest};
use react_runtime::{Bus, BusArgs, Mode, Node, SubscribeOptions};

const WAIT: Duration = Duration::from_secs(10);

fn frame(seq: u64) -> SensorFrame {
    SensorFrame::zeroed(seq, react_messages::now_ns(), 15.0, 1.225, 1.5e-5)
}

/// A rig of this test process alone, in case a bus of these tests ever reaches a running
/// graph (whose rig sim0 it would otherwise drive).
fn rig() -> RigName {
    RigName::new(format!("bustest{}", std::process::id())).unwrap()
}

/// A router and a peer connected to it on a fresh loopback port, multicast off: nothing
/// else on the machine is reached (a peer without `connect` would also join the default
/// loopback router, a running graph's).
async fn zenoh_pair() -> (Bus, Bus) {
    let ep = react_runtime::free_loopback_endpoint().unwrap();
    let a =
        Bus::open(&BusArgs { listen: vec![ep.clone()], mode: Some(Mode::Router), ..Default::default() }).await.unwrap();
    let b = Bus::open(&BusArgs::connect_to(ep, Mode::Peer)).await.unwrap();
    (a, b)
}

async fn pub_sub_roundtrip(publisher_bus: Bus, subscriber_bus: Bus) {
    let key = topics::sensors(&rig());
    let mut sub = subscriber_bus.subscribe::<SensorFrame>(&topics::rig_all(&rig())).await.unwrap();
    let publisher = publisher_bus.publisher::<SensorFrame>(&key).await.unwrap();
    // zenoh subscriptions propagate asynchronously: publish until the first arrives.
    let first = tokio::time::timeout(WAIT, async {
        let mut seq = 0;
        loop {
            publisher.put(&frame(seq)).await.unwrap();
            seq += 1;
            if let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(50), sub.recv()).await {
                return r;
            }
        }
    })
    .await
    .expect("first frame within the wait");
    assert_eq!(first.key, key);
    let base = first.msg.seq + 1;
    // Drain anything still in flight from the discovery loop.
    while let Ok(Some(_)) = tokio::time::timeout(Duration::from_millis(100), sub.recv()).await {}
    // At about the loop's rate: frames use the drop-on-congestion policy, so a burst with
    // no spacing on a loaded machine may lose some by design (seen once in a full suite run).
    for i in 0..50 {
        publisher.put(&frame(base + 1000 + i)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    for i in 0..50 {
        let r = tokio::time::timeout(WAIT, sub.recv()).await.unwrap().unwrap();
        assert_eq!(r.msg.seq, base + 1000 + i, "in order, none lost");
    }

    // Garbage and wrong types on the same key are counted, not delivered, not fatal.
    publisher_bus.put_raw(&key, vec![0xde, 0xad]).await.unwrap();
    publisher_bus
        .put_raw(
            &key,
            encode(&FlapCommand {
                seq: 1,
                t_ns: 0,
                action: [0.0; 2],
                controller: "x".into(),
                policy_version: 0,
                compute_us: 0.0,
            })
            .unwrap(),
        )
        .await
        .unwrap();
    publisher.put(&frame(999_999)).await.unwrap();
    let r = tokio::time::timeout(WAIT, sub.recv()).await.unwrap().unwrap();
    assert_eq!(r.msg.seq, 999_999);
    let (_, _, decode_errors, _, _) = subscriber_bus.stats().counts();
    assert_eq!(decode_errors, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_bus_delivers_in_order_and_counts_bad_payloads() {
    let bus = Bus::memory();
    let stats = std::sync::Arc::new(react_runtime::StatsRecorder::new("sub"));
    pub_sub_roundtrip(bus.clone(), bus.for_node(stats)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_bus_delivers_in_order_and_counts_bad_payloads() {
    let (a, b) = zenoh_pair().await;
    pub_sub_roundtrip(a.clone(), b.clone()).await;
    a.close(WAIT).await.unwrap();
    b.close(WAIT).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_subscriber_queue_drops_and_counts() {
    let bus = Bus::memory();
    let mut sub = bus.subscribe_with::<SensorFrame>("react/**", SubscribeOptions { capacity: 4 }).await.unwrap();
    let p = bus.publisher::<SensorFrame>(&topics::sensors(&rig())).await.unwrap();
    for i in 0..10 {
        p.put(&frame(i)).await.unwrap();
    }
    let mut got = vec![];
    while let Some(r) = sub.try_recv() {
        got.push(r.msg.seq);
    }
    assert_eq!(got, vec![0, 1, 2, 3]);
    assert_eq!(bus.stats().counts().3, 6, "six dropped");
}

async fn query_roundtrip(server: Bus, client: Bus) {
    let key = topics::sim_control(&rig());
    let mut q = server.queryable(&key).await.unwrap();
    tokio::spawn(async move {
        while let Some(query) = q.recv().await {
            match query.decode::<SimControlRequest>() {
                Ok(req) => {
                    let reply = SimControlReply {
                        ok: true,
                        message: "set".into(),
                        seq: 5,
                        u_inf_mps: req.u_inf_mps.unwrap_or(15.0),
                        seed: req.seed.unwrap_or(0),
                        no_flaps: false,
                    };
                    query.reply_message(&reply).await.unwrap();
                }
                Err(e) => query.reply_err(&e).await.unwrap(),
            }
        }
    });
    let req = SimControlRequest { u_inf_mps: Some(20.0), seed: Some(3), ..Default::default() };
    let replies = tokio::time::timeout(WAIT, async {
        loop {
            let r = client.query_typed::<_, SimControlReply>(&key, &req, Duration::from_secs(2)).await.unwrap();
            if !r.is_empty() {
                return r;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
    .unwrap();
    let reply = replies[0].as_ref().unwrap();
    assert_eq!((reply.u_inf_mps, reply.seed), (20.0, 3));
    // A malformed request gets an error reply naming the type.
    let bad = client.query(&key, Some(vec![1, 2, 3]), Duration::from_secs(2)).await.unwrap();
    let err = bad[0].result.as_ref().unwrap_err();
    assert!(err.contains("SimControlRequest"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queries_work_on_both_backends() {
    let m = Bus::memory();
    query_roundtrip(m.clone(), m).await;
    let (a, b) = zenoh_pair().await;
    query_roundtrip(a.clone(), b.clone()).await;
    a.close(WAIT).await.unwrap();
    b.close(WAIT).await.unwrap();
}

async fn liveliness_and_stats(host: Bus, observer: Bus) {
    let name = NodeName::new("unit-node").unwrap();
    let mut stats = observer.subscribe::<react_messages::NodeStats>(&topics::stats_all()).await.unwrap();
    let node = Node::join(name.clone(), &host).await.unwrap();
    let seen = tokio::time::timeout(WAIT, async {
        loop {
            let nodes = observer.alive_nodes(Duration::from_millis(500)).await.unwrap();
            if nodes.contains(&"unit-node".to_string()) {
                return;
            }
        }
    })
    .await;
    assert!(seen.is_ok(), "liveliness token visible");
    let s = tokio::time::timeout(WAIT, stats.recv()).await.unwrap().unwrap();
    assert_eq!(s.msg.node, "unit-node");
    node.finish(Duration::from_secs(2)).await.ok();
    let gone = tokio::time::timeout(WAIT, async {
        loop {
            if !observer.alive_nodes(Duration::from_millis(500)).await.unwrap().contains(&"unit-node".to_string()) {
                return;
            }
        }
    })
    .await;
    assert!(gone.is_ok(), "token undeclared at finish");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_announce_liveliness_and_stats() {
    let m = Bus::memory();
    liveliness_and_stats(m.clone(), m).await;
    let (a, b) = zenoh_pair().await;
    liveliness_and_stats(a, b.clone()).await;
    b.close(WAIT).await.unwrap();
}
