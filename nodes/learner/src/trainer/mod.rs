//! The learner's state in one place: the SAC learner of `react-rl` (actor, critic ensemble,
//! targets, temperature, optimisers), the replay buffer of whole episodes, the released
//! policy version; configuration by preset with overrides, save and resume.

use std::path::{Path, PathBuf};

use anyhow::Context;
use react_rl::bench::BenchConfig;
use react_rl::checkpoint::{Checkpoint, Provenance};
use react_rl::obs::{NORMALISED_CHANNELS, OBS_DIM};
use react_rl::replay::{Episode, EpisodeMeta, ReplayBuffer};
use react_rl::{Actor, Sac, SacConfig};
use serde::{Deserialize, Serialize};
use tch::Device;
use tracing::{info, warn};

use crate::episode::RecordedEpisode;

mod config;

pub use config::{TrainerConfig, TrainerConfigError};

/// Means over one training call.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct TrainSummary {
    pub updates: usize,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub alpha: f64,
    pub entropy: f64,
    pub mean_q: f64,
    /// Std of Q across the critics (their disagreement).
    pub disagreement: f64,
    /// Offline: the behaviour-cloning loss (NaN online).
    pub bc_loss: f64,
}

#[derive(Debug, Serialize, Deserialize)]
struct TrainerMeta {
    policy_version: u64,
    config: TrainerConfig,
}

/// The learner's whole state.
#[derive(Debug)]
pub struct Trainer {
    sac: Sac,
    replay: ReplayBuffer,
    config: TrainerConfig,
    policy_version: u64,
}

impl Trainer {
    /// `offline`: the frontal area, m², of the body the recordings are of (the lab's
    /// offline rewards are in m²: `SacConfig::offline`).
    fn build(config: &TrainerConfig, offline: Option<f64>) -> anyhow::Result<Trainer> {
        config.validate()?;
        let device = config.device()?;
        if device == Device::Cpu {
            tch::set_num_threads(config.threads as i32);
        }
        tch::manual_seed(config.seed as i64);
        let mut sac_cfg = config.sac_config()?;
        if let Some(area_m2) = offline {
            sac_cfg = sac_cfg.offline(area_m2);
        }
        let sac = Sac::new(&config.actor_config()?, &config.critic_config()?, sac_cfg, device)?;
        let replay = ReplayBuffer::new(config.replay_budget_mib * 1024 * 1024);
        Ok(Trainer { sac, replay, config: config.clone(), policy_version: 0 })
    }

    /// A fresh online learner.
    pub fn new(config: &TrainerConfig) -> anyhow::Result<Trainer> {
        Self::build(config, None)
    }

    /// A fresh offline learner (behaviour cloning term, fixed α, the lab's reward units
    /// for a body of frontal area `area_m2`; LEARNING.md).
    pub fn new_offline(config: &TrainerConfig, area_m2: f64) -> anyhow::Result<Trainer> {
        Self::build(config, Some(area_m2))
    }

    /// Where a complete saved state is, if any: `dir`, or `dir.old` when a crash fell
    /// between the two renames of [`Trainer::save`]. An error when something of a state
    /// is there but nothing complete: starting fresh beside it would silently restart
    /// the policy versions.
    pub fn locate(dir: &Path) -> anyhow::Result<Option<PathBuf>> {
        let complete = |d: &Path| d.join("learner.json").is_file() && d.join("trainer.json").is_file();
        let old = sibling(dir, "old");
        if complete(dir) {
            return Ok(Some(dir.to_path_buf()));
        }
        if complete(&old) {
            warn!(dir = %old.display(), "the last save was interrupted between renames: resuming its predecessor");
            return Ok(Some(old));
        }
        let partial: Vec<_> =
            [dir.to_path_buf(), old, sibling(dir, "tmp")].into_iter().filter(|d| d.exists()).collect();
        if partial.is_empty() {
            return Ok(None);
        }
        anyhow::bail!(
            "incomplete learner state in {partial:?} (an interrupted save?): refusing to start fresh beside it; \
             move it away to start a new run"
        )
    }

    /// Resumes a state written by [`Trainer::save`] (networks, optimisers, buffer).
    pub fn load(dir: &Path) -> anyhow::Result<Trainer> {
        let meta_path = dir.join("trainer.json");
        let text = std::fs::read_to_string(&meta_path).with_context(|| format!("reading {}", meta_path.display()))?;
        let meta: TrainerMeta =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", meta_path.display()))?;
        let device = meta.config.device()?;
        let sac = Sac::load(dir, device)?;
        let budget = meta.config.replay_budget_mib * 1024 * 1024;
        let replay_path = dir.join("replay.safetensors");
        let replay = if replay_path.is_file() {
            let (r, evicted) = ReplayBuffer::load(&replay_path, budget)?;
            if !evicted.is_empty() {
                info!(evicted = evicted.len(), "resumed buffer is over the budget: oldest episodes evicted");
            }
            r
        } else {
            ReplayBuffer::new(budget)
        };
        Ok(Trainer { sac, replay, config: meta.config, policy_version: meta.policy_version })
    }

    /// Writes the state into `dir`: the SAC learner (its actor is a policy checkpoint the
    /// policy server loads), the replay buffer and this trainer's settings. Atomic as a
    /// whole: written into `dir.tmp`, synced, then swapped in by renames, so a crash at any
    /// point leaves a complete state that [`Trainer::locate`] finds.
    pub fn save(&self, dir: &Path) -> anyhow::Result<()> {
        let (tmp, old) = (sibling(dir, "tmp"), sibling(dir, "old"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
        }
        std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        self.write_into(&tmp)?;
        sync_tree(&tmp).with_context(|| format!("syncing {}", tmp.display()))?;
        if dir.exists() {
            if old.exists() {
                std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
            }
            std::fs::rename(dir, &old).with_context(|| format!("renaming {} aside", dir.display()))?;
        }
        std::fs::rename(&tmp, dir).with_context(|| format!("renaming {} into place", tmp.display()))?;
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::File::open(parent)
                .and_then(|f| f.sync_all())
                .with_context(|| format!("syncing {}", parent.display()))?;
        }
        if old.exists() {
            std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
        }
        Ok(())
    }

    fn write_into(&self, dir: &Path) -> anyhow::Result<()> {
        let provenance = Provenance {
            source: "learner-state".into(),
            episodes: self.sac.episodes,
            updates: self.sac.updates,
            data: Vec::new(),
            software: concat!("react-learner ", env!("CARGO_PKG_VERSION")).into(),
        };
        self.sac.save(dir, self.policy_version, provenance)?;
        self.replay.save(&dir.join("replay.safetensors"))?;
        let meta = TrainerMeta { policy_version: self.policy_version, config: self.config.clone() };
        std::fs::write(dir.join("trainer.json"), serde_json::to_vec_pretty(&meta)?)?;
        Ok(())
    }

    pub fn actor(&self) -> &Actor {
        &self.sac.actor
    }

    pub fn device_name(&self) -> String {
        react_rl::device_name(self.sac.device())
    }

    /// The settings a run is defined by, for its log and Ready label (updates per episode
    /// as `updates`, which callers may override).
    pub fn describe_with(&self, updates: usize) -> String {
        let s = &self.sac.config;
        let seq = s
            .seq_len
            .map_or("whole episodes".to_string(), |l| format!("{l}-tick sub-sequences (burn-in {})", s.burn_in));
        let temperature = match s.fixed_alpha {
            Some(a) => format!("fixed α {a}"),
            None => format!("target entropy {}", self.sac.target_entropy()),
        };
        let norm = if s.normalise_observations { "taps normalised" } else { "raw Cp" };
        let penalty = if s.mean_penalty > 0.0 { format!(", mean penalty {}", s.mean_penalty) } else { String::new() };
        let target = if s.mean_target { ", critics' target on the mean action" } else { "" };
        let actor = if s.mean_actor { ", actor's Q term at the mean action" } else { "" };
        let advantage = self.config.critic_config().is_ok_and(|c| c.advantage());
        let head = if advantage { " with an advantage head" } else { "" };
        format!(
            "{} preset, {} critics{head} ×{}, batch {} × {seq}, {updates} updates/episode, {temperature}, {norm}{penalty}{target}{actor}",
            self.config.preset, self.config.critic_kind, s.ensemble.critics, s.batch
        )
    }

    /// Transition-gradients per new transition when `updates` updates follow every
    /// `new_ticks` new transitions in episodes of `episode_ticks` (the lab: 40 × 6 × 4096
    /// / 4096 = 240).
    pub fn update_to_data_ratio(&self, updates: usize, episode_ticks: usize, new_ticks: usize) -> f64 {
        SacConfig { updates_per_episode: updates, ..self.sac.config.clone() }
            .update_to_data_ratio(episode_ticks, new_ticks)
    }

    /// [`Trainer::describe_with`] the preset's updates per episode.
    pub fn describe(&self) -> String {
        self.describe_with(self.sac.config.updates_per_episode)
    }

    pub fn updates_done(&self) -> u64 {
        self.sac.updates
    }

    /// The replay buffer (what was collected, as the updates see it).
    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    pub fn buffered_episodes(&self) -> usize {
        self.replay.len()
    }

    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }

    pub fn set_policy_version(&mut self, v: u64) {
        self.policy_version = v;
    }

    /// Appends an episode to the replay buffer (evicting the oldest beyond the budget).
    pub fn add(&mut self, e: &RecordedEpisode) -> anyhow::Result<()> {
        let obs: Vec<f32> = e.obs.iter().flatten().copied().collect();
        let act: Vec<f32> = e.actions.iter().flatten().copied().collect();
        let meta = EpisodeMeta {
            id: e.episode,
            speed_mps: e.u_inf_mps,
            policy_version: self.policy_version,
            source: e.source.clone(),
            terminal: false,
        };
        let ep = Episode::new(&obs, &act, &e.rewards, (OBS_DIM, 2), meta)?;
        if self.sac.config.normalise_observations {
            self.sac.actor.merge_obs_stats(&ep.obs, NORMALISED_CHANNELS).map_err(anyhow::Error::msg)?;
        }
        let evicted = self.replay.push(ep)?;
        if !evicted.is_empty() {
            info!(
                evicted = evicted.len(),
                budget_mib = self.config.replay_budget_mib,
                "replay buffer full: oldest episodes evicted"
            );
        }
        self.sac.episodes += 1;
        Ok(())
    }

    /// `updates` SAC updates on batches from the buffer; their mean statistics.
    pub fn train(&mut self, updates: usize) -> anyhow::Result<TrainSummary> {
        anyhow::ensure!(!self.replay.is_empty(), "the replay buffer is empty");
        let stats = self.sac.update_from(&self.replay, updates)?;
        let n = stats.len().max(1) as f64;
        let mean = |f: &dyn Fn(&react_rl::UpdateStats) -> f64| stats.iter().map(f).sum::<f64>() / n;
        Ok(TrainSummary {
            updates: stats.len(),
            critic_loss: mean(&|s| s.critic_loss),
            actor_loss: mean(&|s| s.actor_loss),
            alpha: mean(&|s| s.alpha),
            entropy: mean(&|s| s.entropy),
            mean_q: mean(&|s| s.mean_q),
            disagreement: mean(&|s| s.q_std),
            bc_loss: if stats.iter().all(|s| s.bc_loss.is_some()) {
                mean(&|s| s.bc_loss.unwrap_or(f64::NAN))
            } else {
                f64::NAN
            },
        })
    }

    /// The critics along the symmetric command at `batches` batches of replayed states
    /// ([`react_rl::sac::Probe`]); changes nothing but the learner's RNG position.
    pub fn probe_symmetric(&mut self, batches: usize, points: usize) -> anyhow::Result<react_rl::sac::Probe> {
        anyhow::ensure!(!self.replay.is_empty(), "the replay buffer is empty");
        Ok(self.sac.probe_symmetric(&self.replay, batches, points)?)
    }

    /// Mean reward against held level and dither over the newer half of the replay
    /// ([`react_analysis::holdcurve`]): what the critics' data says about the deflection.
    pub fn replay_hold_curve(&self) -> anyhow::Result<react_analysis::holdcurve::HoldCurve> {
        let episodes: Vec<&Episode> = self.replay.episodes().collect();
        let newer = &episodes[episodes.len() / 2..];
        let mut levels = Vec::with_capacity(newer.len());
        for e in newer {
            let action = Vec::<f32>::try_from(e.action.flatten(0, -1))?;
            let reward = Vec::<f32>::try_from(&e.reward)?;
            let pairs: Vec<[f32; 2]> = action.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
            levels.push(react_analysis::holdcurve::episode_level(&pairs, &reward)?);
        }
        Ok(react_analysis::holdcurve::hold_curve(&levels)?)
    }

    /// The current actor as a policy checkpoint (what the policy server loads).
    pub fn policy_checkpoint(&self, version: u64, provenance: Provenance) -> anyhow::Result<Checkpoint> {
        Ok(Checkpoint::from_actor(&self.sac.actor, version, provenance)?)
    }
}

/// `react-learner bench`: prints the benchmark's records as JSON lines.
pub fn bench(
    preset: &str,
    batch: Option<usize>,
    seq_len: Option<usize>,
    naive: bool,
    chunked: bool,
) -> anyhow::Result<()> {
    let mut cfg = BenchConfig::preset(preset)?;
    cfg.batch = batch.unwrap_or(cfg.batch);
    cfg.seq_len = seq_len.unwrap_or(cfg.seq_len);
    cfg.naive = naive;
    cfg.chunked = chunked;
    let device = Device::cuda_if_available();
    eprintln!("react-learner bench: preset {preset} on {}", react_rl::device_name(device));
    for r in react_rl::bench::run(&cfg, device)? {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(())
}

/// `<dir>.<suffix>` beside `dir`.
fn sibling(dir: &Path, suffix: &str) -> PathBuf {
    let mut name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".{suffix}"));
    dir.with_file_name(name)
}

/// fsync every file of a directory, then the directory itself.
fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_file() {
            std::fs::File::open(&path)?.sync_all()?;
        }
    }
    std::fs::File::open(dir)?.sync_all()
}
