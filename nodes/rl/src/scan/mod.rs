//! The selective scan of the Mamba block (Gu & Dao 2023), Mamba-1 layout: a diagonal,
//! input-dependent linear recurrence per channel `d` and state `n`,
//!
//! ```text
//! x_t[d,n] = exp(Δ_t[d]·A[d,n]) · x_{t−1}[d,n] + Δ_t[d]·B_t[n]·u_t[d],   x_{−1} = 0
//! y_t[d]   = Σ_n C_t[n]·x_t[d,n] + D[d]·u_t[d]
//! ```
//!
//! Three implementations of the same function:
//!
//! - [`ScanInputs::fused`], what the critics run on a CPU: a fused kernel in plain Rust
//!   ([`kernel`]) that keeps each channel's `N` states in registers, with its exact
//!   derivative brought into autograd by [`backward`] / [`grad`] (see [`fused`]'s doc: a
//!   loss through a fused scan must be back-propagated with those);
//! - [`ScanInputs::chunked`], tensor ops only (so it runs on CUDA, where `fused` falls back
//!   to it), described below;
//! - [`ScanInputs::naive`], the per-step reference used by the tests and the benchmark.
//!
//! The chunked scan splits the sequence into `K = ⌈L/T⌉` chunks of `T` steps, laid out so
//! that one step of all chunks is one tensor `[B·K, D, N]`:
//!
//! 1. pass 1 runs the recurrence inside every chunk at once from a zero state (`T`
//!    sequential steps), giving each chunk's final state `x_end,c`;
//! 2. pass 2 carries the true state across chunk boundaries (`K` steps over `[B, D, N]`):
//!    `X_{c+1} = P_c ⊙ X_c + x_end,c`, with the chunk's whole decay `P_c = exp(A·ΣΔ)`;
//! 3. pass 3 runs the recurrence inside every chunk again, now from `X_c`, contracting
//!    with `C` at each step (`T` steps).
//!
//! So `L` sequential steps become `2T + K` (192 instead of 4096 for `L = 4096`, `T = 64`),
//! for about the same arithmetic as the naive scan: the scan is memory-bound on a CPU, and
//! the per-step work here is batched over chunks instead of paying the per-op and autograd
//! overhead 4096 times. Every exponent is `Δ·A ≤ 0` or `A·ΣΔ ≤ 0` (Δ ≥ 0, A < 0): nothing
//! can overflow, and long decays underflow harmlessly to zero. No `exp(+x)` is ever
//! formed, unlike the factorised `P_t · cumsum(x/P)` form.
//!
//! Why not the SSD formulation (a masked `[T, T]` segment-sum matrix per chunk): with
//! Mamba-1's decay per `(d, n)` (not per head as in Mamba-2) that matrix exists per
//! `(d, n)`, `T` times the recurrence's memory; prototyped, it was several times slower
//! than the naive scan here.

pub mod fused;
pub mod kernel;

pub use fused::{backward, grad, pending, runs_fused, MAX_PENDING};

use tch::Tensor;

/// Default chunk length: `T ≈ √L` balances the two sequential passes for `L = 4096`.
pub const DEFAULT_CHUNK: usize = 64;

/// The operands of a selective scan. Shapes: `u`, `delta` `[B, L, D]`; `a` `[D, N]`
/// (negative: `A = −exp(A_log)`); `b`, `c` `[B, L, N]`; `d` `[D]`. `delta` is the
/// discretisation step after the softplus (≥ 0).
#[derive(Debug, Clone, Copy)]
pub struct ScanInputs<'a> {
    pub u: &'a Tensor,
    pub delta: &'a Tensor,
    pub a: &'a Tensor,
    pub b: &'a Tensor,
    pub c: &'a Tensor,
    pub d: &'a Tensor,
}

impl ScanInputs<'_> {
    /// `y [B, L, D]` by the chunked scan with chunks of `chunk` steps (any `L ≥ 1`: the
    /// last chunk is padded with steps of zero Δ and zero input, which leaves the earlier
    /// outputs unchanged and are cut off).
    pub fn chunked(&self, chunk: usize) -> Tensor {
        let (bs, l, dd) = dims3(self.u);
        if l == 0 {
            return self.u * self.d;
        }
        let t = (chunk.max(1) as i64).min(l);
        let k = (l + t - 1) / t;
        let pad = k * t - l;
        // Time-major chunked layout `[T, B·K, ·]`, made contiguous while it is small (no
        // state axis yet) so that the sequence-sized tensors are contiguous and their
        // per-step slices are contiguous views.
        let chunked = |x: &Tensor| {
            let w = x.size()[2];
            x.constant_pad_nd([0, 0, 0, pad])
                .reshape([bs, k, t, w])
                .permute([2, 0, 1, 3])
                .reshape([t, bs * k, w])
                .contiguous()
        };
        let dt = chunked(self.delta);
        let du = chunked(&(self.delta * self.u));
        let b = chunked(self.b);
        let c = chunked(self.c);
        let n = self.a.size()[1];
        // The per-step decay exp(Δ·A) ≤ 1 and input Δu ⊗ B, each `[B·K, D, N]`, are formed
        // step by step, never as one sequence-sized tensor: step-sized buffers are reused
        // by the allocator, where sequence-sized ones are fresh pages every time (measured:
        // that alone was a third of the time), and their gradients need no stacking.
        let (dts, dus, bvs) = (dt.unbind(0), du.unsqueeze(-1).unbind(0), b.unsqueeze(-2).unbind(0));
        let decays: Vec<Tensor> = dts.iter().map(|dt| (dt.unsqueeze(-1) * self.a).exp()).collect();
        let inputs: Vec<Tensor> = dus.iter().zip(&bvs).map(|(du, b)| du.matmul(b)).collect();
        // The state entering each chunk (zero for a single chunk).
        let entering = if k == 1 {
            Tensor::zeros([bs, dd, n], (self.u.kind(), self.u.device()))
        } else {
            // Pass 1: every chunk's final state from a zero start, x_end,c, all at once.
            let mut x = inputs[0].shallow_clone();
            for (decay, input) in decays.iter().zip(&inputs).skip(1) {
                x = input.addcmul(decay, &x);
            }
            // Pass 2: X_0 = 0, X_{c+1} = P_c X_c + x_end,c, with the chunk's whole decay
            // P_c = exp(A·ΣΔ) (exponent ≤ 0).
            let ends = x.reshape([bs, k, dd, n]).unbind(1);
            let whole = (dt.sum_dim_intlist(0, false, dt.kind()).unsqueeze(-1) * self.a).exp();
            let whole = whole.reshape([bs, k, dd, n]).unbind(1);
            let mut carried = Vec::with_capacity(k as usize);
            let mut state = ends[0].zeros_like();
            for (end, p) in ends.iter().zip(&whole) {
                carried.push(state.shallow_clone());
                state = end.addcmul(p, &state);
            }
            Tensor::stack(&carried, 1)
        };
        // Pass 3: the recurrence again from the true entering states, contracting with C
        // at each step so the states are never stacked.
        let mut x = entering.reshape([bs * k, dd, n]);
        let cs = c.unsqueeze(-1).unbind(0);
        let mut ys = Vec::with_capacity(t as usize);
        for ((decay, input), c) in decays.iter().zip(&inputs).zip(&cs) {
            x = input.addcmul(decay, &x);
            ys.push(x.matmul(c));
        }
        let y = Tensor::stack(&ys, 0).reshape([t, bs, k, dd]).permute([1, 2, 0, 3]).reshape([bs, k * t, dd]);
        y.narrow(1, 0, l) + self.u * self.d
    }

    /// `y [B, L, D]` by the per-step recurrence (the reference: `L` sequential steps, the
    /// layout of mamba-ssm's `selective_scan_ref`).
    pub fn naive(&self) -> Tensor {
        let (bs, _, dd) = dims3(self.u);
        let n = self.a.size()[1];
        let decay = (self.delta.unsqueeze(-1) * self.a).exp();
        let input = (self.delta * self.u).unsqueeze(-1) * self.b.unsqueeze(2);
        // `unbind`, not per-step `select`: select's backward materialises a zero gradient
        // the size of the whole sequence at every step.
        let decays = decay.unbind(1);
        let inputs = input.unbind(1);
        let cs = self.c.unbind(1);
        let mut x = Tensor::zeros([bs, dd, n], (self.u.kind(), self.u.device()));
        let mut ys = Vec::with_capacity(decays.len());
        for ((dec, inp), c) in decays.iter().zip(&inputs).zip(&cs) {
            x = dec * &x + inp;
            ys.push((&x * c.unsqueeze(1)).sum_dim_intlist(-1, false, c.kind()));
        }
        Tensor::stack(&ys, 1) + self.u * self.d
    }
}

pub(crate) fn dims3(t: &Tensor) -> (i64, i64, i64) {
    let s = t.size();
    (s[0], s[1], s[2])
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// Leaves `u, delta, A_log, B, C, D` (double precision), with Δ spread over two
    /// decades so some states decay fast and some hardly at all.
    fn leaves(b: i64, l: i64, d: i64, n: i64) -> Vec<Tensor> {
        let o = (Kind::Double, Device::Cpu);
        vec![
            Tensor::randn([b, l, d], o),
            ((Tensor::randn([b, l, d], o) * 1.5 - 2.5).softplus()),
            Tensor::arange_start(1, n + 1, o).log().repeat([d, 1]) + Tensor::randn([d, n], o) * 0.1,
            Tensor::randn([b, l, n], o),
            Tensor::randn([b, l, n], o),
            Tensor::randn([d], o),
        ]
        .into_iter()
        .map(|t| t.set_requires_grad(true))
        .collect()
    }

    #[derive(Clone, Copy)]
    enum Impl {
        Naive,
        Chunked(usize),
        Fused,
    }

    /// `y` and the gradients of a random projection of `y` w.r.t. every leaf.
    fn run(x: &[Tensor], scan: Impl, w: &Tensor) -> (Tensor, Vec<Tensor>) {
        let a = -x[2].exp();
        let s = ScanInputs { u: &x[0], delta: &x[1], a: &a, b: &x[3], c: &x[4], d: &x[5] };
        let y = match scan {
            Impl::Chunked(t) => s.chunked(t),
            Impl::Naive => s.naive(),
            Impl::Fused => s.fused(),
        };
        let leaves: Vec<&Tensor> = x.iter().collect();
        let grads = grad(&(&y * w).sum(Kind::Double), &leaves);
        (y.detach(), grads)
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
        let scale = b.abs().max().double_value(&[]).max(1e-12);
        (a - b).abs().max().double_value(&[]) / scale
    }

    #[test]
    fn chunked_and_fused_scans_equal_the_naive_scan_in_values_and_gradients() {
        tch::manual_seed(7);
        // L a multiple of the chunk, not a multiple, shorter than a chunk, and 1.
        for (l, chunk) in [(64, 16), (50, 16), (10, 16), (37, 5), (1, 8)] {
            let x = leaves(2, l, 6, 4);
            let w = Tensor::randn([2, l, 6], (Kind::Double, Device::Cpu));
            let (y0, g0) = run(&x, Impl::Naive, &w);
            for (name, scan) in [("chunked", Impl::Chunked(chunk)), ("fused", Impl::Fused)] {
                let (y1, g1) = run(&x, scan, &w);
                let e = max_rel(&y1, &y0);
                assert!(e < 1e-10, "{name} L {l} chunk {chunk}: y differs by {e}");
                for (leaf, (a, b)) in ["u", "delta", "A_log", "B", "C", "D"].iter().zip(g1.iter().zip(&g0)) {
                    let e = max_rel(a, b);
                    assert!(e < 1e-10, "{name} L {l} chunk {chunk}: d/d{leaf} differs by {e}");
                }
            }
        }
        assert_eq!(pending(), 0, "every fused scan was back-propagated");
    }

    /// In single precision (what the critics run) the fused kernel's polynomial exp and
    /// summation order stay within float rounding of the naive scan.
    #[test]
    fn fused_scan_matches_the_naive_scan_in_single_precision() {
        tch::manual_seed(11);
        let x: Vec<Tensor> =
            leaves(3, 200, 8, 6).iter().map(|t| t.detach().to_kind(Kind::Float).set_requires_grad(true)).collect();
        let w = Tensor::randn([3, 200, 8], (Kind::Float, Device::Cpu));
        let (y0, g0) = run(&x, Impl::Naive, &w);
        let (y1, g1) = run(&x, Impl::Fused, &w);
        assert!(max_rel(&y1, &y0) < 1e-5, "y differs by {}", max_rel(&y1, &y0));
        for (leaf, (a, b)) in ["u", "delta", "A_log", "B", "C", "D"].iter().zip(g1.iter().zip(&g0)) {
            assert!(max_rel(a, b) < 1e-4, "d/d{leaf} differs by {}", max_rel(a, b));
        }
    }

    /// Two fused scans stacked (the second's input is the first's output): the gradient
    /// of the first's operands must include the path through the second.
    #[test]
    fn stacked_fused_scans_back_propagate_through_each_other() {
        tch::manual_seed(3);
        let x = leaves(2, 30, 4, 3);
        let w = Tensor::randn([2, 30, 4], (Kind::Double, Device::Cpu));
        let two = |fused: bool| {
            let a = -x[2].exp();
            let s1 = ScanInputs { u: &x[0], delta: &x[1], a: &a, b: &x[3], c: &x[4], d: &x[5] };
            let y1 = if fused { s1.fused() } else { s1.naive() };
            let u2 = y1.tanh();
            let s2 = ScanInputs { u: &u2, ..s1 };
            let y2 = if fused { s2.fused() } else { s2.naive() };
            let leaves: Vec<&Tensor> = x.iter().collect();
            grad(&(&y2 * &w).sum(Kind::Double), &leaves)
        };
        for (leaf, (a, b)) in ["u", "delta", "A_log", "B", "C", "D"].iter().zip(two(true).iter().zip(&two(false))) {
            assert!(max_rel(a, b) < 1e-10, "d/d{leaf} differs by {}", max_rel(a, b));
        }
    }

    /// A forward nobody back-propagates leaves a pending scan; the next backward of an
    /// unrelated loss drops it without error, and forwards without gradient record nothing.
    #[test]
    fn stale_and_gradient_free_scans_leave_nothing_behind() {
        let x = leaves(1, 12, 3, 2);
        let a = -x[2].exp();
        let s = ScanInputs { u: &x[0], delta: &x[1], a: &a, b: &x[3], c: &x[4], d: &x[5] };
        let _ = tch::no_grad(|| s.fused());
        assert_eq!(pending(), 0);
        let _stale = s.fused();
        assert_eq!(pending(), 1);
        let other = (&x[0] * 2.0).sum(Kind::Double);
        let g = grad(&other, &[&x[0]]);
        assert_eq!(pending(), 0);
        assert!((g[0].mean(Kind::Double).double_value(&[]) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn chunked_and_fused_scans_stay_finite_under_extreme_decays() {
        // Δ·A down to −1e4 per step: the factorised form would compute exp(+1e5).
        let o = (Kind::Float, Device::Cpu);
        let (b, l, d, n) = (1, 300, 3, 4);
        let u = Tensor::randn([b, l, d], o);
        let delta = Tensor::full([b, l, d], 100.0, o);
        let a = -Tensor::arange_start(1, n + 1, o).repeat([d, 1]) * 25.0;
        let (bm, c, dd) = (Tensor::randn([b, l, n], o), Tensor::randn([b, l, n], o), Tensor::ones([d], o));
        let s = ScanInputs { u: &u, delta: &delta, a: &a, b: &bm, c: &c, d: &dd };
        let y0 = s.naive();
        for y1 in [s.chunked(64), s.fused()] {
            assert_eq!(y1.isfinite().logical_not().sum(Kind::Int64).int64_value(&[]), 0);
            assert!(max_rel(&y1.to_kind(Kind::Double), &y0.to_kind(Kind::Double)) < 1e-5);
        }
    }
}
