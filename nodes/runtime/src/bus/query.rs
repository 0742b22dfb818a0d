//! Liveliness tokens and queries (the request/reply side of the bus).

use react_messages::{decode, encode, Message};
use tokio::sync::mpsc;

use crate::error::RuntimeError;
use crate::memory::{MemoryBus, MemoryQueryResponder};
use crate::Result;

/// A liveliness token; undeclared when dropped.
pub struct AliveToken {
    pub(super) inner: Option<AliveInner>,
}

impl std::fmt::Debug for AliveToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AliveToken").finish_non_exhaustive()
    }
}

pub(super) enum AliveInner {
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
    pub(super) inner: QueryableInner,
}

impl std::fmt::Debug for Queryable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Queryable").finish_non_exhaustive()
    }
}

pub(super) enum QueryableInner {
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
