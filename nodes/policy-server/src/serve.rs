//! The server's state between ticks: one [`RigLoop`] per rig it answers (controller, mode,
//! replay reading, the newest unanswered frame, command queue), the policy they share
//! (one slot of LSTM state per rig), and the batching of the policy rigs' frames.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use react_messages::{
    now_ns, ControlMode, EpisodeEvent, FlapCommand, PhaseEvent, PolicyRelease, RigName, SensorFrame, N_FLAPS,
};
use react_runtime::{Bus, Outbox, RateLimited, Received, StatsRecorder};
use tokio::sync::mpsc;
use tracing::{debug, error, info, warn};

use crate::controllers::{self, ControlError, Controller, Replay};
use crate::node::{replay_path, Active, Factory, PolicyServerConfig};
use crate::policy::{self, LoadedPolicy, PolicyController};

/// A loaded policy, or why a release was refused.
pub type Ready = Result<LoadedPolicy, String>;

/// A replay mode's recording, read off the tick path: the rig, the number of the mode that
/// asked for it (a later mode supersedes it), the file and what was read.
pub type LoadedReplay = (usize, u64, PathBuf, Result<Vec<[f32; 2]>, String>);

/// A rig whose last frame is older than this is not waited for by a batch (its loop has
/// stopped or paused; the others must not pay the batch wait every tick for it).
const TICKING: Duration = Duration::from_millis(100);

/// One rig's loop inside the server.
pub struct RigLoop {
    pub rig: RigName,
    /// The keys its frames, modes and episodes arrive on.
    sensors_key: String,
    mode_key: String,
    episode_key: String,
    active: Active,
    commands: Outbox<FlapCommand>,
    /// Modes received so far, and the recording being read for the latest (a repeated
    /// mode for it is not read twice; any other mode supersedes it).
    modes_seen: u64,
    loading: Option<(PathBuf, u64)>,
    /// The newest frame not yet answered, and when it arrived.
    pending: Option<(SensorFrame, Instant)>,
    last_frame: Option<Instant>,
}

impl RigLoop {
    pub fn new(rig: RigName, active: Active, commands: Outbox<FlapCommand>) -> Self {
        Self {
            sensors_key: react_messages::topics::sensors(&rig),
            mode_key: react_messages::topics::mode(&rig),
            episode_key: react_messages::topics::episode(&rig),
            rig,
            active,
            commands,
            modes_seen: 0,
            loading: None,
            pending: None,
            last_frame: None,
        }
    }

    fn on_policy(&self) -> bool {
        matches!(self.active, Active::Policy)
    }
}

/// Everything the tick path and the control messages touch.
pub struct Server<'c> {
    pub config: &'c PolicyServerConfig,
    pub bus: Bus,
    pub policy: Option<PolicyController>,
    pub factory: Factory,
    pub rigs: Vec<RigLoop>,
    pub ready_tx: mpsc::Sender<Ready>,
    pub replay_tx: mpsc::Sender<LoadedReplay>,
    pub stats: std::sync::Arc<StatsRecorder>,
    pub log: RateLimited,
    pub skip_log: RateLimited,
    /// The newest version being fetched: while it is, neither it (re-announced) nor an older
    /// version is fetched.
    pub fetching: Option<u64>,
}

/// Far enough ahead to mean "no batch is waiting" to a timer.
fn never() -> tokio::time::Instant {
    tokio::time::Instant::now() + Duration::from_secs(3600)
}

impl Server<'_> {
    fn index(&self, key: &str, of: fn(&RigLoop) -> &str) -> Option<usize> {
        self.rigs.iter().position(|r| of(r) == key)
    }

    /// A fetched release: swapped in between two ticks, if newer than the running one.
    pub fn swap_in(&mut self, ready: Ready) {
        let p = match ready {
            Err(e) => {
                self.fetching = None;
                return error!("policy release refused, the running policy is kept: {e}");
            }
            Ok(p) => p,
        };
        if self.fetching == Some(p.version) {
            self.fetching = None;
        }
        if let Some(running) = self.policy.as_ref().map(|r| r.version()).filter(|&v| v >= p.version) {
            return error!(version = p.version, running, "policy release refused: versions only move forward");
        }
        info!(version = p.version, sha256 = %p.sha256, from = %p.origin, "policy version swapped in");
        match &mut self.policy {
            // The old version is dropped here, between two ticks.
            Some(pc) => {
                if let Err(e) = pc.swap(p) {
                    return error!("policy release refused: {e}");
                }
            }
            None => self.policy = Some(PolicyController::new(p, self.config.deterministic, self.config.exploration)),
        }
        self.factory.policy_loaded = true;
    }

    /// A recording read for a `replay` mode: the rig's controller, unless a later mode came.
    pub fn replay_loaded(&mut self, (k, mode_no, path, loaded): LoadedReplay) {
        let repeat = self.config.baselines.replay.repeat;
        let Some(r) = self.rigs.get_mut(k) else { return };
        if r.loading.as_ref().map(|(_, n)| *n) != Some(mode_no) {
            return info!(rig = %r.rig, path = %path.display(), "replay superseded by a later mode while it was read");
        }
        r.loading = None;
        match loaded {
            Ok(actions) => {
                info!(rig = %r.rig, path = %path.display(), commands = actions.len(), "replay loaded; controller switched");
                r.active = Active::Baseline(Box::new(Replay::new(actions, repeat)));
            }
            Err(e) => {
                error!(rig = %r.rig, path = %path.display(), "replay refused, keeping the current controller: {e}")
            }
        }
    }

    pub fn mode(&mut self, m: Received<ControlMode>) {
        let Some(k) = self.index(&m.key, |r| &r.mode_key) else { return };
        let m = m.msg;
        if m.controller == "replay" {
            return self.read_replay(k, &m);
        }
        let built = self.factory.build(&m);
        let r = &mut self.rigs[k];
        r.modes_seen += 1;
        r.loading = None;
        match built {
            Ok(a) => {
                if let (Active::Policy, Some(pc)) = (&a, &mut self.policy) {
                    pc.set_deterministic_of(k, m.deterministic);
                    pc.reset_slot(k);
                }
                info!(rig = %r.rig, controller = %m.controller, params = ?m.params, deterministic = m.deterministic, "controller switched");
                r.active = a;
            }
            Err(e) => {
                error!(rig = %r.rig, requested = %m.controller, "mode refused, keeping the current controller: {e}")
            }
        }
    }

    /// Reading a recording takes milliseconds to seconds: never on the tick path.
    fn read_replay(&mut self, k: usize, m: &ControlMode) {
        let r = &mut self.rigs[k];
        match replay_path(&self.config.baselines.replay, &m.source) {
            Ok(path) if r.loading.as_ref().is_some_and(|(p, _)| *p == path) => {}
            Ok(path) => {
                r.modes_seen += 1;
                r.loading = Some((path.clone(), r.modes_seen));
                let (tx, mode_no) = (self.replay_tx.clone(), r.modes_seen);
                tokio::task::spawn_blocking(move || {
                    let loaded = controllers::load_replay(&path).map_err(|e| e.to_string());
                    let _ = tx.blocking_send((k, mode_no, path, loaded));
                });
            }
            Err(e) => error!(rig = %r.rig, "mode refused, keeping the current controller: {e}"),
        }
    }

    /// An episode's start resets the rig's controller state.
    pub fn episode(&mut self, e: Received<EpisodeEvent>) {
        let Some(k) = self.index(&e.key, |r| &r.episode_key) else { return };
        if e.msg.event != PhaseEvent::Start {
            return;
        }
        if let Active::Baseline(c) = &mut self.rigs[k].active {
            c.reset();
        }
        if let Some(pc) = &mut self.policy {
            pc.reset_slot(k);
        }
    }

    /// A release announced: fetched off the tick path unless it is running or older.
    pub fn release(&mut self, r: PolicyRelease) {
        // Learners re-announce their latest version (so a server that joined late gets
        // it): one already running is not fetched again.
        if self.policy.as_ref().is_some_and(|p| p.version() == r.version && p.sha256() == r.sha256) {
            return;
        }
        if self.fetching.is_some_and(|v| v >= r.version) {
            return debug!(version = r.version, "policy release announced again while a fetch is under way");
        }
        if let Some(running) = self.policy.as_ref().map(|p| p.version()).filter(|&v| v >= r.version) {
            self.stats.rejected();
            return error!(version = r.version, running, "policy release refused: versions only move forward");
        }
        info!(version = r.version, key = %r.checkpoint_key, "policy release announced; fetching");
        self.fetching = Some(r.version);
        let (bus, tx) = (self.bus.clone(), self.ready_tx.clone());
        let c = self.config;
        let (timeout, precision, seed, slots) =
            (Duration::from_millis(c.fetch_timeout_ms), c.precision, c.seed, self.rigs.len());
        tokio::spawn(async move {
            let _ = tx.send(policy::fetch_release(&bus, &r, timeout, precision, seed, slots).await).await;
        });
    }

    /// A frame arrived: it becomes its rig's pending frame (an older one still pending is
    /// skipped: its tick has closed, and it counts as a deadline miss).
    pub fn take(&mut self, f: Received<SensorFrame>) {
        let Some(k) = self.index(&f.key, |r| &r.sensors_key) else { return };
        let now = Instant::now();
        let r = &mut self.rigs[k];
        if let Some((old, _)) = r.pending.replace((f.msg, now)) {
            self.stats.deadline_miss();
            if let Some(suppressed) = self.skip_log.allow() {
                warn!(rig = %r.rig, skipped = old.seq, suppressed, "behind the sensor stream: an older frame skipped");
            }
        }
        r.last_frame = Some(now);
    }

    /// Answers what can be answered now: every baseline rig's pending frame, and the policy
    /// rigs' frames as one batch once every ticking policy rig has one (or the batch wait
    /// is zero). Otherwise the batch waits for [`Server::batch_closes`].
    pub fn answer_ready(&mut self) {
        for k in 0..self.rigs.len() {
            if !self.rigs[k].on_policy() {
                if let Some((frame, _)) = self.rigs[k].pending.take() {
                    self.answer_baseline(k, &frame);
                }
            }
        }
        let now = Instant::now();
        let waiting_for_someone = self.rigs.iter().any(|r| {
            r.on_policy() && r.pending.is_none() && r.last_frame.is_some_and(|t| now.duration_since(t) < TICKING)
        });
        if self.batch_open() && (!waiting_for_someone || self.config.batch_wait_us == 0) {
            self.answer_batch();
        }
    }

    /// Whether policy rigs' frames are waiting for their batch.
    pub fn batch_open(&self) -> bool {
        self.rigs.iter().any(|r| r.on_policy() && r.pending.is_some())
    }

    /// When the open batch is answered whatever has arrived: the oldest waiting frame's
    /// arrival plus the batch wait, so no rig's frame waits longer than that for others.
    pub fn batch_closes(&self) -> tokio::time::Instant {
        let wait = Duration::from_micros(self.config.batch_wait_us);
        let oldest = self.rigs.iter().filter(|r| r.on_policy()).filter_map(|r| r.pending.as_ref().map(|p| p.1)).min();
        oldest.map_or_else(never, |t| tokio::time::Instant::from_std(t + wait))
    }

    /// One batched inference for every policy rig's pending frame.
    pub fn answer_batch(&mut self) {
        let taken: Vec<(usize, SensorFrame)> = (self.rigs.iter_mut().enumerate())
            .filter(|(_, r)| r.on_policy())
            .filter_map(|(k, r)| r.pending.take().map(|(f, _)| (k, f)))
            .collect();
        let Some(pc) = &mut self.policy else { return };
        let t0 = Instant::now();
        let rows: Vec<(usize, &SensorFrame)> = taken.iter().map(|(k, f)| (*k, f)).collect();
        let actions = pc.act_rows(&rows);
        let compute = t0.elapsed();
        let (label, version) = (pc.label(), pc.policy_version());
        for ((k, frame), action) in taken.iter().zip(actions) {
            self.send(*k, frame, action, &label, version, compute);
        }
    }

    fn answer_baseline(&mut self, k: usize, frame: &SensorFrame) {
        let Active::Baseline(c) = &mut self.rigs[k].active else { return };
        let t0 = Instant::now();
        let action = c.act(frame);
        let compute = t0.elapsed();
        let (label, version) = (c.label(), c.policy_version());
        self.send(k, frame, action, &label, version, compute);
    }

    /// Sends a rig's command if the action is finite; counts and logs what is not sent.
    fn send(
        &self,
        k: usize,
        frame: &SensorFrame,
        action: Result<[f32; N_FLAPS], ControlError>,
        label: &str,
        version: u64,
        compute: Duration,
    ) {
        let r = &self.rigs[k];
        match action {
            Ok(action) if action.iter().all(|a| a.is_finite()) => {
                let cmd = FlapCommand {
                    seq: frame.seq,
                    t_ns: now_ns(),
                    action,
                    controller: label.to_string(),
                    policy_version: version,
                    compute_us: compute.as_secs_f32() * 1e6,
                };
                r.commands.offer(cmd);
                self.stats.record_step(compute);
            }
            Ok(action) => {
                self.stats.rejected();
                if let Some(suppressed) = self.log.allow() {
                    error!(rig = %r.rig, seq = frame.seq, ?action, suppressed, "controller produced a non-finite action; not sent");
                }
            }
            Err(e) => {
                self.stats.rejected();
                if let Some(suppressed) = self.log.allow() {
                    warn!(rig = %r.rig, seq = frame.seq, suppressed, controller = %label, "no command for this frame: {e}");
                }
            }
        }
    }
}
