//! The authenticated bus on real zenoh sessions over loopback: a process without the
//! credentials gets no link, an identity puts only where its rights say, and a wildcard
//! put cannot slip past a narrower right.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use react_runtime::{
    ensure_identities, free_loopback_endpoint, write_policy, Bus, BusArgs, Mode, Proof, RawSubscriber, Rights,
    SubscribeOptions,
};

const WAIT: Duration = Duration::from_secs(10);

fn access_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("react-access-test-{}-{}", std::process::id(), rand_suffix()));
    let users: Vec<String> = ["writer", "reader"].map(String::from).to_vec();
    ensure_identities(&d, &users).unwrap();
    let rights = [
        Rights { user: "writer".into(), publish: vec!["react/t/x".into()], ..Rights::default() },
        Rights { user: "reader".into(), ..Rights::default() },
    ];
    write_policy(&d, &rights, Proof::Password).unwrap();
    d
}

fn rand_suffix() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
}

fn as_user(ep: &str, dir: &Path, user: &str) -> BusArgs {
    BusArgs { access: Some(dir.to_path_buf()), user: Some(user.into()), ..BusArgs::connect_to(ep, Mode::Client) }
}

/// Payloads received on `sub` until `sentinel` arrives from `writer` (which keeps
/// publishing it while subscriptions propagate), plus what comes in 300 ms after.
async fn received_until_sentinel(sub: &mut RawSubscriber, writer: &Bus, sentinel: &[u8]) -> Vec<Vec<u8>> {
    let mut seen = Vec::new();
    tokio::time::timeout(WAIT, async {
        loop {
            writer.put_raw("react/t/x", sentinel.to_vec()).await.unwrap();
            while let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(50), sub.recv()).await {
                let done = s.payload == sentinel;
                seen.push(s.payload);
                if done {
                    return;
                }
            }
        }
    })
    .await
    .expect("the writer's sentinel arrives within the wait");
    while let Ok(Some(s)) = tokio::time::timeout(Duration::from_millis(300), sub.recv()).await {
        seen.push(s.payload);
    }
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_identities_with_the_right_put_are_delivered() {
    let dir = access_dir();
    let ep = free_loopback_endpoint().unwrap();
    let router_args =
        BusArgs { mode: Some(Mode::Router), listen: vec![ep.clone()], access: Some(dir.clone()), ..BusArgs::default() };
    let router = Bus::open(&router_args).await.unwrap();
    let listener = Bus::open(&as_user(&ep, &dir, "reader")).await.unwrap();
    let mut sub = listener.subscribe_raw("react/**", SubscribeOptions::default()).await.unwrap();
    let writer = Bus::open(&as_user(&ep, &dir, "writer")).await.unwrap();
    let reader = Bus::open(&as_user(&ep, &dir, "reader")).await.unwrap();

    // The writer's right holds (the sentinel arrives); then the reader tries the same key
    // and a wildcard that covers it.
    let _ = received_until_sentinel(&mut sub, &writer, b"ready").await;
    reader.put_raw("react/t/x", b"reader-exact".to_vec()).await.unwrap();
    reader.put_raw("react/**", b"reader-wildcard".to_vec()).await.unwrap();
    writer.put_raw("react/**", b"writer-wildcard".to_vec()).await.unwrap();
    let seen = received_until_sentinel(&mut sub, &writer, b"after").await;
    for refused in [&b"reader-exact"[..], b"reader-wildcard", b"writer-wildcard"] {
        assert!(!seen.iter().any(|p| p == refused), "{:?} was delivered: {seen:?}", String::from_utf8_lossy(refused));
    }
    assert!(seen.iter().any(|p| p == b"after"));

    // The router counted each refusal by the session that sent it (zenoh's own counters,
    // read from its admin space): the reader's two puts and the writer's wildcard.
    let denials = router.access_denials(WAIT).await.unwrap();
    let puts: Vec<_> = denials.iter().filter(|d| d.direction == "rx" && d.kind == "put").collect();
    assert_eq!(puts.iter().map(|d| d.count).sum::<u64>(), 3, "{denials:?}");
    let senders: std::collections::BTreeSet<&str> = puts.iter().map(|d| d.remote_zid.as_str()).collect();
    assert_eq!(senders.len(), 2, "{denials:?}");
    // The admin space that holds them is the router's own: a client's query is refused.
    let peek = reader.query("@/*/router/**", None, Duration::from_secs(1)).await.unwrap();
    assert!(peek.iter().all(|r| r.result.is_err()), "a client read the router's admin space: {peek:?}");

    // Without the credentials there is no link: open fails, or nothing it puts arrives.
    let stranger = BusArgs::connect_to(ep.clone(), Mode::Client);
    if let Ok(bus) = Bus::open(&stranger).await {
        bus.put_raw("react/t/x", b"stranger".to_vec()).await.unwrap();
        let seen = received_until_sentinel(&mut sub, &writer, b"last").await;
        assert!(!seen.iter().any(|p| p == b"stranger"), "an unauthenticated put arrived: {seen:?}");
        bus.close(Duration::from_secs(1)).await.ok();
    }
    for b in [reader, writer, listener, router] {
        b.close(Duration::from_secs(1)).await.ok();
    }
    let _ = std::fs::remove_dir_all(dir);
}

fn refused(opened: react_runtime::Result<Bus>) -> react_runtime::RuntimeError {
    match opened {
        Ok(_) => panic!("the session opened"),
        Err(e) => e,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joining_as_an_identity_without_a_password_is_an_error_naming_it() {
    let dir = access_dir();
    let e = refused(Bus::open(&as_user("tcp/127.0.0.1:9", &dir, "mallory")).await);
    assert!(e.to_string().contains("mallory"), "{e}");
    let no_user = BusArgs { user: None, ..as_user("tcp/127.0.0.1:9", &dir, "x") };
    let e = refused(Bus::open(&no_user).await);
    assert!(e.to_string().contains("--bus-user"), "{e}");
    let peer = BusArgs { mode: Some(Mode::Peer), ..as_user("tcp/127.0.0.1:9", &dir, "reader") };
    let e = refused(Bus::open(&peer).await);
    assert!(e.to_string().contains("peer is not allowed"), "{e}");
    let _ = std::fs::remove_dir_all(dir);
}
