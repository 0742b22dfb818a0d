//! The `policy` controller: the REACT actor from a checkpoint, and how releases are fetched
//! and validated off the tick path.

use std::time::Duration;

use react_messages::{decode, PolicyCheckpoint, PolicyRelease, SensorFrame, N_FLAPS};
use react_rl::{
    checkpoint::sha256_hex, ActorStep, BatchRow, Checkpoint, Exploration, ObservationSpec, Precision, OBS_DIM,
};
use react_runtime::Bus;
use tch::Device;

use crate::controllers::{ControlError, Controller};

/// A validated, fused policy ready to swap in.
#[derive(Debug)]
pub struct LoadedPolicy {
    pub step: ActorStep,
    pub version: u64,
    pub sha256: String,
    /// Where it came from (file path or checkpoint key), for logs.
    pub origin: String,
}

/// Validates a checkpoint against this server's observation pipeline and fuses it for
/// `slots` rigs (slot k samples with seed + k).
pub fn prepare(
    ck: &Checkpoint,
    precision: Precision,
    seed: u64,
    slots: usize,
    origin: String,
) -> Result<LoadedPolicy, String> {
    let actor = ck.to_actor(&ObservationSpec::default(), Device::Cpu).map_err(|e| e.to_string())?;
    let step = ActorStep::with_slots(&actor, precision, seed, slots)?;
    Ok(LoadedPolicy { step, version: ck.sidecar.version, sha256: ck.sidecar.sha256.clone(), origin })
}

/// Loads a checkpoint file (either file of the safetensors + JSON pair) for `slots` rigs.
pub fn load_file(
    path: &std::path::Path,
    precision: Precision,
    seed: u64,
    slots: usize,
) -> Result<LoadedPolicy, String> {
    let ck = Checkpoint::load(path).map_err(|e| e.to_string())?;
    prepare(&ck, precision, seed, slots, path.display().to_string())
}

/// Writes a freshly initialised actor of `preset` as a checkpoint pair at `out`.
pub fn init_checkpoint(preset: &str, seed: i64, version: u64, out: &std::path::Path) -> anyhow::Result<()> {
    let cfg = react_rl::ActorConfig::preset(preset).map_err(anyhow::Error::msg)?;
    tch::manual_seed(seed);
    let actor = react_rl::Actor::new(cfg, Device::Cpu).map_err(anyhow::Error::msg)?;
    let provenance = react_rl::Provenance {
        source: "init".into(),
        software: env!("CARGO_PKG_VERSION").into(),
        ..Default::default()
    };
    let ck = Checkpoint::from_actor(&actor, version, provenance)?;
    ck.save(out)?;
    let (w, s) = Checkpoint::paths(out);
    println!("wrote {} and {} (version {version}, sha256 {})", w.display(), s.display(), ck.sidecar.sha256);
    Ok(())
}

/// Fetches a release's checkpoint from the learner's queryable and validates it. Every
/// failure is an error message for the log; nothing here touches the running policy.
pub async fn fetch_release(
    bus: &Bus,
    release: &PolicyRelease,
    timeout: Duration,
    precision: Precision,
    seed: u64,
    slots: usize,
) -> Result<LoadedPolicy, String> {
    let key = &release.checkpoint_key;
    let replies = bus.query(key, None, timeout).await.map_err(|e| format!("querying {key}: {e}"))?;
    let reply = replies.into_iter().next().ok_or_else(|| format!("no reply from {key} within {timeout:?}"))?;
    let bytes = reply.result.map_err(|e| format!("{key} answered with an error: {e}"))?;
    let msg: PolicyCheckpoint = decode(&bytes).map_err(|e| format!("{key}: {e}"))?;
    let got = sha256_hex(&msg.weights);
    if got != release.sha256 {
        return Err(format!("{key}: weights hash {got}, the release announced {}", release.sha256));
    }
    if msg.version != release.version {
        return Err(format!("{key}: checkpoint is version {}, the release announced {}", msg.version, release.version));
    }
    let origin = key.clone();
    // Validation and fusion copy megabytes: keep them off the async workers.
    tokio::task::spawn_blocking(move || {
        let ck = Checkpoint::from_message(&msg).map_err(|e| format!("{origin}: {e}"))?;
        prepare(&ck, precision, seed, slots, origin)
    })
    .await
    .map_err(|e| format!("validation task failed: {e}"))?
}

/// The actor in the loop, for one rig or several: one fused network, one slot of LSTM
/// state, previous action and sampling noise per rig, and each rig's own
/// deterministic/stochastic choice.
#[derive(Debug)]
pub struct PolicyController {
    policy: LoadedPolicy,
    obs: ObservationSpec,
    deterministic: Vec<bool>,
    /// The stochastic action's noise in time, kept across releases.
    exploration: Exploration,
    bufs: Vec<[f32; OBS_DIM]>,
}

impl PolicyController {
    /// Every slot of `policy` starts `deterministic` (or not).
    pub fn new(mut policy: LoadedPolicy, deterministic: bool, exploration: Exploration) -> Self {
        policy.step.set_exploration(exploration);
        let n = policy.step.slots();
        Self {
            policy,
            obs: ObservationSpec::default(),
            deterministic: vec![deterministic; n],
            exploration,
            bufs: vec![[0.0; OBS_DIM]; n],
        }
    }

    /// How many rigs it runs side by side.
    pub fn slots(&self) -> usize {
        self.deterministic.len()
    }

    /// One slot's choice (a slot past the end is ignored).
    pub fn set_deterministic_of(&mut self, slot: usize, d: bool) {
        if let Some(x) = self.deterministic.get_mut(slot) {
            *x = d;
        }
    }

    /// One slot's episode start.
    pub fn reset_slot(&mut self, slot: usize) {
        self.policy.step.reset_slot(slot);
    }

    /// SHA-256 of the running policy's weights.
    pub fn sha256(&self) -> &str {
        &self.policy.sha256
    }

    pub fn version(&self) -> u64 {
        self.policy.version
    }

    /// Swaps in new weights (prepared with as many slots); every slot's LSTM state starts
    /// from zero with them (a state built by other weights means nothing to the new ones).
    /// Returns the old policy; refuses one prepared for another number of rigs.
    pub fn swap(&mut self, mut new: LoadedPolicy) -> Result<LoadedPolicy, String> {
        if new.step.slots() != self.slots() {
            return Err(format!(
                "version {} was prepared for {} rigs, this server runs {}",
                new.version,
                new.step.slots(),
                self.slots()
            ));
        }
        new.step.set_exploration(self.exploration);
        Ok(std::mem::replace(&mut self.policy, new))
    }

    pub fn policy(&self) -> &LoadedPolicy {
        &self.policy
    }

    /// One tick of each row's slot (distinct slots) in one batched inference: the actions
    /// in the rows' order, each its own result (a frame that cannot be observed, or a
    /// non-finite action, fails only its row; its slot's state stays where it was).
    pub fn act_rows(&mut self, rows: &[(usize, &SensorFrame)]) -> Vec<Result<[f32; N_FLAPS], ControlError>> {
        let mut out: Vec<Result<[f32; N_FLAPS], ControlError>> = Vec::with_capacity(rows.len());
        let mut batch = Vec::with_capacity(rows.len());
        for &(slot, frame) in rows {
            let Some(buf) = self.bufs.get_mut(slot) else {
                out.push(Err(ControlError::Policy(format!("slot {slot} of {}", self.deterministic.len()))));
                continue;
            };
            match self.obs.observe_into(frame, buf) {
                Ok(()) => {
                    batch.push(slot);
                    out.push(Ok([0.0; N_FLAPS]));
                }
                Err(e) => out.push(Err(ControlError::Observation(e.to_string()))),
            }
        }
        if batch.is_empty() {
            return out;
        }
        let step_rows: Vec<BatchRow> = batch
            .iter()
            .map(|&slot| BatchRow { slot, obs: &self.bufs[slot], deterministic: self.deterministic[slot] })
            .collect();
        let results = self.policy.step.step_batch(&step_rows);
        let mut next = batch.iter().zip(match results {
            Ok(v) => v.into_iter().map(|r| r.map(|s| s.action)).collect::<Vec<_>>(),
            Err(e) => vec![Err(e); batch.len()],
        });
        for r in out.iter_mut().filter(|r| r.is_ok()) {
            if let Some((_, got)) = next.next() {
                *r = got.map_err(ControlError::Policy);
            }
        }
        out
    }
}

impl Controller for PolicyController {
    fn label(&self) -> String {
        format!("react:v{}", self.policy.version)
    }
    fn policy_version(&self) -> u64 {
        self.policy.version
    }
    /// Every slot's episode start.
    fn reset(&mut self) {
        self.policy.step.reset();
    }
    /// Slot 0's tick (the one-rig server, in-process evaluation).
    fn act(&mut self, frame: &SensorFrame) -> Result<[f32; N_FLAPS], ControlError> {
        self.act_rows(&[(0, frame)]).remove(0)
    }
}
