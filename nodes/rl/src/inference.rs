//! The per-tick actor: batch 1, no autograd, weights fused so each tick is a handful of
//! matrix-vector products over weights read once.
//!
//! Fusions (exact, not approximations): the feed-forward layer and the LSTM input layer
//! share one input `[obs, prev_action]`, so they are one `[2H, obs+act]` product; the
//! LSTM's input and recurrent products are one `[4L, H+L]` product on `[r, h]` with the
//! two biases summed; the mean and log-std heads are one `[2A, H]` product. Sampling of
//! the two output numbers happens in Rust (no tensor ops for a 2-element Gaussian).

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::actor::{Actor, ActorConfig};
use crate::exploration::{Exploration, NoiseProcess};

/// Numeric precision of the per-tick weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 weights and activations: bit-for-bit the training network's arithmetic order
    /// aside from the fusions.
    F32,
    /// bf16 weights and products, f32 LSTM state and heads: half the bytes per tick.
    Bf16,
    /// int8 weights with one f32-derived scale per output row (weight-only quantisation),
    /// bf16 activations, f32 LSTM state and heads: a quarter of the bytes. An
    /// approximation: outputs differ from the f32 network by ~1 % (tested bound 0.05).
    Int8,
}

impl Precision {
    fn kind(self) -> Kind {
        match self {
            Precision::F32 => Kind::Float,
            Precision::Bf16 | Precision::Int8 => Kind::BFloat16,
        }
    }
}

/// A weight matrix in the per-tick layout of its precision.
#[derive(Debug)]
enum Mat {
    Dense(Tensor),
    /// `w` int8 `[N, K]`, `scales` bf16 `[N]`: row i is `w[i] · scales[i]`.
    Int8 {
        w: Tensor,
        scales: Tensor,
    },
}

impl Mat {
    fn new(t: Tensor, precision: Precision) -> Self {
        match precision {
            // f32 batch-1 products run fastest here from column-major storage (measured:
            // `mv` on a transposed view streams ~15 % faster than row-major).
            Precision::F32 => Mat::Dense(t.transpose(0, 1).contiguous().transpose(0, 1)),
            // libtorch's bf16 kernel is fastest row-major.
            Precision::Bf16 => Mat::Dense(t.to_kind(Kind::BFloat16).contiguous()),
            // libtorch's int8 kernel wants whole 64-column blocks; the narrow input layer
            // (obs + action columns) stays bf16.
            Precision::Int8 if t.size().get(1).is_none_or(|k| k % 64 != 0) => {
                Mat::Dense(t.to_kind(Kind::BFloat16).contiguous())
            }
            Precision::Int8 => {
                let scales = t.abs().amax([1i64].as_slice(), false).clamp_min(1e-12) / 127.0;
                let w = (&t / scales.unsqueeze(1)).round().clamp(-127, 127).to_kind(Kind::Int8).contiguous();
                Mat::Int8 { w, scales: scales.to_kind(Kind::BFloat16) }
            }
        }
    }

    /// `bias + W x` for a 1-D `x` of the precision's activation kind.
    fn affine(&self, bias: &Tensor, x: &Tensor) -> Tensor {
        match self {
            Mat::Dense(w) => bias.addmv(w, x),
            Mat::Int8 { w, scales } => x.unsqueeze(0).internal_weight_int8pack_mm(w, scales).squeeze_dim(0) + bias,
        }
    }

    fn bytes(&self) -> usize {
        let b = |t: &Tensor| t.numel() * t.kind().elt_size_in_bytes();
        match self {
            Mat::Dense(w) => b(w),
            Mat::Int8 { w, scales } => b(w) + b(scales),
        }
    }
}

/// What one tick produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutput<const A: usize> {
    /// The command in (-1, 1): tanh(μ) when deterministic, else tanh(μ + σ·ε).
    pub action: [f32; A],
    pub mean: [f32; A],
    pub log_std: [f32; A],
}

/// The actor prepared for ticks, with its LSTM state and previous action.
#[derive(Debug)]
pub struct ActorStep {
    config: ActorConfig,
    precision: Precision,
    w_in: Mat,
    b_in: Tensor,
    w_gates: Mat,
    b_gates: Tensor,
    w_fc1: Mat,
    b_fc1: Tensor,
    w_fc2: Mat,
    b_fc2: Tensor,
    w_head: Tensor,
    b_head: Tensor,
    h: Tensor,
    c: Tensor,
    /// The actor's observation normaliser, as `Actor::normalise` computes it.
    norm_mean: Vec<f32>,
    norm_std: Vec<f32>,
    prev_action: Vec<f32>,
    input: Vec<f32>,
    /// The sampling noise ε (white unless [`ActorStep::set_exploration`] says otherwise).
    noise: NoiseProcess,
    seed: u64,
}

/// Only the two-flap layout is run per tick.
pub const ACT: usize = 2;

impl ActorStep {
    /// Fuses `actor`'s current weights (a copy: later training does not affect this step).
    pub fn new(actor: &Actor, precision: Precision, seed: u64) -> Result<Self, String> {
        let cfg = actor.config.clone();
        if cfg.act_dim != ACT {
            return Err(format!("the per-tick actor drives {ACT} flaps, the network has {} outputs", cfg.act_dim));
        }
        let kind = precision.kind();
        let dev = Device::Cpu;
        let (o, a, h) = (cfg.obs_dim as i64, cfg.act_dim as i64, cfg.hidden as i64);
        let fused = tch::no_grad(|| {
            let cpu = |t: &Tensor| t.detach().to_device(dev).to_kind(Kind::Float);
            // [W_ff | 0] over [obs, prev_action]: the ff branch ignores the action.
            let w_ff = Tensor::cat(&[cpu(&actor.ff.ws), Tensor::zeros([h, a], (Kind::Float, dev))], 1);
            let w_in = Tensor::cat(&[w_ff, cpu(&actor.rec_in.ws)], 0);
            let b_in = Tensor::cat(&[cpu(actor.ff.bs.as_ref().ok_or("ff has no bias")?), cpu(bias(&actor.rec_in)?)], 0);
            let w_gates = Tensor::cat(&[cpu(&actor.lstm.w_ih), cpu(&actor.lstm.w_hh)], 1);
            let b_gates = cpu(&actor.lstm.b_ih) + cpu(&actor.lstm.b_hh);
            let w_head = Tensor::cat(&[cpu(&actor.mean.ws), cpu(&actor.log_std.ws)], 0);
            let b_head = Tensor::cat(&[cpu(bias(&actor.mean)?), cpu(bias(&actor.log_std)?)], 0);
            let k = |t: Tensor| t.to_kind(kind).contiguous();
            let m = |t: Tensor| Mat::new(t, precision);
            Ok::<_, String>((
                m(w_in),
                k(b_in),
                m(w_gates),
                k(b_gates),
                m(cpu(&actor.fc1.ws)),
                k(cpu(bias(&actor.fc1)?)),
                m(cpu(&actor.fc2.ws)),
                k(cpu(bias(&actor.fc2)?)),
                // Heads in f32: two outputs, the precision is worth more than the bytes.
                w_head.contiguous(),
                b_head.contiguous(),
            ))
        })?;
        let (w_in, b_in, w_gates, b_gates, w_fc1, b_fc1, w_fc2, b_fc2, w_head, b_head) = fused;
        let l = cfg.lstm_hidden as i64;
        let to_vec =
            |t: Tensor| Vec::<f32>::try_from(t.to_device(dev)).map_err(|e| format!("observation normaliser: {e}"));
        let (norm_mean, norm_std) = tch::no_grad(|| {
            let n = &actor.obs_norm;
            Ok::<_, String>((
                to_vec(n.mean.detach().to_kind(Kind::Float))?,
                to_vec(n.var.detach().to_kind(Kind::Float).sqrt().clamp_min(crate::actor::OBS_NORM_MIN_STD))?,
            ))
        })?;
        Ok(Self {
            precision,
            w_in,
            b_in,
            w_gates,
            b_gates,
            w_fc1,
            b_fc1,
            w_fc2,
            b_fc2,
            w_head,
            b_head,
            h: Tensor::zeros([l], (Kind::Float, dev)),
            c: Tensor::zeros([l], (Kind::Float, dev)),
            norm_mean,
            norm_std,
            prev_action: vec![0.0; cfg.act_dim],
            input: vec![0.0; (o + a) as usize],
            noise: NoiseProcess::new(Exploration::White, ACT, seed),
            seed,
            config: cfg,
        })
    }

    pub fn config(&self) -> &ActorConfig {
        &self.config
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Bytes of weights read per tick.
    pub fn weight_bytes(&self) -> usize {
        let vecs: usize = [&self.b_in, &self.b_gates, &self.b_fc1, &self.b_fc2, &self.w_head, &self.b_head]
            .iter()
            .map(|t| t.numel() * t.kind().elt_size_in_bytes())
            .sum();
        vecs + [&self.w_in, &self.w_gates, &self.w_fc1, &self.w_fc2].iter().map(|m| m.bytes()).sum::<usize>()
    }

    /// Episode start: LSTM state and previous action to zero, the noise process restarted.
    pub fn reset(&mut self) {
        let _ = self.h.zero_();
        let _ = self.c.zero_();
        self.prev_action.iter_mut().for_each(|a| *a = 0.0);
        self.noise.reset();
    }

    /// How the stochastic action's noise is correlated in time (a fresh process).
    pub fn set_exploration(&mut self, e: Exploration) {
        self.noise = NoiseProcess::new(e, ACT, self.seed);
    }

    /// Overrides the previous action (when what was applied differs from what was chosen).
    pub fn set_prev_action(&mut self, a: [f32; ACT]) {
        self.prev_action.copy_from_slice(&a);
    }

    /// One tick: `obs` is the pipeline's observation (`obs_dim` values), raw: it goes
    /// through the actor's normaliser here.
    pub fn step(&mut self, obs: &[f32], deterministic: bool) -> Result<StepOutput<ACT>, String> {
        let o = self.config.obs_dim;
        if obs.len() != o {
            return Err(format!("observation has {} values, the actor expects {o}", obs.len()));
        }
        for (((x, raw), m), s) in self.input[..o].iter_mut().zip(obs).zip(&self.norm_mean).zip(&self.norm_std) {
            *x = (raw - m) / s;
        }
        self.input[o..].copy_from_slice(&self.prev_action);
        let out = tch::no_grad(|| self.forward());
        let mut head = [0f32; 2 * ACT];
        out.f_copy_data(&mut head, 2 * ACT).map_err(|e| format!("reading the actor output: {e}"))?;
        let mut r = StepOutput { action: [0.0; ACT], mean: [0.0; ACT], log_std: [0.0; ACT] };
        let mut eps = [0f32; ACT];
        if !deterministic {
            self.noise.next_into(&mut eps);
        }
        for i in 0..ACT {
            r.mean[i] = head[i];
            r.log_std[i] = head[ACT + i].clamp(self.config.log_std_min as f32, self.config.log_std_max as f32);
            let u = if deterministic { r.mean[i] } else { r.mean[i] + r.log_std[i].exp() * eps[i] };
            r.action[i] = u.tanh();
        }
        if r.action.iter().any(|a| !a.is_finite()) {
            return Err(format!("the actor produced a non-finite action {:?}", r.action));
        }
        self.prev_action.copy_from_slice(&r.action);
        Ok(r)
    }

    fn forward(&mut self) -> Tensor {
        let kind = self.precision.kind();
        let h = self.config.hidden as i64;
        let x = Tensor::from_slice(&self.input).to_kind(kind);
        let both = self.w_in.affine(&self.b_in, &x).relu_();
        let ff = both.narrow(0, 0, h);
        let r = both.narrow(0, h, h);
        let gates = self.w_gates.affine(&self.b_gates, &Tensor::cat(&[r, self.h.to_kind(kind)], 0));
        let gates = gates.to_kind(Kind::Float);
        let g = gates.chunk(4, 0);
        let (i, f, gg, o) = (g[0].sigmoid(), g[1].sigmoid(), g[2].tanh(), g[3].sigmoid());
        let c = f * &self.c + i * gg;
        let hn = o * c.tanh();
        self.c = c;
        self.h = hn;
        let z = Tensor::cat(&[ff, self.h.to_kind(kind)], 0);
        let z = self.w_fc1.affine(&self.b_fc1, &z).relu_();
        let z = self.w_fc2.affine(&self.b_fc2, &z).relu_().to_kind(Kind::Float);
        self.b_head.addmv(&self.w_head, &z)
    }
}

fn bias(l: &tch::nn::Linear) -> Result<&Tensor, String> {
    l.bs.as_ref().ok_or_else(|| "linear layer without bias".to_string())
}
