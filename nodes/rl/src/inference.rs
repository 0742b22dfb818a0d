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

    /// `bias + x Wᵀ` for rows `x` `[n, K]`.
    fn affine_rows(&self, bias: &Tensor, x: &Tensor) -> Tensor {
        match self {
            Mat::Dense(w) => bias.addmm(x, &w.tr()),
            Mat::Int8 { w, scales } => x.internal_weight_int8pack_mm(w, scales) + bias,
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

/// The actor prepared for ticks: fused weights shared by one or more slots, each slot one
/// rig's episode (its LSTM state, previous action and sampling noise). Slot 0 of a
/// one-slot step is the policy server's single rig; [`ActorStep::step_batch`] runs several
/// slots' ticks as one batched product over weights read once.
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
    /// The actor's observation normaliser, as `Actor::normalise` computes it.
    norm_mean: Vec<f32>,
    norm_std: Vec<f32>,
    slots: Vec<Slot>,
    /// `[obs, prev_action]` rows of the tick being computed.
    input: Vec<f32>,
    seed: u64,
}

/// One episode's state inside an [`ActorStep`].
#[derive(Debug)]
struct Slot {
    h: Tensor,
    c: Tensor,
    prev_action: [f32; ACT],
    /// The sampling noise ε (white unless [`ActorStep::set_exploration`] says otherwise);
    /// slot k draws from seed + k.
    noise: NoiseProcess,
}

/// One slot's tick of a batch.
#[derive(Debug, Clone, Copy)]
pub struct BatchRow<'a> {
    pub slot: usize,
    /// The pipeline's observation, raw (normalised inside).
    pub obs: &'a [f32],
    pub deterministic: bool,
}

/// Only the two-flap layout is run per tick.
pub const ACT: usize = 2;

impl ActorStep {
    /// Fuses `actor`'s current weights (a copy: later training does not affect this step),
    /// with one slot.
    pub fn new(actor: &Actor, precision: Precision, seed: u64) -> Result<Self, String> {
        Self::with_slots(actor, precision, seed, 1)
    }

    /// Fuses `actor`'s weights for `slots` episodes at once (1 to 256).
    pub fn with_slots(actor: &Actor, precision: Precision, seed: u64, slots: usize) -> Result<Self, String> {
        let cfg = actor.config.clone();
        if cfg.act_dim != ACT {
            return Err(format!("the per-tick actor drives {ACT} flaps, the network has {} outputs", cfg.act_dim));
        }
        if !(1..=256).contains(&slots) {
            return Err(format!("expected 1 to 256 slots, got {slots}"));
        }
        let kind = precision.kind();
        let dev = Device::Cpu;
        let (a, h) = (cfg.act_dim as i64, cfg.hidden as i64);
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
        let (norm_mean, norm_std) = normaliser(actor)?;
        let l = cfg.lstm_hidden as i64;
        let slot = |k: usize| Slot {
            h: Tensor::zeros([l], (Kind::Float, dev)),
            c: Tensor::zeros([l], (Kind::Float, dev)),
            prev_action: [0.0; ACT],
            noise: NoiseProcess::new(Exploration::White, ACT, seed.wrapping_add(k as u64)),
        };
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
            norm_mean,
            norm_std,
            slots: (0..slots).map(slot).collect(),
            input: Vec::with_capacity(slots * (cfg.obs_dim + ACT)),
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

    /// How many episodes this step runs side by side.
    pub fn slots(&self) -> usize {
        self.slots.len()
    }

    /// Bytes of weights read per tick.
    pub fn weight_bytes(&self) -> usize {
        let vecs: usize = [&self.b_in, &self.b_gates, &self.b_fc1, &self.b_fc2, &self.w_head, &self.b_head]
            .iter()
            .map(|t| t.numel() * t.kind().elt_size_in_bytes())
            .sum();
        vecs + [&self.w_in, &self.w_gates, &self.w_fc1, &self.w_fc2].iter().map(|m| m.bytes()).sum::<usize>()
    }

    /// Episode start of every slot (see [`ActorStep::reset_slot`]).
    pub fn reset(&mut self) {
        (0..self.slots.len()).for_each(|k| self.reset_slot(k));
    }

    /// Episode start of one slot: its LSTM state and previous action to zero, its noise
    /// process restarted. A slot past the end is ignored.
    pub fn reset_slot(&mut self, slot: usize) {
        if let Some(s) = self.slots.get_mut(slot) {
            let _ = s.h.zero_();
            let _ = s.c.zero_();
            s.prev_action = [0.0; ACT];
            s.noise.reset();
        }
    }

    /// How the stochastic action's noise is correlated in time (a fresh process per slot).
    pub fn set_exploration(&mut self, e: Exploration) {
        for (k, s) in self.slots.iter_mut().enumerate() {
            s.noise = NoiseProcess::new(e, ACT, self.seed.wrapping_add(k as u64));
        }
    }

    /// One tick of slot 0.
    pub fn step(&mut self, obs: &[f32], deterministic: bool) -> Result<StepOutput<ACT>, String> {
        let mut rows = self.step_batch(&[BatchRow { slot: 0, obs, deterministic }])?;
        rows.remove(0)
    }

    /// One tick of each row's slot (distinct slots), in the rows' order. One row runs the
    /// matrix-vector path (the fastest batch-1 tick); several run one matrix product per
    /// layer. A malformed batch (a slot out of range or twice, an observation of the wrong
    /// length) changes nothing; a row whose action is not finite fails alone, its slot's
    /// state left where it was.
    pub fn step_batch(&mut self, rows: &[BatchRow<'_>]) -> Result<Vec<Result<StepOutput<ACT>, String>>, String> {
        self.fill_input(rows)?;
        let n = rows.len();
        let mut head = vec![0f32; n * 2 * ACT];
        let (hs, cs) = tch::no_grad(|| {
            let (out, hs, cs) = if n == 1 { self.forward_one(rows[0].slot) } else { self.forward_rows(rows) };
            out.f_copy_data(&mut head, n * 2 * ACT).map(|_| (hs, cs))
        })
        .map_err(|e| format!("reading the actor output: {e}"))?;
        let mut outs = Vec::with_capacity(n);
        for (j, row) in rows.iter().enumerate() {
            let slot = &mut self.slots[row.slot];
            let out = sample(&head[j * 2 * ACT..(j + 1) * 2 * ACT], &self.config, row.deterministic, &mut slot.noise);
            if out.action.iter().any(|a| !a.is_finite()) {
                outs.push(Err(format!("the actor produced a non-finite action {:?} (slot {})", out.action, row.slot)));
                continue;
            }
            slot.prev_action = out.action;
            slot.h = hs.get(j as i64);
            slot.c = cs.get(j as i64);
            outs.push(Ok(out));
        }
        Ok(outs)
    }

    /// Checks the rows and writes their normalised `[obs, prev_action]` into `input`.
    fn fill_input(&mut self, rows: &[BatchRow<'_>]) -> Result<(), String> {
        let o = self.config.obs_dim;
        if rows.is_empty() {
            return Err("a batch needs at least one row".into());
        }
        self.input.clear();
        for (j, row) in rows.iter().enumerate() {
            let Some(slot) = self.slots.get(row.slot) else {
                return Err(format!("row {j}: slot {} of {}", row.slot, self.slots.len()));
            };
            if rows[..j].iter().any(|r| r.slot == row.slot) {
                return Err(format!("row {j}: slot {} appears twice in one batch", row.slot));
            }
            if row.obs.len() != o {
                return Err(format!("row {j}: observation has {} values, the actor expects {o}", row.obs.len()));
            }
            let normalised = row.obs.iter().zip(&self.norm_mean).zip(&self.norm_std).map(|((x, m), s)| (x - m) / s);
            self.input.extend(normalised);
            self.input.extend_from_slice(&slot.prev_action);
        }
        Ok(())
    }

    /// Batch 1: matrix-vector products. Returns the heads `[2A]` and the slot's new `h`, `c`
    /// as `[1, L]`.
    fn forward_one(&self, slot: usize) -> (Tensor, Tensor, Tensor) {
        let kind = self.precision.kind();
        let h = self.config.hidden as i64;
        let s = &self.slots[slot];
        let x = Tensor::from_slice(&self.input).to_kind(kind);
        let both = self.w_in.affine(&self.b_in, &x).relu_();
        let (ff, r) = (both.narrow(0, 0, h), both.narrow(0, h, h));
        let gates = self.w_gates.affine(&self.b_gates, &Tensor::cat(&[r, s.h.to_kind(kind)], 0));
        let (hn, cn) = lstm_cell(&gates.to_kind(Kind::Float), &s.c, 0);
        let z = Tensor::cat(&[ff, hn.to_kind(kind)], 0);
        let z = self.w_fc1.affine(&self.b_fc1, &z).relu_();
        let z = self.w_fc2.affine(&self.b_fc2, &z).relu_().to_kind(Kind::Float);
        (self.b_head.addmv(&self.w_head, &z), hn.unsqueeze(0), cn.unsqueeze(0))
    }

    /// Several slots: one matrix product per layer over `[n, K]` rows. Returns the heads
    /// `[n, 2A]` and the rows' new `h`, `c` as `[n, L]`.
    fn forward_rows(&self, rows: &[BatchRow<'_>]) -> (Tensor, Tensor, Tensor) {
        let kind = self.precision.kind();
        let (n, h) = (rows.len() as i64, self.config.hidden as i64);
        let x = Tensor::from_slice(&self.input).view([n, -1]).to_kind(kind);
        let state = |f: fn(&Slot) -> &Tensor| {
            Tensor::stack(&rows.iter().map(|r| f(&self.slots[r.slot])).collect::<Vec<_>>(), 0)
        };
        let (h0, c0) = (state(|s| &s.h), state(|s| &s.c));
        let both = self.w_in.affine_rows(&self.b_in, &x).relu_();
        let (ff, r) = (both.narrow(1, 0, h), both.narrow(1, h, h));
        let gates = self.w_gates.affine_rows(&self.b_gates, &Tensor::cat(&[r, h0.to_kind(kind)], 1));
        let (hn, cn) = lstm_cell(&gates.to_kind(Kind::Float), &c0, 1);
        let z = Tensor::cat(&[ff, hn.to_kind(kind)], 1);
        let z = self.w_fc1.affine_rows(&self.b_fc1, &z).relu_();
        let z = self.w_fc2.affine_rows(&self.b_fc2, &z).relu_().to_kind(Kind::Float);
        (self.b_head.addmm(&z, &self.w_head.tr()), hn, cn)
    }
}

/// The LSTM cell on gates `[…, 4L]` (i, f, g, o along `dim`) and the previous cell state.
fn lstm_cell(gates: &Tensor, c: &Tensor, dim: i64) -> (Tensor, Tensor) {
    let g = gates.chunk(4, dim);
    let (i, f, gg, o) = (g[0].sigmoid(), g[1].sigmoid(), g[2].tanh(), g[3].sigmoid());
    let c = f * c + i * gg;
    (o * c.tanh(), c)
}

/// One row's action from its heads `[mean; log_std]`: tanh(μ) or tanh(μ + σ·ε).
fn sample(head: &[f32], cfg: &ActorConfig, deterministic: bool, noise: &mut NoiseProcess) -> StepOutput<ACT> {
    let mut r = StepOutput { action: [0.0; ACT], mean: [0.0; ACT], log_std: [0.0; ACT] };
    let mut eps = [0f32; ACT];
    if !deterministic {
        noise.next_into(&mut eps);
    }
    for i in 0..ACT {
        r.mean[i] = head[i];
        r.log_std[i] = head[ACT + i].clamp(cfg.log_std_min as f32, cfg.log_std_max as f32);
        let u = if deterministic { r.mean[i] } else { r.mean[i] + r.log_std[i].exp() * eps[i] };
        r.action[i] = u.tanh();
    }
    r
}

/// The actor's observation normaliser as mean and standard deviation per channel.
fn normaliser(actor: &Actor) -> Result<(Vec<f32>, Vec<f32>), String> {
    let to_vec =
        |t: Tensor| Vec::<f32>::try_from(t.to_device(Device::Cpu)).map_err(|e| format!("observation normaliser: {e}"));
    tch::no_grad(|| {
        let n = &actor.obs_norm;
        Ok((
            to_vec(n.mean.detach().to_kind(Kind::Float))?,
            to_vec(n.var.detach().to_kind(Kind::Float).sqrt().clamp_min(crate::actor::OBS_NORM_MIN_STD))?,
        ))
    })
}

fn bias(l: &tch::nn::Linear) -> Result<&Tensor, String> {
    l.bs.as_ref().ok_or_else(|| "linear layer without bias".to_string())
}
