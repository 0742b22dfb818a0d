//! `react-policy-server bench`: per-tick latency of the controllers on this CPU, with in
//! the same run the memory-streaming floor of the actor's weights and the PyTorch eager
//! reference (the venv's torch), so the ratios are measured, not quoted.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use hdrhistogram::Histogram;
use react_messages::SensorFrame;
use react_rl::actor::{Actor, ActorConfig};
use react_rl::{Checkpoint, Precision, Provenance};
use serde_json::json;
use tch::{Device, Kind, Tensor};

use crate::controllers::{BaselineConfig, Controller, CopFeedback};
use crate::policy::{prepare, PolicyController};

#[derive(Debug, Clone)]
pub struct BenchArgs {
    pub preset: String,
    pub threads: usize,
    pub ticks: usize,
    pub pytorch: bool,
}

#[derive(Debug, Clone, Copy)]
struct Percentiles {
    p50: f64,
    p99: f64,
    max: f64,
}

fn measure(ticks: usize, mut f: impl FnMut()) -> Percentiles {
    let warmup = (ticks / 10).max(50);
    let mut h = Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds");
    for i in 0..warmup + ticks {
        let t0 = Instant::now();
        f();
        let ns = t0.elapsed().as_nanos() as u64;
        if i >= warmup {
            let _ = h.record(ns.max(1));
        }
    }
    let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
    Percentiles { p50: us(0.5), p99: us(0.99), max: h.max() as f64 / 1e3 }
}

/// A realistic frame: suction base with a spanwise asymmetry, 15 m/s.
fn frame(seq: u64) -> SensorFrame {
    let mut f = SensorFrame::zeroed(seq, 0, 15.0, 1.225, 1.5e-5);
    for (k, p) in f.pressure_pa.iter_mut().enumerate() {
        let z = (k % 8) as f32 / 7.0 - 0.5;
        *p = -30.0 - 4.0 * z + ((seq as f32 * 0.37 + k as f32).sin());
    }
    f
}

/// Reads a buffer once, the way a matrix-vector product reads its weights: 8 independent
/// integer lanes (one-cycle XOR), so the loop is bound by bandwidth, not arithmetic.
fn stream_once(buf: &[u64]) -> u64 {
    let mut acc = [0u64; 8];
    for chunk in buf.chunks_exact(8) {
        for (a, x) in acc.iter_mut().zip(chunk) {
            *a ^= x;
        }
    }
    acc.iter().fold(0, |s, a| s ^ a)
}

fn floor(bytes: usize, ticks: usize) -> Percentiles {
    let buf: Vec<u64> = (0..bytes as u64 / 8).collect();
    let mut sink = 0u64;
    let p = measure(ticks, || sink ^= stream_once(&buf));
    std::hint::black_box(sink);
    p
}

fn line(v: serde_json::Value) {
    println!("{v}");
}

fn python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("REACT_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let home = PathBuf::from(std::env::var_os("HOME")?);
    let cache = std::env::var_os("REACT_CACHE_DIR").map(PathBuf::from).unwrap_or_else(|| home.join(".cache/react-rs"));
    let p = cache.join("venv-torch-2.13.0/bin/python");
    p.is_file().then_some(p)
}

fn pytorch_reference(cfg: &ActorConfig, threads: usize, ticks: usize) -> Result<serde_json::Value, String> {
    let py = python().ok_or("no Python environment (run scripts/setup.sh or set REACT_PYTHON)")?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("bench/pytorch_actor.py");
    let out = Command::new(&py)
        .arg(&script)
        .args(["--hidden", &cfg.hidden.to_string(), "--lstm", &cfg.lstm_hidden.to_string()])
        .args(["--threads", &threads.to_string(), "--ticks", &ticks.to_string()])
        .output()
        .map_err(|e| format!("running {}: {e}", py.display()))?;
    if !out.status.success() {
        return Err(format!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr)));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().unwrap_or("")).map_err(|e| format!("reading the reference's output: {e}"))
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let cfg = ActorConfig::preset(&args.preset).map_err(anyhow::Error::msg)?;
    tch::set_num_threads(args.threads as i32);
    tch::manual_seed(0);
    let actor = Actor::new(cfg.clone(), Device::Cpu).map_err(anyhow::Error::msg)?;
    let ck = Checkpoint::from_actor(&actor, 1, Provenance { source: "bench".into(), ..Default::default() })?;
    let base = json!({"bench": "policy_tick", "preset": args.preset, "threads": args.threads, "ticks": args.ticks,
                      "parameters": cfg.parameters()});
    let with = |extra: serde_json::Value| {
        let mut v = base.clone();
        if let (Some(o), Some(e)) = (v.as_object_mut(), extra.as_object()) {
            o.extend(e.clone());
        }
        v
    };
    let unfused = unfused_tick(&actor, args.ticks);
    line(with(json!({"impl": "tch-unfused-f32", "p50_us": unfused.p50, "p99_us": unfused.p99, "max_us": unfused.max})));
    let best = fused_ticks(&ck, args.ticks, &with)?;
    batched_ticks(&ck, args.ticks, &with)?;
    baseline_ticks(args.ticks, &with)?;
    if args.pytorch {
        match pytorch_reference(&cfg, args.threads, args.ticks) {
            Ok(r) => {
                line(with(r.clone()));
                if let (Some((name, b)), Some(p50), Some(p99)) = (&best, r["p50_us"].as_f64(), r["p99_us"].as_f64()) {
                    line(json!({
                        "bench": "policy_tick_summary", "preset": args.preset, "threads": args.threads,
                        "best": name, "best_p99_us": b.p99, "pytorch_p99_us": p99,
                        "speedup_p50_vs_pytorch": p50 / b.p50, "speedup_p99_vs_pytorch": p99 / b.p99,
                        "speedup_p99_vs_unfused_tch": unfused.p99 / b.p99,
                    }));
                }
            }
            Err(e) => line(with(json!({"impl": "pytorch-eager", "error": e}))),
        }
    }
    Ok(())
}

/// The training network run step by step: what an unfused port of the PyTorch code costs.
fn unfused_tick(actor: &Actor, ticks: usize) -> Percentiles {
    tch::no_grad(|| {
        let mut state = actor.zero_state(1);
        let mut prev = Tensor::zeros([1, 1, 2], (Kind::Float, Device::Cpu));
        let obs = Tensor::randn([1, 1, 65], (Kind::Float, Device::Cpu)) * 0.3;
        measure(ticks, || {
            let (mean, _ls, s) = actor.forward(&obs, &prev, &state);
            state = s;
            prev = mean.tanh();
            let mut out = [0f32; 2];
            let _ = prev.f_copy_data(&mut out, 2);
        })
    })
}

/// The policy server's own controller at each precision, beside the memory floor of its
/// weights; the one with the lowest p99.
fn fused_ticks(
    ck: &Checkpoint,
    ticks: usize,
    with: &dyn Fn(serde_json::Value) -> serde_json::Value,
) -> anyhow::Result<Option<(String, Percentiles)>> {
    let mut best: Option<(String, Percentiles)> = None;
    for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
        let p = prepare(ck, precision, 0, 1, "bench".into()).map_err(anyhow::Error::msg)?;
        let bytes = p.step.weight_bytes();
        let mut pc = PolicyController::new(p, false, react_rl::Exploration::White);
        let mut seq = 0u64;
        let frames: Vec<SensorFrame> = (0..64).map(frame).collect();
        let tick = measure(ticks, || {
            seq += 1;
            let _ = std::hint::black_box(pc.act(&frames[(seq % 64) as usize]));
        });
        let fl = floor(bytes, ticks);
        let name = format!(
            "tch-fused-{}",
            match precision {
                Precision::F32 => "f32",
                Precision::Bf16 => "bf16",
                Precision::Int8 => "int8-weights",
            }
        );
        line(with(json!({
            "impl": name, "p50_us": tick.p50, "p99_us": tick.p99, "max_us": tick.max,
            "weight_bytes": bytes, "floor_p50_us": fl.p50,
            "floor_gb_per_s": bytes as f64 / fl.p50 / 1e3,
            "p50_over_floor": tick.p50 / fl.p50,
            "includes": "observation pipeline + actor + sampling"
        })));
        if best.as_ref().is_none_or(|(_, b)| tick.p99 < b.p99) {
            best = Some((name, tick));
        }
    }
    Ok(best)
}

/// One tick of N rigs as one batched inference (f32), against N one-rig ticks in the same
/// run: what a policy server of several rigs computes per tick.
fn batched_ticks(
    ck: &Checkpoint,
    ticks: usize,
    with: &dyn Fn(serde_json::Value) -> serde_json::Value,
) -> anyhow::Result<()> {
    let frames: Vec<SensorFrame> = (0..64).map(frame).collect();
    let single = {
        let p = prepare(ck, Precision::F32, 0, 1, "bench".into()).map_err(anyhow::Error::msg)?;
        let mut pc = PolicyController::new(p, true, react_rl::Exploration::White);
        let mut seq = 0usize;
        measure(ticks, || {
            seq += 1;
            let _ = std::hint::black_box(pc.act(&frames[seq % 64]));
        })
    };
    for n in [2usize, 4, 8] {
        let p = prepare(ck, Precision::F32, 0, n, "bench".into()).map_err(anyhow::Error::msg)?;
        let mut pc = PolicyController::new(p, true, react_rl::Exploration::White);
        let mut seq = 0usize;
        let batch = measure(ticks, || {
            seq += 1;
            let rows: Vec<(usize, &SensorFrame)> = (0..n).map(|k| (k, &frames[(seq + k) % 64])).collect();
            let _ = std::hint::black_box(pc.act_rows(&rows));
        });
        line(with(json!({
            "impl": "tch-fused-f32-batched", "rigs": n, "p50_us": batch.p50, "p99_us": batch.p99, "max_us": batch.max,
            "p50_us_per_rig": batch.p50 / n as f64, "one_rig_p50_us": single.p50,
            "p50_over_n_one_rig_ticks": batch.p50 / (n as f64 * single.p50),
            "includes": "N observation pipelines + one batched actor step + N samplings"
        })));
    }
    Ok(())
}

/// The baselines, for scale.
fn baseline_ticks(ticks: usize, with: &dyn Fn(serde_json::Value) -> serde_json::Value) -> anyhow::Result<()> {
    let rig = react_messages::rig::RigGeometry::default();
    let b = BaselineConfig::default();
    let none = Default::default();
    let mut baselines: Vec<(&str, Box<dyn Controller>)> = vec![
        (
            "proportional",
            Box::new(CopFeedback::proportional(rig.clone(), &b.proportional, &none).map_err(anyhow::Error::msg)?),
        ),
        ("filtered", Box::new(CopFeedback::filtered(rig.clone(), &b.filtered, &none).map_err(anyhow::Error::msg)?)),
        ("loop-shaped", Box::new(CopFeedback::loop_shaped(rig, &b.loop_shaped, &none).map_err(anyhow::Error::msg)?)),
    ];
    for (name, c) in &mut baselines {
        let f = frame(1);
        let t = measure(ticks, || {
            let _ = std::hint::black_box(c.act(&f));
        });
        line(with(json!({"impl": name, "p50_us": t.p50, "p99_us": t.p99, "max_us": t.max})));
    }
    Ok(())
}
