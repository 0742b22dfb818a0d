//! The policy-server node: one `cmd` per `sensors` frame of each rig it answers,
//! controller chosen by the rig's `mode`, policy versions followed from
//! `react/learner/policy`. The tick path lives in [`crate::serve`].

use std::path::PathBuf;

use react_messages::rig::RigGeometry;
use react_messages::{now_ns, topics, ControlMode, EpisodeEvent, FlapCommand, PolicyRelease, RigName, SensorFrame};
use react_rl::{Exploration, Precision};
use react_runtime::{Bus, FieldError, NodeConfig, RateLimited, Shutdown};
use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;
use tracing::info;

use crate::controllers::{self, BaselineConfig, Controller, CopFeedback, Neutral, Replay};
use crate::policy::{self, PolicyController};
use crate::serve::{LoadedReplay, Ready, RigLoop, Server};

/// The node's configuration (TOML). Every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyServerConfig {
    /// The rig it answers (`sim0` when neither this nor `rigs` is given).
    pub rig: Option<String>,
    /// Several rigs answered by this one process instead (a manifest's `rigs = "all"`
    /// lists them): each rig keeps its own controller, mode, episode resets and LSTM
    /// state; the rigs running `policy` are answered with one batched inference per tick.
    pub rigs: Vec<String>,
    /// With several rigs: the longest a policy rig's frame waits for the frames of the
    /// other policy rigs that are ticking, so that one inference answers them all (µs,
    /// 0 to 5000; 0 batches only frames already queued). No frame waits longer.
    pub batch_wait_us: u64,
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
            rig: None,
            rigs: Vec::new(),
            batch_wait_us: 300,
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
        self.rig_names()?;
        if self.batch_wait_us > 5_000 {
            return Err(FieldError::new("batch_wait_us", format!("expected 0 to 5000, got {}", self.batch_wait_us)));
        }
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

/// Most rigs one server answers (slots of one batched inference).
const MAX_RIGS: usize = 64;

impl PolicyServerConfig {
    /// The rigs it answers, in order (rig k runs slot k of the policy): `rigs`, or `rig`.
    pub fn rig_names(&self) -> Result<Vec<RigName>, FieldError> {
        if self.rigs.is_empty() {
            let rig = self.rig.clone().unwrap_or_else(|| "sim0".into());
            return Ok(vec![RigName::new(rig).map_err(|e| FieldError::new("rig", e.to_string()))?]);
        }
        if self.rig.is_some() {
            return Err(FieldError::new("rig", "give rig (one rig) or rigs (several), not both"));
        }
        react_runtime::rig_list("rigs", &self.rigs, MAX_RIGS)
    }
}

/// The recording a replay mode plays: its `source` inside `baselines.replay.dir`, or the
/// configured `path` when the mode names none. A source outside the directory (after
/// resolving `..` and links) is refused, so a mode cannot make the server read any file.
pub(crate) fn replay_path(cfg: &controllers::ReplayConfig, source: &str) -> Result<PathBuf, String> {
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

/// What a rig's loop runs now.
pub(crate) enum Active {
    Baseline(Box<dyn Controller>),
    Policy,
}

/// Builds baselines from the config and a mode's parameters.
pub(crate) struct Factory {
    cfg: PolicyServerConfig,
    pub(crate) policy_loaded: bool,
}

impl Factory {
    pub(crate) fn build(&mut self, mode: &ControlMode) -> Result<Active, String> {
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

/// Runs the server until shutdown.
pub async fn run(config: PolicyServerConfig, bus: Bus, shutdown: Shutdown) -> anyhow::Result<()> {
    let rigs = config.rig_names().map_err(|e| anyhow::anyhow!("{}: {}", e.field, e.problem))?;
    tch::set_num_threads(config.threads as i32);
    let policy: Option<PolicyController> = match &config.checkpoint {
        Some(path) => {
            let p = policy::load_file(path, config.precision, config.seed, rigs.len()).map_err(anyhow::Error::msg)?;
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
    let keys = |topic: fn(&RigName) -> String| rigs.iter().map(topic).collect::<Vec<_>>();
    let mut frames = bus.subscribe_each::<SensorFrame>(&keys(topics::sensors)).await?;
    let mut modes = bus.subscribe_each::<ControlMode>(&keys(topics::mode)).await?;
    let mut episodes = bus.subscribe_each::<EpisodeEvent>(&keys(topics::episode)).await?;
    let mut releases = bus.subscribe::<PolicyRelease>(&topics::learner_policy()).await?;
    let mut loops = Vec::with_capacity(rigs.len());
    for rig in &rigs {
        let active = factory.build(&initial).map_err(anyhow::Error::msg)?;
        // The tick path never awaits the network: commands leave through a bounded queue.
        let commands = bus.publisher::<FlapCommand>(&topics::cmd(rig)).await?.into_outbox(10);
        loops.push(RigLoop::new(rig.clone(), active, commands));
    }
    let (ready_tx, mut ready_rx) = mpsc::channel::<Ready>(4);
    let (replay_tx, mut replay_rx) = mpsc::channel::<LoadedReplay>(2 * rigs.len());
    let names: Vec<&str> = rigs.iter().map(RigName::as_str).collect();
    info!(rigs = ?names, controller = %config.controller, threads = config.threads, precision = ?config.precision, "policy server ready");
    let mut server = Server {
        config: &config,
        stats: bus.stats().clone(),
        bus,
        policy,
        factory,
        rigs: loops,
        ready_tx,
        replay_tx,
        log: RateLimited::per_second(),
        skip_log: RateLimited::per_second(),
        fetching: None,
    };
    loop {
        tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            // Control messages first: each is applied between two ticks.
            Some(ready) = ready_rx.recv() => server.swap_in(ready),
            Some(loaded) = replay_rx.recv() => server.replay_loaded(loaded),
            Some(m) = modes.recv() => server.mode(m),
            Some(e) = episodes.recv() => server.episode(e),
            Some(r) = releases.recv() => server.release(r.msg),
            Some(f) = frames.recv() => {
                // Answering an old frame is useless (its tick has closed): each rig's newest.
                server.take(f);
                while let Some(newer) = frames.try_recv() {
                    server.take(newer);
                }
                server.answer_ready();
            }
            _ = tokio::time::sleep_until(server.batch_closes()), if server.batch_open() => server.answer_batch(),
            else => break,
        }
    }
    info!("policy server stopped");
    Ok(())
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
