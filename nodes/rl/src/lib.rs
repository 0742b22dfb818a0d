//! Networks and learning for REACT-rs, on libtorch through `tch`: the actor used by the
//! policy server and the critics and SAC update used by the learner (LEARNING.md).
//! Only those two crates depend on this one; nothing else links libtorch.
//!
//! - [`obs`]: the observation pipeline (pure Rust) both sides share;
//! - [`actor`]: the MLP + LSTM actor, its tanh-squashed Gaussian and log-prob;
//! - [`inference`]: the fused batch-1 per-tick actor of the policy server;
//! - [`checkpoint`]: safetensors + JSON sidecar, validated on load;
//! - learning (used by the learner): [`scan`] (the chunked selective scan and its naive
//!   reference), [`mamba`] (the Mamba block), [`critic`] (the Mamba, LSTM and MLP critics
//!   behind one trait), [`ensemble`] (critics, targets, target aggregation), [`sac`] (the
//!   SAC update, its config, the learner state on disk), [`replay`] (episodes within a
//!   memory budget, batches, file), [`optim`] (Adam with saveable moments), [`store`]
//!   (named tensors in safetensors files), [`bench`](mod@bench) (learning throughput), [`config`]
//!   (the shared configuration error), [`exploration`] (white, red or pink behaviour noise);
//! - the device layer below: which device to run on and what libtorch sees.

pub mod actor;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod ensemble;
pub mod exploration;
pub mod inference;
pub mod mamba;
pub mod obs;
pub mod optim;
pub mod replay;
pub mod sac;
pub mod scan;
pub mod store;

pub use actor::{Actor, ActorConfig, LstmState, Sample};
pub use checkpoint::{Checkpoint, CheckpointError, Provenance, Sidecar};
pub use inference::{ActorStep, BatchRow, Precision, StepOutput};
pub use obs::{ObsError, ObservationSpec, OBS_DIM};

pub use config::ConfigError;
pub use critic::{action_value, Critic, CriticConfig, CriticKind};
pub use ensemble::{Ensemble, EnsembleConfig, TargetAggregation};
pub use exploration::{Exploration, NoiseProcess};
pub use replay::{Episode, EpisodeMeta, ReplayBuffer, ReplayError, SampleSpec};
pub use sac::{Batch, Sac, SacConfig, SacError, UpdateStats};

use serde::Serialize;
use tch::{Cuda, Device};

/// What libtorch sees on this machine.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceReport {
    pub cuda_available: bool,
    pub cuda_devices: i64,
    pub cudnn_available: bool,
    /// Intra-op threads libtorch uses by default.
    pub threads: i32,
    /// The device networks run on by default (`cuda:0` when available, else `cpu`).
    pub default_device: String,
}

/// CUDA when available, else CPU (LEARNING.md).
pub fn default_device() -> Device {
    Device::cuda_if_available()
}

pub fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        Device::Mps => "mps".into(),
        Device::Vulkan => "vulkan".into(),
    }
}

pub fn device_report() -> DeviceReport {
    DeviceReport {
        cuda_available: Cuda::is_available(),
        cuda_devices: Cuda::device_count(),
        cudnn_available: Cuda::cudnn_is_available(),
        threads: tch::get_num_threads(),
        default_device: device_name(default_device()),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    #[test]
    fn libtorch_computes_on_the_default_device() {
        let d = default_device();
        let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]).to_device(d);
        let b = a.matmul(&a).to_kind(Kind::Float).to_device(Device::Cpu);
        let v: Vec<f32> = Vec::<f32>::try_from(b.flatten(0, 1)).expect("float tensor");
        assert_eq!(v, vec![7.0, 10.0, 15.0, 22.0]);
        let r = device_report();
        assert_eq!(r.cuda_available, r.cuda_devices > 0);
    }
}
