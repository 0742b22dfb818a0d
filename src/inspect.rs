//! Live monitoring: `react tap` (echo decoded samples), `react topics` (rates and sizes),
//! `react nodes` (liveliness and stats). Tools join the bus as zenoh clients of the router
//! by default, so they fail fast with a clear message when no graph is running.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::topics::{self, decode_untyped_to_json, MessageKind};
use react_messages::NodeStats;
use react_runtime::{Bus, BusArgs, Mode, Shutdown, SubscribeOptions};
use serde_json::json;

/// Opens the bus for a tool: client mode unless told otherwise.
pub async fn open_tool_bus(args: &BusArgs) -> anyhow::Result<Bus> {
    let mut args = args.clone();
    if args.mode.is_none() && args.zenoh_config.is_none() {
        args.mode = Some(Mode::Client);
    }
    let shown =
        if args.connect.is_empty() { react_runtime::DEFAULT_ENDPOINT.to_string() } else { args.connect.join(", ") };
    Bus::open(&args).await.with_context(|| format!("cannot join the bus at {shown} (is `react up` running?)"))
}

/// One sample rendered for printing.
fn render(key: &str, payload: &[u8], recv_ns: u64) -> serde_json::Value {
    let kind = MessageKind::of_key(key);
    let type_name = kind.map(MessageKind::name).unwrap_or("unknown");
    let decoded = match kind {
        Some(k) => k.decode_to_json(payload),
        None => decode_untyped_to_json(payload),
    };
    match decoded {
        Ok(msg) => {
            json!({"key": key, "type": type_name, "recv_ns": recv_ns, "size": payload.len(), "msg": msg})
        }
        Err(e) => {
            json!({"key": key, "type": type_name, "recv_ns": recv_ns, "size": payload.len(), "error": e.to_string()})
        }
    }
}

pub struct TapOptions {
    pub keyexpr: String,
    pub json: bool,
    pub count: Option<u64>,
    pub timeout: Option<Duration>,
}

/// `react tap`: prints every sample on `keyexpr`, decoded by its topic's type. Returns
/// false when `--timeout` ran out before `--count` samples arrived.
pub async fn tap(bus: &Bus, opts: TapOptions, shutdown: Shutdown) -> anyhow::Result<bool> {
    let mut sub = bus.subscribe_raw(&opts.keyexpr, SubscribeOptions { capacity: 65_536 }).await?;
    let deadline = opts.timeout.map(|t| tokio::time::Instant::now() + t);
    let mut printed = 0u64;
    let stdout = std::io::stdout();
    loop {
        if opts.count.is_some_and(|c| printed >= c) {
            return Ok(true);
        }
        let sample = tokio::select! {
            s = sub.recv() => match s { Some(s) => s, None => return Ok(true) },
            _ = shutdown.wait() => return Ok(true),
            _ = async { match deadline { Some(d) => tokio::time::sleep_until(d).await, None => std::future::pending().await } } => {
                return Ok(opts.count.is_none());
            }
        };
        let v = render(&sample.key, &sample.payload, sample.recv_ns);
        let line = if opts.json {
            v.to_string()
        } else {
            let body = v.get("msg").or_else(|| v.get("error")).map(|m| m.to_string()).unwrap_or_default();
            let tag = if v.get("error").is_some() { "DECODE ERROR" } else { v["type"].as_str().unwrap_or("?") };
            format!("{} [{}] {}", sample.key, tag, body)
        };
        let mut out = stdout.lock();
        // A closed pipe (`react tap ... | head`) ends the tap quietly.
        if writeln!(out, "{line}").and_then(|_| out.flush()).is_err() {
            return Ok(true);
        }
        printed += 1;
    }
}

#[derive(Default)]
struct KeyRate {
    count: u64,
    bytes: u64,
    errors: u64,
}

/// `react topics`: live keys with message rate and mean size over a window.
pub async fn topics_report(bus: &Bus, keyexpr: &str, window: Duration, as_json: bool) -> anyhow::Result<()> {
    let mut sub = bus.subscribe_raw(keyexpr, SubscribeOptions { capacity: 1 << 18 }).await?;
    let mut rates: BTreeMap<String, KeyRate> = BTreeMap::new();
    let t0 = Instant::now();
    let deadline = tokio::time::Instant::now() + window;
    while let Ok(Some(s)) = tokio::time::timeout_at(deadline, sub.recv()).await {
        let r = rates.entry(s.key.clone()).or_default();
        r.count += 1;
        r.bytes += s.payload.len() as u64;
        if let Some(kind) = MessageKind::of_key(&s.key) {
            if kind.decode_to_json(&s.payload).is_err() {
                r.errors += 1;
            }
        }
    }
    let secs = t0.elapsed().as_secs_f64().max(1e-3);
    let mut out = std::io::stdout().lock();
    if !as_json {
        writeln!(
            out,
            "{:<40} {:<14} {:>9} {:>10} {:>11} {:>7}",
            "KEY", "TYPE", "RATE_HZ", "MEAN_B", "KIB_PER_S", "ERRORS"
        )?;
    }
    for (key, r) in &rates {
        let type_name = MessageKind::of_key(key).map(MessageKind::name).unwrap_or("unknown");
        let hz = r.count as f64 / secs;
        let mean = r.bytes as f64 / r.count as f64;
        let kibs = r.bytes as f64 / secs / 1024.0;
        if as_json {
            writeln!(
                out,
                "{}",
                json!({"key": key, "type": type_name, "count": r.count, "rate_hz": hz, "mean_bytes": mean, "kib_per_s": kibs, "decode_errors": r.errors, "window_s": secs})
            )?;
        } else {
            writeln!(out, "{key:<40} {type_name:<14} {hz:>9.1} {mean:>10.0} {kibs:>11.1} {:>7}", r.errors)?;
        }
    }
    if rates.is_empty() && !as_json {
        writeln!(out, "(no samples on {keyexpr} in {:.1} s)", secs)?;
    }
    Ok(())
}

/// `react nodes`: live nodes (liveliness) with their latest stats.
pub async fn nodes_report(bus: &Bus, window: Duration, as_json: bool) -> anyhow::Result<()> {
    let mut stats_sub = bus.subscribe::<NodeStats>(&topics::stats_all()).await?;
    let alive = bus.alive_nodes(window).await?;
    let mut latest: BTreeMap<String, NodeStats> = BTreeMap::new();
    // Stats come at 1 Hz: listen long enough to hear each live node once.
    let deadline = tokio::time::Instant::now() + Duration::from_millis(1_200);
    while let Ok(Some(r)) = tokio::time::timeout_at(deadline, stats_sub.recv()).await {
        latest.insert(r.msg.node.clone(), r.msg);
        if alive.iter().all(|n| latest.contains_key(n)) {
            break;
        }
    }
    let mut out = std::io::stdout().lock();
    if !as_json {
        writeln!(
            out,
            "{:<20} {:>9} {:>9} {:>9} {:>7} {:>7} {:>7} {:>9} {:>9}",
            "NODE", "UPTIME_S", "RECEIVED", "PUBLISHED", "DEC_ERR", "DROPPED", "MISSES", "LAT_P50", "LAT_P99"
        )?;
    }
    for name in &alive {
        let s = latest.get(name);
        if as_json {
            writeln!(out, "{}", json!({"node": name, "alive": true, "stats": s}))?;
            continue;
        }
        match s {
            Some(s) => writeln!(
                out,
                "{:<20} {:>9.1} {:>9} {:>9} {:>7} {:>7} {:>7} {:>7.0}us {:>7.0}us",
                name,
                s.uptime_s,
                s.received,
                s.published,
                s.decode_errors,
                s.dropped,
                s.deadline_misses,
                s.latency.p50_us,
                s.latency.p99_us
            )?,
            None => writeln!(out, "{name:<20} (no stats yet)")?,
        }
    }
    if alive.is_empty() && !as_json {
        writeln!(out, "(no live nodes)")?;
    }
    Ok(())
}

pub struct PubOptions {
    pub key: String,
    pub type_name: Option<String>,
    pub json: String,
    pub count: u64,
    pub rate_hz: f64,
}

/// `react pub`: publishes a JSON message as the key's type (like `ros2 topic pub`).
/// `t_ns` is stamped at each publish when the JSON leaves it out.
pub async fn publish(bus: &Bus, opts: PubOptions, shutdown: Shutdown) -> anyhow::Result<()> {
    let kind = match &opts.type_name {
        Some(t) => MessageKind::from_name(t).with_context(|| {
            format!("unknown --type {t:?}; expected one of {:?}", MessageKind::ALL.map(MessageKind::name))
        })?,
        None => MessageKind::of_key(&opts.key)
            .with_context(|| format!("{} is not a topic of the system; give --type", opts.key))?,
    };
    let template: serde_json::Value = serde_json::from_str(&opts.json).context("the message is not valid JSON")?;
    let stamp = template.get("t_ns").is_none();
    // Check the message once before publishing anything.
    let mut probe = template.clone();
    if stamp {
        probe["t_ns"] = json!(0);
    }
    kind.encode_from_json(probe).map_err(anyhow::Error::msg)?;
    if !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0) {
        anyhow::bail!("--rate must be > 0 Hz, got {}", opts.rate_hz);
    }
    let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / opts.rate_hz));
    // Give subscriptions a moment to reach a fresh session before the first sample.
    tokio::time::sleep(Duration::from_millis(300)).await;
    for _ in 0..opts.count {
        tokio::select! { _ = every.tick() => {}, _ = shutdown.wait() => break }
        let mut msg = template.clone();
        if stamp {
            msg["t_ns"] = json!(react_messages::now_ns());
        }
        let bytes = kind.encode_from_json(msg).map_err(anyhow::Error::msg)?;
        bus.put_raw(&opts.key, bytes).await?;
    }
    Ok(())
}
