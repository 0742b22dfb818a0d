//! The test kit the node crates' tests share: a node under test as a task on a bus
//! ([`spawn_node`]), readiness waits on what the node declares (its graph tokens) and on
//! conditions ([`eventually`]) instead of fixed sleeps, a bounded stop, free loopback
//! ports. Every wait is bounded and names what it waited for when it gives up.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use react_messages::topics::Endpoint;
use react_runtime::{Bus, Shutdown, StatsRecorder};
use tokio::task::JoinHandle;

/// The default bound of a wait.
pub const WAIT: Duration = Duration::from_secs(10);

/// How often a condition is polled.
const POLL: Duration = Duration::from_millis(5);

/// A node running as a task on a test's bus.
#[derive(Debug)]
pub struct NodeTask {
    /// The name its bus handle carries (its counters and graph tokens).
    pub name: String,
    /// Its counters.
    pub stats: Arc<StatsRecorder>,
    pub shutdown: Shutdown,
    handle: JoinHandle<anyhow::Result<()>>,
    observer: Bus,
}

/// Starts `run(node_bus, shutdown)` as a task: `node_bus` is `bus` named `name` (so the
/// node's counters are [`NodeTask::stats`] and its endpoints announce themselves).
pub fn spawn_node<F, Fut>(bus: &Bus, name: &str, run: F) -> NodeTask
where
    F: FnOnce(Bus, Shutdown) -> Fut,
    Fut: Future<Output = anyhow::Result<()>> + Send + 'static,
{
    let stats = Arc::new(StatsRecorder::new(name));
    let shutdown = Shutdown::new();
    let handle = tokio::spawn(run(bus.for_node(stats.clone()), shutdown.clone()));
    NodeTask { name: name.to_string(), stats, shutdown, handle, observer: bus.clone() }
}

impl NodeTask {
    /// Waits until the node has subscribed to each of `keys` (exactly as it subscribes),
    /// at most `within`; panics naming the keys still missing.
    pub async fn subscribed(&self, keys: &[String], within: Duration) {
        self.declared(Endpoint::Subscriber, keys, within).await;
    }

    /// Waits until the node has declared a publisher on each of `keys`.
    pub async fn publishing(&self, keys: &[String], within: Duration) {
        self.declared(Endpoint::Publisher, keys, within).await;
    }

    async fn declared(&self, endpoint: Endpoint, keys: &[String], within: Duration) {
        let what = format!("{} to declare {endpoint:?}s on {keys:?}", self.name);
        eventually(within, &what, || async {
            let graph = self.observer.graph(Duration::from_millis(200)).await.ok()?;
            let missing =
                keys.iter().any(|k| !graph.iter().any(|(n, e, g)| *n == self.name && *e == endpoint && g == k));
            (!missing).then_some(())
        })
        .await;
    }

    /// Whether the node's task has ended (by itself: an error, or its own stop).
    pub fn is_finished(&self) -> bool {
        self.handle.is_finished()
    }

    /// Triggers the shutdown and returns the node's result, waiting at most `within`;
    /// panics when it does not end in time or its task panicked.
    pub async fn stop(self, within: Duration) -> anyhow::Result<()> {
        self.shutdown.trigger();
        self.join(within).await
    }

    /// The node's result once it ends by itself, waiting at most `within`.
    pub async fn join(self, within: Duration) -> anyhow::Result<()> {
        match tokio::time::timeout(within, self.handle).await {
            Ok(Ok(result)) => result,
            Ok(Err(e)) => panic!("{}'s task panicked: {e}", self.name),
            Err(_) => panic!("{} did not end within {within:?}", self.name),
        }
    }
}

/// Polls `probe` until it gives `Some`, at most `within`; panics naming `what`.
pub async fn eventually<T, Fut>(within: Duration, what: &str, mut probe: impl FnMut() -> Fut) -> T
where
    Fut: Future<Output = Option<T>>,
{
    let deadline = tokio::time::Instant::now() + within;
    loop {
        if let Some(v) = probe().await {
            return v;
        }
        if tokio::time::Instant::now() >= deadline {
            panic!("waited {within:?} for {what}");
        }
        tokio::time::sleep(POLL).await;
    }
}

/// A free loopback TCP port (bound, then released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or_else(|e| panic!("no free loopback TCP port: {e}"))
}

/// A free loopback UDP address `127.0.0.1:<port>` (bound, then released).
pub fn free_udp_addr() -> String {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.to_string())
        .unwrap_or_else(|e| panic!("no free loopback UDP port: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use react_messages::{topics, RigName, SensorFrame};

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_node_is_ready_once_it_has_subscribed_and_stops_within_the_bound() {
        let bus = Bus::memory();
        let key = topics::sensors(&RigName::new("kit0").unwrap_or_else(|e| panic!("{e}")));
        let k = key.clone();
        let node = spawn_node(&bus, "probe", move |bus, shutdown| async move {
            // Subscribes late: a fixed sleep shorter than this would race.
            tokio::time::sleep(Duration::from_millis(300)).await;
            let _sub = bus.subscribe::<SensorFrame>(&k).await?;
            shutdown.wait().await;
            Ok(())
        });
        let started = tokio::time::Instant::now();
        node.subscribed(std::slice::from_ref(&key), WAIT).await;
        assert!(started.elapsed() >= Duration::from_millis(300), "ready before it subscribed");
        assert!(!node.is_finished());
        node.stop(WAIT).await.unwrap_or_else(|e| panic!("{e}"));
    }

    #[tokio::test]
    #[should_panic(expected = "waited 50ms for nothing")]
    async fn eventually_gives_up_naming_what_it_waited_for() {
        eventually(Duration::from_millis(50), "nothing", || async { None::<()> }).await;
    }
}
