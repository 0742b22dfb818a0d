//! `react-learner train --from <runs…>`: offline learning from MCAP recordings (LEARNING.md,
//! "Offline learning"). Every recorded interaction phase (and, with `--evaluation`, every
//! benchmark evaluation phase against the baseline just before it) of every run, at any
//! speed, becomes an episode through the same assembly and observation code as online;
//! then the offline SAC update (behaviour cloning term, fixed α) runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use react_messages::rig::RigGeometry;
use react_messages::topics::{self, MessageKind};
use react_messages::RigName;
use react_messages::{EpisodeEvent, FlapCommand, SensorFrame};
use react_rl::checkpoint::Provenance;
use react_rl::obs::ObservationSpec;
use tracing::{info, warn};

use crate::episode::{Assembler, AssemblyConfig, RecordedEpisode};
use crate::trainer::{Trainer, TrainerConfig};

#[derive(Debug, Clone)]
pub struct OfflineOptions {
    pub trainer: TrainerConfig,
    pub runs: Vec<PathBuf>,
    pub updates: usize,
    pub include_evaluation: bool,
    pub out: PathBuf,
    pub max_gap_fraction: f64,
}

/// The episodes of one recording (file or run folder), in recording order. Each rig's
/// topics are assembled apart (a farm's recording holds several rigs' ticks and episode
/// numbers side by side); each episode names its rig in `source`.
pub fn episodes_of(run: &Path, config: AssemblyConfig) -> anyhow::Result<Vec<RecordedEpisode>> {
    let contents = react_recording::read_run(run)?;
    for w in &contents.warnings {
        warn!(run = %run.display(), "{w}");
    }
    let mut rigs: BTreeMap<RigName, (Assembler, u64)> = BTreeMap::new();
    let mut out = Vec::new();
    let take = |rig: &RigName, a: &mut Assembler, latest: u64, force: bool, out: &mut Vec<RecordedEpisode>| match a
        .take_ready(latest, force)
    {
        Some(Ok(mut e)) => {
            e.source = format!("rig {rig} of {}", run.display());
            out.push(e);
        }
        Some(Err(e)) => warn!(run = %run.display(), rig = %rig, "episode dropped: {e}"),
        None => {}
    };
    for m in &contents.messages {
        let Some(rig) = topics::rig_of_key(&m.topic) else { continue };
        let (a, latest) =
            rigs.entry(rig.clone()).or_insert_with(|| (Assembler::new(ObservationSpec::default(), config), 0));
        match MessageKind::of_key(&m.topic) {
            Some(MessageKind::SensorFrame) => {
                if let Ok(f) = m.decode::<SensorFrame>() {
                    *latest = (*latest).max(f.seq);
                    a.on_frame(&f);
                }
            }
            Some(MessageKind::FlapCommand) => {
                if let Ok(c) = m.decode::<FlapCommand>() {
                    a.on_command(&c);
                }
            }
            Some(MessageKind::EpisodeEvent) => {
                if let Ok(e) = m.decode::<EpisodeEvent>() {
                    a.on_event(&e);
                }
            }
            _ => continue,
        }
        take(&rig, a, *latest, false, &mut out);
    }
    for (rig, (a, latest)) in &mut rigs {
        take(rig, a, *latest, true, &mut out);
    }
    Ok(out)
}

pub fn train(opts: &OfflineOptions) -> anyhow::Result<()> {
    let area = RigGeometry::default().frontal_area_m2();
    let config = AssemblyConfig {
        reward: opts.trainer.reward,
        max_gap_fraction: opts.max_gap_fraction,
        area_m2: area,
        include_evaluation: opts.include_evaluation,
    };
    let mut trainer = Trainer::new_offline(&opts.trainer, f64::from(area))?;
    let mut total = 0;
    for run in &opts.runs {
        let eps = episodes_of(run, config).with_context(|| format!("reading {}", run.display()))?;
        let speeds: Vec<String> = eps.iter().map(|e| format!("{:.0}", e.u_inf_mps)).collect();
        info!(run = %run.display(), episodes = eps.len(), speeds = %speeds.join(","), "episodes from the recording");
        for e in &eps {
            trainer.add(e)?;
        }
        total += eps.len();
    }
    anyhow::ensure!(
        total > 0,
        "no usable episode in {:?} (runs of protocol \"episodes\", or --evaluation for benchmark runs)",
        opts.runs
    );
    let s = trainer.train(opts.updates)?;
    info!(
        updates = s.updates,
        critic_loss = s.critic_loss,
        actor_loss = s.actor_loss,
        bc_loss = s.bc_loss,
        "offline training done"
    );
    std::fs::create_dir_all(&opts.out)?;
    trainer.save(&opts.out.join("learner"))?;
    let provenance = Provenance {
        source: "offline".into(),
        episodes: total as u64,
        updates: trainer.updates_done(),
        data: opts.runs.iter().map(|r| r.display().to_string()).collect(),
        software: concat!("react-learner ", env!("CARGO_PKG_VERSION")).into(),
    };
    let path = opts.out.join("policy.safetensors");
    trainer.policy_checkpoint(0, provenance)?.save(&path)?;
    println!("{total} episodes, {} updates; policy written to {}", trainer.updates_done(), path.display());
    Ok(())
}
