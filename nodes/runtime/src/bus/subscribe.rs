//! Subscribers: raw samples in arrival order, and typed ones that decode them.

use std::marker::PhantomData;
use std::sync::Arc;

use react_messages::{decode, Message};
use tokio::sync::mpsc;
use tracing::warn;

use super::{AliveToken, RawSample, Received};
use crate::memory::MemorySubscription;
use crate::ratelimit::RateLimited;
use crate::stats::StatsRecorder;

pub(super) enum SubscriptionGuard {
    Zenoh(#[allow(dead_code)] zenoh::pubsub::Subscriber<()>),
    Memory(#[allow(dead_code)] MemorySubscription),
}

/// Undecoded samples in arrival order.
pub struct RawSubscriber {
    pub(super) rx: mpsc::Receiver<RawSample>,
    pub(super) _guards: Vec<SubscriptionGuard>,
    pub(super) _graph: Vec<Option<AliveToken>>,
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
    pub(super) raw: RawSubscriber,
    pub(super) stats: Arc<StatsRecorder>,
    pub(super) decode_log: RateLimited,
    pub(super) _type: PhantomData<fn() -> M>,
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
