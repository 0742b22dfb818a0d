//! The logger node: subscribers on the async side, the MCAP writer on its own thread.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::topics::{self, MessageKind};
use react_messages::{decode, now_ns, PolicyRelease, SimControlReply, SimControlRequest};
use react_recording::{RunWriter, WriterOptions};
use react_runtime::{Bus, FieldError, NodeConfig, RateLimited, Shutdown, StatsRecorder, SubscribeOptions};
use serde::{Deserialize, Serialize};
use tracing::{error, info, warn};

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoggerConfig {
    /// Key expressions to record.
    pub keys: Vec<String>,
    /// Key expressions to leave out of `keys` (counted, and said at the end).
    pub exclude: Vec<String>,
    /// Where runs go: `<dir>/<run>/<run>-000.mcap`, relative to the working directory.
    pub dir: PathBuf,
    /// Run name (empty: `run-<UTC date and time>`).
    pub run: String,
    /// Chunks are closed and handed to the OS at least this often, ms: a killed logger
    /// loses at most this much.
    pub flush_ms: u64,
    /// Messages buffered between the subscribers and the writer thread.
    pub queue: usize,
    /// The deploy manifest to store in the run (default: the one `react up` started).
    pub manifest: Option<PathBuf>,
    /// Extra run metadata (operator, tunnel, notes).
    pub metadata: BTreeMap<String, String>,
    pub writer: WriterOptions,
}

impl Default for LoggerConfig {
    fn default() -> Self {
        Self {
            keys: vec![topics::everything()],
            exclude: Vec::new(),
            dir: PathBuf::from("runs"),
            run: String::new(),
            flush_ms: 500,
            queue: 200_000,
            manifest: None,
            metadata: BTreeMap::new(),
            writer: WriterOptions::default(),
        }
    }
}

impl NodeConfig for LoggerConfig {
    fn validate(&self) -> Result<(), FieldError> {
        if self.keys.is_empty() {
            return Err(FieldError::new("keys", "at least one key expression"));
        }
        for (field, list) in [("keys", &self.keys), ("exclude", &self.exclude)] {
            if let Some(k) = list.iter().find(|k| k.is_empty() || k.contains(' ')) {
                return Err(FieldError::new(field, format!("{k:?} is not a key expression")));
            }
        }
        if !(50..=10_000).contains(&self.flush_ms) {
            return Err(FieldError::new("flush_ms", format!("expected 50 to 10000, got {}", self.flush_ms)));
        }
        if !(1_000..=10_000_000).contains(&self.queue) {
            return Err(FieldError::new("queue", format!("expected 1000 to 10000000, got {}", self.queue)));
        }
        if !self.run.is_empty() && (self.run.contains('/') || self.run.starts_with('.')) {
            return Err(FieldError::new("run", format!("{:?} must be a plain folder name", self.run)));
        }
        Ok(())
    }
}

/// How long a clean stop may take to record what the subscribers still hold.
const DRAIN: Duration = Duration::from_secs(3);

/// What the writer thread is told.
enum Item {
    Message { key: String, payload: Vec<u8>, recv_ns: u64 },
    Metadata { name: String, map: BTreeMap<String, String> },
}

/// `t_ns` of any message, without decoding the rest.
#[derive(Deserialize)]
struct Stamp {
    #[serde(default)]
    t_ns: u64,
}

/// The `t_ns` of a payload (0 when it has none), for the MCAP publish time.
pub fn publish_time_of(payload: &[u8]) -> u64 {
    publish_time(payload)
}

fn publish_time(payload: &[u8]) -> u64 {
    rmp_serde::from_slice::<Stamp>(payload).map(|s| s.t_ns).unwrap_or(0)
}

/// `run-20261213T011400Z` from the wall clock (UTC).
pub fn default_run_name() -> String {
    let stamp = humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string();
    format!("run-{}", stamp.replace(['-', ':'], ""))
}

/// Runs the logger until shutdown, then finalises the recording.
pub async fn run(config: LoggerConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    // Subscribe first: everything published from now on is recorded.
    let mut subs = Vec::new();
    for k in &config.keys {
        subs.push(
            bus.subscribe_raw(k, SubscribeOptions { capacity: 65_536 })
                .await
                .with_context(|| format!("subscribing {k}"))?,
        );
    }
    let run_name = if config.run.is_empty() { default_run_name() } else { config.run.clone() };
    let mut writer = RunWriter::create(&config.dir, &run_name, config.writer.clone())?;
    let path = writer.current_path().map(|p| p.display().to_string()).unwrap_or_default();
    info!(path, keys = ?config.keys, "recording");

    let mut run_meta = config.metadata.clone();
    run_meta.insert("run".into(), run_name.clone());
    run_meta.insert("started_ns".into(), now_ns().to_string());
    run_meta.insert("software".into(), concat!("react-rs ", env!("CARGO_PKG_VERSION")).into());
    run_meta.insert("keys".into(), config.keys.join(","));
    if !config.exclude.is_empty() {
        run_meta.insert("exclude".into(), config.exclude.join(","));
    }
    if let Ok(h) = nix::unistd::gethostname() {
        run_meta.insert("host".into(), h.to_string_lossy().into_owned());
    }
    writer.run_metadata("run", run_meta)?;
    let manifest = config.manifest.clone().or_else(|| std::env::var_os("REACT_MANIFEST").map(PathBuf::from));
    if let Some(p) = manifest {
        match std::fs::read_to_string(&p) {
            Ok(text) => {
                let mut m = BTreeMap::new();
                m.insert("path".into(), p.display().to_string());
                m.insert("toml".into(), text);
                writer.run_metadata("deploy_manifest", m)?;
            }
            Err(e) => warn!(path = %p.display(), "cannot read the deploy manifest for the run metadata: {e}"),
        }
    }
    writer.flush()?;

    let (tx, rx) = std_mpsc::sync_channel::<Item>(config.queue);
    let pending = Arc::new(AtomicUsize::new(0));
    let stats = bus.stats().clone();
    let flush = Duration::from_millis(config.flush_ms);
    let writer_thread = {
        let (pending, stats) = (pending.clone(), stats.clone());
        std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || write_loop(writer, rx, flush, pending, stats))?
    };

    // The simulators' state at start: seed, speed, flaps (an empty request changes nothing).
    let sims = bus
        .query_typed::<SimControlRequest, SimControlReply>(
            "react/*/sim/control",
            &SimControlRequest::default(),
            Duration::from_secs(1),
        )
        .await
        .unwrap_or_default();
    for reply in sims.into_iter().flatten() {
        let mut m = BTreeMap::new();
        m.insert("seed".into(), reply.seed.to_string());
        m.insert("u_inf_mps".into(), reply.u_inf_mps.to_string());
        m.insert("no_flaps".into(), reply.no_flaps.to_string());
        m.insert("seq".into(), reply.seq.to_string());
        let _ = tx.try_send(Item::Metadata { name: "simulator".into(), map: m });
    }

    let (merged_tx, mut merged) = tokio::sync::mpsc::channel(65_536);
    let mut forwarders = Vec::new();
    for mut s in subs {
        let (t, sd) = (merged_tx.clone(), shutdown.clone());
        forwarders.push(tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = sd.wait() => {
                        // A clean stop records what already arrived.
                        while let Some(m) = s.try_recv() {
                            if t.send(m).await.is_err() { break }
                        }
                        break;
                    }
                    m = s.recv() => match m {
                        Some(m) => if t.send(m).await.is_err() { break },
                        None => break,
                    }
                }
            }
        }));
    }
    drop(merged_tx);

    let full_log = RateLimited::per_second();
    let behind_log = RateLimited::new(Duration::from_secs(5));
    let mut dropped = 0u64;
    let mut excluded = 0u64;
    let mut stop_by: Option<tokio::time::Instant> = None;
    loop {
        let sample = match stop_by {
            None => tokio::select! {
                _ = shutdown.wait() => {
                    // Drain what the subscribers hold (bounded), then close.
                    stop_by = Some(tokio::time::Instant::now() + DRAIN);
                    continue;
                }
                s = merged.recv() => match s { Some(s) => s, None => break },
            },
            Some(by) => match tokio::time::timeout_at(by, merged.recv()).await {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(_) => {
                    let left = merged.len() as u64;
                    dropped += left;
                    error!(lost = left, "stopping: {left} received messages NOT recorded (drain took over {DRAIN:?})");
                    break;
                }
            },
        };
        stats.received();
        if config.exclude.iter().any(|e| topics::key_matches(e, &sample.key)) {
            excluded += 1;
            continue;
        }
        if MessageKind::of_key(&sample.key) == Some(MessageKind::PolicyRelease) {
            if let Ok(r) = decode::<PolicyRelease>(&sample.payload) {
                let mut m = BTreeMap::new();
                m.insert("version".into(), r.version.to_string());
                m.insert("sha256".into(), r.sha256.clone());
                m.insert("bytes".into(), r.bytes.to_string());
                m.insert("episode".into(), r.episode.to_string());
                m.insert("config".into(), r.config.clone());
                m.insert("checkpoint_key".into(), r.checkpoint_key.clone());
                let _ = tx.try_send(Item::Metadata { name: format!("policy:v{}", r.version), map: m });
            }
        }
        let item = Item::Message { key: sample.key, payload: sample.payload, recv_ns: sample.recv_ns };
        pending.fetch_add(1, Ordering::Relaxed);
        match tx.try_send(item) {
            Ok(()) => {
                let backlog = pending.load(Ordering::Relaxed);
                if backlog > config.queue / 2 {
                    if let Some(suppressed) = behind_log.allow() {
                        warn!(backlog, queue = config.queue, suppressed, "the writer is falling behind");
                    }
                }
            }
            Err(std_mpsc::TrySendError::Full(_)) => {
                pending.fetch_sub(1, Ordering::Relaxed);
                dropped += 1;
                stats.dropped();
                if let Some(suppressed) = full_log.allow() {
                    error!(dropped, suppressed, "message NOT recorded: the writer's queue is full");
                }
            }
            Err(std_mpsc::TrySendError::Disconnected(_)) => {
                // The writer failed (its error comes from the join below): stop loudly.
                pending.fetch_sub(1, Ordering::Relaxed);
                dropped += 1;
                stats.dropped();
                break;
            }
        }
    }
    for f in forwarders {
        f.abort();
    }
    drop(tx);
    let summary = tokio::task::spawn_blocking(move || writer_thread.join()).await;
    match summary {
        Ok(Ok(Ok((files, messages, bytes)))) => {
            info!(messages, bytes, dropped, excluded, files = ?files, "recording closed");
            Ok(())
        }
        Ok(Ok(Err(e))) => {
            let lost = dropped + pending.load(Ordering::Relaxed) as u64;
            error!(lost, "RECORDING STOPPED: {e}");
            Err(anyhow::anyhow!("recording stopped: {e} ({lost} messages NOT recorded since)"))
        }
        Ok(Err(_)) => Err(anyhow::anyhow!("the writer thread panicked")),
        Err(e) => Err(anyhow::anyhow!("joining the writer thread: {e}")),
    }
}

type Finished = (Vec<PathBuf>, u64, u64);

/// Closes what can be closed after a failure, keeping the failure as the error.
fn stopped(w: RunWriter, e: react_recording::WriteError) -> react_recording::WriteError {
    if let Err(also) = w.finish() {
        warn!("closing the recording after the failure: {also}");
    }
    e
}

fn write_loop(
    mut w: RunWriter,
    rx: std_mpsc::Receiver<Item>,
    flush: Duration,
    pending: Arc<AtomicUsize>,
    stats: Arc<StatsRecorder>,
) -> Result<Finished, react_recording::WriteError> {
    let mut last_flush = Instant::now();
    loop {
        let wait = flush.saturating_sub(last_flush.elapsed());
        match rx.recv_timeout(wait) {
            Ok(Item::Message { key, payload, recv_ns }) => {
                pending.fetch_sub(1, Ordering::Relaxed);
                let t = publish_time(&payload);
                if let Err(e) = w.write(&key, &payload, recv_ns, t) {
                    // A failed write (full disk, failed rotation) ends the recording: what
                    // was flushed before stays readable, nothing after is pretended.
                    stats.dropped();
                    return Err(stopped(w, e));
                }
                stats.published();
            }
            Ok(Item::Metadata { name, map }) => {
                if let Err(e) = w.metadata(&name, map) {
                    return Err(stopped(w, e));
                }
            }
            Err(std_mpsc::RecvTimeoutError::Timeout) => {}
            Err(std_mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if last_flush.elapsed() >= flush {
            if let Err(e) = w.flush() {
                return Err(stopped(w, e));
            }
            last_flush = Instant::now();
        }
    }
    let (messages, bytes) = (w.messages(), w.bytes());
    let files = w.finish()?;
    Ok((files, messages, bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exclusions_are_checked_like_keys() {
        let c = LoggerConfig { exclude: vec!["react/*/cmd".into()], ..LoggerConfig::default() };
        assert!(c.validate().is_ok());
        let bad = LoggerConfig { exclude: vec!["react/a b".into()], ..LoggerConfig::default() };
        assert_eq!(bad.validate().map_err(|e| e.field), Err("exclude".to_string()));
    }

    #[test]
    fn run_names_are_utc_timestamps() {
        let n = default_run_name();
        assert!(n.starts_with("run-20") && n.ends_with('Z') && n.len() == "run-20261213T011400Z".len(), "{n}");
    }

    #[test]
    fn the_publish_time_is_read_from_any_message() {
        let f = react_messages::SensorFrame::zeroed(3, 12345, 15.0, 1.2, 1.5e-5);
        assert_eq!(publish_time(&react_messages::encode(&f).unwrap_or_default()), 12345);
        assert_eq!(publish_time(b"\xc0"), 0);
    }
}
