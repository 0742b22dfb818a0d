//! Learning throughput, as numbers (the learner exposes it as `react-learner bench`):
//!
//! - `critic_update`: one critic-ensemble update (forward, backward and Adam step of each
//!   of `N` Mamba critics on a `[B, L]` batch) with each scan: `fused` (CPU only: on CUDA
//!   the critics' fused scan is the chunked one), `chunked` and, in the same run, the
//!   naive per-step reference; sequence steps per second = `B·L / seconds`;
//! - `scan`: the selective scan alone (forward and backward) on the critic block's shapes
//!   `[B, L, d_inner, d_state]`, each implementation;
//! - `scan_speedup`: naive seconds / each implementation's seconds, for the update
//!   (`of: critic_update`) and for the scan alone (`of: scan`);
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
use crate::scan::ScanInputs;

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
    /// Also time the chunked scan (on a CPU at paper size its per-step tensors need tens
    /// of GB for autograd; on CUDA it is the critics' scan and always timed).
    pub chunked: bool,
}

impl BenchConfig {
    /// The lab's batch: 6 sequences of 4096 ticks, 2 critics, paper networks.
    pub fn paper() -> Self {
        Self {
            preset: "paper".into(),
            batch: 6,
            seq_len: 4096,
            critics: 2,
            chunk: 64,
            repeats: 3,
            naive: true,
            chunked: true,
        }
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
    /// `critic_update`, `scan`, `scan_speedup` or `actor_inference`.
    pub bench: String,
    pub preset: String,
    /// `fused`, `chunked` or `naive` (critic and scan records; for a ratio, the
    /// implementation compared with naive).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    /// What a ratio compares: `critic_update` or `scan`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub of: Option<String>,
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

/// Seconds per forward + backward of the scan alone, on the critic block's shapes.
fn scan_seconds(cfg: &BenchConfig, scan: ScanImpl, device: Device) -> f64 {
    let mc = if cfg.preset == "paper" { MambaCriticConfig::paper() } else { MambaCriticConfig::small() };
    let (b, l) = (cfg.batch as i64, cfg.seq_len as i64);
    let (d, n) = (mc.mamba.d_inner() as i64, mc.mamba.d_state as i64);
    let o = (Kind::Float, device);
    tch::manual_seed(0);
    let leaf = |t: Tensor| t.set_requires_grad(true);
    let u = leaf(Tensor::randn([b, l, d], o));
    let delta = leaf((Tensor::randn([b, l, d], o) - 3.0).softplus());
    let a_log = leaf(Tensor::arange_start(1, n + 1, o).log().repeat([d, 1]));
    let (bm, c, dd) =
        (leaf(Tensor::randn([b, l, n], o)), leaf(Tensor::randn([b, l, n], o)), leaf(Tensor::ones([d], o)));
    let w = Tensor::randn([b, l, d], o);
    time(cfg.repeats, device, || {
        let a = -a_log.exp();
        let s = ScanInputs { u: &u, delta: &delta, a: &a, b: &bm, c: &c, d: &dd };
        let y = match scan {
            ScanImpl::Fused => s.fused(),
            ScanImpl::Chunked => s.chunked(cfg.chunk),
            ScanImpl::Naive => s.naive(),
        };
        let _ = crate::scan::grad(&(y * &w).sum(Kind::Float), &[&u, &delta, &a_log, &bm, &c, &dd]);
    })
}

fn scan_name(scan: ScanImpl) -> &'static str {
    match scan {
        ScanImpl::Fused => "fused",
        ScanImpl::Chunked => "chunked",
        ScanImpl::Naive => "naive",
    }
}

/// Runs the benchmark on `device` and returns its records.
pub fn run(cfg: &BenchConfig, device: Device) -> Result<Vec<BenchRecord>, ConfigError> {
    cfg.validate()?;
    let steps = (cfg.batch * cfg.seq_len) as f64;
    let record = |bench: &str, scan: Option<ScanImpl>, of: Option<&str>, seconds: Option<f64>, speedup: Option<f64>| {
        BenchRecord {
            bench: bench.into(),
            preset: cfg.preset.clone(),
            scan: scan.map(|s| scan_name(s).into()),
            of: of.map(Into::into),
            batch: cfg.batch,
            seq_len: cfg.seq_len,
            critics: cfg.critics,
            chunk: cfg.chunk,
            device: crate::device_name(device),
            threads: tch::get_num_threads(),
            seconds,
            steps_per_s: seconds.map(|s| steps / s),
            speedup,
        }
    };
    let mut out = Vec::new();
    // On CUDA the fused scan is the chunked one: measured once.
    let mut scans = Vec::new();
    let fused = crate::scan::runs_fused(device, Kind::Float);
    if fused {
        scans.push(ScanImpl::Fused);
    }
    if cfg.chunked || !fused {
        scans.push(ScanImpl::Chunked);
    }
    if cfg.naive {
        scans.push(ScanImpl::Naive);
    }
    for (bench, seconds) in [
        (
            "critic_update",
            &(|s| critic_update_seconds(cfg, s, device)) as &dyn Fn(ScanImpl) -> Result<f64, ConfigError>,
        ),
        ("scan", &|s| Ok(scan_seconds(cfg, s, device))),
    ] {
        let mut timed = Vec::new();
        for &scan in &scans {
            let secs = seconds(scan)?;
            out.push(record(bench, Some(scan), None, Some(secs), None));
            timed.push((scan, secs));
        }
        if let Some(&(_, naive)) = timed.iter().find(|(s, _)| *s == ScanImpl::Naive) {
            for &(scan, secs) in timed.iter().filter(|(s, _)| *s != ScanImpl::Naive) {
                out.push(record("scan_speedup", Some(scan), Some(bench), None, Some(naive / secs)));
            }
        }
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
    out.push(record("actor_inference", None, None, Some(secs), None));
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A tiny run gives one record per scan and measure, and the ratios against naive.
    #[test]
    fn a_tiny_run_reports_every_scan_and_the_ratios() {
        let cfg = BenchConfig { batch: 1, seq_len: 16, repeats: 1, ..BenchConfig::small() };
        let records = run(&cfg, Device::Cpu).unwrap();
        let names = |bench: &str| -> Vec<String> {
            records.iter().filter(|r| r.bench == bench).filter_map(|r| r.scan.clone()).collect()
        };
        assert_eq!(names("critic_update"), ["fused", "chunked", "naive"]);
        assert_eq!(names("scan"), ["fused", "chunked", "naive"]);
        let ratios: Vec<_> = records.iter().filter(|r| r.bench == "scan_speedup").collect();
        assert_eq!(ratios.len(), 4);
        assert!(ratios.iter().all(|r| r.speedup.is_some_and(|s| s.is_finite() && s > 0.0)));
        assert!(records.iter().any(|r| r.bench == "actor_inference"));
        let without = run(&BenchConfig { naive: false, chunked: false, ..cfg }, Device::Cpu).unwrap();
        assert_eq!(without.iter().filter(|r| r.bench == "critic_update").count(), 1);
        assert!(without.iter().all(|r| r.bench != "scan_speedup"));
        assert!(BenchConfig { chunk: 0, ..BenchConfig::small() }.validate().is_err());
    }
}
