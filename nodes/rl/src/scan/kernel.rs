//! The fused selective scan on plain slices: forward and its exact reverse-mode derivative,
//! with each channel's `N` states in registers/L1 so that the `[B, L, D, N]` state never
//! goes to memory (the CPU counterpart of mamba-ssm's fused kernel; the tensor-op scans
//! in [`super`] write several state-sized tensors per step and are memory-bound).
//!
//! Channels are processed [`LANES`] at a time, one per SIMD lane: every operation of the
//! recurrence is lane-wise (sums over states accumulate per lane; the sums over channels
//! that `B` and `C` need accumulate per lane too and are reduced once per batch row), so
//! the loops vectorise without any reassociation. Layouts are the tensors' own, row-major:
//! `u`, `delta`, `y` and their gradients `[B, L, D]`; `a` `[D, N]` (negative); `b`, `c`
//! `[B, L, N]`. The recurrence is the one of [`super`]'s module doc without the `D` skip:
//! `x_t = exp(Δ_t·A)·x_{t−1} + Δ_t·u_t·B_t`, `y_t = C_t·x_t`, `x_{−1} = 0`.
//!
//! Batch rows are split into `threads` contiguous ranges on scoped threads. Everything but
//! `∂A` (a sum over rows, added per thread in thread order) is independent of the thread
//! count; for a given count nothing depends on scheduling.

use std::ops::{Add, AddAssign, Mul};

use wide::f32x8;

/// Channels per SIMD block.
pub const LANES: usize = 8;

/// The element types the kernel runs on, each with its [`LANES`]-wide vector.
pub trait Real: Copy + Send + Sync + Default + Add<Output = Self> + AddAssign + 'static {
    type Lanes: Lanes<Self>;
}

/// [`LANES`] values of `S` in one (or a pair of) SIMD registers.
pub trait Lanes<S>: Copy + Send + Sync + Add<Output = Self> + Mul<Output = Self> + AddAssign {
    fn splat(s: S) -> Self;
    /// `width ≤ LANES` values from `s`, zero beyond.
    fn load(s: &[S], width: usize) -> Self;
    /// The first `width` lanes into `s`.
    fn store(self, s: &mut [S], width: usize);
    /// `exp` of every lane, for lanes `≤ 0` (every exponent of the scan is `Δ·A ≤ 0`).
    fn exp_nonpos(self) -> Self;
    fn sum(self) -> S;
}

impl Real for f32 {
    type Lanes = f32x8;
}

/// `wide`'s vector: AVX where the build enables it, two SSE halves otherwise. Its `exp`
/// is a degree-5 polynomial after range reduction (≤ 2 ulp on `[−87, 0]`, tested), 0
/// below −87.3, NaN for NaN.
impl Lanes<f32> for f32x8 {
    #[inline(always)]
    fn splat(s: f32) -> Self {
        f32x8::splat(s)
    }

    #[inline(always)]
    fn load(s: &[f32], width: usize) -> Self {
        // Full blocks as fixed-size arrays, here and in `store`: a variable-length copy is a
        // `memcpy` call per step (and LLVM folds two copies of different lengths into one).
        if let Some(full) = s.first_chunk::<LANES>().filter(|_| width == LANES) {
            return f32x8::from(*full);
        }
        let mut out = [0.0; LANES];
        for (o, &v) in out.iter_mut().zip(&s[..width]) {
            *o = v;
        }
        f32x8::from(out)
    }

    #[inline(always)]
    fn store(self, s: &mut [f32], width: usize) {
        let v = self.to_array();
        if let Some(full) = s.first_chunk_mut::<LANES>().filter(|_| width == LANES) {
            *full = v;
            return;
        }
        for (o, v) in s[..width].iter_mut().zip(v) {
            *o = v;
        }
    }

    #[inline(always)]
    fn exp_nonpos(self) -> Self {
        // `wide`'s exp maps NaN to 0, which would hide a NaN exponent: keep it NaN.
        self.is_nan().blend(self, self.exp())
    }

    #[inline(always)]
    fn sum(self) -> f32 {
        self.reduce_add()
    }
}

impl Real for f64 {
    type Lanes = F64Lanes;
}

/// Plain `f64` lanes with libm's `exp`: the double-precision reference the tests check
/// the derivative with.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct F64Lanes([f64; LANES]);

impl Add for F64Lanes {
    type Output = Self;
    fn add(mut self, o: Self) -> Self {
        self += o;
        self
    }
}

impl AddAssign for F64Lanes {
    fn add_assign(&mut self, o: Self) {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            *a += b;
        }
    }
}

impl Mul for F64Lanes {
    type Output = Self;
    fn mul(mut self, o: Self) -> Self {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            *a *= b;
        }
        self
    }
}

impl Lanes<f64> for F64Lanes {
    fn splat(s: f64) -> Self {
        Self([s; LANES])
    }

    fn load(s: &[f64], width: usize) -> Self {
        let mut out = [0.0; LANES];
        out[..width].copy_from_slice(&s[..width]);
        Self(out)
    }

    fn store(self, s: &mut [f64], width: usize) {
        s[..width].copy_from_slice(&self.0[..width]);
    }

    fn exp_nonpos(mut self) -> Self {
        for v in &mut self.0 {
            *v = v.exp();
        }
        self
    }

    fn sum(self) -> f64 {
        self.0.iter().sum()
    }
}

/// Sizes of one scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub batch: usize,
    pub len: usize,
    pub channels: usize,
    pub states: usize,
}

/// The operands, laid out as the module doc says.
#[derive(Debug, Clone, Copy)]
pub struct Operands<'a, F> {
    pub dims: Dims,
    pub u: &'a [F],
    pub delta: &'a [F],
    pub a: &'a [F],
    pub b: &'a [F],
    pub c: &'a [F],
}

/// Gradients of a scalar w.r.t. every operand, in the operands' layouts.
#[derive(Debug, Clone, PartialEq)]
pub struct Grads<F> {
    pub u: Vec<F>,
    pub delta: Vec<F>,
    pub a: Vec<F>,
    pub b: Vec<F>,
    pub c: Vec<F>,
}

/// One batch row's slices (`[L, D]` and `[L, N]`).
#[derive(Clone, Copy)]
struct Row<'a, F> {
    u: &'a [F],
    delta: &'a [F],
    b: &'a [F],
    c: &'a [F],
}

/// A block of `width` channels starting at `first` within a row: its `A` as one vector
/// per state (padding lanes 0: decay 1 on a state that stays 0).
struct Block<F: Real> {
    first: usize,
    width: usize,
    a: Vec<F::Lanes>,
}

impl<F: Real> Block<F> {
    fn all(dims: Dims, a: &[F]) -> Vec<Self> {
        let (d, n) = (dims.channels, dims.states);
        (0..d.div_ceil(LANES))
            .map(|k| {
                let first = k * LANES;
                let width = LANES.min(d - first);
                let a = (0..n)
                    .map(|j| {
                        let column: Vec<F> = (0..width).map(|l| a[(first + l) * n + j]).collect();
                        F::Lanes::load(&column, width)
                    })
                    .collect();
                Self { first, width, a }
            })
            .collect()
    }

    /// `Δ_t`, `u_t` of this block.
    #[inline(always)]
    fn inputs(&self, row: Row<'_, F>, t: usize, channels: usize) -> (F::Lanes, F::Lanes) {
        let at = t * channels + self.first;
        (F::Lanes::load(&row.delta[at..], self.width), F::Lanes::load(&row.u[at..], self.width))
    }

    /// One step: `x_t = exp(Δ_t·A)⊙x_{t−1} + Δ_t·u_t·B_t` into `x`, leaving the decays
    /// in `decay`.
    #[inline(always)]
    fn step(
        &self,
        row: Row<'_, F>,
        t: usize,
        dims: Dims,
        prev: &[F::Lanes],
        x: &mut [F::Lanes],
        decay: &mut [F::Lanes],
    ) {
        let (dt, ut) = self.inputs(row, t, dims.channels);
        let du = dt * ut;
        let bt = &row.b[t * dims.states..(t + 1) * dims.states];
        for ((((xn, &xp), dec), &an), &bn) in x.iter_mut().zip(prev).zip(decay.iter_mut()).zip(&self.a).zip(bt) {
            *dec = (dt * an).exp_nonpos();
            *xn = *dec * xp + du * F::Lanes::splat(bn);
        }
    }
}

impl<'a, F: Real> Operands<'a, F> {
    /// Panics on inconsistent lengths: callers build the slices from tensors of checked
    /// shapes, so a mismatch is a bug here, not bad input.
    fn check(&self) {
        let Dims { batch, len, channels, states } = self.dims;
        assert_eq!(self.u.len(), batch * len * channels, "u");
        assert_eq!(self.delta.len(), batch * len * channels, "delta");
        assert_eq!(self.a.len(), channels * states, "a");
        assert_eq!(self.b.len(), batch * len * states, "b");
        assert_eq!(self.c.len(), batch * len * states, "c");
    }

    fn row(&self, b: usize) -> Row<'a, F> {
        let Dims { len, channels, states, .. } = self.dims;
        let (seq, proj) = (b * len * channels..(b + 1) * len * channels, b * len * states..(b + 1) * len * states);
        Row { u: &self.u[seq.clone()], delta: &self.delta[seq], b: &self.b[proj.clone()], c: &self.c[proj] }
    }

    /// `y [B, L, D]`.
    pub fn forward(&self, threads: usize) -> Vec<F> {
        self.check();
        let dims = self.dims;
        let Dims { len, channels, states, .. } = dims;
        let blocks = Block::all(dims, self.a);
        let zero = F::Lanes::splat(F::default());
        let mut y = vec![F::default(); self.u.len()];
        split_rows(dims.batch, threads, vec![(&mut y[..], len * channels)], |first, mut out| {
            let ys = out.remove(0);
            let (mut x, mut prev, mut decay) = (vec![zero; states], vec![zero; states], vec![zero; states]);
            for (i, y) in ys.chunks_exact_mut(len * channels).enumerate() {
                let row = self.row(first + i);
                for blk in &blocks {
                    prev.fill(zero);
                    for t in 0..len {
                        blk.step(row, t, dims, &prev, &mut x, &mut decay);
                        std::mem::swap(&mut x, &mut prev);
                        let x = &prev;
                        let mut acc = zero;
                        for (&xn, &cn) in x.iter().zip(&row.c[t * states..(t + 1) * states]) {
                            acc += F::Lanes::splat(cn) * xn;
                        }
                        acc.store(&mut y[t * channels + blk.first..], blk.width);
                    }
                }
            }
        });
        y
    }

    /// The gradients of `Σ gy·y` (a vector-Jacobian product), recomputing each block's
    /// states on the way.
    pub fn backward(&self, gy: &[F], threads: usize) -> Grads<F> {
        self.check();
        let dims = self.dims;
        let Dims { batch, len, channels, states } = dims;
        assert_eq!(gy.len(), self.u.len(), "gy");
        let blocks = Block::all(dims, self.a);
        let zero = F::Lanes::splat(F::default());
        let (mut gu, mut gdelta) = (vec![F::default(); self.u.len()], vec![F::default(); self.u.len()]);
        let (mut gb, mut gc) = (vec![F::default(); self.b.len()], vec![F::default(); self.c.len()]);
        let outputs = vec![
            (&mut gu[..], len * channels),
            (&mut gdelta[..], len * channels),
            (&mut gb[..], len * states),
            (&mut gc[..], len * states),
        ];
        let partial_a = split_rows(batch, threads, outputs, |first, out| {
            let [gu_rows, gdelta_rows, gb_rows, gc_rows]: [&mut [F]; 4] = match out.try_into() {
                Ok(four) => four,
                Err(_) => unreachable!("four outputs were split"),
            };
            let mut ga = vec![F::default(); channels * states];
            let (mut xs, mut decays) = (vec![zero; len * states], vec![zero; len * states]);
            let (mut gx, mut ga_lanes) = (vec![zero; states], vec![zero; states]);
            let initial = vec![zero; states];
            // ∂B, ∂C per lane for the whole row, reduced over lanes once per row.
            let (mut gb_lanes, mut gc_lanes) = (vec![zero; len * states], vec![zero; len * states]);
            let rows = gu_rows
                .chunks_exact_mut(len * channels)
                .zip(gdelta_rows.chunks_exact_mut(len * channels))
                .zip(gb_rows.chunks_exact_mut(len * states).zip(gc_rows.chunks_exact_mut(len * states)));
            for (i, ((gu, gdelta), (gb, gc))) in rows.enumerate() {
                let bi = first + i;
                let row = self.row(bi);
                let gy = &gy[bi * len * channels..(bi + 1) * len * channels];
                gb_lanes.fill(zero);
                gc_lanes.fill(zero);
                for blk in &blocks {
                    // Forward again, keeping x_t and exp(Δ_t A) for the reverse sweep.
                    for t in 0..len {
                        let (done, rest) = xs.split_at_mut(t * states);
                        let prev = if t > 0 { &done[(t - 1) * states..] } else { &initial[..] };
                        blk.step(row, t, dims, prev, &mut rest[..states], &mut decays[t * states..(t + 1) * states]);
                    }
                    gx.fill(zero);
                    ga_lanes.fill(zero);
                    for t in (0..len).rev() {
                        let (dt, ut) = blk.inputs(row, t, channels);
                        let du = dt * ut;
                        let at = t * channels + blk.first;
                        let g = F::Lanes::load(&gy[at..], blk.width);
                        let span = t * states..(t + 1) * states;
                        let (bt, ct) = (&row.b[span.clone()], &row.c[span.clone()]);
                        let (xt, dec) = (&xs[span.clone()], &decays[span.clone()]);
                        let (gbt, gct) = (&mut gb_lanes[span.clone()], &mut gc_lanes[span]);
                        let prev = if t > 0 { &xs[(t - 1) * states..t * states] } else { &initial[..] };
                        let (mut through_decay, mut through_input) = (zero, zero);
                        for n in 0..states {
                            // gx_t = C_t·gy_t + exp(Δ_{t+1}A)·gx_{t+1} (the decay was applied
                            // at the end of step t+1).
                            let gxn = gx[n] + F::Lanes::splat(ct[n]) * g;
                            gct[n] += g * xt[n];
                            gbt[n] += gxn * du;
                            through_input += gxn * F::Lanes::splat(bt[n]);
                            // ∂/∂(Δ_t A) of the decay term: gx·x_{t−1}·exp(Δ_t A).
                            let g_exponent = gxn * prev[n] * dec[n];
                            through_decay += g_exponent * blk.a[n];
                            ga_lanes[n] += g_exponent * dt;
                            gx[n] = gxn * dec[n];
                        }
                        (through_decay + through_input * ut).store(&mut gdelta[at..], blk.width);
                        (through_input * dt).store(&mut gu[at..], blk.width);
                    }
                    let mut column = [F::default(); LANES];
                    for (n, &lanes) in ga_lanes.iter().enumerate() {
                        lanes.store(&mut column, LANES);
                        for (l, &v) in column.iter().take(blk.width).enumerate() {
                            ga[(blk.first + l) * states + n] += v;
                        }
                    }
                }
                for ((b, c), (&bl, &cl)) in gb.iter_mut().zip(gc.iter_mut()).zip(gb_lanes.iter().zip(&gc_lanes)) {
                    *b = bl.sum();
                    *c = cl.sum();
                }
            }
            ga
        });
        let mut ga = vec![F::default(); self.a.len()];
        for p in &partial_a {
            for (d, &s) in ga.iter_mut().zip(p) {
                *d += s;
            }
        }
        Grads { u: gu, delta: gdelta, a: ga, b: gb, c: gc }
    }
}

/// Splits the batch rows into at most `threads` contiguous ranges and runs
/// `work(first_row, slices)` on each, where `slices` holds that range of every output
/// (each given with its elements per row). Returns each range's result in row order.
fn split_rows<F: Send, R: Send>(
    rows: usize,
    threads: usize,
    outputs: Vec<(&mut [F], usize)>,
    work: impl Fn(usize, Vec<&mut [F]>) -> R + Sync,
) -> Vec<R> {
    let threads = threads.clamp(1, rows.max(1));
    if threads == 1 {
        return vec![work(0, outputs.into_iter().map(|(s, _)| s).collect())];
    }
    let per_thread = rows.div_ceil(threads);
    let mut ranges: Vec<Vec<&mut [F]>> = (0..rows.div_ceil(per_thread)).map(|_| Vec::new()).collect();
    for (out, per_row) in outputs {
        for (range, chunk) in ranges.iter_mut().zip(out.chunks_mut(per_thread * per_row)) {
            range.push(chunk);
        }
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = ranges
            .into_iter()
            .enumerate()
            .map(|(i, slices)| {
                let work = &work;
                s.spawn(move || work(i * per_thread, slices))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn vector_exp_is_within_two_ulp_of_libm_on_its_range() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let got = f32x8::splat(x).exp_nonpos().to_array()[3] as f64;
            let want = (x as f64).exp();
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 2.5e-7, "worst relative error {worst}");
        assert_eq!(f32x8::splat(0.0).exp_nonpos().to_array(), [1.0; LANES]);
        assert_eq!(f32x8::splat(-1e4).exp_nonpos().to_array(), [0.0; LANES]);
        assert!(f32x8::splat(f32::NAN).exp_nonpos().to_array().iter().all(|v| v.is_nan()));
    }

    fn rng(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        }
    }

    /// Random operands: `u`, `Δ > 0`, `A < 0`, `B`, `C`.
    fn operands(dims: Dims, seed: u64) -> Vec<Vec<f64>> {
        let mut rnd = rng(seed);
        let (n, m) = (dims.batch * dims.len * dims.channels, dims.batch * dims.len * dims.states);
        vec![
            (0..n).map(|_| rnd()).collect(),
            (0..n).map(|_| rnd() + 0.7).collect(),
            (0..dims.channels * dims.states).map(|_| -1.0 - rnd()).collect(),
            (0..m).map(|_| rnd()).collect(),
            (0..m).map(|_| rnd()).collect(),
        ]
    }

    fn ops(dims: Dims, v: &[Vec<f64>]) -> Operands<'_, f64> {
        Operands { dims, u: &v[0], delta: &v[1], a: &v[2], b: &v[3], c: &v[4] }
    }

    /// One channel by hand: N = 1, A = −1, Δ = 1, u = 1, B = C = 1 gives
    /// x_t = e⁻¹x_{t−1} + 1, so y = [1, 1 + e⁻¹].
    #[test]
    fn forward_matches_a_hand_computed_channel() {
        let dims = Dims { batch: 1, len: 2, channels: 1, states: 1 };
        let ones = [1.0f64; 2];
        let y = Operands { dims, u: &ones, delta: &ones, a: &[-1.0], b: &ones, c: &ones }.forward(1);
        assert!((y[0] - 1.0).abs() < 1e-15 && (y[1] - (1.0 + (-1.0f64).exp())).abs() < 1e-15, "{y:?}");
    }

    /// The backward is the derivative of the forward: central differences on every
    /// operand of a small random scan, in f64, with several threads.
    #[test]
    fn backward_matches_finite_differences() {
        // 11 channels: a full block of LANES and a partial one.
        let dims = Dims { batch: 2, len: 5, channels: 11, states: 3 };
        let mut vals = operands(dims, 0x2545_f491_4f6c_dd1d);
        let mut rnd = rng(99);
        let gy: Vec<f64> = (0..dims.batch * dims.len * dims.channels).map(|_| rnd()).collect();
        let loss = |v: &[Vec<f64>]| -> f64 { ops(dims, v).forward(3).iter().zip(&gy).map(|(y, g)| y * g).sum() };
        let grads = ops(dims, &vals).backward(&gy, 3);
        let analytic = [&grads.u, &grads.delta, &grads.a, &grads.b, &grads.c];
        for (k, name) in ["u", "delta", "a", "b", "c"].iter().enumerate() {
            for i in 0..vals[k].len() {
                let h = 1e-6;
                vals[k][i] += h;
                let up = loss(&vals);
                vals[k][i] -= 2.0 * h;
                let down = loss(&vals);
                vals[k][i] += h;
                let numeric = (up - down) / (2.0 * h);
                let err = (numeric - analytic[k][i]).abs();
                assert!(err < 1e-7 * (1.0 + numeric.abs()), "d/d{name}[{i}]: {} vs {numeric}", analytic[k][i]);
            }
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count_except_for_rounding_of_da() {
        let dims = Dims { batch: 3, len: 33, channels: 13, states: 4 };
        let vals = operands(dims, 7);
        let ops = ops(dims, &vals);
        let gy: Vec<f64> = operands(dims, 8).swap_remove(0);
        assert_eq!(ops.forward(1), ops.forward(4));
        let (one, many) = (ops.backward(&gy, 1), ops.backward(&gy, 4));
        assert_eq!((&one.u, &one.delta, &one.b, &one.c), (&many.u, &many.delta, &many.b, &many.c));
        assert!(one.a.iter().zip(&many.a).all(|(p, q)| (p - q).abs() < 1e-12 * (1.0 + q.abs())));
    }
}
