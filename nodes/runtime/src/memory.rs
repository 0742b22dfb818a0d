//! The in-memory bus: same semantics as zenoh for one process (key-expression matching,
//! bounded subscriber queues, queries, liveliness), no network.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use react_messages::now_ns;
use tokio::sync::mpsc;
use zenoh::key_expr::KeyExpr;

use crate::bus::{deliver, IncomingQuery, RawSample, Reply, Responder};
use crate::ratelimit::RateLimited;
use crate::stats::StatsRecorder;

#[derive(Clone, Default)]
pub(crate) struct MemoryBus {
    state: Arc<Mutex<State>>,
}

#[derive(Default)]
struct State {
    next_id: u64,
    subs: Vec<Sub>,
    queryables: Vec<(u64, KeyExpr<'static>, mpsc::Sender<IncomingQuery>)>,
    alive: BTreeMap<String, usize>,
}

struct Sub {
    id: u64,
    keyexpr: KeyExpr<'static>,
    tx: mpsc::Sender<RawSample>,
    stats: Arc<StatsRecorder>,
    log: RateLimited,
}

/// Removes the subscription when dropped.
pub(crate) struct MemorySubscription {
    bus: MemoryBus,
    id: u64,
}

impl Drop for MemorySubscription {
    fn drop(&mut self) {
        self.bus.lock().subs.retain(|s| s.id != self.id);
    }
}

/// The reply channel of one in-memory query.
pub(crate) struct MemoryQueryResponder(mpsc::UnboundedSender<Reply>);

impl MemoryQueryResponder {
    pub(crate) fn send(self, reply: Reply) {
        // The querier may have timed out and gone; that is not an error for the replier.
        let _ = self.0.send(reply);
    }
}

impl MemoryBus {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock leaves plain data; keep going with it.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(crate) fn subscribe(
        &self,
        keyexpr: KeyExpr<'static>,
        tx: mpsc::Sender<RawSample>,
        stats: Arc<StatsRecorder>,
    ) -> MemorySubscription {
        let mut s = self.lock();
        s.next_id += 1;
        let id = s.next_id;
        s.subs.push(Sub { id, keyexpr, tx, stats, log: RateLimited::per_second() });
        MemorySubscription { bus: self.clone(), id }
    }

    pub(crate) fn publish(&self, key: &str, payload: Vec<u8>) {
        let Ok(ke) = KeyExpr::try_from(key) else {
            return;
        };
        let s = self.lock();
        for sub in s.subs.iter().filter(|sub| sub.keyexpr.intersects(&ke)) {
            let raw = RawSample { key: key.to_string(), payload: payload.clone(), recv_ns: now_ns() };
            deliver(&sub.tx, raw, &sub.stats, &sub.log);
        }
    }

    pub(crate) fn has_subscribers(&self, key: &str) -> bool {
        let Ok(ke) = KeyExpr::try_from(key) else {
            return false;
        };
        self.lock().subs.iter().any(|s| s.keyexpr.intersects(&ke))
    }

    pub(crate) fn set_alive(&self, key: &str, alive: bool) {
        let mut s = self.lock();
        if alive {
            *s.alive.entry(key.to_string()).or_default() += 1;
        } else if let Some(n) = s.alive.get_mut(key) {
            *n -= 1;
            if *n == 0 {
                s.alive.remove(key);
            }
        }
    }

    pub(crate) fn alive_keys(&self) -> Vec<String> {
        self.lock().alive.keys().cloned().collect()
    }

    pub(crate) fn queryable(&self, keyexpr: KeyExpr<'static>) -> mpsc::Receiver<IncomingQuery> {
        let (tx, rx) = mpsc::channel(64);
        let mut s = self.lock();
        s.next_id += 1;
        let id = s.next_id;
        s.queryables.push((id, keyexpr, tx));
        rx
    }

    pub(crate) async fn query(&self, ke: &KeyExpr<'static>, payload: Option<Vec<u8>>, timeout: Duration) -> Vec<Reply> {
        let (tx, mut rx) = mpsc::unbounded_channel();
        {
            let mut s = self.lock();
            s.queryables.retain(|(_, _, q)| !q.is_closed());
            for (_, qke, q) in s.queryables.iter().filter(|(_, qke, _)| qke.intersects(ke)) {
                let query = IncomingQuery {
                    key: qke.as_str().to_string(),
                    payload: payload.clone(),
                    responder: Responder::Memory(MemoryQueryResponder(tx.clone())),
                };
                let _ = q.try_send(query);
            }
        }
        drop(tx);
        let mut out = Vec::new();
        let deadline = tokio::time::Instant::now() + timeout;
        // Ends when every responder replied or was dropped, or at the timeout.
        while let Ok(Some(reply)) = tokio::time::timeout_at(deadline, rx.recv()).await {
            out.push(reply);
        }
        out
    }

    /// Ends every subscription and queryable (their `recv` returns `None`).
    pub(crate) fn close(&self) {
        let mut s = self.lock();
        s.subs.clear();
        s.queryables.clear();
        s.alive.clear();
    }
}
