//! The `policy` controller: the REACT actor from a checkpoint, and how releases are fetched
//! and validated off the tick path.

use std::time::Duration;

use react_messages::{decode, PolicyCheckpoint, PolicyRelease, SensorFrame, N_FLAPS};
use react_rl::{checkpoint::sha256_hex, ActorStep, Checkpoint, Exploration, ObservationSpec, Precision, OBS_DIM};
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

/// Validates a checkpoint against this server's observation pipeline and fuses it.
pub fn prepare(ck: &Checkpoint, precision: Precision, seed: u64, origin: String) -> Result<LoadedPolicy, String> {
    let actor = ck.to_actor(&ObservationSpec::default(), Device::Cpu).map_err(|e| e.to_string())?;
    let step = ActorStep::new(&actor, precision, seed)?;
    Ok(LoadedPolicy { step, version: ck.sidecar.version, sha256: ck.sidecar.sha256.clone(), origin })
}

/// Loads a checkpoint file (either file of the safetensors + JSON pair).
pub fn load_file(path: &std::path::Path, precision: Precision, seed: u64) -> Result<LoadedPolicy, String> {
    let ck = Checkpoint::load(path).map_err(|e| e.to_string())?;
    prepare(&ck, precision, seed, path.display().to_string())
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
        prepare(&ck, precision, seed, origin)
    })
    .await
    .map_err(|e| format!("validation task failed: {e}"))?
}

/// The actor in the loop.
#[derive(Debug)]
pub struct PolicyController {
    policy: LoadedPolicy,
    obs: ObservationSpec,
    deterministic: bool,
    /// The stochastic action's noise in time, kept across releases.
    exploration: Exploration,
    buf: [f32; OBS_DIM],
}

impl PolicyController {
    pub fn new(mut policy: LoadedPolicy, deterministic: bool, exploration: Exploration) -> Self {
        policy.step.set_exploration(exploration);
        Self { policy, obs: ObservationSpec::default(), deterministic, exploration, buf: [0.0; OBS_DIM] }
    }

    pub fn set_deterministic(&mut self, d: bool) {
        self.deterministic = d;
    }

    /// SHA-256 of the running policy's weights.
    pub fn sha256(&self) -> &str {
        &self.policy.sha256
    }

    pub fn version(&self) -> u64 {
        self.policy.version
    }

    /// Swaps in new weights; the LSTM state starts from zero with them (a state built by
    /// other weights means nothing to the new ones). Returns the old policy.
    pub fn swap(&mut self, mut new: LoadedPolicy) -> LoadedPolicy {
        new.step.set_exploration(self.exploration);
        std::mem::replace(&mut self.policy, new)
    }

    pub fn policy(&self) -> &LoadedPolicy {
        &self.policy
    }
}

impl Controller for PolicyController {
    fn label(&self) -> String {
        format!("react:v{}", self.policy.version)
    }
    fn policy_version(&self) -> u64 {
        self.policy.version
    }
    fn reset(&mut self) {
        self.policy.step.reset();
    }
    fn act(&mut self, frame: &SensorFrame) -> Result<[f32; N_FLAPS], ControlError> {
        self.obs.observe_into(frame, &mut self.buf).map_err(|e| ControlError::Observation(e.to_string()))?;
        let out = self.policy.step.step(&self.buf, self.deterministic).map_err(ControlError::Policy)?;
        Ok(out.action)
    }
}
