//! The bridge node: one raw subscription, a channel per key as keys appear, derived
//! channels per rig.

use std::collections::HashMap;
use std::sync::Arc;

use foxglove::{ChannelBuilder, Context, RawChannel, Schema, WebSocketServer};
use react_messages::rig::RigGeometry;
use react_messages::topics::{self, MessageKind};
use react_messages::{decode, FlapCommand, RigName, SensorFrame};
use react_runtime::{Bus, FieldError, NodeConfig, RateLimited, RawSample, Shutdown, SubscribeOptions};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use react_messages::live::{self, Aero, Controller, RigView, TapGrid};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// Address the WebSocket server listens on (`0.0.0.0` to be reached from other hosts).
    pub host: String,
    /// 8765 is Foxglove's default; 0 picks a free port (logged).
    pub port: u16,
    /// The bus keys served, one key expression.
    pub keys: String,
    /// Bus samples buffered before the bridge drops (and counts) new ones.
    pub queue: usize,
    /// Messages kept per client before its oldest are dropped (a slow viewer only loses
    /// its own messages).
    pub client_backlog: usize,
    /// The body whose taps the frames carry (CoP_z weights, the tap grid).
    pub geometry: RigGeometry,
}

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8765,
            keys: topics::everything(),
            queue: 4096,
            client_backlog: 1024,
            geometry: RigGeometry::default(),
        }
    }
}

impl NodeConfig for FoxgloveConfig {
    fn validate(&self) -> Result<(), FieldError> {
        if self.host.trim().is_empty() {
            return Err(FieldError::new("host", "empty"));
        }
        if !self.keys.starts_with(topics::ROOT) {
            return Err(FieldError::new("keys", format!("{:?} is not under {:?}", self.keys, topics::ROOT)));
        }
        if !(1..=1 << 20).contains(&self.queue) {
            return Err(FieldError::new("queue", format!("expected 1 to 2^20, got {}", self.queue)));
        }
        if !(1..=1 << 20).contains(&self.client_backlog) {
            return Err(FieldError::new("client_backlog", format!("expected 1 to 2^20, got {}", self.client_backlog)));
        }
        self.geometry.clone().validated().map(|_| ()).map_err(|e| FieldError::new("geometry", e.to_string()))
    }
}

/// Foxglove channel names of the derived views of `rig` (not bus keys).
pub fn derived_channel(rig: &RigName, what: &str) -> String {
    format!("derived/{rig}/{what}")
}

/// Channels created so far, by name; the foxglove context owns them.
struct Channels {
    ctx: Arc<Context>,
    by_name: HashMap<String, Arc<RawChannel>>,
}

impl Channels {
    /// The channel `name` with `schema`, created on first use.
    fn get(
        &mut self,
        name: &str,
        schema: &str,
        json_schema: impl FnOnce() -> serde_json::Value,
    ) -> Option<Arc<RawChannel>> {
        if let Some(c) = self.by_name.get(name) {
            return Some(c.clone());
        }
        let schema = Schema::new(schema, "jsonschema", json_schema().to_string().into_bytes());
        match ChannelBuilder::new(name).message_encoding("json").schema(schema).context(&self.ctx).build_raw() {
            Ok(c) => {
                info!(channel = name, "channel advertised");
                self.by_name.insert(name.to_string(), c.clone());
                Some(c)
            }
            Err(e) => {
                warn!(channel = name, "cannot create the channel: {e}");
                None
            }
        }
    }

    /// Logs `msg` (JSON) on `name`, stamped with `log_ns`.
    fn log_json<T: Serialize + JsonSchema>(&mut self, name: &str, msg: &T, log_ns: u64) {
        let type_name = std::any::type_name::<T>().rsplit("::").next().unwrap_or("derived");
        let schema = || topics::inline_refs(schemars::schema_for!(T).to_value());
        let Some(c) = self.get(name, type_name, schema).filter(|c| c.has_sinks()) else { return };
        match serde_json::to_vec(msg) {
            Ok(bytes) => c.log_with_meta(&bytes, foxglove::PartialMetadata { log_time: Some(log_ns) }),
            Err(e) => warn!(channel = name, "not sent: {e}"),
        }
    }
}

pub async fn run(config: FoxgloveConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let ctx = Context::new();
    let server = WebSocketServer::new()
        .name("react-rs")
        .bind(config.host.clone(), config.port)
        .message_backlog_size(config.client_backlog)
        .context(&ctx)
        .start()
        .await
        .map_err(|e| {
            anyhow::anyhow!("starting the Foxglove WebSocket server on {}:{}: {e}", config.host, config.port)
        })?;
    info!(url = %format!("ws://{}:{}", config.host, server.port()), keys = %config.keys, "Foxglove bridge ready");
    let mut samples = bus.subscribe_raw(&config.keys, SubscribeOptions { capacity: config.queue }).await?;
    let mut bridge = Bridge {
        channels: Channels { ctx, by_name: HashMap::new() },
        views: HashMap::new(),
        geometry: config.geometry.clone(),
        stats: bus.stats().clone(),
        decode_log: RateLimited::per_second(),
    };
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            s = samples.recv() => match s {
                Some(s) => bridge.on_sample(&s),
                None => break,
            },
        }
    }
    server.stop().wait().await;
    Ok(())
}

struct Bridge {
    channels: Channels,
    views: HashMap<RigName, RigView>,
    geometry: RigGeometry,
    stats: Arc<react_runtime::StatsRecorder>,
    decode_log: RateLimited,
}

impl Bridge {
    /// Forwards a sample as JSON if a client subscribes to its key, then updates the
    /// rig's derived views. JSON is built only for channels with a subscriber, so an
    /// unwatched bridge costs a decode of the frames and commands, nothing more.
    fn on_sample(&mut self, s: &RawSample) {
        self.stats.received();
        let Some(kind) = MessageKind::of_key(&s.key) else { return };
        let channel = self.channels.get(&s.key, kind.name(), || kind.json_schema_inlined());
        if let Some(c) = channel.filter(|c| c.has_sinks()) {
            match kind.decode_to_json(&s.payload).map(|j| serde_json::to_vec(&j)) {
                Ok(Ok(bytes)) => c.log_with_meta(&bytes, foxglove::PartialMetadata { log_time: Some(s.recv_ns) }),
                Ok(Err(e)) => warn!(key = %s.key, "not forwarded: {e}"),
                Err(e) => return self.undecodable(&s.key, &e),
            }
        }
        if let Some(rig) = topics::rig_of_key(&s.key) {
            self.derive(kind, &rig, s);
        }
    }

    /// Counted in NodeStats (`decode_errors`); logged at most once a second.
    fn undecodable(&self, key: &str, e: &react_messages::DecodeError) {
        self.stats.decode_error();
        if let Some(suppressed) = self.decode_log.allow() {
            warn!(key, suppressed, "not forwarded: {e}");
        }
    }

    /// The derived views of a frame or a command. A payload that does not decode is
    /// counted here when no client took the raw key (which counts it otherwise).
    fn derive(&mut self, kind: MessageKind, rig: &RigName, s: &RawSample) {
        let raw_checked = self.channels.by_name.get(&s.key).is_some_and(|c| c.has_sinks());
        match kind {
            MessageKind::SensorFrame => {
                let f = match decode::<SensorFrame>(&s.payload) {
                    Ok(f) => f,
                    Err(e) if !raw_checked => return self.undecodable(&s.key, &e),
                    Err(_) => return,
                };
                let view = self.views.entry(rig.clone()).or_insert_with(|| RigView::new(self.geometry.clone()));
                let (aero, grid): (Aero, TapGrid) = view.on_frame(&f, s.recv_ns);
                let slow = view.decimate(aero);
                self.channels.log_json(&derived_channel(rig, "aero"), &aero, s.recv_ns);
                self.channels.log_json(&derived_channel(rig, "taps"), &grid, s.recv_ns);
                if let Some(slow) = slow {
                    self.channels.log_json(&derived_channel(rig, "aero_10hz"), &slow, s.recv_ns);
                }
            }
            MessageKind::FlapCommand => {
                let c = match decode::<FlapCommand>(&s.payload) {
                    Ok(c) => c,
                    Err(e) if !raw_checked => return self.undecodable(&s.key, &e),
                    Err(_) => return,
                };
                let d: Controller = live::controller(&c);
                self.channels.log_json(&derived_channel(rig, "controller"), &d, s.recv_ns);
            }
            _ => {}
        }
    }
}
