//! The fused CPU scan ([`super::kernel`]) as a differentiable tensor operation.
//!
//! tch has no custom autograd functions, so the kernel's derivative enters the graph in
//! two steps. The forward turns the kernel's output into a fresh leaf `y` and records the
//! operands on a per-thread list of pending scans. [`backward`] (or [`grad`]) then, for
//! each pending scan reachable from the loss, latest first: takes `gy = ∂loss/∂y` with
//! the graph kept, runs the kernel's backward, and adds the surrogate
//! `Σ_k ⟨operand_k, detached gradient_k⟩` to the loss, whose derivative w.r.t. each
//! operand is exactly that gradient. One ordinary backward of the completed loss then
//! reaches every parameter upstream of the scans. Latest first makes stacked scans
//! correct: a later scan's surrogate is part of the loss when an earlier scan's `gy` is
//! taken.
//!
//! **A loss whose graph contains a fused scan must be back-propagated with [`backward`] or
//! [`grad`]**: a plain `loss.backward()` stops at `y` and leaves everything before the scan
//! without gradient. Forwards without gradient (`no_grad`, or operands that do not require
//! it) record nothing. Pending scans that no loss reaches (a forward nobody
//! back-propagated) are dropped by the next [`backward`]; at most [`MAX_PENDING`] are kept.

use std::cell::RefCell;

use tch::{Device, Kind, Tensor};

use super::kernel::{Dims, Grads, Operands, Real};
use super::{dims3, ScanInputs, DEFAULT_CHUNK};

/// The most scans kept waiting for a backward on one thread (older ones are dropped).
pub const MAX_PENDING: usize = 64;

thread_local! {
    static PENDING: RefCell<Vec<Pending>> = const { RefCell::new(Vec::new()) };
}

/// A scan whose output is a leaf waiting for its gradient.
struct Pending {
    y: Tensor,
    /// `u, Δ, A, B, C` as the graph holds them.
    operands: [Tensor; 5],
    saved: Saved,
}

/// The operands' values in the kernel's layouts.
enum Saved {
    F32(Owned<f32>),
    F64(Owned<f64>),
}

/// The operands' values (row-major, the kernel's layouts).
struct Owned<F> {
    dims: Dims,
    u: Vec<F>,
    delta: Vec<F>,
    a: Vec<F>,
    b: Vec<F>,
    c: Vec<F>,
}

impl<F: Real + tch::kind::Element> Owned<F> {
    fn new(s: &ScanInputs, dims: Dims) -> Self {
        Self { dims, u: values(s.u), delta: values(s.delta), a: values(s.a), b: values(s.b), c: values(s.c) }
    }

    fn operands(&self) -> Operands<'_, F> {
        Operands { dims: self.dims, u: &self.u, delta: &self.delta, a: &self.a, b: &self.b, c: &self.c }
    }

    fn shape(&self, rows: usize, cols: usize) -> [i64; 3] {
        [self.dims.batch as i64, rows as i64, cols as i64]
    }

    /// `y [B, L, D]`.
    fn forward(&self, threads: usize) -> Tensor {
        let Dims { len, channels, .. } = self.dims;
        Tensor::from_slice(&self.operands().forward(threads)).reshape(self.shape(len, channels))
    }

    /// The gradients as tensors shaped like `u, Δ, A, B, C`.
    fn backward(&self, gy: &Tensor, threads: usize) -> [Tensor; 5] {
        let Dims { len, channels, states, .. } = self.dims;
        let Grads { u, delta, a, b, c } = self.operands().backward(&values(gy), threads);
        [
            Tensor::from_slice(&u).reshape(self.shape(len, channels)),
            Tensor::from_slice(&delta).reshape(self.shape(len, channels)),
            Tensor::from_slice(&a).reshape([channels as i64, states as i64]),
            Tensor::from_slice(&b).reshape(self.shape(len, states)),
            Tensor::from_slice(&c).reshape(self.shape(len, states)),
        ]
    }
}

/// A tensor's values, row-major, as `F` (the caller has checked the kind).
fn values<F: tch::kind::Element>(t: &Tensor) -> Vec<F> {
    let flat = t.detach().contiguous().reshape([-1]);
    let mut out = vec![F::ZERO; flat.numel()];
    flat.to_kind(F::KIND).copy_data(&mut out, flat.numel());
    out
}

/// Whether [`ScanInputs::fused`] runs the kernel here (CPU, f32 or f64); elsewhere it runs
/// the chunked scan.
pub fn runs_fused(device: Device, kind: Kind) -> bool {
    device == Device::Cpu && matches!(kind, Kind::Float | Kind::Double)
}

impl ScanInputs<'_> {
    /// `y [B, L, D]` by the fused kernel on a CPU (f32 or f64), by
    /// [`ScanInputs::chunked`] elsewhere. See the module doc for back-propagation.
    pub fn fused(&self) -> Tensor {
        let (bs, l, dd) = dims3(self.u);
        if !runs_fused(self.u.device(), self.u.kind()) || l == 0 {
            return self.chunked(DEFAULT_CHUNK);
        }
        let dims =
            Dims { batch: bs as usize, len: l as usize, channels: dd as usize, states: self.a.size()[1] as usize };
        let threads = tch::get_num_threads().max(1) as usize;
        let (core, saved) = match self.u.kind() {
            Kind::Double => {
                let owned = Owned::<f64>::new(self, dims);
                (owned.forward(threads), Saved::F64(owned))
            }
            _ => {
                let owned = Owned::<f32>::new(self, dims);
                (owned.forward(threads), Saved::F32(owned))
            }
        };
        let operands = [self.u, self.delta, self.a, self.b, self.c];
        let core = if grad_mode() && operands.iter().any(|t| t.requires_grad()) {
            let y = core.contiguous().set_requires_grad(true);
            let operands = operands.map(Tensor::shallow_clone);
            PENDING.with(|p| {
                let mut p = p.borrow_mut();
                if p.len() >= MAX_PENDING {
                    p.remove(0);
                }
                p.push(Pending { y: y.shallow_clone(), operands, saved });
            });
            y
        } else {
            core
        };
        core + self.u * self.d
    }
}

/// Whether autograd records operations here (false inside `tch::no_grad`): tch does not
/// expose the flag, so a one-element probe asks.
fn grad_mode() -> bool {
    let probe = Tensor::zeros([1], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    (&probe * 1.0).requires_grad()
}

/// `loss.backward()` (a scalar loss), through the fused scans in its graph too.
pub fn backward(loss: &Tensor) {
    complete(loss).backward();
}

/// The gradients of `loss` (a scalar) w.r.t. `inputs`, through the fused scans in its
/// graph too (`Tensor::run_backward` for one loss, graph not kept).
pub fn grad(loss: &Tensor, inputs: &[&Tensor]) -> Vec<Tensor> {
    Tensor::run_backward(&[complete(loss)], inputs, false, false)
}

/// How many fused scans wait for a backward on this thread.
pub fn pending() -> usize {
    PENDING.with(|p| p.borrow().len())
}

/// `loss` plus the surrogate of every pending scan it reaches (module doc).
fn complete(loss: &Tensor) -> Tensor {
    let pending = PENDING.with(|p| std::mem::take(&mut *p.borrow_mut()));
    let threads = tch::get_num_threads().max(1) as usize;
    let mut total = loss.shallow_clone();
    for scan in pending.into_iter().rev() {
        let Some(gy) = Tensor::run_backward(&[&total], &[&scan.y], true, false).pop().filter(Tensor::defined) else {
            continue;
        };
        let grads = match &scan.saved {
            Saved::F32(o) => o.backward(&gy, threads),
            Saved::F64(o) => o.backward(&gy, threads),
        };
        for (operand, g) in scan.operands.iter().zip(grads) {
            if operand.requires_grad() {
                // ⟨operand, g⟩ as a dot product: no operand-sized product is written, and
                // its derivative is `g` scaled (one write). Not `+=`: on a Tensor that adds in
                // place, into the caller's loss.
                let sum = total + operand.reshape([-1]).dot(&g.to_kind(operand.kind()).reshape([-1]));
                total = sum;
            }
        }
    }
    total
}
