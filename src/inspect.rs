//! Live monitoring: `react tap` (echo decoded samples), `react topics` (rates and sizes),
//! `react nodes` (liveliness and stats). Tools join the bus as zenoh clients of the router
//! by default, so they fail fast with a clear message when no graph is running.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::topics::{self, decode_untyped_to_json, Endpoint, MessageKind};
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
    /// Print only this field of each sample (`msg.drag_n`, `msg.pressure_pa.3`).
    pub field: Option<String>,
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
        let line = if let Some(path) = &opts.field {
            let value = select(&v, path).with_context(|| format!("--field on {} ({})", sample.key, v["type"]))?;
            if opts.json {
                json!({"key": sample.key, "recv_ns": sample.recv_ns, "value": value}).to_string()
            } else {
                value.to_string()
            }
        } else if opts.json {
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

/// The value at a dotted path of a rendered sample: object fields by name, array items by
/// index. A wrong name says which names exist there.
fn select<'a>(v: &'a serde_json::Value, path: &str) -> anyhow::Result<&'a serde_json::Value> {
    let mut at = v;
    let mut walked = String::new();
    for part in path.split('.') {
        let here = if walked.is_empty() { "the sample".to_string() } else { walked.clone() };
        at = match at {
            serde_json::Value::Object(m) => m.get(part).with_context(|| {
                format!("no field {part:?} in {here} (fields: {})", m.keys().cloned().collect::<Vec<_>>().join(", "))
            })?,
            serde_json::Value::Array(a) => {
                let i: usize = part.parse().with_context(|| format!("{here} is a list: index it with a number"))?;
                a.get(i).with_context(|| format!("{here} has {} items, no index {i}", a.len()))?
            }
            _ => anyhow::bail!("{here} is a value, it has no field {part:?}"),
        };
        walked = if walked.is_empty() { part.to_string() } else { format!("{walked}.{part}") };
    }
    Ok(at)
}

#[derive(Default)]
struct KeyRate {
    count: u64,
    bytes: u64,
    errors: u64,
    gaps: Gaps,
}

/// Inter-arrival times of one key (receive stamps), ms: what decides whether a 100 Hz
/// stream is usable, which a mean rate hides.
#[derive(Debug, Default)]
struct Gaps {
    last_ns: Option<u64>,
    n: u64,
    min: f64,
    max: f64,
    mean: f64,
    /// Sum of squared deviations (Welford).
    m2: f64,
}

impl Gaps {
    fn arrived(&mut self, recv_ns: u64) {
        if let Some(last) = self.last_ns {
            let g = recv_ns.saturating_sub(last) as f64 / 1e6;
            self.n += 1;
            if self.n == 1 {
                (self.min, self.max) = (g, g);
            } else {
                (self.min, self.max) = (self.min.min(g), self.max.max(g));
            }
            let d = g - self.mean;
            self.mean += d / self.n as f64;
            self.m2 += d * (g - self.mean);
        }
        self.last_ns = Some(recv_ns);
    }

    /// (min, max, std) in ms; None before two arrivals.
    fn summary(&self) -> Option<(f64, f64, f64)> {
        let std = if self.n > 1 { (self.m2 / (self.n - 1) as f64).sqrt() } else { 0.0 };
        (self.n >= 1).then_some((self.min, self.max, std))
    }
}

/// `react topics`: live keys with message rate and mean size over a window, with the
/// nodes that publish and subscribe to each (their graph tokens); keys a node declared a
/// publisher on but that stayed silent in the window are listed too.
pub async fn topics_report(bus: &Bus, keyexpr: &str, window: Duration, as_json: bool) -> anyhow::Result<()> {
    let (mut rates, secs) = sample_rates(bus, keyexpr, window).await?;
    let graph = bus.graph(Duration::from_millis(500)).await.unwrap_or_else(|e| {
        eprintln!("warning: publishers and subscribers unknown: {e}");
        Vec::new()
    });
    for (_, endpoint, key) in &graph {
        if *endpoint == Endpoint::Publisher && topics::key_matches(keyexpr, key) {
            rates.entry(key.clone()).or_default();
        }
    }
    let mut out = std::io::stdout().lock();
    if !as_json {
        writeln!(
            out,
            "{:<40} {:<14} {:>9} {:>10} {:>11} {:>7} {:>22} {:>5} {:>5}",
            "KEY", "TYPE", "RATE_HZ", "MEAN_B", "KIB_PER_S", "ERRORS", "GAP_MS min/max/std", "PUBS", "SUBS"
        )?;
    }
    for (key, r) in &rates {
        let (pubs, subs) = endpoints_of(&graph, key);
        writeln!(out, "{}", topic_row(key, r, secs, &pubs, &subs, as_json))?;
    }
    if rates.is_empty() && !as_json {
        writeln!(out, "(no samples on {keyexpr} in {:.1} s)", secs)?;
    }
    Ok(())
}

/// Every sample on `keyexpr` for `window`: per-key counts, sizes, gaps, decode errors.
async fn sample_rates(bus: &Bus, keyexpr: &str, window: Duration) -> anyhow::Result<(BTreeMap<String, KeyRate>, f64)> {
    let mut sub = bus.subscribe_raw(keyexpr, SubscribeOptions { capacity: 1 << 18 }).await?;
    let mut rates: BTreeMap<String, KeyRate> = BTreeMap::new();
    let t0 = Instant::now();
    let deadline = tokio::time::Instant::now() + window;
    while let Ok(Some(s)) = tokio::time::timeout_at(deadline, sub.recv()).await {
        let r = rates.entry(s.key.clone()).or_default();
        r.count += 1;
        r.bytes += s.payload.len() as u64;
        r.gaps.arrived(s.recv_ns);
        if let Some(kind) = MessageKind::of_key(&s.key) {
            if kind.decode_to_json(&s.payload).is_err() {
                r.errors += 1;
            }
        }
    }
    Ok((rates, t0.elapsed().as_secs_f64().max(1e-3)))
}

/// The nodes publishing on `key` and those whose subscriptions match it.
fn endpoints_of(graph: &[(String, Endpoint, String)], key: &str) -> (Vec<String>, Vec<String>) {
    let nodes = |e: Endpoint, hit: &dyn Fn(&str) -> bool| -> Vec<String> {
        let mut n: Vec<String> =
            graph.iter().filter(|(_, end, k)| *end == e && hit(k)).map(|(node, _, _)| node.clone()).collect();
        n.dedup();
        n
    };
    (nodes(Endpoint::Publisher, &|k| k == key), nodes(Endpoint::Subscriber, &|k| topics::key_matches(k, key)))
}

/// One line of `react topics` (a JSON object with `as_json`).
fn topic_row(key: &str, r: &KeyRate, secs: f64, pubs: &[String], subs: &[String], as_json: bool) -> String {
    let type_name = MessageKind::of_key(key).map(MessageKind::name).unwrap_or("unknown");
    let hz = r.count as f64 / secs;
    let mean = if r.count == 0 { 0.0 } else { r.bytes as f64 / r.count as f64 };
    let kibs = r.bytes as f64 / secs / 1024.0;
    let gaps = r.gaps.summary();
    if as_json {
        let (gap_min, gap_max, gap_std) = (gaps.map(|g| g.0), gaps.map(|g| g.1), gaps.map(|g| g.2));
        return json!({"key": key, "type": type_name, "count": r.count, "rate_hz": hz, "mean_bytes": mean,
                      "kib_per_s": kibs, "decode_errors": r.errors, "window_s": secs,
                      "gap_min_ms": gap_min, "gap_max_ms": gap_max, "gap_std_ms": gap_std,
                      "publishers": pubs, "subscribers": subs, "silent": r.count == 0})
        .to_string();
    }
    let g = gaps.map_or_else(|| "-".to_string(), |(lo, hi, sd)| format!("{lo:.1}/{hi:.1}/{sd:.2}"));
    let silent = if r.count == 0 { "  (declared, silent)" } else { "" };
    format!(
        "{key:<40} {type_name:<14} {hz:>9.1} {mean:>10.0} {kibs:>11.1} {:>7} {g:>22} {:>5} {:>5}{silent}",
        r.errors,
        pubs.len(),
        subs.len()
    )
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_field_path_walks_objects_and_lists_and_names_what_exists() {
        let frame = react_messages::SensorFrame::zeroed(7, 1, 15.0, 1.2, 1.5e-5);
        let v = render("react/sim0/sensors", &react_messages::encode(&frame).unwrap(), 99);
        assert_eq!(select(&v, "msg.seq").unwrap(), &json!(7));
        assert_eq!(select(&v, "msg.pressure_pa.63").unwrap(), &json!(0.0));
        assert_eq!(select(&v, "recv_ns").unwrap(), &json!(99));
        let e = select(&v, "msg.drag").unwrap_err().to_string();
        assert!(e.contains("no field \"drag\" in msg") && e.contains("drag_n"), "{e}");
        let e = select(&v, "msg.pressure_pa.64").unwrap_err().to_string();
        assert!(e.contains("msg.pressure_pa has 64 items"), "{e}");
        assert!(select(&v, "msg.seq.x").unwrap_err().to_string().contains("msg.seq is a value"));
    }

    #[test]
    fn inter_arrival_gaps_give_min_max_and_sample_std_in_ms() {
        let mut g = Gaps::default();
        assert_eq!(g.summary(), None);
        g.arrived(1_000_000_000);
        assert_eq!(g.summary(), None, "one arrival has no gap");
        // Gaps of 10, 10, 12 and 8 ms: mean 10, sample std sqrt(8/3).
        for t_ms in [10, 20, 32, 40] {
            g.arrived(1_000_000_000 + t_ms * 1_000_000);
        }
        let (lo, hi, sd) = g.summary().unwrap();
        assert_eq!((lo, hi), (8.0, 12.0));
        assert!((sd - (8.0f64 / 3.0).sqrt()).abs() < 1e-9, "{sd}");
    }
}
