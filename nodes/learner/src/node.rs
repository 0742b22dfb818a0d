//! The learner node, online on the bus: episodes assembled from `sensors`, `cmd` and
//! `episode` of each rig it learns from; training in the update phase the conductor
//! announces; each new policy version published on `react/learner/policy` (every rig's
//! policy server follows it) and served by the checkpoint queryable; `Ready` reported on
//! the rig's `episode` when the update with its episode is done.
//!
//! Several rigs: each rig's episodes are assembled apart (their ticks and episode numbers
//! are their own). An update phase that starts while the trainer is away waits; when it
//! is back, one update of `updates_per_episode` × (waiting rigs) covers every waiting rig,
//! so the ratio of updates to data stays that of one rig, and each of them gets `Ready`
//! with the version that update released. A rig that stops sending simply stops
//! contributing; one that starts later is learned from from its first whole episode.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use react_messages::rig::RigGeometry;
use react_messages::{
    now_ns, topics, EpisodeEvent, EpisodePhase, FlapCommand, PhaseEvent, PolicyRelease, RigName, SensorFrame,
};
use react_runtime::{Bus, FieldError, IncomingQuery, NodeConfig, Publisher, Shutdown};
use serde::Deserialize;
use tracing::{error, info, warn};

use crate::episode::{Assembler, AssemblyConfig, RecordedEpisode};
use crate::progress::Progress;
use crate::releases::{newest_release, Releases};
use crate::trainer::{Trainer, TrainerConfig};

/// `[node.config]` of the learner.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// The rigs whose episodes it learns from (a manifest's `rigs = "all"` lists them), or
    /// `["*"]`: every rig on the bus, each from its first whole episode (a learner service
    /// that rigs' runs in other graphs join and leave).
    pub rigs: Vec<String>,
    /// Networks, SAC and replay settings (`preset = "small" | "paper"` plus overrides).
    pub trainer: TrainerConfig,
    /// SAC updates after each episode (paper: 40).
    pub updates_per_episode: usize,
    /// Where checkpoints go: `<dir>/learner/` (the full state), `<dir>/policy-vN.*` and
    /// `<dir>/progress.jsonl` (each episode recorded and update done, [`crate::progress`]).
    pub checkpoint_dir: PathBuf,
    /// Save the full learner state every this many updates (and on shutdown).
    pub checkpoint_every: u64,
    /// Resume from `<checkpoint_dir>/learner` when it exists.
    pub resume: bool,
    /// Largest share of an episode's ticks that may miss a frame or a command.
    pub max_gap_fraction: f64,
    /// How many released versions the checkpoint queryable keeps.
    pub keep_versions: usize,
    pub geometry: RigGeometry,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            rigs: vec!["sim0".into()],
            trainer: TrainerConfig::default(),
            updates_per_episode: 40,
            checkpoint_dir: PathBuf::from("checkpoints"),
            checkpoint_every: 200,
            resume: true,
            max_gap_fraction: 0.02,
            keep_versions: 4,
            geometry: RigGeometry::default(),
        }
    }
}

impl NodeConfig for LearnerConfig {
    fn validate(&self) -> Result<(), FieldError> {
        self.rig_names()?;
        self.trainer.validate().map_err(|e| FieldError::new(format!("trainer.{}", e.field), e.problem))?;
        if !(1..=100_000).contains(&self.updates_per_episode) {
            return Err(FieldError::new(
                "updates_per_episode",
                format!("expected 1 to 100000, got {}", self.updates_per_episode),
            ));
        }
        if self.checkpoint_every == 0 {
            return Err(FieldError::new("checkpoint_every", "must be at least 1"));
        }
        if !(0.0..=0.5).contains(&self.max_gap_fraction) {
            return Err(FieldError::new(
                "max_gap_fraction",
                format!("expected 0 to 0.5, got {}", self.max_gap_fraction),
            ));
        }
        if !(1..=100).contains(&self.keep_versions) {
            return Err(FieldError::new("keep_versions", format!("expected 1 to 100, got {}", self.keep_versions)));
        }
        self.geometry.clone().validated().map_err(|e| FieldError::new(format!("geometry.{}", e.field), e.problem))?;
        Ok(())
    }
}

impl LearnerConfig {
    /// Whether it learns from every rig on the bus (`rigs = ["*"]`).
    pub fn every_rig(&self) -> bool {
        self.rigs.len() == 1 && self.rigs[0] == "*"
    }

    /// `rigs` as names: at least one, each a key chunk, none twice (none for `["*"]`).
    pub fn rig_names(&self) -> Result<Vec<RigName>, FieldError> {
        if self.every_rig() {
            return Ok(Vec::new());
        }
        if self.rigs.iter().any(|r| r == "*") {
            return Err(FieldError::new("rigs", "\"*\" (every rig on the bus) stands alone: rigs = [\"*\"]"));
        }
        if self.rigs.is_empty() {
            return Err(FieldError::new("rigs", "expected at least one rig, e.g. [\"sim0\"]"));
        }
        react_runtime::rig_list("rigs", &self.rigs, MAX_RIGS)
    }
}

/// Most rigs one learner takes episodes from by name (the manifest's limit too).
const MAX_RIGS: usize = 64;

/// Runs the learner until shutdown, then finishes the update in progress and saves.
pub async fn run(config: LearnerConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig_names = config.rig_names().map_err(|e| anyhow::anyhow!("{}: {}", e.field, e.problem))?;
    let trainer = load_trainer(&config).await?;
    info!(device = %trainer.device_name(), config = %trainer.describe(), rigs = ?config.rigs, "learner ready");
    let assembly = AssemblyConfig {
        reward: config.trainer.reward,
        max_gap_fraction: config.max_gap_fraction,
        area_m2: config.geometry.frontal_area_m2(),
        include_evaluation: false,
    };
    // One subscription per topic for every rig; samples are routed by their key's rig.
    let every = RigName::every();
    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&every)).await?;
    let mut cmds = bus.subscribe::<FlapCommand>(&topics::cmd(&every)).await?;
    let mut events = bus.subscribe::<EpisodeEvent>(&topics::episode(&every)).await?;
    let mut rigs = Vec::with_capacity(rig_names.len());
    for rig in rig_names {
        rigs.push(RigFeed::new(&bus, rig, assembly).await?);
    }
    let mut queries = bus.queryable(&topics::learner_checkpoint_all()).await?;
    let publisher = bus.publisher::<PolicyRelease>(&topics::learner_policy()).await?;
    let mut releases = Releases::new(config.keep_versions);
    let version = trainer.policy_version();
    // Version `version` is the policy the next interaction runs. It is announced again
    // every second, so a policy server that joins later still gets it (servers skip a
    // version they already run).
    let names: Vec<&RigName> = rigs.iter().map(|r| &r.rig).collect();
    let latest = releases.release(&publisher, &trainer, (version, 0), &config.checkpoint_dir, &names).await?;
    let mut announce = tokio::time::interval(std::time::Duration::from_secs(1));
    announce.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut l = Learner {
        config: &config,
        bus,
        assembly,
        rigs,
        publisher,
        releases,
        latest,
        version,
        last_saved: trainer.updates_done(),
        idle: Some(trainer),
        waiting: Vec::new(),
        progress: Progress::open(&config.checkpoint_dir),
    };
    // The trainer is away (on a blocking thread) while it trains; the loop keeps draining
    // the bus meanwhile, and episodes recorded then wait in `waiting`.
    let mut training: Option<tokio::task::JoinHandle<TrainOutcome>> = None;
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            done = async { training.as_mut().expect("guarded").await }, if training.is_some() => {
                training = None;
                l.trained(done?).await?;
            }
            _ = announce.tick() => l.reannounce().await,
            Some(q) = queries.recv() => l.serve(q).await,
            Some(e) = events.recv() => l.event(&e.key, &e.msg).await,
            Some(c) = cmds.recv() => {
                if let Some(r) = l.feed(&c.key).await {
                    r.assembler.on_command(&c.msg);
                }
            }
            Some(f) = frames.recv() => {
                if let Some(r) = l.feed(&f.key).await {
                    r.latest_seq = r.latest_seq.max(f.msg.seq);
                    r.assembler.on_frame(&f.msg);
                }
            }
            else => break,
        }
        l.collect();
        if training.is_none() {
            training = l.start_update();
        }
    }
    l.finish(training).await
}

/// The saved learner when `resume` finds one, else a fresh one whose versions continue
/// after those already released in `checkpoint_dir`.
async fn load_trainer(config: &LearnerConfig) -> anyhow::Result<Trainer> {
    let cfg = config.clone();
    tokio::task::spawn_blocking(move || -> anyhow::Result<Trainer> {
        let state_dir = cfg.checkpoint_dir.join("learner");
        let found = if cfg.resume { Trainer::locate(&state_dir)? } else { None };
        if let Some(dir) = found {
            let t = Trainer::load(&dir)?;
            info!(dir = %dir.display(), updates = t.updates_done(), episodes = t.buffered_episodes(), "resumed");
            return Ok(t);
        }
        let mut t = Trainer::new(&cfg.trainer)?;
        // Versions only move forward, also for a fresh learner beside older releases.
        if let Some(v) = newest_release(&cfg.checkpoint_dir)? {
            info!(newest = v, "fresh learner: policy versions continue after the released ones");
            t.set_policy_version(v + 1);
        }
        Ok(t)
    })
    .await?
}

/// One rig's stream: its episodes, its newest tick, its update phase waiting.
struct RigFeed {
    rig: RigName,
    assembler: Assembler,
    /// Where `Ready` goes.
    ready: Publisher<EpisodeEvent>,
    latest_seq: u64,
    /// The episode whose update phase started and has not been trained on yet.
    pending_update: Option<u64>,
}

impl RigFeed {
    async fn new(bus: &Bus, rig: RigName, assembly: AssemblyConfig) -> anyhow::Result<Self> {
        let ready = bus.publisher::<EpisodeEvent>(&topics::episode(&rig)).await?;
        let assembler = Assembler::new(react_rl::obs::ObservationSpec::default(), assembly);
        Ok(RigFeed { rig, assembler, ready, latest_seq: 0, pending_update: None })
    }
}

/// The learner's state between bus messages.
struct Learner<'c> {
    config: &'c LearnerConfig,
    /// For the feeds of rigs that join (`rigs = ["*"]`).
    bus: Bus,
    assembly: AssemblyConfig,
    rigs: Vec<RigFeed>,
    publisher: Publisher<PolicyRelease>,
    releases: Releases,
    /// The newest release, re-announced every second.
    latest: PolicyRelease,
    version: u64,
    /// Updates done at the last save.
    last_saved: u64,
    /// The trainer, when it is not training.
    idle: Option<Trainer>,
    /// Episodes recorded while the trainer was away.
    waiting: Vec<RecordedEpisode>,
    progress: Progress,
}

impl Learner<'_> {
    /// An update done: save when due, release the next version, add the episodes that
    /// waited, report Ready to each rig the update was for.
    async fn trained(&mut self, (mut t, summary, batch, t0): TrainOutcome) -> anyhow::Result<()> {
        let episode = batch.iter().map(|(_, e)| *e).max().unwrap_or(0);
        match summary {
            Ok(s) => info!(
                episode,
                rigs = batch.len(),
                updates = s.updates,
                critic_loss = format!("{:.4}", s.critic_loss),
                actor_loss = format!("{:.4}", s.actor_loss),
                alpha = format!("{:.4}", s.alpha),
                disagreement = format!("{:.4}", s.disagreement),
                seconds = format!("{:.2}", t0.elapsed().as_secs_f64()),
                "update done"
            ),
            Err(e) => warn!(episode, "no update: {e:#}"),
        }
        if t.updates_done() >= self.last_saved + self.config.checkpoint_every {
            save(&t, self.config)?;
            self.last_saved = t.updates_done();
        }
        self.version += 1;
        t.set_policy_version(self.version);
        self.latest = self.release(&t, episode).await?;
        self.progress.update(t.updates_done(), self.version, batch.len());
        for ep in self.waiting.drain(..) {
            add(&mut t, &ep);
        }
        self.idle = Some(t);
        for (i, episode) in batch {
            let r = &self.rigs[i];
            let msg = EpisodeEvent {
                t_ns: now_ns(),
                seq: r.latest_seq,
                episode,
                phase: EpisodePhase::Update,
                event: PhaseEvent::Ready,
                phase_ticks: 0,
                label: format!("v{}", self.version),
            };
            r.ready.put(&msg).await?;
        }
        Ok(())
    }

    /// Releases the trainer's actor as `self.version` to every rig.
    async fn release(&mut self, t: &Trainer, episode: u64) -> anyhow::Result<PolicyRelease> {
        let names: Vec<&RigName> = self.rigs.iter().map(|r| &r.rig).collect();
        self.releases.release(&self.publisher, t, (self.version, episode), &self.config.checkpoint_dir, &names).await
    }

    async fn reannounce(&self) {
        if let Err(e) = self.publisher.put(&PolicyRelease { t_ns: now_ns(), ..self.latest.clone() }).await {
            warn!("re-announcing version {}: {e}", self.latest.version);
        }
    }

    /// A checkpoint query: the bytes of a version still served.
    async fn serve(&self, q: IncomingQuery) {
        let v = q.key().rsplit('/').next().and_then(|v| v.parse::<u64>().ok());
        match v.and_then(|v| self.releases.bytes_of(v)) {
            Some(b) => {
                if let Err(e) = q.reply(b.to_vec()).await {
                    warn!("checkpoint reply: {e}");
                }
            }
            None => warn!(key = %q.key(), "checkpoint query for a version not served"),
        }
    }

    /// The rig a sample's key belongs to, if the learner learns from it; with `["*"]`, a
    /// rig heard for the first time gets its feed.
    async fn feed(&mut self, key: &str) -> Option<&mut RigFeed> {
        let rig = topics::rig_of_key(key)?;
        if let Some(i) = self.rigs.iter().position(|r| r.rig == rig) {
            return self.rigs.get_mut(i);
        }
        if !self.config.every_rig() {
            return None;
        }
        match RigFeed::new(&self.bus, rig, self.assembly).await {
            Ok(f) => {
                info!(rig = %f.rig, "a new rig on the bus: learning from its whole episodes");
                self.rigs.push(f);
                self.rigs.last_mut()
            }
            Err(e) => {
                warn!(key, "cannot answer a new rig: {e:#}");
                None
            }
        }
    }

    async fn event(&mut self, key: &str, e: &EpisodeEvent) {
        // Our own Ready comes back on the same topic; the assembler ignores it.
        let Some(r) = self.feed(key).await else { return };
        r.assembler.on_event(e);
        if e.phase == EpisodePhase::Update && e.event == PhaseEvent::Start {
            r.pending_update = Some(e.episode);
        }
    }

    /// Finished episodes into the replay (or the queue while training). An update
    /// starting before the settle ticks passed takes what arrived (a missing last frame
    /// or command counts as a gap).
    fn collect(&mut self) {
        for r in &mut self.rigs {
            let Some(got) = r.assembler.take_ready(r.latest_seq, r.pending_update.is_some()) else { continue };
            match got {
                Ok(mut ep) => {
                    ep.source = format!("rig {}", r.rig);
                    info!(
                        rig = %r.rig,
                        episode = ep.episode,
                        ticks = ep.len(),
                        gaps = ep.gaps,
                        u_inf_mps = ep.u_inf_mps,
                        ret = format!("{:.3}", ep.episode_return()),
                        drag_change_pct = format!("{:+.2}", ep.drag_change_pct),
                        "episode recorded"
                    );
                    self.progress.episode(&r.rig, &ep);
                    match &mut self.idle {
                        Some(t) => add(t, &ep),
                        None => self.waiting.push(ep),
                    }
                }
                Err(e) => warn!(rig = %r.rig, "episode dropped: {e}"),
            }
        }
    }

    /// One update for every rig whose update phase waits, on a blocking thread, when the
    /// trainer is idle.
    fn start_update(&mut self) -> Option<tokio::task::JoinHandle<TrainOutcome>> {
        self.idle.as_ref()?;
        let batch: Vec<(usize, u64)> =
            self.rigs.iter_mut().enumerate().filter_map(|(i, r)| Some((i, r.pending_update.take()?))).collect();
        if batch.is_empty() {
            return None;
        }
        let mut t = self.idle.take()?;
        let updates = self.config.updates_per_episode * batch.len();
        Some(tokio::task::spawn_blocking(move || {
            let t0 = Instant::now();
            let s = t.train(updates);
            (t, s, batch, t0)
        }))
    }

    /// Finishes the update in progress (its state is worth saving) and saves.
    async fn finish(mut self, training: Option<tokio::task::JoinHandle<TrainOutcome>>) -> anyhow::Result<()> {
        if let Some(h) = training {
            let (t, _, _, _) = h.await?;
            self.idle = Some(t);
        }
        if let Some(t) = &self.idle {
            save(t, self.config)?;
            info!(updates = t.updates_done(), version = self.version, "learner stopped");
        }
        Ok(())
    }
}

/// A finished update: the trainer back, its summary, (rig index, episode) it was for, its start.
type TrainOutcome = (Trainer, anyhow::Result<crate::trainer::TrainSummary>, Vec<(usize, u64)>, Instant);

fn add(t: &mut Trainer, ep: &RecordedEpisode) {
    if let Err(e) = t.add(ep) {
        error!("episode {} not added to the replay buffer: {e:#}", ep.episode);
    }
}

fn save(trainer: &Trainer, config: &LearnerConfig) -> anyhow::Result<()> {
    let dir = config.checkpoint_dir.join("learner");
    trainer.save(&dir).with_context(|| format!("saving the learner state to {}", dir.display()))?;
    info!(dir = %dir.display(), updates = trainer.updates_done(), "learner state saved");
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn rigs_are_names_each_once_or_every_rig_alone() {
        let with =
            |rigs: &[&str]| LearnerConfig { rigs: rigs.iter().map(|r| r.to_string()).collect(), ..Default::default() };
        assert_eq!(with(&["sim0", "t2"]).rig_names().unwrap().len(), 2);
        assert!(!with(&["sim0"]).every_rig());
        assert!(with(&["*"]).every_rig() && with(&["*"]).rig_names().unwrap().is_empty());
        for bad in [&["*", "sim0"][..], &["sim0", "sim0"], &[], &["a/b"]] {
            let e = with(bad).validate().expect_err("refused");
            assert!(e.field.starts_with("rigs"), "{bad:?}: {e}");
        }
        assert!(with(&["sim0", "*"]).validate().unwrap_err().problem.contains("stands alone"));
    }
}
