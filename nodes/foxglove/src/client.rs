//! A minimal client of the Foxglove WebSocket protocol (`foxglove.sdk.v1`): enough to check
//! a bridge from a test or a health check (handshake, advertisements, subscriptions,
//! binary message frames with JSON payloads).

use std::collections::HashMap;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use serde_json::{json, Value};
use tokio::net::TcpStream;
use tokio::time::Instant;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message as Ws;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

/// The subprotocol the SDK's server speaks.
pub const SUBPROTOCOL: &str = "foxglove.sdk.v1";

/// A channel as the server advertises it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct Advertised {
    pub id: u64,
    pub topic: String,
    pub encoding: String,
    pub schema_name: String,
    pub schema: String,
    pub schema_encoding: String,
}

/// One message frame: the subscription it answers, its log time and its JSON payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub subscription: u32,
    pub log_ns: u64,
    pub json: Value,
}

#[derive(Debug)]
pub struct Client {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
    channels: HashMap<String, Advertised>,
}

impl Client {
    /// Connects to `url` (`ws://host:port`), retrying until `timeout` while the server starts.
    pub async fn connect(url: &str, timeout: Duration) -> anyhow::Result<Client> {
        let deadline = Instant::now() + timeout;
        loop {
            let mut req = url.into_client_request()?;
            req.headers_mut().insert("sec-websocket-protocol", SUBPROTOCOL.parse()?);
            match tokio_tungstenite::connect_async(req).await {
                Ok((ws, resp)) => {
                    let agreed = resp.headers().get("sec-websocket-protocol").and_then(|v| v.to_str().ok());
                    anyhow::ensure!(agreed == Some(SUBPROTOCOL), "{url} agreed to {agreed:?}, not {SUBPROTOCOL}");
                    return Ok(Client { ws, channels: HashMap::new() });
                }
                Err(e) if Instant::now() > deadline => anyhow::bail!("no Foxglove server at {url}: {e}"),
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        }
    }

    /// Reads until every topic in `topics` has been advertised (channels appear with their
    /// first message), then returns them.
    pub async fn channels(&mut self, topics: &[&str], timeout: Duration) -> anyhow::Result<Vec<Advertised>> {
        let deadline = Instant::now() + timeout;
        while let Some(missing) = topics.iter().find(|t| !self.channels.contains_key(**t)) {
            let Ok(next) = tokio::time::timeout_at(deadline, self.ws.next()).await else {
                anyhow::bail!("{missing} not advertised within {timeout:?} (have {:?})", self.channels.keys());
            };
            let Some(m) = next.transpose()? else { anyhow::bail!("the server closed the connection") };
            self.take_advertisements(&m)?;
        }
        Ok(topics.iter().filter_map(|t| self.channels.get(*t).cloned()).collect())
    }

    /// Subscribes to `(subscription id, channel id)` pairs.
    pub async fn subscribe(&mut self, pairs: &[(u32, u64)]) -> anyhow::Result<()> {
        let subs: Vec<Value> = pairs.iter().map(|(id, ch)| json!({"id": id, "channelId": ch})).collect();
        let msg = json!({"op": "subscribe", "subscriptions": subs});
        Ok(self.ws.send(Ws::Text(msg.to_string().into())).await?)
    }

    /// The next message frame before `deadline`; `Ok(None)` when the deadline passes.
    pub async fn next_message(&mut self, deadline: Instant) -> anyhow::Result<Option<Received>> {
        loop {
            let Ok(next) = tokio::time::timeout_at(deadline, self.ws.next()).await else { return Ok(None) };
            let Some(m) = next.transpose()? else { anyhow::bail!("the server closed the connection") };
            match m {
                Ws::Binary(b) => return message_data(&b).map(Some),
                other => self.take_advertisements(&other)?,
            }
        }
    }

    fn take_advertisements(&mut self, m: &Ws) -> anyhow::Result<()> {
        let Ws::Text(t) = m else { return Ok(()) };
        let v: Value = serde_json::from_str(t)?;
        if v["op"] == "advertise" {
            let list: Vec<Advertised> = serde_json::from_value(v["channels"].clone())?;
            self.channels.extend(list.into_iter().map(|c| (c.topic.clone(), c)));
        }
        Ok(())
    }
}

/// Opcode 1: u32 subscription id, u64 log time (little-endian), then the payload.
fn message_data(b: &[u8]) -> anyhow::Result<Received> {
    anyhow::ensure!(b.len() >= 13 && b[0] == 1, "not a message-data frame ({} bytes, opcode {:?})", b.len(), b.first());
    let subscription = u32::from_le_bytes([b[1], b[2], b[3], b[4]]);
    let mut t = [0u8; 8];
    t.copy_from_slice(&b[5..13]);
    Ok(Received { subscription, log_ns: u64::from_le_bytes(t), json: serde_json::from_slice(&b[13..])? })
}
