//! The logger node: subscribers on the async side, the MCAP writer on its own thread.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use react_messages::topics::{self, MessageKind};
use react_messages::{decode, now_ns, PolicyRelease, SimControlReply, SimControlRequest};
use react_recording::{RunWriter, WriterOptions};
use react_runtime::{
    Bus, FieldError, NodeConfig, RateLimited, RawSample, RawSubscriber, Shutdown, StatsRecorder, SubscribeOptions,
};
use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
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
    let subs = subscribe(&bus, &config.keys).await?;
    let run_name = if config.run.is_empty() { default_run_name() } else { config.run.clone() };
    let mut writer = RunWriter::create(&config.dir, &run_name, config.writer.clone())?;
    let path = writer.current_path().map(|p| p.display().to_string()).unwrap_or_default();
    info!(path, keys = ?config.keys, "recording");
    writer.run_metadata("run", run_metadata(&config, &run_name))?;
    record_manifest(&mut writer, &config)?;
    writer.flush()?;

    let (tx, rx) = std_mpsc::sync_channel::<Item>(config.queue);
    let mut rec = Recorder::new(&config, tx, bus.stats().clone());
    let writer_thread = {
        let (flush, pending, stats) = (Duration::from_millis(config.flush_ms), rec.pending.clone(), rec.stats.clone());
        std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || write_loop(writer, rx, flush, pending, stats))?
    };
    for (name, map) in simulator_metadata(&bus).await {
        rec.metadata(name, map);
    }
    let (mut merged, forwarders) = forward(subs, &shutdown);
    record_until_stopped(&mut rec, &mut merged, &shutdown).await;
    for f in forwarders {
        f.abort();
    }
    let Recorder { tx, pending, dropped, excluded, .. } = rec;
    drop(tx);
    match tokio::task::spawn_blocking(move || writer_thread.join()).await {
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

async fn subscribe(bus: &Bus, keys: &[String]) -> anyhow::Result<Vec<RawSubscriber>> {
    let mut subs = Vec::with_capacity(keys.len());
    for k in keys {
        let s = bus.subscribe_raw(k, SubscribeOptions { capacity: 65_536 }).await;
        subs.push(s.with_context(|| format!("subscribing {k}"))?);
    }
    Ok(subs)
}

/// The `run` metadata record: name, start, software, keys, exclusions, host.
fn run_metadata(config: &LoggerConfig, run_name: &str) -> BTreeMap<String, String> {
    let mut m = config.metadata.clone();
    m.insert("run".into(), run_name.to_string());
    m.insert("started_ns".into(), now_ns().to_string());
    m.insert("software".into(), concat!("react-rs ", env!("CARGO_PKG_VERSION")).into());
    m.insert("keys".into(), config.keys.join(","));
    if !config.exclude.is_empty() {
        m.insert("exclude".into(), config.exclude.join(","));
    }
    if let Ok(h) = nix::unistd::gethostname() {
        m.insert("host".into(), h.to_string_lossy().into_owned());
    }
    m
}

/// The deploy manifest the graph was started from (config, else `REACT_MANIFEST`), as
/// the `deploy_manifest` record; an unreadable one is a warning.
fn record_manifest(writer: &mut RunWriter, config: &LoggerConfig) -> anyhow::Result<()> {
    let manifest = config.manifest.clone().or_else(|| std::env::var_os("REACT_MANIFEST").map(PathBuf::from));
    let Some(p) = manifest else { return Ok(()) };
    match std::fs::read_to_string(&p) {
        Ok(text) => {
            let m = BTreeMap::from([("path".to_string(), p.display().to_string()), ("toml".to_string(), text)]);
            writer.run_metadata("deploy_manifest", m)?;
        }
        Err(e) => warn!(path = %p.display(), "cannot read the deploy manifest for the run metadata: {e}"),
    }
    Ok(())
}

/// The simulators' state at start (seed, speed, flaps), one `simulator` record per
/// simulator answering within a second (an empty request changes nothing).
async fn simulator_metadata(bus: &Bus) -> Vec<(String, BTreeMap<String, String>)> {
    let request = SimControlRequest::default();
    let replies = bus
        .query_typed::<SimControlRequest, SimControlReply>(&topics::sim_control_all(), &request, Duration::from_secs(1))
        .await
        .unwrap_or_default();
    let record = |r: SimControlReply| {
        let m = BTreeMap::from([
            ("seed".to_string(), r.seed.to_string()),
            ("u_inf_mps".to_string(), r.u_inf_mps.to_string()),
            ("no_flaps".to_string(), r.no_flaps.to_string()),
            ("seq".to_string(), r.seq.to_string()),
        ]);
        ("simulator".to_string(), m)
    };
    replies.into_iter().flatten().map(record).collect()
}

/// One task per subscriber into one channel; at shutdown each passes on what its
/// subscriber already holds, then ends.
fn forward(subs: Vec<RawSubscriber>, shutdown: &Shutdown) -> (mpsc::Receiver<RawSample>, Vec<JoinHandle<()>>) {
    let (merged_tx, merged) = mpsc::channel(65_536);
    let forwarders = subs
        .into_iter()
        .map(|mut s| {
            let (t, sd) = (merged_tx.clone(), shutdown.clone());
            tokio::spawn(async move {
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
            })
        })
        .collect();
    (merged, forwarders)
}

/// Records until shutdown, then drains what the subscribers hold for at most
/// [`DRAIN`], or until the writer has gone.
async fn record_until_stopped(rec: &mut Recorder<'_>, merged: &mut mpsc::Receiver<RawSample>, shutdown: &Shutdown) {
    let mut stop_by: Option<tokio::time::Instant> = None;
    loop {
        let sample = match stop_by {
            None => tokio::select! {
                _ = shutdown.wait() => {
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
                    rec.dropped += left;
                    error!(lost = left, "stopping: {left} received messages NOT recorded (drain took over {DRAIN:?})");
                    break;
                }
            },
        };
        if !rec.record(sample) {
            break;
        }
    }
}

/// The async side of the recording: the writer's queue and what did not reach it.
struct Recorder<'c> {
    config: &'c LoggerConfig,
    tx: std_mpsc::SyncSender<Item>,
    /// Messages queued and not yet written.
    pending: Arc<AtomicUsize>,
    stats: Arc<StatsRecorder>,
    full_log: RateLimited,
    behind_log: RateLimited,
    dropped: u64,
    excluded: u64,
    /// Releases already given a `policy:v<N>` record: learners re-announce their newest.
    releases_recorded: BTreeSet<(u64, String)>,
}

impl<'c> Recorder<'c> {
    fn new(config: &'c LoggerConfig, tx: std_mpsc::SyncSender<Item>, stats: Arc<StatsRecorder>) -> Self {
        Self {
            config,
            tx,
            pending: Arc::new(AtomicUsize::new(0)),
            stats,
            full_log: RateLimited::per_second(),
            behind_log: RateLimited::new(Duration::from_secs(5)),
            dropped: 0,
            excluded: 0,
            releases_recorded: BTreeSet::new(),
        }
    }

    /// Queues a metadata record; one that does not fit is said.
    fn metadata(&mut self, name: String, map: BTreeMap<String, String>) {
        if self.tx.try_send(Item::Metadata { name: name.clone(), map }).is_err() {
            warn!(name, "metadata record NOT recorded: the writer's queue is full or closed");
        }
    }

    /// Queues one sample (and a release's metadata); `false` when the writer has gone.
    fn record(&mut self, sample: RawSample) -> bool {
        self.stats.received();
        if self.config.exclude.iter().any(|e| topics::key_matches(e, &sample.key)) {
            self.excluded += 1;
            return true;
        }
        if MessageKind::of_key(&sample.key) == Some(MessageKind::PolicyRelease) {
            if let Ok(r) = decode::<PolicyRelease>(&sample.payload) {
                if self.releases_recorded.insert((r.version, r.sha256.clone())) {
                    self.metadata(format!("policy:v{}", r.version), release_metadata(r));
                }
            }
        }
        let item = Item::Message { key: sample.key, payload: sample.payload, recv_ns: sample.recv_ns };
        self.pending.fetch_add(1, Ordering::Relaxed);
        match self.tx.try_send(item) {
            Ok(()) => {
                let backlog = self.pending.load(Ordering::Relaxed);
                if backlog > self.config.queue / 2 {
                    if let Some(suppressed) = self.behind_log.allow() {
                        warn!(backlog, queue = self.config.queue, suppressed, "the writer is falling behind");
                    }
                }
                true
            }
            Err(std_mpsc::TrySendError::Full(_)) => {
                self.lost();
                if let Some(suppressed) = self.full_log.allow() {
                    error!(dropped = self.dropped, suppressed, "message NOT recorded: the writer's queue is full");
                }
                true
            }
            Err(std_mpsc::TrySendError::Disconnected(_)) => {
                // The writer failed (its error comes from the join): stop loudly.
                self.lost();
                false
            }
        }
    }

    fn lost(&mut self) {
        self.pending.fetch_sub(1, Ordering::Relaxed);
        self.dropped += 1;
        self.stats.dropped();
    }
}

/// A policy release's `policy:v<N>` record.
fn release_metadata(r: PolicyRelease) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("version".to_string(), r.version.to_string()),
        ("sha256".to_string(), r.sha256),
        ("bytes".to_string(), r.bytes.to_string()),
        ("episode".to_string(), r.episode.to_string()),
        ("config".to_string(), r.config),
        ("checkpoint_key".to_string(), r.checkpoint_key),
    ])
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
    fn a_re_announced_release_is_recorded_each_time_and_its_metadata_once() {
        let config = LoggerConfig::default();
        let (tx, rx) = std_mpsc::sync_channel(16);
        let mut rec = Recorder::new(&config, tx, Arc::new(StatsRecorder::new("logger")));
        let release = |version, sha: &str| react_messages::PolicyRelease {
            t_ns: 1,
            version,
            checkpoint_key: topics::learner_checkpoint(version),
            sha256: sha.repeat(32),
            bytes: 10,
            episode: 1,
            config: "small".into(),
        };
        for r in [release(1, "aa"), release(1, "aa"), release(2, "bb"), release(1, "aa")] {
            let payload = react_messages::encode(&r).unwrap_or_default();
            assert!(rec.record(RawSample { key: topics::learner_policy(), payload, recv_ns: 1 }));
        }
        let items: Vec<Item> = rx.try_iter().collect();
        let messages = items.iter().filter(|i| matches!(i, Item::Message { .. })).count();
        let metadata: Vec<&str> = items
            .iter()
            .filter_map(|i| if let Item::Metadata { name, .. } = i { Some(name.as_str()) } else { None })
            .collect();
        assert_eq!(messages, 4, "every announcement is a message on the bus, recorded");
        assert_eq!(metadata, ["policy:v1", "policy:v2"]);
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
