//! Typed publishers and the non-blocking [`Outbox`] in front of one.

use std::marker::PhantomData;
use std::sync::Arc;

use react_messages::{encode, Message};
use tokio::sync::mpsc;
use tracing::warn;
use zenoh::Wait;

use super::AliveToken;
use crate::error::RuntimeError;
use crate::memory::MemoryBus;
use crate::ratelimit::RateLimited;
use crate::stats::StatsRecorder;
use crate::Result;

/// A typed publisher.
pub struct Publisher<M> {
    pub(super) key: String,
    pub(super) inner: PublisherInner,
    pub(super) stats: Arc<StatsRecorder>,
    pub(super) _graph: Option<AliveToken>,
    pub(super) _type: PhantomData<fn(&M)>,
}

impl<M> std::fmt::Debug for Publisher<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher").field("key", &self.key).finish()
    }
}

pub(super) enum PublisherInner {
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
