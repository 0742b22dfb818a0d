//! The monitor node: bus subscriptions folded into a [`View`], an update broadcast every
//! `batch_ms`, a poller for liveliness and the e-stop, and the HTTP server.

use std::sync::Arc;
use std::time::Duration;

use futures_util::future::select_all;
use react_messages::rig::RigGeometry;
use react_messages::{now_ns, topics, RigName};
use react_runtime::{
    estop, Bus, FieldError, NodeConfig, RateLimited, RawSample, RawSubscriber, Shutdown, SubscribeOptions,
};
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc};
use tracing::{info, warn};

use crate::http;
use crate::view::View;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MonitorConfig {
    /// Address the page is served on (`0.0.0.0` to be reached from other hosts: anyone
    /// who reaches it can engage the e-stop, as on the bus).
    pub host: String,
    /// 0 picks a free port (logged).
    pub port: u16,
    /// The rig shown.
    pub rig: String,
    /// How often the page gets an update (every sample since the last one, batched).
    pub batch_ms: u64,
    /// Updates a slow page may fall behind before it skips ahead (told how many it lost).
    pub client_backlog: usize,
    /// Bus samples buffered per subscription before new ones are dropped (and counted).
    pub queue: usize,
    /// How often liveliness and the actuator bridge's status are polled.
    pub poll_ms: u64,
    /// The body whose taps the frames carry (CoP_z weights, the tap map).
    pub geometry: RigGeometry,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8080,
            rig: "sim0".into(),
            batch_ms: 100,
            client_backlog: 64,
            queue: 4096,
            poll_ms: 1000,
            geometry: RigGeometry::default(),
        }
    }
}

impl NodeConfig for MonitorConfig {
    fn validate(&self) -> Result<(), FieldError> {
        if self.host.trim().is_empty() {
            return Err(FieldError::new("host", "empty"));
        }
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        if !(10..=2000).contains(&self.batch_ms) {
            return Err(FieldError::new("batch_ms", format!("expected 10 to 2000, got {}", self.batch_ms)));
        }
        if !(200..=60_000).contains(&self.poll_ms) {
            return Err(FieldError::new("poll_ms", format!("expected 200 to 60000, got {}", self.poll_ms)));
        }
        if !(1..=4096).contains(&self.client_backlog) {
            return Err(FieldError::new("client_backlog", format!("expected 1 to 4096, got {}", self.client_backlog)));
        }
        if !(1..=1 << 20).contains(&self.queue) {
            return Err(FieldError::new("queue", format!("expected 1 to 2^20, got {}", self.queue)));
        }
        self.geometry.clone().validated().map(|_| ()).map_err(|e| FieldError::new("geometry", e.to_string()))
    }
}

/// What the HTTP handlers share.
#[derive(Debug, Clone)]
pub struct Shared {
    pub bus: Bus,
    pub rig: RigName,
    /// Serialised updates, newest last.
    pub updates: broadcast::Sender<Arc<str>>,
    /// The last update, for `/api/state` and a page's first paint.
    pub last: Arc<std::sync::Mutex<Option<Arc<str>>>>,
    /// Ends the pages' event streams.
    pub shutdown: Shutdown,
}

pub async fn run(config: MonitorConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    let (updates, _) = broadcast::channel(config.client_backlog);
    let shared =
        Shared { bus: bus.clone(), rig: rig.clone(), updates, last: Default::default(), shutdown: shutdown.clone() };
    let listener = tokio::net::TcpListener::bind((config.host.as_str(), config.port))
        .await
        .map_err(|e| anyhow::anyhow!("binding the monitoring page to {}:{}: {e}", config.host, config.port))?;
    let addr = listener.local_addr()?;
    let server = tokio::spawn(http::serve(listener, shared.clone(), shutdown.clone()));
    info!(url = %format!("http://{addr}/"), rig = %rig, "monitoring page ready");

    let opts = SubscribeOptions { capacity: config.queue };
    let mut subs = Vec::new();
    for key in
        [topics::sensors(&rig), topics::cmd(&rig), topics::setpoint(&rig), topics::episode(&rig), topics::stats_all()]
    {
        subs.push(bus.subscribe_raw(&key, opts).await?);
    }
    let (polled, mut polls) = mpsc::channel(4);
    let poller =
        tokio::spawn(poll(bus.clone(), rig.clone(), Duration::from_millis(config.poll_ms), polled, shutdown.clone()));
    let mut view = View::new(rig, config.geometry.clone());
    let mut tick = tokio::time::interval(Duration::from_millis(config.batch_ms));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let decode_log = RateLimited::per_second();
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            s = recv_any(&mut subs) => match s {
                Some(s) => on_sample(&mut view, &bus, &s, &decode_log),
                None => break,
            },
            p = polls.recv() => if let Some(p) = p { p.apply(&mut view) },
            _ = tick.tick() => publish(&mut view, &shared),
        }
    }
    poller.abort();
    if let Err(e) = server.await? {
        warn!("the HTTP server ended with an error: {e}");
    }
    Ok(())
}

fn on_sample(view: &mut View, bus: &Bus, s: &RawSample, log: &RateLimited) {
    bus.stats().received();
    if !view.on_sample(&s.key, &s.payload, s.recv_ns) {
        bus.stats().decode_error();
        if let Some(suppressed) = log.allow() {
            warn!(key = %s.key, suppressed, "a payload did not decode (counted, not shown)");
        }
    }
}

/// The next sample of any subscription (cancel-safe: each `recv` is).
async fn recv_any(subs: &mut [RawSubscriber]) -> Option<RawSample> {
    let (s, _, _) = select_all(subs.iter_mut().map(|s| Box::pin(s.recv()))).await;
    s
}

/// Sends the update to every page; a page that lags skips ahead (broadcast semantics).
fn publish(view: &mut View, shared: &Shared) {
    let Some(update) = view.take_update(now_ns()) else { return };
    match serde_json::to_string(&update) {
        Ok(json) => {
            let json: Arc<str> = json.into();
            if let Ok(mut last) = shared.last.lock() {
                *last = Some(json.clone());
            }
            // No page connected is not an error.
            let _ = shared.updates.send(json);
        }
        Err(e) => warn!("update not sent: {e}"),
    }
}

/// One poll's answers.
#[derive(Debug)]
struct Polled {
    alive: Option<Vec<String>>,
    actuator: Option<react_messages::ActuatorStatus>,
}

impl Polled {
    fn apply(self, view: &mut View) {
        if let Some(alive) = &self.alive {
            view.on_alive(alive);
        }
        view.on_actuator(self.actuator.as_ref());
    }
}

/// Liveliness and the actuator status every `every`, off the sample loop (queries wait).
async fn poll(bus: Bus, rig: RigName, every: Duration, out: mpsc::Sender<Polled>, shutdown: Shutdown) {
    let answer = every.mul_f32(0.8);
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = shutdown.wait() => return,
            _ = tick.tick() => {}
        }
        let alive = bus.alive_nodes(answer).await.map_err(|e| warn!("liveliness poll: {e}")).ok();
        let actuator = estop::status_within(&bus, &rig, answer).await.ok();
        if out.send(Polled { alive, actuator }).await.is_err() {
            return;
        }
    }
}
