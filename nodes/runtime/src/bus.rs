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
use zenoh::Wait;

use crate::args::BusArgs;
use crate::error::RuntimeError;
use crate::memory::{MemoryBus, MemoryQueryResponder, MemorySubscription};
use crate::ratelimit::RateLimited;
use crate::stats::StatsRecorder;
use crate::Result;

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

/// A typed publisher.
pub struct Publisher<M> {
    key: String,
    inner: PublisherInner,
    stats: Arc<StatsRecorder>,
    _graph: Option<AliveToken>,
    _type: PhantomData<fn(&M)>,
}

impl<M> std::fmt::Debug for Publisher<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher").field("key", &self.key).finish()
    }
}

enum PublisherInner {
    Zenoh(zenoh::pubsub::Publisher<'static>),
    Memory(MemoryBus, String),
}

impl<M: Message> Publisher<M> {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Encodes and publishes one message.
    pub async fn put(&self, msg: &M) -> Result<()> {
        let bytes = encode(msg)?;
        self.put_encoded(bytes).await
    }

    /// Publishes bytes that are already an encoded `M` (benchmarks, relays).
    pub async fn put_encoded(&self, bytes: Vec<u8>) -> Result<()> {
        match &self.inner {
            PublisherInner::Zenoh(p) => {
                p.put(bytes).await.map_err(|e| RuntimeError::zenoh(format!("put on {}", self.key), e))?
            }
            PublisherInner::Memory(m, key) => m.publish(key, bytes),
        }
        self.stats.published();
        Ok(())
    }

    /// Whether any subscriber currently matches this publisher's key.
    pub async fn has_subscribers(&self) -> Result<bool> {
        match &self.inner {
            PublisherInner::Zenoh(p) => p
                .matching_status()
                .await
                .map(|m| m.matching())
                .map_err(|e| RuntimeError::zenoh(format!("matching status of {}", self.key), e)),
            PublisherInner::Memory(m, key) => Ok(m.has_subscribers(key)),
        }
    }

    /// [`Publisher::has_subscribers`] from a non-async context.
    pub fn has_subscribers_blocking(&self) -> bool {
        match &self.inner {
            PublisherInner::Zenoh(p) => p.matching_status().wait().map(|m| m.matching()).unwrap_or(false),
            PublisherInner::Memory(m, key) => m.has_subscribers(key),
        }
    }

    /// Publishes from a non-async context (zenoh's `put` is non-blocking for express data
    /// unless the queue is congested).
    pub fn put_blocking(&self, msg: &M) -> Result<()> {
        let bytes = encode(msg)?;
        match &self.inner {
            PublisherInner::Zenoh(p) => {
                p.put(bytes).wait().map_err(|e| RuntimeError::zenoh(format!("put on {}", self.key), e))?
            }
            PublisherInner::Memory(m, key) => m.publish(key, bytes),
        }
        self.stats.published();
        Ok(())
    }
}

impl<M: Message> Publisher<M> {
    /// Turns the publisher into a bounded, non-blocking hand-off: [`Outbox::offer`] never
    /// awaits the network, a task does the publishing. Needs a tokio runtime.
    pub fn into_outbox(self, capacity: usize) -> Outbox<M> {
        let (tx, mut rx) = mpsc::channel::<M>(capacity.max(1));
        let stats = self.stats.clone();
        let key = self.key.clone();
        tokio::spawn(async move {
            let log = RateLimited::per_second();
            while let Some(m) = rx.recv().await {
                if let Err(e) = self.put(&m).await {
                    if let Some(suppressed) = log.allow() {
                        warn!(key = %self.key, suppressed, "publishing: {e}");
                    }
                }
            }
        });
        Outbox { tx, stats, key, log: RateLimited::per_second() }
    }
}

/// A publisher behind a bounded queue (see [`Publisher::into_outbox`]): what a control
/// loop uses so that a stalled link or router can never hold up a tick.
pub struct Outbox<M> {
    tx: mpsc::Sender<M>,
    stats: Arc<StatsRecorder>,
    key: String,
    log: RateLimited,
}

impl<M> std::fmt::Debug for Outbox<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outbox").field("key", &self.key).finish()
    }
}

impl<M: Message> Outbox<M> {
    /// Queues a message for publishing without waiting; `false` when the queue is full
    /// (the link has not drained it): dropped, counted in NodeStats `dropped`, logged.
    pub fn offer(&self, msg: M) -> bool {
        match self.tx.try_send(msg) {
            Ok(()) => true,
            Err(_) => {
                self.stats.dropped();
                if let Some(suppressed) = self.log.allow() {
                    warn!(key = %self.key, suppressed, "outgoing queue full: message dropped (link or router stalled)");
                }
                false
            }
        }
    }
}

enum SubscriptionGuard {
    Zenoh(#[allow(dead_code)] zenoh::pubsub::Subscriber<()>),
    Memory(#[allow(dead_code)] MemorySubscription),
}

/// Undecoded samples in arrival order.
pub struct RawSubscriber {
    rx: mpsc::Receiver<RawSample>,
    _guards: Vec<SubscriptionGuard>,
    _graph: Vec<Option<AliveToken>>,
}

impl std::fmt::Debug for RawSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawSubscriber").finish_non_exhaustive()
    }
}

impl RawSubscriber {
    /// The next sample; `None` once the bus is closed. Cancel-safe.
    pub async fn recv(&mut self) -> Option<RawSample> {
        self.rx.recv().await
    }

    /// A sample if one is queued, without waiting.
    pub fn try_recv(&mut self) -> Option<RawSample> {
        self.rx.try_recv().ok()
    }
}

/// Decoded messages of one type in arrival order. Payloads that fail to decode are
/// counted (`decode_errors`) and logged at most once a second, then skipped.
pub struct Subscriber<M> {
    raw: RawSubscriber,
    stats: Arc<StatsRecorder>,
    decode_log: RateLimited,
    _type: PhantomData<fn() -> M>,
}

impl<M> std::fmt::Debug for Subscriber<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscriber").finish_non_exhaustive()
    }
}

impl<M: Message> Subscriber<M> {
    /// The next message that decodes; `None` once the bus is closed. Cancel-safe.
    pub async fn recv(&mut self) -> Option<Received<M>> {
        loop {
            let raw = self.raw.recv().await?;
            if let Some(r) = self.accept(raw) {
                return Some(r);
            }
        }
    }

    /// The next queued message that decodes, without waiting.
    pub fn try_recv(&mut self) -> Option<Received<M>> {
        loop {
            let raw = self.raw.try_recv()?;
            if let Some(r) = self.accept(raw) {
                return Some(r);
            }
        }
    }

    fn accept(&mut self, raw: RawSample) -> Option<Received<M>> {
        match decode::<M>(&raw.payload) {
            Ok(msg) => {
                self.stats.received();
                if let Some(stamp) = msg.stamp_ns() {
                    self.stats.record_latency_ns(raw.recv_ns.saturating_sub(stamp));
                }
                Some(Received { key: raw.key, msg, recv_ns: raw.recv_ns, size: raw.payload.len() })
            }
            Err(e) => {
                self.stats.decode_error();
                if let Some(suppressed) = self.decode_log.allow() {
                    warn!(key = %raw.key, suppressed, error = %e, "dropped undecodable payload");
                }
                None
            }
        }
    }
}

/// A liveliness token; undeclared when dropped.
pub struct AliveToken {
    inner: Option<AliveInner>,
}

impl std::fmt::Debug for AliveToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AliveToken").finish_non_exhaustive()
    }
}

enum AliveInner {
    Zenoh(zenoh::liveliness::LivelinessToken),
    Memory(MemoryBus, String),
}

impl AliveToken {
    /// Undeclares the token now (otherwise on drop).
    pub async fn undeclare(mut self) -> Result<()> {
        match self.inner.take() {
            Some(AliveInner::Zenoh(t)) => {
                t.undeclare().await.map_err(|e| RuntimeError::zenoh("undeclaring liveliness", e))
            }
            Some(AliveInner::Memory(m, key)) => {
                m.set_alive(&key, false);
                Ok(())
            }
            None => Ok(()),
        }
    }
}

impl Drop for AliveToken {
    fn drop(&mut self) {
        if let Some(AliveInner::Memory(m, key)) = self.inner.take() {
            m.set_alive(&key, false);
        }
        // A zenoh token undeclares itself when dropped.
    }
}

/// One reply to a query: the replying key and its payload or error text.
#[derive(Debug, Clone)]
pub struct Reply {
    pub key: String,
    pub result: std::result::Result<Vec<u8>, String>,
}

/// Queries arriving at a queryable.
pub struct Queryable {
    inner: QueryableInner,
}

impl std::fmt::Debug for Queryable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Queryable").finish_non_exhaustive()
    }
}

enum QueryableInner {
    Zenoh(zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>),
    Memory(mpsc::Receiver<IncomingQuery>),
}

impl Queryable {
    /// The next query; `None` once the bus is closed. Cancel-safe.
    pub async fn recv(&mut self) -> Option<IncomingQuery> {
        match &mut self.inner {
            QueryableInner::Zenoh(q) => {
                let query = q.recv_async().await.ok()?;
                Some(IncomingQuery {
                    key: query.key_expr().as_str().to_owned(),
                    payload: query.payload().map(|p| p.to_bytes().into_owned()),
                    responder: Responder::Zenoh(query),
                })
            }
            QueryableInner::Memory(rx) => rx.recv().await,
        }
    }
}

/// A query to answer (once, or with an error).
pub struct IncomingQuery {
    pub(crate) key: String,
    pub(crate) payload: Option<Vec<u8>>,
    pub(crate) responder: Responder,
}

impl std::fmt::Debug for IncomingQuery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IncomingQuery").field("key", &self.key).finish_non_exhaustive()
    }
}

pub(crate) enum Responder {
    Zenoh(zenoh::query::Query),
    Memory(MemoryQueryResponder),
}

impl IncomingQuery {
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn payload(&self) -> Option<&[u8]> {
        self.payload.as_deref()
    }

    /// Decodes the payload as `M` (an absent payload is an error).
    pub fn decode<M: Message>(&self) -> std::result::Result<M, String> {
        let bytes = self.payload().ok_or_else(|| format!("query carries no {} payload", M::TYPE_NAME))?;
        decode::<M>(bytes).map_err(|e| e.to_string())
    }

    pub async fn reply(self, payload: Vec<u8>) -> Result<()> {
        match self.responder {
            Responder::Zenoh(q) => {
                q.reply(q.key_expr().clone(), payload).await.map_err(|e| RuntimeError::zenoh("replying to query", e))
            }
            Responder::Memory(r) => {
                r.send(Reply { key: self.key, result: Ok(payload) });
                Ok(())
            }
        }
    }

    pub async fn reply_message<M: Message>(self, msg: &M) -> Result<()> {
        let bytes = encode(msg)?;
        self.reply(bytes).await
    }

    pub async fn reply_err(self, message: &str) -> Result<()> {
        match self.responder {
            Responder::Zenoh(q) => {
                q.reply_err(message.as_bytes().to_vec()).await.map_err(|e| RuntimeError::zenoh("replying to query", e))
            }
            Responder::Memory(r) => {
                r.send(Reply { key: self.key, result: Err(message.to_string()) });
                Ok(())
            }
        }
    }
}
