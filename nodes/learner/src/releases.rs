//! The learner's releases: each version saved as `policy-v<N>.safetensors`, announced on
//! `learner/policy`, its bytes kept for the checkpoint queryable (the newest `keep_versions`).

use std::collections::VecDeque;
use std::path::Path;

use anyhow::Context;
use react_messages::{encode, now_ns, topics, PolicyCheckpoint, PolicyRelease, RigName};
use react_rl::checkpoint::Provenance;
use react_runtime::Publisher;
use tracing::info;

use crate::trainer::Trainer;

/// Released versions, newest last, as the queryable serves them.
pub(crate) struct Releases {
    keep: usize,
    served: VecDeque<(u64, Vec<u8>)>,
}

impl Releases {
    pub(crate) fn new(keep: usize) -> Self {
        Self { keep, served: VecDeque::new() }
    }

    pub(crate) fn bytes_of(&self, version: u64) -> Option<&[u8]> {
        self.served.iter().find(|(v, _)| *v == version).map(|(_, b)| b.as_slice())
    }

    /// Saves `version` of the trainer's actor as `policy-v<version>.safetensors` in
    /// `checkpoint_dir`, keeps its bytes for the queryable and announces it.
    pub(crate) async fn release(
        &mut self,
        publisher: &Publisher<PolicyRelease>,
        trainer: &Trainer,
        (version, episode): (u64, u64),
        checkpoint_dir: &Path,
        rigs: &[&RigName],
    ) -> anyhow::Result<PolicyRelease> {
        let provenance = Provenance {
            source: "online".into(),
            episodes: episode,
            updates: trainer.updates_done(),
            data: rigs.iter().map(|r| format!("rig {r}")).collect(),
            software: concat!("react-learner ", env!("CARGO_PKG_VERSION")).into(),
        };
        let ck = trainer.policy_checkpoint(version, provenance)?;
        std::fs::create_dir_all(checkpoint_dir).with_context(|| format!("creating {}", checkpoint_dir.display()))?;
        ck.save(&checkpoint_dir.join(format!("policy-v{version}.safetensors")))?;
        let msg: PolicyCheckpoint = ck.to_message()?;
        let bytes = encode(&msg)?;
        let r = PolicyRelease {
            t_ns: now_ns(),
            version,
            checkpoint_key: topics::learner_checkpoint(version),
            sha256: ck.sidecar.sha256.clone(),
            bytes: msg.weights.len() as u64,
            episode,
            config: trainer.describe(),
        };
        self.served.push_back((version, bytes));
        while self.served.len() > self.keep {
            self.served.pop_front();
        }
        publisher.put(&r).await?;
        info!(version, episode, sha256 = %r.sha256, "policy version released");
        Ok(r)
    }
}

/// The highest `policy-vN.safetensors` in `dir`, if any.
pub(crate) fn newest_release(dir: &Path) -> anyhow::Result<Option<u64>> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(anyhow::anyhow!("reading {}: {e}", dir.display())),
    };
    let mut newest = None;
    for entry in entries {
        let name = entry.with_context(|| format!("reading {}", dir.display()))?.file_name();
        let version = name
            .to_str()
            .and_then(|n| n.strip_prefix("policy-v"))
            .and_then(|n| n.strip_suffix(".safetensors"))
            .and_then(|n| n.parse::<u64>().ok());
        newest = newest.max(version);
    }
    Ok(newest)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_newest_release_is_the_highest_policy_file_and_other_files_do_not_count() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(newest_release(&dir.path().join("absent")).unwrap(), None);
        assert_eq!(newest_release(dir.path()).unwrap(), None);
        for name in
            ["policy-v0.safetensors", "policy-v12.safetensors", "policy-v7.safetensors", "policy-v99.json", "notes"]
        {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        assert_eq!(newest_release(dir.path()).unwrap(), Some(12));
    }
}
