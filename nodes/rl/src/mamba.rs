//! The Mamba block (Gu & Dao 2023) of the critic's sequence branch (LEARNING.md):
//! in-projection to `x` and the gate `z` (each `d_inner = expand·d_model`), a causal
//! depthwise convolution of width `d_conv` (left padding only) + SiLU on `x`, the
//! x-projection to `(dt_rank + 2·d_state)` giving the input-dependent Δ (through `dt_proj`
//! and a softplus), B and C, the selective scan with `A = −exp(A_log)` and the `D` skip,
//! the SiLU gate, and the out-projection.
//!
//! Initialisation follows mamba-ssm: `A_log = log(1..=d_state)` on every channel (S4D-real),
//! `D = 1`, `dt_proj`'s bias the inverse softplus of Δ drawn log-uniformly in
//! `[dt_min, dt_max]` (floored at 1e-4), its weight uniform within `±dt_rank^−½`, the
//! projections and the convolution PyTorch's default `U(±1/√fan_in)`.
//!
//! Strictly causal: output `t` depends on inputs `0..=t` only (the convolution sees
//! `t−d_conv+1..=t`, the scan is a forward recurrence).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Init, Module};
use tch::Tensor;

use crate::config::{check_count, check_real, ConfigError};
use crate::scan::{ScanInputs, DEFAULT_CHUNK};

/// Which implementation of the selective scan a block runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScanImpl {
    /// [`ScanInputs::fused`]: the fused kernel on a CPU, the chunked scan on CUDA. Losses
    /// through it are back-propagated with [`crate::scan::backward`].
    #[default]
    Fused,
    /// [`ScanInputs::chunked`] with chunks of [`MambaConfig::chunk`] steps.
    Chunked,
    /// [`ScanInputs::naive`], the per-step reference (tests and benchmarks).
    Naive,
}

/// Sizes of a Mamba block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MambaConfig {
    pub d_model: usize,
    pub d_state: usize,
    pub d_conv: usize,
    pub expand: usize,
    /// Rank of Δ's projection; 0 = ⌈d_model/16⌉ (mamba-ssm's "auto").
    #[serde(default)]
    pub dt_rank: usize,
    #[serde(default = "default_dt_min")]
    pub dt_min: f64,
    #[serde(default = "default_dt_max")]
    pub dt_max: f64,
    /// Chunk length of the chunked scan.
    #[serde(default = "default_chunk")]
    pub chunk: usize,
    #[serde(default)]
    pub scan: ScanImpl,
}

fn default_dt_min() -> f64 {
    0.001
}
fn default_dt_max() -> f64 {
    0.1
}
fn default_chunk() -> usize {
    DEFAULT_CHUNK
}

impl MambaConfig {
    /// The lab's block: d_model 512, d_state 64, d_conv 4, expand 2.
    pub fn paper() -> Self {
        Self {
            d_model: 512,
            d_state: 64,
            d_conv: 4,
            expand: 2,
            dt_rank: 0,
            dt_min: default_dt_min(),
            dt_max: default_dt_max(),
            chunk: DEFAULT_CHUNK,
            scan: ScanImpl::Fused,
        }
    }

    /// CPU tests and CI: d_model 32, d_state 8.
    pub fn small() -> Self {
        Self { d_model: 32, d_state: 8, ..Self::paper() }
    }

    pub fn d_inner(&self) -> usize {
        self.expand * self.d_model
    }

    /// The effective Δ rank.
    pub fn dt_rank(&self) -> usize {
        if self.dt_rank == 0 {
            self.d_model.div_ceil(16)
        } else {
            self.dt_rank
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        check_count("d_model", self.d_model, 1, 8192)?;
        check_count("d_state", self.d_state, 1, 1024)?;
        check_count("d_conv", self.d_conv, 1, 64)?;
        check_count("expand", self.expand, 1, 16)?;
        check_count("dt_rank", self.dt_rank, 0, 8192)?;
        check_count("chunk", self.chunk, 1, 65536)?;
        check_real("dt_min", self.dt_min, 1e-6, 10.0)?;
        check_real("dt_max", self.dt_max, self.dt_min, 10.0)?;
        Ok(())
    }
}

/// A Mamba block's parameters (names under the block's path: `in_proj`, `conv`,
/// `x_proj`, `dt_proj`, `A_log`, `D`, `out_proj`).
#[derive(Debug)]
pub struct MambaBlock {
    pub config: MambaConfig,
    pub in_proj: nn::Linear,
    /// Depthwise convolution, weight `[d_inner, 1, d_conv]`, bias `[d_inner]`.
    pub conv_w: Tensor,
    pub conv_b: Tensor,
    pub x_proj: nn::Linear,
    pub dt_proj: nn::Linear,
    /// `[d_inner, d_state]`; `A = −exp(A_log)`.
    pub a_log: Tensor,
    /// `[d_inner]`.
    pub d: Tensor,
    pub out_proj: nn::Linear,
}

/// PyTorch's default linear layer init, `U(±1/√fan_in)`, optionally without bias.
fn torch_linear(p: nn::Path<'_>, i: usize, o: usize, bias: bool) -> nn::Linear {
    let bound = 1.0 / (i as f64).sqrt();
    let u = Init::Uniform { lo: -bound, up: bound };
    nn::linear(p, i as i64, o as i64, nn::LinearConfig { ws_init: u, bs_init: Some(u), bias })
}

impl MambaBlock {
    /// A fresh block under `p` (seed with `tch::manual_seed` for reproducible weights).
    /// `config` must have passed [`MambaConfig::validate`].
    pub fn new(p: nn::Path<'_>, config: MambaConfig) -> Self {
        let (dm, di, ds, dc, r) = (config.d_model, config.d_inner(), config.d_state, config.d_conv, config.dt_rank());
        let in_proj = torch_linear(&p / "in_proj", dm, 2 * di, false);
        let cb = 1.0 / (dc as f64).sqrt();
        let conv_w = (&p / "conv").var("weight", &[di as i64, 1, dc as i64], Init::Uniform { lo: -cb, up: cb });
        let conv_b = (&p / "conv").var("bias", &[di as i64], Init::Uniform { lo: -cb, up: cb });
        let x_proj = torch_linear(&p / "x_proj", di, r + 2 * ds, false);
        let std = 1.0 / (r as f64).sqrt();
        let dt_proj = nn::linear(
            &p / "dt_proj",
            r as i64,
            di as i64,
            nn::LinearConfig {
                ws_init: Init::Uniform { lo: -std, up: std },
                bs_init: Some(Init::Const(0.0)),
                bias: true,
            },
        );
        let a_log = p.var("A_log", &[di as i64, ds as i64], Init::Const(0.0));
        let d = p.var("D", &[di as i64], Init::Const(1.0));
        let out_proj = torch_linear(&p / "out_proj", di, dm, false);
        let (lo, hi) = (config.dt_min.ln(), config.dt_max.ln());
        tch::no_grad(|| {
            let dev = p.device();
            let s4d = Tensor::arange_start(1, ds as i64 + 1, (tch::Kind::Float, dev)).log();
            a_log.shallow_clone().copy_(&s4d.unsqueeze(0).expand([di as i64, ds as i64], false));
            // Δ log-uniform in [dt_min, dt_max]; the bias is its inverse softplus
            // Δ + log(−expm1(−Δ)) so that softplus(bias) = Δ at initialisation.
            let dt = (Tensor::rand([di as i64], (tch::Kind::Float, dev)) * (hi - lo) + lo).exp().clamp_min(1e-4);
            let inv = &dt + dt.neg().expm1().neg().log();
            if let Some(b) = &dt_proj.bs {
                b.shallow_clone().copy_(&inv);
            }
        });
        Self { config, in_proj, conv_w, conv_b, x_proj, dt_proj, a_log, d, out_proj }
    }

    /// `x [B, L, d_model]` → `[B, L, d_model]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let (di, ds, r) = (self.config.d_inner() as i64, self.config.d_state as i64, self.config.dt_rank() as i64);
        let xz = self.in_proj.forward(x);
        let (xi, z) = (xz.narrow(-1, 0, di), xz.narrow(-1, di, di));
        // Causal depthwise convolution: pad d_conv−1 steps on the left only.
        let k = self.config.d_conv as i64;
        let xc =
            xi.transpose(1, 2).constant_pad_nd([k - 1, 0]).conv1d(&self.conv_w, Some(&self.conv_b), [1], [0], [1], di);
        let u = xc.transpose(1, 2).silu();
        let proj = self.x_proj.forward(&u);
        let (dt_in, b, c) = (proj.narrow(-1, 0, r), proj.narrow(-1, r, ds), proj.narrow(-1, r + ds, ds));
        let delta = self.dt_proj.forward(&dt_in).softplus();
        let a = -self.a_log.exp();
        let s = ScanInputs { u: &u, delta: &delta, a: &a, b: &b.contiguous(), c: &c.contiguous(), d: &self.d };
        let y = match self.config.scan {
            ScanImpl::Fused => s.fused(),
            ScanImpl::Chunked => s.chunked(self.config.chunk),
            ScanImpl::Naive => s.naive(),
        };
        self.out_proj.forward(&(y * z.silu()))
    }
}
