//! The [`Bus`]: typed publish/subscribe, queries and liveliness over zenoh or in memory.

use std::marker::PhantomData;
use std::sync::Arc;
use std::time::Duration;

use react_messages::topics::Endpoint;
use react_messages::{decode, encode, now_ns, topics, Message, NodeName};
use tokio::sync::mpsc;
use tracing::warn;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::{CongestionControl, Priority};

use crate::args::BusArgs;
use crate::error::RuntimeError;
use crate::memory::MemoryBus;
use crate::ratelimit::RateLimited;
use crate::stats::StatsRecorder;
use crate::Result;

mod publish;
mod query;
mod subscribe;

use publish::PublisherInner;
pub use publish::{Outbox, Publisher};
pub(crate) use query::Responder;
use query::{AliveInner, QueryableInner};
pub use query::{AliveToken, IncomingQuery, Queryable, Reply};
use subscribe::SubscriptionGuard;
pub use subscribe::{RawSubscriber, Subscriber};

/// The counters' name of a bus no node has claimed (tools): it announces no graph tokens.
const UNNAMED: &str = "unnamed";

/// One payload as it arrived, before decoding.
#[derive(Debug, Clone)]
pub struct RawSample {
    pub key: String,
    pub payload: Vec<u8>,
    /// Receive time (ns since the Unix epoch), taken in the transport callback.
    pub recv_ns: u64,
}

/// A decoded message with where and when it arrived.
#[derive(Debug, Clone)]
pub struct Received<M> {
    pub key: String,
    pub msg: M,
    pub recv_ns: u64,
    /// Encoded size in bytes.
    pub size: usize,
}

/// Subscriber settings.
#[derive(Debug, Clone, Copy)]
pub struct SubscribeOptions {
    /// Messages buffered between the transport callback and `recv`. When full, new
    /// messages are dropped, counted in NodeStats (`dropped`) and logged.
    pub capacity: usize,
}

impl Default for SubscribeOptions {
    fn default() -> Self {
        // 10 s of one 100 Hz topic: a node that falls this far behind is broken anyway.
        Self { capacity: 1024 }
    }
}

/// A connection to the bus, with the counters of the node that uses it. Cheap to clone.
#[derive(Clone)]
pub struct Bus {
    backend: Backend,
    stats: Arc<StatsRecorder>,
}

impl std::fmt::Debug for Bus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = match self.backend {
            Backend::Zenoh(_) => "zenoh",
            Backend::Memory(_) => "memory",
        };
        f.debug_struct("Bus").field("backend", &kind).field("node", &self.stats.node()).finish()
    }
}

#[derive(Clone)]
enum Backend {
    Zenoh(zenoh::Session),
    Memory(MemoryBus),
}

fn key_expr(key: &str) -> Result<KeyExpr<'static>> {
    KeyExpr::try_from(key.to_string()).map_err(|e| RuntimeError::config("key expression", format!("{key:?}: {e}")))
}

impl Bus {
    /// Opens a zenoh session as `args` say.
    pub async fn open(args: &BusArgs) -> Result<Bus> {
        let config = args.to_zenoh_config()?;
        let session = zenoh::open(config).await.map_err(|e| RuntimeError::zenoh("opening session", e))?;
        Ok(Bus { backend: Backend::Zenoh(session), stats: Arc::new(StatsRecorder::new(UNNAMED)) })
    }

    /// A fresh in-memory bus (one per test); clone it or use [`Bus::for_node`] to give
    /// several nodes their own handles.
    pub fn memory() -> Bus {
        Bus { backend: Backend::Memory(MemoryBus::default()), stats: Arc::new(StatsRecorder::new(UNNAMED)) }
    }

    /// The same bus with another node's counters.
    pub fn for_node(&self, stats: Arc<StatsRecorder>) -> Bus {
        Bus { backend: self.backend.clone(), stats }
    }

    /// This handle's counters.
    pub fn stats(&self) -> &Arc<StatsRecorder> {
        &self.stats
    }

    /// A publisher of `M` on `key`.
    pub async fn publisher<M: Message>(&self, key: &str) -> Result<Publisher<M>> {
        let ke = key_expr(key)?;
        let inner = match &self.backend {
            Backend::Zenoh(s) => {
                // Express: no batching delay on the 100 Hz path. Control data drops on a
                // congested link (a stalled loop is worse than a lost tick, which the
                // bridge's watchdog handles); records wait for the link (M::REALTIME).
                let p = s
                    .declare_publisher(ke)
                    .congestion_control(congestion::<M>())
                    .priority(Priority::DataHigh)
                    .express(true)
                    .await
                    .map_err(|e| RuntimeError::zenoh(format!("declaring publisher on {key}"), e))?;
                PublisherInner::Zenoh(p)
            }
            Backend::Memory(m) => PublisherInner::Memory(m.clone(), key.to_string()),
        };
        let graph = self.announce(Endpoint::Publisher, key).await;
        Ok(Publisher { key: key.to_string(), inner, stats: self.stats.clone(), _graph: graph, _type: PhantomData })
    }

    /// A typed subscriber on a key expression (wildcards allowed).
    pub async fn subscribe<M: Message>(&self, keyexpr: &str) -> Result<Subscriber<M>> {
        self.subscribe_with(keyexpr, SubscribeOptions::default()).await
    }

    pub async fn subscribe_with<M: Message>(&self, keyexpr: &str, opts: SubscribeOptions) -> Result<Subscriber<M>> {
        let raw = self.subscribe_raw(keyexpr, opts).await?;
        Ok(Subscriber { raw, stats: self.stats.clone(), decode_log: RateLimited::per_second(), _type: PhantomData })
    }

    /// One typed subscriber on several key expressions, their samples in one arrival
    /// order (`Received::key` says which): a node serving several rigs waits on one queue.
    pub async fn subscribe_each<M: Message>(&self, keyexprs: &[String]) -> Result<Subscriber<M>> {
        let raw = self.subscribe_raw_each(keyexprs, SubscribeOptions::default()).await?;
        Ok(Subscriber { raw, stats: self.stats.clone(), decode_log: RateLimited::per_second(), _type: PhantomData })
    }

    /// A subscriber that hands over payloads undecoded (logger, `react tap`).
    pub async fn subscribe_raw(&self, keyexpr: &str, opts: SubscribeOptions) -> Result<RawSubscriber> {
        self.subscribe_raw_each(&[keyexpr.to_string()], opts).await
    }

    async fn subscribe_raw_each(&self, keyexprs: &[String], opts: SubscribeOptions) -> Result<RawSubscriber> {
        let (tx, rx) = mpsc::channel(opts.capacity.max(1));
        let (mut guards, mut graph) = (Vec::with_capacity(keyexprs.len()), Vec::with_capacity(keyexprs.len()));
        for keyexpr in keyexprs {
            guards.push(self.declare_into(keyexpr, tx.clone()).await?);
            graph.push(self.announce(Endpoint::Subscriber, keyexpr).await);
        }
        Ok(RawSubscriber { rx, _guards: guards, _graph: graph })
    }

    /// Samples on `keyexpr` delivered into `tx` from the transport callback.
    async fn declare_into(&self, keyexpr: &str, tx: mpsc::Sender<RawSample>) -> Result<SubscriptionGuard> {
        let ke = key_expr(keyexpr)?;
        Ok(match &self.backend {
            Backend::Zenoh(s) => {
                let stats = self.stats.clone();
                let log = RateLimited::per_second();
                let sub = s
                    .declare_subscriber(ke)
                    .callback(move |sample| {
                        if sample.kind() != zenoh::sample::SampleKind::Put {
                            return;
                        }
                        // Stamp first: the latency is publish → callback, not our copies.
                        let recv_ns = now_ns();
                        let raw = RawSample {
                            key: sample.key_expr().as_str().to_owned(),
                            payload: sample.payload().to_bytes().into_owned(),
                            recv_ns,
                        };
                        deliver(&tx, raw, &stats, &log);
                    })
                    .await
                    .map_err(|e| RuntimeError::zenoh(format!("declaring subscriber on {keyexpr}"), e))?;
                SubscriptionGuard::Zenoh(sub)
            }
            Backend::Memory(m) => SubscriptionGuard::Memory(m.subscribe(ke, tx, self.stats.clone())),
        })
    }

    /// Publishes already-encoded bytes (tools that relay or inject payloads). Waits on a
    /// congested link: tools are not on the 100 Hz path.
    pub async fn put_raw(&self, key: &str, payload: Vec<u8>) -> Result<()> {
        let ke = key_expr(key)?;
        match &self.backend {
            Backend::Zenoh(s) => s
                .put(ke, payload)
                .congestion_control(CongestionControl::Block)
                .priority(Priority::DataHigh)
                .express(true)
                .await
                .map_err(|e| RuntimeError::zenoh(format!("put on {key}"), e))?,
            Backend::Memory(m) => m.publish(key, payload),
        }
        self.stats.published();
        Ok(())
    }

    /// Declares `react/@alive/<node>`; the token lives until dropped or undeclared.
    pub async fn declare_alive(&self, node: &NodeName) -> Result<AliveToken> {
        self.declare_token(topics::alive(node)).await
    }

    /// The graph token of a node's publisher or subscriber (`topics::graph_token`), held
    /// as long as it is. Tools (an unnamed bus) announce nothing; a token the bus refuses
    /// is logged and the endpoint works without it.
    async fn announce(&self, endpoint: Endpoint, keyexpr: &str) -> Option<AliveToken> {
        let node = Some(self.stats.node()).filter(|n| *n != UNNAMED).and_then(|n| NodeName::new(n).ok())?;
        match self.declare_token(topics::graph_token(&node, endpoint, keyexpr)).await {
            Ok(t) => Some(t),
            Err(e) => {
                warn!(keyexpr, "the {endpoint:?} is not announced to `react topics`: {e}");
                None
            }
        }
    }

    async fn declare_token(&self, key: String) -> Result<AliveToken> {
        match &self.backend {
            Backend::Zenoh(s) => {
                let token = s
                    .liveliness()
                    .declare_token(key_expr(&key)?)
                    .await
                    .map_err(|e| RuntimeError::zenoh(format!("declaring liveliness {key}"), e))?;
                Ok(AliveToken { inner: Some(AliveInner::Zenoh(token)) })
            }
            Backend::Memory(m) => {
                m.set_alive(&key, true);
                Ok(AliveToken { inner: Some(AliveInner::Memory(m.clone(), key)) })
            }
        }
    }

    /// Names of the nodes whose liveliness token is visible now.
    pub async fn alive_nodes(&self, timeout: Duration) -> Result<Vec<String>> {
        let keys = self.liveliness_keys(&topics::alive_all(), timeout).await?;
        let mut names: Vec<String> = keys.iter().filter_map(|k| topics::node_of_key(k).map(str::to_string)).collect();
        names.sort();
        names.dedup();
        Ok(names)
    }

    /// Every node's declared publishers and subscribers now: (node, endpoint, key
    /// expression), sorted, from their graph tokens.
    pub async fn graph(&self, timeout: Duration) -> Result<Vec<(String, Endpoint, String)>> {
        let keys = self.liveliness_keys(&topics::graph_all(), timeout).await?;
        let mut graph: Vec<_> = keys.iter().filter_map(|k| topics::parse_graph_token(k)).collect();
        graph.sort();
        graph.dedup();
        Ok(graph)
    }

    /// The keys of the liveliness tokens `pattern` matches.
    async fn liveliness_keys(&self, pattern: &str, timeout: Duration) -> Result<Vec<String>> {
        match &self.backend {
            Backend::Zenoh(s) => {
                let replies = s
                    .liveliness()
                    .get(key_expr(pattern)?)
                    .timeout(timeout)
                    .await
                    .map_err(|e| RuntimeError::zenoh("liveliness query", e))?;
                let mut keys = Vec::new();
                while let Ok(reply) = replies.recv_async().await {
                    if let Ok(sample) = reply.result() {
                        keys.push(sample.key_expr().as_str().to_string());
                    }
                }
                Ok(keys)
            }
            Backend::Memory(m) => Ok(m.alive_keys().into_iter().filter(|k| topics::key_matches(pattern, k)).collect()),
        }
    }

    /// Waits until `node`'s liveliness token is visible (a child process has joined).
    pub async fn wait_for_node(&self, node: &str, timeout: Duration) -> Result<()> {
        let deadline = tokio::time::Instant::now() + timeout;
        while !self.alive_nodes(Duration::from_millis(200)).await?.iter().any(|n| n == node) {
            if tokio::time::Instant::now() >= deadline {
                return Err(RuntimeError::Timeout(timeout, format!("node {node} to join the bus")));
            }
        }
        Ok(())
    }

    /// Serves queries on `key` (simulator control, checkpoints).
    pub async fn queryable(&self, key: &str) -> Result<Queryable> {
        let ke = key_expr(key)?;
        let inner = match &self.backend {
            Backend::Zenoh(s) => QueryableInner::Zenoh(
                s.declare_queryable(ke)
                    .await
                    .map_err(|e| RuntimeError::zenoh(format!("declaring queryable on {key}"), e))?,
            ),
            Backend::Memory(m) => QueryableInner::Memory(m.queryable(ke)),
        };
        Ok(Queryable { inner })
    }

    /// Sends a query and collects every reply that arrives within `timeout`.
    pub async fn query(&self, key: &str, payload: Option<Vec<u8>>, timeout: Duration) -> Result<Vec<Reply>> {
        let ke = key_expr(key)?;
        match &self.backend {
            Backend::Zenoh(s) => {
                let mut get = s.get(ke).timeout(timeout);
                if let Some(p) = payload {
                    get = get.payload(p);
                }
                let replies = get.await.map_err(|e| RuntimeError::zenoh(format!("query {key}"), e))?;
                let mut out = Vec::new();
                while let Ok(reply) = replies.recv_async().await {
                    out.push(match reply.into_result() {
                        Ok(sample) => Reply {
                            key: sample.key_expr().as_str().to_owned(),
                            result: Ok(sample.payload().to_bytes().into_owned()),
                        },
                        Err(e) => Reply {
                            key: key.to_string(),
                            result: Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
                        },
                    });
                }
                Ok(out)
            }
            Backend::Memory(m) => Ok(m.query(&ke, payload, timeout).await),
        }
    }

    /// The zenoh session id (None on the memory bus).
    pub fn session_id(&self) -> Option<String> {
        match &self.backend {
            Backend::Zenoh(s) => Some(s.zid().to_string()),
            Backend::Memory(_) => None,
        }
    }

    /// What this router's access control has refused so far, per source and message kind
    /// (zenoh's own counters; see [`crate::denials`]). Empty on the memory bus. Needs the
    /// admin space, which an authenticated router enables (`BusArgs::to_zenoh_config`).
    pub async fn access_denials(&self, timeout: Duration) -> Result<Vec<crate::Denial>> {
        let Backend::Zenoh(s) = &self.backend else { return Ok(Vec::new()) };
        let key = format!("@/{}/router/metrics", s.zid());
        let selector = (key_expr(&key)?, "compression=false;per_key=false;descriptors=false");
        let replies =
            s.get(selector).timeout(timeout).await.map_err(|e| RuntimeError::zenoh(format!("query {key}"), e))?;
        let mut text = String::new();
        while let Ok(reply) = replies.recv_async().await {
            match reply.into_result() {
                Ok(sample) => text.push_str(&String::from_utf8_lossy(&sample.payload().to_bytes())),
                Err(e) => {
                    let why = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                    return Err(RuntimeError::zenoh(format!("query {key}"), why));
                }
            }
        }
        Ok(crate::denials::parse_denials(&text))
    }

    /// Typed query: encodes the request, decodes each reply (errors become `Err`).
    pub async fn query_typed<Req: Message, Rep: Message>(
        &self,
        key: &str,
        request: &Req,
        timeout: Duration,
    ) -> Result<Vec<std::result::Result<Rep, String>>> {
        let replies = self.query(key, Some(encode(request)?), timeout).await?;
        Ok(replies.into_iter().map(|r| r.result.and_then(|b| decode::<Rep>(&b).map_err(|e| e.to_string()))).collect())
    }

    /// Closes the session, waiting at most `timeout` (zenoh's close can block on peers).
    pub async fn close(&self, timeout: Duration) -> Result<()> {
        match &self.backend {
            Backend::Zenoh(s) => match tokio::time::timeout(timeout, s.close()).await {
                Ok(r) => r.map_err(|e| RuntimeError::zenoh("closing session", e)),
                Err(_) => Err(RuntimeError::Timeout(timeout, "the zenoh session to close".into())),
            },
            Backend::Memory(m) => {
                m.close();
                Ok(())
            }
        }
    }
}

fn congestion<M: Message>() -> CongestionControl {
    if M::REALTIME {
        CongestionControl::Drop
    } else {
        CongestionControl::Block
    }
}

/// Hands a sample from a transport callback to the subscriber's queue without blocking.
pub(crate) fn deliver(tx: &mpsc::Sender<RawSample>, raw: RawSample, stats: &StatsRecorder, log: &RateLimited) {
    match tx.try_send(raw) {
        Ok(()) => {}
        Err(mpsc::error::TrySendError::Full(raw)) => {
            stats.dropped();
            if let Some(suppressed) = log.allow() {
                warn!(key = %raw.key, suppressed, "subscriber queue full: message dropped (node falling behind)");
            }
        }
        // The subscriber was dropped; nothing is waiting for this message.
        Err(mpsc::error::TrySendError::Closed(_)) => {}
    }
}
