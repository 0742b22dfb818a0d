//! The policy-server node: one `cmd` per `sensors` frame, controller chosen by `mode`,
//! policy versions followed from `react/learner/policy`.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use react_messages::rig::RigGeometry;
use react_messages::{
    now_ns, topics, ControlMode, EpisodeEvent, FlapCommand, PhaseEvent, PolicyRelease, RigName, SensorFrame,
};
use react_rl::{Exploration, Precision};
use react_runtime::{Bus, FieldError, NodeConfig, RateLimited, Shutdown, StatsRecorder};
use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;
use tracing::{error, info, warn};

use crate::controllers::{self, BaselineConfig, Controller, CopFeedback, Neutral, Replay};
use crate::policy::{self, LoadedPolicy, PolicyController};

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyServerConfig {
    pub rig: String,
    /// Controller at start-up (`neutral`, `proportional`, `filtered`, `loop-shaped`,
    /// `replay`, `policy`); `mode` messages change it.
    pub controller: String,
    /// `policy` at start-up: tanh(mean) instead of sampling.
    pub deterministic: bool,
    /// A checkpoint to load at start-up (either file of the safetensors + JSON pair).
    pub checkpoint: Option<PathBuf>,
    /// libtorch intra-op threads: 1 is fastest for batch-1 ticks (TOOLCHAIN.md).
    pub threads: usize,
    /// Per-tick weights: `f32` or `bf16`.
    pub precision: Precision,
    /// Seed of the policy's sampling noise.
    pub seed: u64,
    /// How the sampling noise is correlated in time when not deterministic: `white` (SAC's
    /// independent draws, the lab's), `pink` (power ∝ 1/f) or `red:<ticks>`.
    pub exploration: Exploration,
    /// How long to wait for the learner's checkpoint queryable.
    pub fetch_timeout_ms: u64,
    /// Body geometry (tap positions for CoP_z).
    pub geometry: RigGeometry,
    pub baselines: BaselineConfig,
}

impl Default for PolicyServerConfig {
    fn default() -> Self {
        Self {
            rig: "sim0".into(),
            controller: "neutral".into(),
            deterministic: true,
            checkpoint: None,
            threads: 1,
            precision: Precision::F32,
            seed: 1,
            exploration: Exploration::White,
            fetch_timeout_ms: 5_000,
            geometry: RigGeometry::default(),
            baselines: BaselineConfig::default(),
        }
    }
}

impl NodeConfig for PolicyServerConfig {
    fn validate(&self) -> Result<(), FieldError> {
        RigName::new(self.rig.clone()).map_err(|e| FieldError::new("rig", e.to_string()))?;
        if !(1..=64).contains(&self.threads) {
            return Err(FieldError::new("threads", format!("expected 1 to 64, got {}", self.threads)));
        }
        if !(100..=600_000).contains(&self.fetch_timeout_ms) {
            return Err(FieldError::new(
                "fetch_timeout_ms",
                format!("expected 100 to 600000, got {}", self.fetch_timeout_ms),
            ));
        }
        self.geometry.clone().validated().map_err(|e| FieldError::new(format!("geometry.{}", e.field), e.problem))?;
        // Every baseline must be buildable from its defaults: a typo'd corner fails here,
        // not at the moment a scenario switches to it.
        let cfg = self.clone();
        let mut f = Factory { cfg, policy_loaded: false };
        for name in ["proportional", "filtered", "loop-shaped"] {
            let mode = ControlMode {
                t_ns: 0,
                controller: name.into(),
                deterministic: true,
                params: Default::default(),
                source: String::new(),
            };
            f.build(&mode).map_err(|e| FieldError::new(format!("baselines.{}", name.replace('-', "_")), e))?;
        }
        let known = ["neutral", "proportional", "filtered", "loop-shaped", "replay", "policy"];
        if !known.contains(&self.controller.as_str()) {
            return Err(FieldError::new("controller", format!("{:?} is not one of {known:?}", self.controller)));
        }
        if self.controller == "policy" && self.checkpoint.is_none() {
            return Err(FieldError::new("checkpoint", "controller = \"policy\" at start-up needs a checkpoint"));
        }
        if self.controller == "replay" && self.baselines.replay.path.is_empty() {
            return Err(FieldError::new("baselines.replay.path", "controller = \"replay\" at start-up needs a file"));
        }
        let dir = &self.baselines.replay.dir;
        if !dir.is_empty() && !std::path::Path::new(dir).is_dir() {
            return Err(FieldError::new("baselines.replay.dir", format!("{dir:?} is not a directory")));
        }
        Ok(())
    }
}

/// The recording a replay mode plays: its `source` inside `baselines.replay.dir`, or the
/// configured `path` when the mode names none. A source outside the directory (after
/// resolving `..` and links) is refused, so a mode cannot make the server read any file.
fn replay_path(cfg: &controllers::ReplayConfig, source: &str) -> Result<PathBuf, String> {
    if source.is_empty() {
        if cfg.path.is_empty() {
            return Err("replay: no source file in the mode and none configured".into());
        }
        return Ok(PathBuf::from(&cfg.path));
    }
    if cfg.dir.is_empty() {
        return Err(format!("replay: the mode names {source:?}, but baselines.replay.dir is not set"));
    }
    let dir =
        std::fs::canonicalize(&cfg.dir).map_err(|e| format!("replay: baselines.replay.dir {:?}: {e}", cfg.dir))?;
    let file = std::fs::canonicalize(dir.join(source)).map_err(|e| format!("replay: {source:?}: {e}"))?;
    if !file.starts_with(&dir) {
        return Err(format!("replay: {source:?} is outside baselines.replay.dir ({})", dir.display()));
    }
    Ok(file)
}

/// A replay mode's recording, read off the tick path, with the number of the mode that
/// asked for it (a later mode supersedes it).
type LoadedReplay = (u64, PathBuf, Result<Vec<[f32; 2]>, String>);

/// What the server runs now.
enum Active {
    Baseline(Box<dyn Controller>),
    Policy,
}

/// Builds baselines from the config and a mode's parameters.
struct Factory {
    cfg: PolicyServerConfig,
    policy_loaded: bool,
}

impl Factory {
    fn build(&mut self, mode: &ControlMode) -> Result<Active, String> {
        let rig = self.cfg.geometry.clone().validated().map_err(|e| e.to_string())?;
        let b = &self.cfg.baselines;
        let p = &mode.params;
        Ok(match mode.controller.as_str() {
            "neutral" => Active::Baseline(Box::new(Neutral)),
            "proportional" => Active::Baseline(Box::new(CopFeedback::proportional(rig, &b.proportional, p)?)),
            "filtered" => Active::Baseline(Box::new(CopFeedback::filtered(rig, &b.filtered, p)?)),
            "loop-shaped" => Active::Baseline(Box::new(CopFeedback::loop_shaped(rig, &b.loop_shaped, p)?)),
            "replay" => {
                let path = replay_path(&b.replay, &mode.source)?;
                let actions = controllers::load_replay(&path).map_err(|e| e.to_string())?;
                info!(path = %path.display(), commands = actions.len(), "replay loaded");
                Active::Baseline(Box::new(Replay::new(actions, b.replay.repeat)))
            }
            "policy" => {
                if !self.policy_loaded {
                    return Err("policy: no policy loaded yet (no checkpoint configured, no release received)".into());
                }
                Active::Policy
            }
            other => return Err(format!("unknown controller {other:?}")),
        })
    }
}

/// A loaded policy, or why a release was refused.
type Ready = Result<LoadedPolicy, String>;

/// Runs the server until shutdown.
pub async fn run(config: PolicyServerConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rig = RigName::new(config.rig.clone())?;
    tch::set_num_threads(config.threads as i32);
    let policy: Option<PolicyController> = match &config.checkpoint {
        Some(path) => {
            let p = policy::load_file(path, config.precision, config.seed).map_err(anyhow::Error::msg)?;
            info!(version = p.version, sha256 = %p.sha256, path = %path.display(), "policy loaded");
            Some(PolicyController::new(p, config.deterministic, config.exploration))
        }
        None => None,
    };
    let mut factory = Factory { cfg: config.clone(), policy_loaded: policy.is_some() };
    let initial = ControlMode {
        t_ns: now_ns(),
        controller: config.controller.clone(),
        deterministic: config.deterministic,
        params: Default::default(),
        source: String::new(),
    };
    let active = factory.build(&initial).map_err(anyhow::Error::msg)?;

    let mut frames = bus.subscribe::<SensorFrame>(&topics::sensors(&rig)).await?;
    let mut modes = bus.subscribe::<ControlMode>(&topics::mode(&rig)).await?;
    let mut episodes = bus.subscribe::<EpisodeEvent>(&topics::episode(&rig)).await?;
    let mut releases = bus.subscribe::<PolicyRelease>(&topics::learner_policy()).await?;
    // The tick path never awaits the network: commands leave through a bounded queue.
    let commands = bus.publisher::<FlapCommand>(&topics::cmd(&rig)).await?.into_outbox(10);
    let (ready_tx, mut ready_rx) = mpsc::channel::<Ready>(4);
    let (replay_tx, mut replay_rx) = mpsc::channel::<LoadedReplay>(2);
    info!(rig = %rig, controller = %config.controller, threads = config.threads, precision = ?config.precision, "policy server ready");
    let mut server = Server {
        config: &config,
        stats: bus.stats().clone(),
        bus,
        policy,
        factory,
        active,
        commands,
        ready_tx,
        replay_tx,
        modes_seen: 0,
        loading: None,
        log: RateLimited::per_second(),
        skip_log: RateLimited::per_second(),
    };
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            // Control messages first: each is applied between two ticks.
            Some(ready) = ready_rx.recv() => server.swap_in(ready),
            Some(loaded) = replay_rx.recv() => server.replay_loaded(loaded),
            Some(m) = modes.recv() => server.mode(m.msg),
            Some(e) = episodes.recv() => server.episode(&e.msg),
            Some(r) = releases.recv() => server.release(r.msg),
            Some(f) = frames.recv() => {
                // Answering an old frame is useless (its tick has closed): take the newest.
                let (mut frame, mut skipped) = (f.msg, 0u64);
                while let Some(newer) = frames.try_recv() {
                    frame = newer.msg;
                    skipped += 1;
                }
                server.frame(&frame, skipped);
            }
            else => break,
        }
    }
    info!("policy server stopped");
    Ok(())
}

/// The server's state between ticks.
struct Server<'c> {
    config: &'c PolicyServerConfig,
    bus: Bus,
    policy: Option<PolicyController>,
    factory: Factory,
    active: Active,
    commands: react_runtime::Outbox<FlapCommand>,
    ready_tx: mpsc::Sender<Ready>,
    replay_tx: mpsc::Sender<LoadedReplay>,
    /// Modes received so far, and the recording being read for the latest (a repeated
    /// mode for it is not read twice; any other mode supersedes it).
    modes_seen: u64,
    loading: Option<(PathBuf, u64)>,
    stats: std::sync::Arc<StatsRecorder>,
    log: RateLimited,
    skip_log: RateLimited,
}

impl Server<'_> {
    /// A fetched release: swapped in between two ticks, if newer than the running one.
    fn swap_in(&mut self, ready: Ready) {
        match ready {
            Ok(p) if self.policy.as_ref().is_some_and(|running| running.version() >= p.version) => {
                let running = self.policy.as_ref().map_or(0, |r| r.version());
                error!(version = p.version, running, "policy release refused: versions only move forward");
            }
            Ok(p) => {
                info!(version = p.version, sha256 = %p.sha256, from = %p.origin, "policy version swapped in");
                match &mut self.policy {
                    Some(pc) => {
                        // The old version is dropped here, between two ticks.
                        pc.swap(p);
                    }
                    None => {
                        self.policy = Some(PolicyController::new(p, self.config.deterministic, self.config.exploration))
                    }
                }
                self.factory.policy_loaded = true;
            }
            Err(e) => error!("policy release refused, the running policy is kept: {e}"),
        }
    }

    /// A recording read for a `replay` mode: the controller, unless a later mode came.
    fn replay_loaded(&mut self, (mode_no, path, loaded): LoadedReplay) {
        if self.loading.as_ref().map(|(_, n)| *n) != Some(mode_no) {
            info!(path = %path.display(), "replay superseded by a later mode while it was read");
            return;
        }
        self.loading = None;
        match loaded {
            Ok(actions) => {
                info!(path = %path.display(), commands = actions.len(), "replay loaded; controller switched");
                self.active = Active::Baseline(Box::new(Replay::new(actions, self.config.baselines.replay.repeat)));
            }
            Err(e) => error!(path = %path.display(), "replay refused, keeping the current controller: {e}"),
        }
    }

    fn mode(&mut self, m: ControlMode) {
        if m.controller == "replay" {
            return self.read_replay(&m);
        }
        self.modes_seen += 1;
        self.loading = None;
        match self.factory.build(&m) {
            Ok(a) => {
                if let (Active::Policy, Some(pc)) = (&a, &mut self.policy) {
                    pc.set_deterministic(m.deterministic);
                    pc.reset();
                }
                info!(controller = %m.controller, params = ?m.params, deterministic = m.deterministic, "controller switched");
                self.active = a;
            }
            Err(e) => error!(requested = %m.controller, "mode refused, keeping the current controller: {e}"),
        }
    }

    /// Reading a recording takes milliseconds to seconds: never on the tick path.
    fn read_replay(&mut self, m: &ControlMode) {
        match replay_path(&self.config.baselines.replay, &m.source) {
            Ok(path) if self.loading.as_ref().is_some_and(|(p, _)| *p == path) => {}
            Ok(path) => {
                self.modes_seen += 1;
                self.loading = Some((path.clone(), self.modes_seen));
                let (tx, mode_no) = (self.replay_tx.clone(), self.modes_seen);
                tokio::task::spawn_blocking(move || {
                    let loaded = controllers::load_replay(&path).map_err(|e| e.to_string());
                    let _ = tx.blocking_send((mode_no, path, loaded));
                });
            }
            Err(e) => error!("mode refused, keeping the current controller: {e}"),
        }
    }

    /// An episode's start resets the controllers' state.
    fn episode(&mut self, e: &EpisodeEvent) {
        if e.event == PhaseEvent::Start {
            if let Active::Baseline(c) = &mut self.active {
                c.reset();
            }
            if let Some(pc) = &mut self.policy {
                pc.reset();
            }
        }
    }

    /// A release announced: fetched off the tick path unless it is running or older.
    fn release(&mut self, r: PolicyRelease) {
        // Learners re-announce their latest version (so a server that joined late gets
        // it): one already running is not fetched again.
        if self.policy.as_ref().is_some_and(|p| p.version() == r.version && p.sha256() == r.sha256) {
            return;
        }
        if let Some(running) = self.policy.as_ref().map(|p| p.version()).filter(|&v| v >= r.version) {
            self.stats.rejected();
            error!(version = r.version, running, "policy release refused: versions only move forward");
            return;
        }
        info!(version = r.version, key = %r.checkpoint_key, "policy release announced; fetching");
        let (bus, tx) = (self.bus.clone(), self.ready_tx.clone());
        let c = self.config;
        let (timeout, precision, seed) = (Duration::from_millis(c.fetch_timeout_ms), c.precision, c.seed);
        tokio::spawn(async move {
            let _ = tx.send(policy::fetch_release(&bus, &r, timeout, precision, seed).await).await;
        });
    }

    /// The newest frame, after `skipped` older ones (each a deadline miss).
    fn frame(&mut self, frame: &SensorFrame, skipped: u64) {
        for _ in 0..skipped {
            self.stats.deadline_miss();
        }
        if skipped > 0 {
            if let Some(suppressed) = self.skip_log.allow() {
                warn!(skipped, seq = frame.seq, suppressed, "behind the sensor stream: older frames skipped");
            }
        }
        answer(frame, &mut self.active, &mut self.policy, &self.commands, &self.stats, &self.log);
    }
}

fn answer(
    frame: &SensorFrame,
    active: &mut Active,
    policy: &mut Option<PolicyController>,
    commands: &react_runtime::Outbox<FlapCommand>,
    stats: &StatsRecorder,
    log: &RateLimited,
) {
    let t0 = Instant::now();
    let controller: &mut dyn Controller = match active {
        Active::Baseline(c) => c.as_mut(),
        Active::Policy => match policy {
            Some(p) => p,
            None => return,
        },
    };
    match controller.act(frame) {
        Ok(action) if action.iter().all(|a| a.is_finite()) => {
            let compute = t0.elapsed();
            let cmd = FlapCommand {
                seq: frame.seq,
                t_ns: now_ns(),
                action,
                controller: controller.label(),
                policy_version: controller.policy_version(),
                compute_us: compute.as_secs_f32() * 1e6,
            };
            commands.offer(cmd);
            stats.record_step(compute);
        }
        Ok(action) => {
            stats.rejected();
            if let Some(suppressed) = log.allow() {
                error!(seq = frame.seq, ?action, suppressed, "controller produced a non-finite action; not sent");
            }
        }
        Err(e) => {
            stats.rejected();
            if let Some(suppressed) = log.allow() {
                warn!(seq = frame.seq, suppressed, controller = %controller.label(), "no command for this frame: {e}");
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use controllers::ReplayConfig;

    #[test]
    fn a_mode_names_recordings_only_inside_the_replay_directory() {
        let root = std::env::temp_dir().join(format!("react-replay-{}-{}", std::process::id(), now_ns()));
        let dir = root.join("run");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("commands-001.csv"), "0,0,0\n").unwrap();
        std::fs::write(root.join("secret.csv"), "0,0,0\n").unwrap();
        std::os::unix::fs::symlink(root.join("secret.csv"), dir.join("link.csv")).unwrap();
        let cfg = ReplayConfig { dir: dir.display().to_string(), path: "fixed.csv".into(), ..Default::default() };
        let inside = std::fs::canonicalize(dir.join("commands-001.csv")).unwrap();
        assert_eq!(replay_path(&cfg, "commands-001.csv").unwrap(), inside);
        assert_eq!(replay_path(&cfg, &dir.join("commands-001.csv").display().to_string()).unwrap(), inside);
        assert_eq!(replay_path(&cfg, "").unwrap(), PathBuf::from("fixed.csv"), "no source: the configured file");
        for escape in ["../secret.csv", "link.csv", root.join("secret.csv").to_str().unwrap(), "/etc/hostname"] {
            let e = replay_path(&cfg, escape).expect_err(escape);
            assert!(e.contains("outside baselines.replay.dir") || e.contains("No such file"), "{escape}: {e}");
        }
        assert!(replay_path(&cfg, "missing.csv").is_err());
        let closed = ReplayConfig { dir: String::new(), ..cfg };
        let e = replay_path(&closed, "commands-001.csv").expect_err("no directory configured");
        assert!(e.contains("baselines.replay.dir is not set"), "{e}");
        std::fs::remove_dir_all(&root).ok();
    }
}
