//! The learner's state in a directory, for resuming:
//!
//! ```text
//! actor.safetensors + actor.json    the actor as a policy checkpoint (checkpoint.rs), so
//!                                   the policy server can load it as it is
//! critic<i>.safetensors             critic i, i = 0..N
//! target<i>.safetensors             its target copy
//! temperature.safetensors           log_alpha
//! adam_actor.safetensors            optimiser moments and step counts
//! adam_critic<i>.safetensors
//! adam_alpha.safetensors            (auto-α only)
//! learner.json                      format, configs, counters, RNG state (written last:
//!                                   a directory without it is not a learner state)
//! ```

use std::path::{Path, PathBuf};

use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use tch::Device;

use super::{Sac, SacConfig, SacError};
use crate::actor::ActorConfig;
use crate::checkpoint::{Checkpoint, Provenance};
use crate::critic::CriticConfig;
use crate::obs::ObservationSpec;
use crate::store;

/// `learner.json`'s format tag.
pub const LEARNER_FORMAT: &str = "react-learner/1";

/// `learner.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerMeta {
    pub format: String,
    pub actor: ActorConfig,
    pub critic: CriticConfig,
    pub sac: SacConfig,
    pub updates: u64,
    pub episodes: u64,
    pub rng: Xoshiro256PlusPlus,
    pub created_ns: u64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SacError + '_ {
    move |e| SacError::State(format!("{}: {e}", path.display()))
}

impl Sac {
    /// Writes the whole learner state into `dir` (created if needed; files replaced).
    /// The actor checkpoint carries `version` and `provenance`.
    pub fn save(&self, dir: &Path, version: u64, provenance: Provenance) -> Result<(), SacError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        // learner.json goes first out and last in: a state being replaced is never read
        // half old, half new.
        let meta_path = dir.join("learner.json");
        if meta_path.exists() {
            std::fs::remove_file(&meta_path).map_err(io(&meta_path))?;
        }
        Checkpoint::from_actor(&self.actor, version, provenance)?.save(&dir.join("actor"))?;
        for (i, (c, t)) in self.ensemble.critics.iter().zip(&self.ensemble.targets).enumerate() {
            store::save_vars(c.var_store(), &dir.join(format!("critic{i}.safetensors")))?;
            store::save_vars(t.var_store(), &dir.join(format!("target{i}.safetensors")))?;
        }
        store::save_vars(&self.temperature, &dir.join("temperature.safetensors"))?;
        self.actor_opt.save(&dir.join("adam_actor.safetensors"))?;
        for (i, o) in self.critic_opts.iter().enumerate() {
            o.save(&dir.join(format!("adam_critic{i}.safetensors")))?;
        }
        if let Some(o) = &self.alpha_opt {
            o.save(&dir.join("adam_alpha.safetensors"))?;
        }
        let meta = LearnerMeta {
            format: LEARNER_FORMAT.into(),
            actor: self.actor.config.clone(),
            critic: self.ensemble.critics[0].config().clone(),
            sac: self.config.clone(),
            updates: self.updates,
            episodes: self.episodes,
            rng: self.rng.clone(),
            created_ns: react_messages::now_ns(),
        };
        let json = serde_json::to_string_pretty(&meta).map_err(|e| SacError::State(e.to_string()))?;
        let tmp = dir.join("learner.json.tmp");
        std::fs::write(&tmp, json).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &meta_path).map_err(io(&meta_path))
    }

    /// Reads a state written by [`Sac::save`] onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Self, SacError> {
        let meta_path = dir.join("learner.json");
        let text = std::fs::read_to_string(&meta_path).map_err(io(&meta_path))?;
        let meta: LearnerMeta =
            serde_json::from_str(&text).map_err(|e| SacError::State(format!("{}: {e}", meta_path.display())))?;
        if meta.format != LEARNER_FORMAT {
            return Err(SacError::State(format!("format {:?} is not {LEARNER_FORMAT:?}", meta.format)));
        }
        let ckpt = Checkpoint::load(&dir.join("actor"))?;
        if ckpt.sidecar.config != meta.actor {
            return Err(SacError::State("actor.json's architecture differs from learner.json's".into()));
        }
        let actor = ckpt.to_actor(&ObservationSpec::default(), device)?;
        let mut sac = Sac::with_actor(actor, &meta.critic, meta.sac)?;
        let p = |name: String| -> PathBuf { dir.join(name) };
        for (i, (c, t)) in sac.ensemble.critics.iter_mut().zip(&mut sac.ensemble.targets).enumerate() {
            store::load_vars(c.var_store_mut(), &p(format!("critic{i}.safetensors")))?;
            store::load_vars(t.var_store_mut(), &p(format!("target{i}.safetensors")))?;
        }
        store::load_vars(&mut sac.temperature, &p("temperature.safetensors".into()))?;
        sac.actor_opt.load(&p("adam_actor.safetensors".into()))?;
        for (i, o) in sac.critic_opts.iter_mut().enumerate() {
            o.load(&p(format!("adam_critic{i}.safetensors")))?;
        }
        if let Some(o) = &mut sac.alpha_opt {
            o.load(&p("adam_alpha.safetensors".into()))?;
        }
        sac.updates = meta.updates;
        sac.episodes = meta.episodes;
        sac.rng = meta.rng;
        Ok(sac)
    }
}
