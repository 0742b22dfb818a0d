//! The sensor-bridge node: a receive thread on the observation port, one SensorFrame per
//! good datagram, everything else dropped, counted and logged with its sender.

use std::net::{IpAddr, SocketAddr, UdpSocket};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::{now_ns, topics, FlowConditions, RigName, SensorFrame};
use react_runtime::{Bus, FieldError, NodeConfig, Outbox, RateLimited, Shutdown, StatsRecorder, Subscriber};
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::channels::{ChannelMap, Channels, Flow};

/// Frames queued between the receive thread and the bus, at most: 100 ms at 100 Hz. A
/// link stalled longer than that loses frames (counted) instead of stalling the receiver.
const OUTBOX_FRAMES: usize = 10;

/// Where U, ρ and ν come from (the PXI does not send them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlowSource {
    /// The fixed values below (the tunnel's PID holds U to ±0.25 %).
    Config,
    /// The latest FlowConditions on `react/<rig>/tunnel/flow`; the values below until the
    /// first one arrives.
    Topic,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowConfig {
    pub source: FlowSource,
    pub u_inf_mps: f32,
    pub rho_kgm3: f32,
    pub nu_m2s: f32,
    /// With `topic`: warn when no update arrived for this long, s.
    pub stale_after_s: f64,
}

impl Default for FlowConfig {
    fn default() -> Self {
        Self { source: FlowSource::Config, u_inf_mps: 15.0, rho_kgm3: 1.225, nu_m2s: 1.5e-5, stale_after_s: 10.0 }
    }
}

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorBridgeConfig {
    pub rig: String,
    /// The observation port (the lab's default: all interfaces, 16388).
    pub bind_addr: String,
    /// Accepted senders: IP addresses (`10.0.0.2`) or `ip:port`. Empty: anyone.
    pub allow_from: Vec<String>,
    /// The PXI's clock period, ms: a longer silence between datagrams is a gap.
    pub period_ms: f64,
    pub channels: ChannelMap,
    pub flow: FlowConfig,
}

impl Default for SensorBridgeConfig {
    fn default() -> Self {
        Self {
            rig: "tunnel".into(),
            bind_addr: "0.0.0.0:16388".into(),
            allow_from: Vec::new(),
            period_ms: 10.0,
            channels: ChannelMap::default(),
            flow: FlowConfig::default(),
        }
    }
}

/// One allow-list entry.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Allowed {
    Ip(IpAddr),
    Addr(SocketAddr),
}

fn parse_allow(s: &str) -> Result<Allowed, String> {
    s.parse::<SocketAddr>()
        .map(Allowed::Addr)
        .or_else(|_| s.parse::<IpAddr>().map(Allowed::Ip))
        .map_err(|_| format!("{s:?} is neither an IP address nor ip:port"))
}

impl NodeConfig for SensorBridgeConfig {
    fn validate(&self) -> Result<(), FieldError> {
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        self.bind_addr
            .parse::<SocketAddr>()
            .map_err(|e| FieldError::new("bind_addr", format!("{:?}: {e}", self.bind_addr)))?;
        for (i, a) in self.allow_from.iter().enumerate() {
            parse_allow(a).map_err(|e| FieldError::new(format!("allow_from[{i}]"), e))?;
        }
        if !(self.period_ms.is_finite() && (1.0..=1000.0).contains(&self.period_ms)) {
            return Err(FieldError::new("period_ms", format!("expected 1 to 1000, got {}", self.period_ms)));
        }
        self.channels.validated()?;
        let f = &self.flow;
        let probe = FlowConditions { t_ns: 0, u_inf_mps: f.u_inf_mps, rho_kgm3: f.rho_kgm3, nu_m2s: f.nu_m2s };
        react_messages::Message::validate(&probe).map_err(|e| FieldError::new("flow", e))?;
        if !(f.stale_after_s.is_finite() && f.stale_after_s > 0.0) {
            return Err(FieldError::new("flow.stale_after_s", "must be > 0"));
        }
        Ok(())
    }
}

/// The latest flow conditions and when they arrived.
type SharedFlow = Arc<Mutex<(Flow, Option<Instant>)>>;

/// Runs the bridge until shutdown.
pub async fn run(config: SensorBridgeConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    let channels = config.channels.validated()?;
    let allow =
        config.allow_from.iter().map(|a| parse_allow(a)).collect::<Result<Vec<_>, _>>().map_err(anyhow::Error::msg)?;
    let socket = UdpSocket::bind(&config.bind_addr)
        .with_context(|| format!("binding the observation port {}", config.bind_addr))?;
    socket.set_read_timeout(Some(Duration::from_millis(100)))?;
    let publisher = bus.publisher::<SensorFrame>(&topics::sensors(&rig)).await?.into_outbox(OUTBOX_FRAMES);
    let f = &config.flow;
    let flow: SharedFlow =
        Arc::new(Mutex::new((Flow { u_inf_mps: f.u_inf_mps, rho_kgm3: f.rho_kgm3, nu_m2s: f.nu_m2s }, None)));

    let flow_task = match f.source {
        FlowSource::Topic => {
            let sub = bus.subscribe::<FlowConditions>(&topics::tunnel_flow(&rig)).await?;
            Some(tokio::spawn(follow_flow(sub, flow.clone(), shutdown.clone())))
        }
        FlowSource::Config => None,
    };
    info!(
        rig = %rig,
        bind = %socket.local_addr().map(|a| a.to_string()).unwrap_or_default(),
        allow = ?config.allow_from,
        flow = ?f.source,
        "sensor bridge listening"
    );
    let rx = Receiver {
        socket,
        channels,
        allow,
        publisher,
        flow,
        flow_source: f.source,
        stale_after: Duration::from_secs_f64(f.stale_after_s),
        period: Duration::from_secs_f64(config.period_ms / 1e3),
        stats: bus.stats().clone(),
        shutdown: shutdown.clone(),
    };
    let thread = std::thread::Builder::new().name("pxi-rx".into()).spawn(move || rx.run())?;
    let r = tokio::task::spawn_blocking(move || thread.join()).await;
    shutdown.trigger();
    if let Some(t) = flow_task {
        let _ = t.await;
    }
    match r {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => anyhow::bail!("the receive thread panicked"),
        Err(e) => anyhow::bail!("joining the receive thread: {e}"),
    }
}

/// Keeps the shared flow conditions at the tunnel's latest, stamped with when they came.
async fn follow_flow(mut sub: Subscriber<FlowConditions>, flow: SharedFlow, shutdown: Shutdown) {
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            m = sub.recv() => match m {
                Some(m) => {
                    let c = m.msg;
                    if let Ok(mut g) = flow.lock() {
                        *g = (Flow { u_inf_mps: c.u_inf_mps, rho_kgm3: c.rho_kgm3, nu_m2s: c.nu_m2s }, Some(Instant::now()));
                    }
                }
                None => break,
            }
        }
    }
}

struct Receiver {
    socket: UdpSocket,
    channels: Channels,
    allow: Vec<Allowed>,
    publisher: Outbox<SensorFrame>,
    flow: SharedFlow,
    flow_source: FlowSource,
    stale_after: Duration,
    period: Duration,
    stats: Arc<StatsRecorder>,
    shutdown: Shutdown,
}

impl Receiver {
    fn allowed(&self, from: SocketAddr) -> bool {
        self.allow.is_empty()
            || self.allow.iter().any(|a| match a {
                Allowed::Ip(ip) => *ip == from.ip(),
                Allowed::Addr(addr) => *addr == from,
            })
    }

    /// The flow conditions to stamp on a frame; on the topic source, a warning (at most
    /// every 10 s after the first) while they are stale.
    fn current_flow(&self, warned: &mut bool, log: &RateLimited) -> Flow {
        let (flow, updated) =
            self.flow.lock().map(|g| *g).unwrap_or((Flow { u_inf_mps: 0.0, rho_kgm3: 1.225, nu_m2s: 1.5e-5 }, None));
        if self.flow_source == FlowSource::Topic {
            let stale = updated.is_none_or(|t| t.elapsed() > self.stale_after);
            if stale && (!*warned || log.allow().is_some()) {
                warn!(
                    u = flow.u_inf_mps,
                    "no recent FlowConditions on the tunnel/flow topic: stamping the last known (or configured) U"
                );
                *warned = true;
            }
        }
        flow
    }

    /// 1.5 periods without a datagram since the last good one: the PXI's ticks in between
    /// were lost or late, each counted as a deadline miss.
    fn count_gap(&self, last_good: Option<Instant>, arrived: Instant, seq: u64, log: &RateLimited) {
        let Some(prev) = last_good else { return };
        let dt = arrived - prev;
        if dt <= self.period.mul_f64(1.5) {
            return;
        }
        let missing = (dt.as_secs_f64() / self.period.as_secs_f64()).round() as u64 - 1;
        for _ in 0..missing.max(1) {
            self.stats.deadline_miss();
        }
        if let Some(suppressed) = log.allow() {
            warn!(seq, gap_ms = dt.as_secs_f64() * 1e3, missing, suppressed, "gap in the PXI stream");
        }
    }

    fn run(self) {
        // One byte more than a datagram, so that an oversize one is seen as such.
        let mut buf = [0u8; react_messages::pxi::OBS_BYTES + 1];
        let mut seq = 0u64;
        let mut last_good: Option<Instant> = None;
        let mut flow_warned = false;
        let (bad_log, sender_log, gap_log, flow_log) = (
            RateLimited::per_second(),
            RateLimited::per_second(),
            RateLimited::per_second(),
            RateLimited::new(Duration::from_secs(10)),
        );
        while !self.shutdown.is_triggered() {
            let (n, from) = match self.socket.recv_from(&mut buf) {
                Ok(x) => x,
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
                Err(e) => {
                    if let Some(suppressed) = bad_log.allow() {
                        warn!(suppressed, "receiving on the observation port: {e}");
                    }
                    continue;
                }
            };
            let arrived = Instant::now();
            let t_ns = now_ns();
            if !self.allowed(from) {
                self.stats.rejected();
                if let Some(suppressed) = sender_log.allow() {
                    warn!(%from, bytes = n, suppressed, "datagram from a sender outside allow_from dropped");
                }
                continue;
            }
            let flow = self.current_flow(&mut flow_warned, &flow_log);
            match self.channels.decode(&buf[..n], seq + 1, t_ns, flow) {
                Ok(frame) => {
                    seq += 1;
                    self.count_gap(last_good, arrived, seq, &gap_log);
                    last_good = Some(arrived);
                    self.stats.received();
                    // Never waits on the bus: a stalled link must not stop the receive loop.
                    self.publisher.offer(frame);
                }
                Err(e) => {
                    self.stats.decode_error();
                    if let Some(suppressed) = bad_log.allow() {
                        warn!(%from, bytes = n, suppressed, "datagram dropped: {e}");
                    }
                }
            }
        }
        info!(frames = seq, "sensor bridge stopped");
    }
}
