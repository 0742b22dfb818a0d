//! Learning throughput, as numbers (the learner exposes it as `react-learner bench`):
//!
//! - `critic_update`: one critic-ensemble update (forward, backward and Adam step of each
//!   of `N` Mamba critics on a `[B, L]` batch) with the chunked scan and, in the same run,
//!   with the naive per-step scan; sequence steps per second = `B·L / seconds`;
//! - `scan_speedup`: their ratio;
//! - `actor_inference`: the actor over `[B, L]` sequences without autograd.
//!
//! Timings are the median of `repeats` runs after one warm-up. The inputs are random:
//! throughput does not depend on values. Records are serialisable (one JSON line each).

use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::actor::{Actor, ActorConfig};
use crate::config::{check_count, ConfigError};
use crate::critic::{Critic, CriticConfig, MambaCriticConfig};
use crate::mamba::ScanImpl;
use crate::optim::Adam;

/// What to measure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchConfig {
    /// Network sizes: `paper` or `small`.
    pub preset: String,
    pub batch: usize,
    pub seq_len: usize,
    pub critics: usize,
    /// Chunk length of the chunked scan.
    pub chunk: usize,
    pub repeats: usize,
    /// Also time the naive scan (slow: minutes at paper size on a CPU).
    pub naive: bool,
}

impl BenchConfig {
    /// The lab's batch: 6 sequences of 4096 ticks, 2 critics, paper networks.
    pub fn paper() -> Self {
        Self { preset: "paper".into(), batch: 6, seq_len: 4096, critics: 2, chunk: 64, repeats: 3, naive: true }
    }

    /// The same batch with the small networks (CPU, CI).
    pub fn small() -> Self {
        Self { preset: "small".into(), ..Self::paper() }
    }

    /// `paper` or `small`.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "paper" => Ok(Self::paper()),
            "small" => Ok(Self::small()),
            other => Err(ConfigError::new("preset", format!("unknown preset {other:?} (paper or small)"))),
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.preset != "paper" && self.preset != "small" {
            return Err(ConfigError::new("preset", format!("{:?} is not paper or small", self.preset)));
        }
        check_count("batch", self.batch, 1, 1 << 16)?;
        check_count("seq_len", self.seq_len, 1, 1 << 20)?;
        check_count("critics", self.critics, 1, crate::ensemble::MAX_CRITICS)?;
        check_count("chunk", self.chunk, 1, 1 << 16)?;
        check_count("repeats", self.repeats, 1, 1000)
    }
}

/// One measured figure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchRecord {
    /// `critic_update`, `scan_speedup` or `actor_inference`.
    pub bench: String,
    pub preset: String,
    /// `chunked` or `naive` (critic records).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    pub batch: usize,
    pub seq_len: usize,
    pub critics: usize,
    pub chunk: usize,
    pub device: String,
    /// libtorch intra-op threads.
    pub threads: i32,
    /// Median seconds per update / forward (absent for the ratio).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seconds: Option<f64>,
    /// Sequence steps per second, `B·L / seconds`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps_per_s: Option<f64>,
    /// `naive seconds / chunked seconds` (the ratio record).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speedup: Option<f64>,
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median seconds of `f` over `repeats` runs after one warm-up.
fn time(repeats: usize, device: Device, mut f: impl FnMut()) -> f64 {
    f();
    sync(device);
    median(
        (0..repeats)
            .map(|_| {
                let t0 = Instant::now();
                f();
                sync(device);
                t0.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// Seconds per critic-ensemble update with `scan`.
fn critic_update_seconds(cfg: &BenchConfig, scan: ScanImpl, device: Device) -> Result<f64, ConfigError> {
    let mut mc = if cfg.preset == "paper" { MambaCriticConfig::paper() } else { MambaCriticConfig::small() };
    mc.mamba.chunk = cfg.chunk;
    mc.mamba.scan = scan;
    let ccfg = CriticConfig::Mamba(mc.clone());
    tch::manual_seed(0);
    let critics: Vec<Box<dyn Critic>> = (0..cfg.critics).map(|_| ccfg.build(device)).collect::<Result<_, _>>()?;
    let mut opts: Vec<Adam> = critics.iter().map(|c| Adam::new(&[c.var_store()], 3e-4)).collect();
    let (b, l) = (cfg.batch as i64, cfg.seq_len as i64);
    let o = (Kind::Float, device);
    let obs = Tensor::randn([b, l, mc.obs_dim as i64], o);
    let act = Tensor::rand([b, l, mc.act_dim as i64], o) * 2.0 - 1.0;
    let prev = Tensor::rand([b, l, mc.act_dim as i64], o) * 2.0 - 1.0;
    let y = Tensor::randn([b, l, 1], o);
    Ok(time(cfg.repeats, device, || {
        for (c, opt) in critics.iter().zip(opts.iter_mut()) {
            let loss = (c.forward(&obs, &act, &prev) - &y).square().mean(Kind::Float);
            opt.backward_step(&loss);
        }
    }))
}

/// Runs the benchmark on `device` and returns its records.
pub fn run(cfg: &BenchConfig, device: Device) -> Result<Vec<BenchRecord>, ConfigError> {
    cfg.validate()?;
    let steps = (cfg.batch * cfg.seq_len) as f64;
    let record = |bench: &str, scan: Option<&str>, seconds: Option<f64>, speedup: Option<f64>| BenchRecord {
        bench: bench.into(),
        preset: cfg.preset.clone(),
        scan: scan.map(Into::into),
        batch: cfg.batch,
        seq_len: cfg.seq_len,
        critics: cfg.critics,
        chunk: cfg.chunk,
        device: crate::device_name(device),
        threads: tch::get_num_threads(),
        seconds,
        steps_per_s: seconds.map(|s| steps / s),
        speedup,
    };
    let mut out = Vec::new();
    let chunked = critic_update_seconds(cfg, ScanImpl::Chunked, device)?;
    out.push(record("critic_update", Some("chunked"), Some(chunked), None));
    if cfg.naive {
        let naive = critic_update_seconds(cfg, ScanImpl::Naive, device)?;
        out.push(record("critic_update", Some("naive"), Some(naive), None));
        out.push(record("scan_speedup", None, None, Some(naive / chunked)));
    }
    let acfg = if cfg.preset == "paper" { ActorConfig::paper() } else { ActorConfig::small() };
    let actor = Actor::new(acfg.clone(), device).map_err(|e| ConfigError::new("actor", e))?;
    let (b, l) = (cfg.batch as i64, cfg.seq_len as i64);
    let obs = Tensor::randn([b, l, acfg.obs_dim as i64], (Kind::Float, device));
    let prev = Tensor::zeros([b, l, acfg.act_dim as i64], (Kind::Float, device));
    let secs = time(cfg.repeats, device, || {
        let _g = tch::no_grad_guard();
        let _ = actor.forward(&obs, &prev, &actor.zero_state(b));
    });
    out.push(record("actor_inference", None, Some(secs), None));
    Ok(out)
}
