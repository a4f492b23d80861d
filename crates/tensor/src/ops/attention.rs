//! Scaled-dot-product attention, `softmax(q·kᵀ·scale [+ causal mask]) · v`, that never
//! materialises the Lq×Lk score matrix: FlashAttention's tiling (Dao et al. 2022) on the CPU.
//!
//! Forward: for each (batch, head, query block) the key blocks are visited in order; each score
//! block `S = q·kᵀ` is a small gemm on strided views (nothing transposed or copied), folded into a
//! running row max `m`, running sum `l` and a rescaled output accumulator (the online softmax),
//! then `P·v` is accumulated by a second gemm. The log-sum-exp of each row is saved for backward.
//!
//! Backward (FlashAttention-2, Dao 2023, Alg. 2): with `D = rowsum(dO ∘ O)`, recompute
//! `P = exp(S − lse)` block-wise; `dV += Pᵀ·dO`, `dP = dO·vᵀ`, `dS = P ∘ (dP − D)`,
//! `dQ += dS·k·scale`, `dK += dSᵀ·q·scale`. Tasks own a contiguous range of key blocks of one
//! head, so `dK`/`dV` need no synchronisation; each task's `dQ` contribution goes to its own
//! buffer (the first chunk of each head writes straight into `dq`) and the buffers are summed in
//! chunk order. The split depends only on the shapes, so results are bit-identical for any
//! thread count. Inside a task gemm runs single-threaded.
//!
//! Scores are kept in base 2: q is pre-scaled by `scale·log2(e)` so the softmax uses `exp2`
//! (one multiply fewer per score); `lse` is returned in natural log.
//!
//! Causal masking is torch's `is_causal`: query i sees keys j ≤ i (top-left aligned, also when
//! Lq ≠ Lk).

use crate::memory::ScratchGuard;
use crate::ops::matmul::{gemm_into, GemmElem, MatRef};
use crate::ops::unary::float_compute;
use crate::{DType, Error, Result, Tensor};
use rayon::prelude::*;
use std::f64::consts::{LN_2, LOG2_E};

/// Block sizes (rows of q × rows of k) of the forward and backward tiles.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Blocks {
    pub fwd_q: usize,
    pub fwd_k: usize,
    pub bwd_q: usize,
    pub bwd_k: usize,
}

/// Tuned at 1×5×4096×64 f32 (examples/attn_speed.rs): big enough that gemm's packing is
/// amortised (a 64-row block runs gemm ~30% slower), small enough that a task's score blocks
/// (512 KiB forward, 2 × 128 KiB backward) stay in L2.
pub(crate) const BLOCKS: Blocks = Blocks {
    fwd_q: 256,
    fwd_k: 512,
    bwd_q: 128,
    bwd_k: 256,
};

/// Fewest parallel tasks (forward query blocks, backward key blocks) worth splitting for.
const MIN_TASKS: usize = 32;

impl Blocks {
    /// The blocks used for a problem: no larger than the sequences, and halved (down to 32 rows)
    /// until there are `MIN_TASKS` tasks, so that short sequences still spread over the threads.
    /// Depends only on the shapes: the blocking (and so the rounding) is the same for any number
    /// of threads.
    fn fit(self, dims: Dims) -> Blocks {
        let Dims { b, h, lq, lk, .. } = dims;
        let split = |mut blk: usize, len: usize| {
            while blk > 32 && b * h * len.div_ceil(blk) < MIN_TASKS {
                blk /= 2;
            }
            blk.min(len).max(1)
        };
        Blocks {
            fwd_q: split(self.fwd_q, lq),
            fwd_k: self.fwd_k.min(lk).max(1),
            bwd_q: self.bwd_q.min(lq).max(1),
            bwd_k: split(self.bwd_k, lk),
        }
    }
}

/// Backward tasks aimed for: with fewer (batch·head) pairs than this, each head's key blocks are
/// split into chunks (each with its own dQ buffer) so that the threads have work to balance.
const BWD_TARGET_TASKS: usize = 16;
/// Cap on the extra dQ buffers of the chunked backward.
const BWD_PARTIAL_BYTES: usize = 24 << 20;

/// Float types the attention kernels run in.
pub(crate) trait AttnElem: GemmElem {
    /// `2^self` for `self ≤ 0` (scores minus their row max or log-sum-exp).
    fn fast_exp2(self) -> Self;
}

impl AttnElem for f32 {
    /// Cephes `exp2f`: `2^x = 2^n · (1 + f·P(f))`, n = round(x), f ∈ [−½, ½], relative error
    /// < 2e-7. Branch-free so the softmax loops vectorise. Inputs below −126 give ≤ 2^-126, not 0:
    /// negligible next to the row maximum's 1.
    #[inline(always)]
    fn fast_exp2(self) -> f32 {
        // Adding 1.5·2^23 rounds to an integer (ties to even) for |x| < 2^22; its low mantissa
        // bits are then n itself.
        const MAGIC: f32 = 12_582_912.0;
        let x = self.clamp(-126.0, 127.0);
        let t = x + MAGIC;
        let n = t - MAGIC;
        let f = x - n;
        let p = ((((1.535_336_2e-4 * f + 1.339_887_4e-3) * f + 9.618_438e-3) * f + 5.550_332_5e-2)
            * f
            + 2.402_264_8e-1)
            * f
            + 6.931_472e-1;
        let ni = t.to_bits() as i32 - MAGIC.to_bits() as i32;
        (1.0 + f * p) * f32::from_bits(((ni + 127) << 23) as u32)
    }
}

impl AttnElem for f64 {
    #[inline(always)]
    fn fast_exp2(self) -> f64 {
        self.exp2()
    }
}

/// A `[B, H, L, D]` operand read in place through its strides (transposed, permuted or
/// head-broadcast views included).
#[derive(Clone, Copy)]
struct View<'a, T> {
    data: &'a [T],
    off: usize,
    st: [usize; 4],
}

impl<'a, T: Copy> View<'a, T> {
    fn new(t: &'a Tensor, op: &'static str) -> Result<Self>
    where
        T: crate::Element,
    {
        let s = t.layout().strides();
        Ok(View {
            data: t.cpu(op)?.slice::<T>()?,
            off: t.layout().offset(),
            st: [s[0], s[1], s[2], s[3]],
        })
    }
    #[inline]
    fn index(&self, b: usize, h: usize, i: usize) -> usize {
        self.off + b * self.st[0] + h * self.st[1] + i * self.st[2]
    }
    #[inline]
    fn at(&self, b: usize, h: usize, i: usize, j: usize) -> T {
        self.data[self.index(b, h, i) + j * self.st[3]]
    }
    /// Rows `i..` of head (b, h) as a matrix.
    #[inline]
    fn rows(&self, b: usize, h: usize, i: usize) -> MatRef<'a, T> {
        MatRef {
            data: &self.data[self.index(b, h, i)..],
            rs: self.st[2] as isize,
            cs: self.st[3] as isize,
        }
    }
    /// The transpose of [`View::rows`]: element (d, j) is row i + j, column d.
    #[inline]
    fn rows_t(&self, b: usize, h: usize, i: usize) -> MatRef<'a, T> {
        MatRef {
            data: &self.data[self.index(b, h, i)..],
            rs: self.st[3] as isize,
            cs: self.st[2] as isize,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    h: usize,
    lq: usize,
    lk: usize,
    d: usize,
    dv: usize,
}

struct Ctx<'a, T> {
    q: View<'a, T>,
    k: View<'a, T>,
    v: View<'a, T>,
    dims: Dims,
    /// `scale·log2(e)`: scores in base 2.
    c2: T,
    causal: bool,
    /// Backward only.
    dout: Option<View<'a, T>>,
    delta: &'a [T],
    lse2: &'a [T],
    scale: T,
}

/// Number of keys of a block starting at `k0` that query row `i` may see.
#[inline(always)]
fn visible(causal: bool, i: usize, k0: usize, bkc: usize) -> usize {
    if causal {
        bkc.min((i + 1).saturating_sub(k0))
    } else {
        bkc
    }
}

/// Lanes of the row reductions: fixed, so the reduction order never depends on the SIMD width.
const LANES: usize = 16;

#[inline(always)]
fn row_max<T: AttnElem>(row: &[T]) -> T {
    let mut acc = [T::neg_infinity(); LANES];
    let mut it = row.chunks_exact(LANES);
    for c in &mut it {
        for l in 0..LANES {
            acc[l] = if c[l] > acc[l] { c[l] } else { acc[l] };
        }
    }
    for (l, &v) in it.remainder().iter().enumerate() {
        acc[l] = if v > acc[l] { v } else { acc[l] };
    }
    acc.iter()
        .fold(T::neg_infinity(), |m, &v| if v > m { v } else { m })
}

/// `row ← 2^(row − m)`, returning the sum.
#[inline(always)]
fn exp2_shift_sum<T: AttnElem>(row: &mut [T], m: T) -> T {
    let mut acc = [T::zero(); LANES];
    let mut it = row.chunks_exact_mut(LANES);
    for c in &mut it {
        for l in 0..LANES {
            let e = (c[l] - m).fast_exp2();
            c[l] = e;
            acc[l] += e;
        }
    }
    for (l, v) in it.into_remainder().iter_mut().enumerate() {
        let e = (*v - m).fast_exp2();
        *v = e;
        acc[l] += e;
    }
    acc.iter().fold(T::zero(), |s, &v| s + v)
}

/// `q` rows `q0..q0 + rows` of head (b, h), scaled by `c2`, into a contiguous `rows × d` block.
#[inline(always)]
fn load_q<T: AttnElem>(cx: &Ctx<'_, T>, b: usize, h: usize, q0: usize, rows: usize, qs: &mut [T]) {
    let d = cx.dims.d;
    for i in 0..rows {
        let base = cx.q.index(b, h, q0 + i);
        let row = &mut qs[i * d..(i + 1) * d];
        if cx.q.st[3] == 1 {
            row.iter_mut()
                .zip(&cx.q.data[base..base + d])
                .for_each(|(o, &x)| *o = x * cx.c2);
        } else {
            row.iter_mut()
                .enumerate()
                .for_each(|(j, o)| *o = cx.q.at(b, h, q0 + i, j) * cx.c2);
        }
    }
}

simd_kernel! {
    /// Forward of one query block (rows `q0..q0 + lse.len()` of head (b, h)): `out` is its
    /// `rows × dv` output (zero on entry, used as the accumulator), `lse` its log-sum-exps.
    fn fwd_block<T: AttnElem>(cx: &Ctx<'_, T>, bk: usize, b: usize, h: usize, q0: usize, out: &mut [T], lse: &mut [T]) {
        let Dims { lk, d, dv, .. } = cx.dims;
        let bq = lse.len();
        let _scratch = ScratchGuard::new((bq * d + bq * bk + 2 * bq) * std::mem::size_of::<T>());
        let mut qs = vec![T::zero(); bq * d];
        load_q(cx, b, h, q0, bq, &mut qs);
        let mut s = vec![T::zero(); bq * bk];
        let mut m = vec![T::neg_infinity(); bq];
        let mut l = vec![T::zero(); bq];
        // Causal: keys past the block's last query row are masked for every row.
        let kend = if cx.causal { lk.min(q0 + bq) } else { lk };
        let mut k0 = 0;
        while k0 < kend {
            let bkc = bk.min(kend - k0);
            let sb = &mut s[..bq * bkc];
            gemm_into(bq, bkc, d, sb, bkc, false, MatRef { data: &qs, rs: d as isize, cs: 1 }, cx.k.rows_t(b, h, k0), 1);
            for i in 0..bq {
                let row = &mut sb[i * bkc..(i + 1) * bkc];
                let (seen, masked) = row.split_at_mut(visible(cx.causal, q0 + i, k0, bkc));
                masked.iter_mut().for_each(|v| *v = T::zero());
                if seen.is_empty() {
                    continue;
                }
                let mx = row_max(seen);
                let m_new = if mx > m[i] { mx } else { m[i] };
                let sum = exp2_shift_sum(seen, m_new);
                // Online softmax: rescale what was accumulated under the old maximum.
                let alpha = if m[i] == T::neg_infinity() { T::zero() } else { (m[i] - m_new).fast_exp2() };
                l[i] = l[i] * alpha + sum;
                if alpha != T::one() {
                    out[i * dv..(i + 1) * dv].iter_mut().for_each(|o| *o = *o * alpha);
                }
                m[i] = m_new;
            }
            gemm_into(bq, dv, bkc, out, dv, true, MatRef { data: sb, rs: bkc as isize, cs: 1 }, cx.v.rows(b, h, k0), 1);
            k0 += bkc;
        }
        let ln2 = T::cast_f64(LN_2);
        for i in 0..bq {
            let inv = T::one() / l[i];
            out[i * dv..(i + 1) * dv].iter_mut().for_each(|o| *o = *o * inv);
            lse[i] = (m[i] + l[i].log2()) * ln2;
        }
    }
}

simd_kernel! {
    /// Backward of key blocks `kb0..kb1` of head `bh` against every query block that sees them.
    /// `dk`, `dv` are those keys' gradient rows (zero on entry); `dq` holds query rows `r0..Lq`
    /// and receives this chunk's contribution.
    fn bwd_chunk<T: AttnElem>(
        cx: &Ctx<'_, T>, blocks: Blocks, bh: usize, kb0: usize, kb1: usize, dk: &mut [T], dv: &mut [T], dq: &mut [T], r0: usize,
    ) {
        let Dims { h: nh, lq, lk, d, dv: dvd, .. } = cx.dims;
        let (bq, bk) = (blocks.bwd_q, blocks.bwd_k);
        let (b, h) = (bh / nh, bh % nh);
        // invariant: backward contexts carry dout (set by `bwd`).
        let dout = cx.dout.unwrap();
        let _scratch = ScratchGuard::new((bq * d + 2 * bq * bk) * std::mem::size_of::<T>());
        let mut qs = vec![T::zero(); bq * d];
        let mut p = vec![T::zero(); bq * bk];
        let mut ds = vec![T::zero(); bq * bk];
        let (lse2, delta) = (&cx.lse2[bh * lq..(bh + 1) * lq], &cx.delta[bh * lq..(bh + 1) * lq]);
        for kb in kb0..kb1 {
            let k0 = kb * bk;
            let bkc = bk.min(lk - k0);
            let local = k0 - kb0 * bk;
            let dk_b = &mut dk[local * d..(local + bkc) * d];
            let dv_b = &mut dv[local * dvd..(local + bkc) * dvd];
            let mut q0 = if cx.causal { k0 / bq * bq } else { 0 };
            while q0 < lq {
                let bqc = bq.min(lq - q0);
                load_q(cx, b, h, q0, bqc, &mut qs);
                let pb = &mut p[..bqc * bkc];
                gemm_into(bqc, bkc, d, pb, bkc, false, MatRef { data: &qs, rs: d as isize, cs: 1 }, cx.k.rows_t(b, h, k0), 1);
                for i in 0..bqc {
                    let row = &mut pb[i * bkc..(i + 1) * bkc];
                    let (seen, masked) = row.split_at_mut(visible(cx.causal, q0 + i, k0, bkc));
                    let li = lse2[q0 + i];
                    seen.iter_mut().for_each(|s| *s = (*s - li).fast_exp2());
                    masked.iter_mut().for_each(|v| *v = T::zero());
                }
                let pb = &p[..bqc * bkc];
                // dV += Pᵀ·dO (Pᵀ read through strides).
                gemm_into(bkc, dvd, bqc, dv_b, dvd, true, MatRef { data: pb, rs: 1, cs: bkc as isize }, dout.rows(b, h, q0), 1);
                // dP = dO·vᵀ, then dS = P ∘ (dP − D)·scale in place.
                let dsb = &mut ds[..bqc * bkc];
                gemm_into(bqc, bkc, dvd, dsb, bkc, false, dout.rows(b, h, q0), cx.v.rows_t(b, h, k0), 1);
                for i in 0..bqc {
                    let di = delta[q0 + i];
                    let r = i * bkc..(i + 1) * bkc;
                    dsb[r.clone()].iter_mut().zip(&pb[r]).for_each(|(g, &p)| *g = p * (*g - di) * cx.scale);
                }
                let dsb = &ds[..bqc * bkc];
                gemm_into(bkc, d, bqc, dk_b, d, true, MatRef { data: dsb, rs: 1, cs: bkc as isize }, cx.q.rows(b, h, q0), 1);
                gemm_into(bqc, d, bkc, &mut dq[(q0 - r0) * d..], d, true, MatRef { data: dsb, rs: bkc as isize, cs: 1 }, cx.k.rows(b, h, k0), 1);
                q0 += bqc;
            }
        }
    }
}

/// Checks q `[B, H, Lq, D]`, k `[B, H, Lk, D]`, v `[B, H, Lk, Dv]`.
fn check_qkv(op: &'static str, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Dims> {
    let bad = || {
        Error::shape(
            op,
            format!(
                "q {:?}, k {:?}, v {:?}: expected q [B, H, Lq, D], k [B, H, Lk, D], v [B, H, Lk, Dv]",
                q.shape(),
                k.shape(),
                v.shape()
            ),
        )
    };
    if q.rank() != 4 || k.rank() != 4 || v.rank() != 4 {
        return Err(bad());
    }
    let (qs, ks, vs) = (q.shape(), k.shape(), v.shape());
    if qs[..2] != ks[..2] || qs[..2] != vs[..2] || ks[2] != vs[2] || qs[3] != ks[3] {
        return Err(bad());
    }
    for t in [k, v] {
        if t.dtype() != q.dtype() {
            return Err(Error::DTypeMismatch {
                op,
                lhs: q.dtype(),
                rhs: t.dtype(),
            });
        }
        if !t.device().same(q.device()) {
            return Err(Error::DeviceMismatch {
                op,
                lhs: q.device().to_string(),
                rhs: t.device().to_string(),
            });
        }
    }
    if !q.dtype().is_float() {
        return Err(Error::DType {
            op,
            dtype: q.dtype(),
            details: " (needs a float tensor)".into(),
        });
    }
    let dims = Dims {
        b: qs[0],
        h: qs[1],
        lq: qs[2],
        lk: ks[2],
        d: qs[3],
        dv: vs[3],
    };
    if dims.lk == 0 || dims.d == 0 || dims.dv == 0 {
        return Err(Error::shape(
            op,
            format!("q {qs:?}, k {ks:?}, v {vs:?}: needs at least one key and non-empty head dims"),
        ));
    }
    Ok(dims)
}

/// Scaled-dot-product attention `softmax(q·kᵀ·scale)·v` (torch
/// `F.scaled_dot_product_attention(q, k, v, is_causal=causal, scale=scale)`), q `[B, H, Lq, D]`,
/// k `[B, H, Lk, D]`, v `[B, H, Lk, Dv]` → `[B, H, Lq, Dv]`. Any strides (a `[B, L, H, D]`
/// tensor permuted, heads broadcast) are read in place. Working memory is O(block sizes).
pub fn sdpa(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
    Ok(sdpa_fwd(q, k, v, scale, causal)?.0)
}

/// [`sdpa`] that also returns the row log-sum-exps `[B, H, Lq]` of the (scaled, masked) scores,
/// in the compute dtype (f32 for half inputs), which [`sdpa_backward`] needs.
pub fn sdpa_fwd(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor)> {
    check_fwd(q, k, v, scale)?;
    crate::backend::dispatch("sdpa", &[q, k, v])?.sdpa_fwd(q, k, v, scale, causal)
}

/// [`sdpa_fwd`] on the CPU with the given block sizes (the tests' way to exercise block edges).
#[cfg(test)]
pub(crate) fn sdpa_fwd_blocks(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
    blocks: Blocks,
) -> Result<(Tensor, Tensor)> {
    check_fwd(q, k, v, scale)?;
    sdpa_fwd_cpu(q, k, v, scale, causal, blocks)
}

fn check_fwd(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Result<()> {
    let op = "sdpa";
    check_qkv(op, q, k, v)?;
    if !scale.is_finite() {
        return Err(Error::arg(op, format!("scale {scale} must be finite")));
    }
    Ok(())
}

/// Fused backward of [`sdpa_fwd`]: `(dq, dk, dv)` from the forward inputs, its output `out`, its
/// `lse` and the output gradient. Recomputes the probabilities block-wise; working memory is
/// O(block sizes) plus, when there are fewer than 16 (batch·head) pairs, a few dQ-sized buffers
/// (at most 24 MiB) that let the key blocks of one head run in parallel.
#[allow(clippy::too_many_arguments)]
pub fn sdpa_backward(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    grad_out: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor, Tensor)> {
    check_bwd(q, k, v, out, lse, grad_out, scale)?;
    crate::backend::dispatch("sdpa_backward", &[q, k, v, out, lse, grad_out])?
        .sdpa_backward(q, k, v, out, lse, grad_out, scale, causal)
}

#[cfg(test)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn sdpa_backward_blocks(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    grad_out: &Tensor,
    scale: f64,
    causal: bool,
    blocks: Blocks,
) -> Result<(Tensor, Tensor, Tensor)> {
    check_bwd(q, k, v, out, lse, grad_out, scale)?;
    sdpa_backward_cpu(q, k, v, out, lse, grad_out, scale, causal, blocks)
}

fn check_bwd(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    grad_out: &Tensor,
    scale: f64,
) -> Result<()> {
    let op = "sdpa_backward";
    let dims = check_qkv(op, q, k, v)?;
    let Dims { b, h, lq, dv, .. } = dims;
    let oshape = [b, h, lq, dv];
    for (what, t) in [("out", out), ("grad_out", grad_out)] {
        if t.shape() != oshape {
            return Err(Error::shape(
                op,
                format!(
                    "{what} {:?}: expected {oshape:?} for q {:?}, v {:?}",
                    t.shape(),
                    q.shape(),
                    v.shape()
                ),
            ));
        }
        if t.dtype() != q.dtype() {
            return Err(Error::DTypeMismatch {
                op,
                lhs: q.dtype(),
                rhs: t.dtype(),
            });
        }
    }
    if lse.shape() != [b, h, lq] {
        return Err(Error::shape(
            op,
            format!("lse {:?}: expected {:?}", lse.shape(), [b, h, lq]),
        ));
    }
    if !scale.is_finite() {
        return Err(Error::arg(op, format!("scale {scale} must be finite")));
    }
    Ok(())
}

/// Boundaries (in key blocks) of the chunks each head's backward is split into: contiguous
/// ranges of roughly equal work (with a causal mask, early key blocks meet more query blocks).
fn key_chunks(dims: Dims, blocks: Blocks, causal: bool, elem: usize) -> Vec<usize> {
    let Dims {
        b, h, lq, lk, d, ..
    } = dims;
    let (bq, bk) = (blocks.bwd_q, blocks.bwd_k);
    let (nkb, nqb, bh) = (lk.div_ceil(bk), lq.div_ceil(bq), b * h);
    let mut c = BWD_TARGET_TASKS.div_ceil(bh.max(1)).clamp(1, nkb.max(1));
    while c > 1 && (c - 1) * bh * lq * d * elem > BWD_PARTIAL_BYTES {
        c -= 1;
    }
    let work: Vec<usize> = (0..nkb)
        .map(|kb| {
            if causal {
                nqb - (kb * bk / bq).min(nqb)
            } else {
                nqb
            }
        })
        .collect();
    let total: usize = work.iter().sum();
    let mut bounds = vec![0];
    let mut acc = 0;
    for (kb, w) in work.iter().enumerate() {
        acc += w;
        if bounds.len() < c && kb + 1 < nkb && acc * c >= total * bounds.len() {
            bounds.push(kb + 1);
        }
    }
    bounds.push(nkb);
    bounds
}

/// One backward task: a chunk of key blocks of head `bh` and the gradient rows it owns.
struct Task<'a, T> {
    bh: usize,
    kb0: usize,
    kb1: usize,
    dk: &'a mut [T],
    dv: &'a mut [T],
    /// The head's whole `dq` for the head's first chunk; the others get their own buffer.
    dq: Option<&'a mut [T]>,
}

#[allow(clippy::too_many_arguments)]
fn bwd<T: AttnElem>(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    o: &Tensor,
    dout: &Tensor,
    lse: &[f64],
    dims: Dims,
    scale: f64,
    causal: bool,
    blocks: Blocks,
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "sdpa_backward";
    let Dims {
        b,
        h,
        lq,
        lk,
        d,
        dv,
    } = dims;
    let bh_n = b * h;
    let blocks = blocks.fit(dims);
    let (ov, gv) = (View::<T>::new(o, op)?, View::<T>::new(dout, op)?);
    // Per-row terms: D = rowsum(dO ∘ O) (f64 accumulation) and the lse in base 2.
    let elem = std::mem::size_of::<T>();
    let _rows_scratch = ScratchGuard::new(2 * bh_n * lq * elem);
    let mut delta = vec![T::zero(); bh_n * lq];
    delta
        .par_chunks_mut(lq.max(1))
        .enumerate()
        .for_each(|(bh, dl)| {
            let (bi, hi) = (bh / h, bh % h);
            for (i, dl) in dl.iter_mut().enumerate() {
                *dl = T::cast_f64(
                    (0..dv)
                        .map(|j| ov.at(bi, hi, i, j).as_f64() * gv.at(bi, hi, i, j).as_f64())
                        .sum::<f64>(),
                );
            }
        });
    let lse2: Vec<T> = lse.iter().map(|&l| T::cast_f64(l * LOG2_E)).collect();
    let cx = Ctx {
        q: View::new(q, op)?,
        k: View::new(k, op)?,
        v: View::new(v, op)?,
        dims,
        c2: T::cast_f64(scale * LOG2_E),
        causal,
        dout: Some(gv),
        delta: &delta,
        lse2: &lse2,
        scale: T::cast_f64(scale),
    };
    let outputs = ScratchGuard::new(bh_n * (lq * d + lk * d + lk * dv) * elem);
    let mut dq = vec![T::zero(); bh_n * lq * d];
    let mut dk = vec![T::zero(); bh_n * lk * d];
    let mut dvv = vec![T::zero(); bh_n * lk * dv];
    if lq > 0 {
        let bounds = key_chunks(dims, blocks, causal, elem);
        let nchunks = bounds.len() - 1;
        let bk = blocks.bwd_k;
        let mut tasks = Vec::with_capacity(bh_n * nchunks);
        for (bh, ((dk_h, dv_h), dq_h)) in dk
            .chunks_mut(lk * d)
            .zip(dvv.chunks_mut(lk * dv))
            .zip(dq.chunks_mut(lq * d))
            .enumerate()
        {
            let (mut dk_rest, mut dv_rest, mut dq_h) = (dk_h, dv_h, Some(dq_h));
            for w in bounds.windows(2) {
                let rows = (w[1] * bk).min(lk) - w[0] * bk;
                let (dk_c, r) = dk_rest.split_at_mut(rows * d);
                dk_rest = r;
                let (dv_c, r) = dv_rest.split_at_mut(rows * dv);
                dv_rest = r;
                tasks.push(Task {
                    bh,
                    kb0: w[0],
                    kb1: w[1],
                    dk: dk_c,
                    dv: dv_c,
                    dq: dq_h.take(),
                });
            }
        }
        let parts: Vec<Option<(usize, Vec<T>, ScratchGuard)>> = tasks
            .into_par_iter()
            .map(|t| match t.dq {
                Some(dq) => {
                    bwd_chunk(&cx, blocks, t.bh, t.kb0, t.kb1, t.dk, t.dv, dq, 0);
                    None
                }
                None => {
                    // Query rows before the chunk's first key are masked out under causal.
                    let r0 = if causal {
                        (t.kb0 * bk / blocks.bwd_q * blocks.bwd_q).min(lq)
                    } else {
                        0
                    };
                    let guard = ScratchGuard::new((lq - r0) * d * elem);
                    let mut part = vec![T::zero(); (lq - r0) * d];
                    bwd_chunk(&cx, blocks, t.bh, t.kb0, t.kb1, t.dk, t.dv, &mut part, r0);
                    Some((r0, part, guard))
                }
            })
            .collect();
        if nchunks > 1 {
            dq.par_chunks_mut(lq * d)
                .enumerate()
                .for_each(|(bh, dq_h)| {
                    for (r0, part, _) in parts[bh * nchunks..(bh + 1) * nchunks].iter().flatten() {
                        dq_h[r0 * d..]
                            .iter_mut()
                            .zip(part)
                            .for_each(|(a, &p)| *a += p);
                    }
                });
        }
    }
    drop(outputs);
    Ok((
        Tensor::from_vec(dq, &[b, h, lq, d])?,
        Tensor::from_vec(dk, &[b, h, lk, d])?,
        Tensor::from_vec(dvv, &[b, h, lk, dv])?,
    ))
}

/// The CPU kernel of [`sdpa_fwd`] with the given block sizes.
pub(crate) fn sdpa_fwd_cpu(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
    blocks: Blocks,
) -> Result<(Tensor, Tensor)> {
    let op = "sdpa";
    let dims = check_qkv(op, q, k, v)?;
    let (qc, dt) = float_compute(op, q)?;
    let (kc, vc) = (k.to_dtype(qc.dtype())?, v.to_dtype(qc.dtype())?);
    fn run<T: AttnElem>(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        dims: Dims,
        scale: f64,
        causal: bool,
        blocks: Blocks,
    ) -> Result<(Tensor, Tensor)> {
        let op = "sdpa";
        let blocks = blocks.fit(dims);
        let Dims { b, h, lq, dv, .. } = dims;
        let cx = Ctx {
            q: View::new(q, op)?,
            k: View::new(k, op)?,
            v: View::new(v, op)?,
            dims,
            c2: T::cast_f64(scale * LOG2_E),
            causal,
            dout: None,
            delta: &[],
            lse2: &[],
            scale: T::cast_f64(scale),
        };
        // The outputs count towards the peak while they are being computed, before they become
        // tensors (which register them themselves).
        let outputs = ScratchGuard::new((b * h * lq * (dv + 1)) * std::mem::size_of::<T>());
        let mut out = vec![T::zero(); b * h * lq * dv];
        let mut lse = vec![T::zero(); b * h * lq];
        if lq > 0 {
            let bq = blocks.fwd_q;
            out.par_chunks_mut(lq * dv)
                .zip(lse.par_chunks_mut(lq))
                .enumerate()
                .for_each(|(bh, (o, l))| {
                    o.par_chunks_mut(bq * dv)
                        .zip(l.par_chunks_mut(bq))
                        .enumerate()
                        .for_each(|(qb, (o, l))| {
                            fwd_block(&cx, blocks.fwd_k, bh / h, bh % h, qb * bq, o, l);
                        });
                });
        }
        drop(outputs);
        Ok((
            Tensor::from_vec(out, &[b, h, lq, dv])?,
            Tensor::from_vec(lse, &[b, h, lq])?,
        ))
    }
    let (out, lse) = match qc.dtype() {
        DType::F32 => run::<f32>(&qc, &kc, &vc, dims, scale, causal, blocks)?,
        DType::F64 => run::<f64>(&qc, &kc, &vc, dims, scale, causal, blocks)?,
        d => return Err(Error::dtype(op, d)),
    };
    Ok((out.to_dtype(dt)?, lse))
}

/// The CPU kernel of [`sdpa_backward`] with the given block sizes.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sdpa_backward_cpu(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    grad_out: &Tensor,
    scale: f64,
    causal: bool,
    blocks: Blocks,
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "sdpa_backward";
    let dims = check_qkv(op, q, k, v)?;
    let (qc, dt) = float_compute(op, q)?;
    let ct = qc.dtype();
    let (kc, vc, oc, gc) = (
        k.to_dtype(ct)?,
        v.to_dtype(ct)?,
        out.to_dtype(ct)?,
        grad_out.to_dtype(ct)?,
    );
    let lse = lse.to_vec_f64()?;
    let (dq, dk, dvt) = match ct {
        DType::F32 => bwd::<f32>(&qc, &kc, &vc, &oc, &gc, &lse, dims, scale, causal, blocks)?,
        DType::F64 => bwd::<f64>(&qc, &kc, &vc, &oc, &gc, &lse, dims, scale, causal, blocks)?,
        d => return Err(Error::dtype(op, d)),
    };
    Ok((dq.to_dtype(dt)?, dk.to_dtype(dt)?, dvt.to_dtype(dt)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::norm::tests::assert_close;

    /// Small blocks so that short sequences span many blocks with ragged ends.
    const TINY: Blocks = Blocks {
        fwd_q: 3,
        fwd_k: 5,
        bwd_q: 4,
        bwd_k: 3,
    };

    fn rand(seed: u64, shape: &[usize], dt: DType) -> Tensor {
        Tensor::randn(seed, 0.0, 1.0, shape, dt, &crate::Device::Cpu).unwrap()
    }

    fn v64(t: &Tensor) -> Vec<f64> {
        t.to_vec_f64().unwrap()
    }

    struct Naive {
        out: Vec<f64>,
        lse: Vec<f64>,
        dq: Vec<f64>,
        dk: Vec<f64>,
        dv: Vec<f64>,
    }

    /// Materialises P = softmax(q·kᵀ·scale + mask) per head and differentiates it directly:
    /// dV = Pᵀ·dO, dP = dO·vᵀ, dS = P ∘ (dP − rowsum(P ∘ dP)), dQ = dS·k·scale, dK = dSᵀ·q·scale.
    fn naive(
        q: &[f64],
        k: &[f64],
        v: &[f64],
        dout: &[f64],
        dims: Dims,
        scale: f64,
        causal: bool,
    ) -> Naive {
        let Dims {
            b,
            h,
            lq,
            lk,
            d,
            dv,
        } = dims;
        let mut r = Naive {
            out: vec![0.0; b * h * lq * dv],
            lse: vec![0.0; b * h * lq],
            dq: vec![0.0; b * h * lq * d],
            dk: vec![0.0; b * h * lk * d],
            dv: vec![0.0; b * h * lk * dv],
        };
        for bh in 0..b * h {
            let (qo, ko, vo, oo) = (bh * lq * d, bh * lk * d, bh * lk * dv, bh * lq * dv);
            let mut p = vec![0.0; lq * lk];
            for i in 0..lq {
                let s: Vec<f64> = (0..lk)
                    .map(|j| {
                        if causal && j > i {
                            f64::NEG_INFINITY
                        } else {
                            scale
                                * (0..d)
                                    .map(|t| q[qo + i * d + t] * k[ko + j * d + t])
                                    .sum::<f64>()
                        }
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let sum: f64 = s.iter().map(|x| (x - m).exp()).sum();
                r.lse[bh * lq + i] = m + sum.ln();
                for j in 0..lk {
                    p[i * lk + j] = (s[j] - m).exp() / sum;
                    for t in 0..dv {
                        r.out[oo + i * dv + t] += p[i * lk + j] * v[vo + j * dv + t];
                    }
                }
            }
            for i in 0..lq {
                let dp: Vec<f64> = (0..lk)
                    .map(|j| {
                        (0..dv)
                            .map(|t| dout[oo + i * dv + t] * v[vo + j * dv + t])
                            .sum()
                    })
                    .collect();
                let rs: f64 = (0..lk).map(|j| p[i * lk + j] * dp[j]).sum();
                for j in 0..lk {
                    let pij = p[i * lk + j];
                    let ds = pij * (dp[j] - rs);
                    for t in 0..dv {
                        r.dv[vo + j * dv + t] += pij * dout[oo + i * dv + t];
                    }
                    for t in 0..d {
                        r.dq[qo + i * d + t] += scale * ds * k[ko + j * d + t];
                        r.dk[ko + j * d + t] += scale * ds * q[qo + i * d + t];
                    }
                }
            }
        }
        r
    }

    fn inputs(seed: u64, dims: Dims, dt: DType) -> (Tensor, Tensor, Tensor, Tensor) {
        let Dims {
            b,
            h,
            lq,
            lk,
            d,
            dv,
        } = dims;
        (
            rand(seed, &[b, h, lq, d], dt),
            rand(seed + 1, &[b, h, lk, d], dt),
            rand(seed + 2, &[b, h, lk, dv], dt),
            rand(seed + 3, &[b, h, lq, dv], dt),
        )
    }

    fn dims(b: usize, h: usize, lq: usize, lk: usize, d: usize, dv: usize) -> Dims {
        Dims {
            b,
            h,
            lq,
            lk,
            d,
            dv,
        }
    }

    #[test]
    fn fast_exp2_is_accurate_to_f32_precision() {
        let mut worst = (0.0f64, 0.0f64);
        for i in 0..=200_000 {
            let x = -126.0 * i as f64 / 200_000.0;
            let got = (x as f32).fast_exp2() as f64;
            let want = (x as f32 as f64).exp2();
            let rel = (got - want).abs() / want;
            if rel > worst.1 {
                worst = (x, rel);
            }
        }
        assert!(
            worst.1 < 3e-7,
            "fast_exp2 relative error {:e} at x = {}",
            worst.1,
            worst.0
        );
        assert_eq!((0.0f32).fast_exp2(), 1.0);
        assert!((-1e30f32).fast_exp2() <= 2f32.powi(-126) && f32::NEG_INFINITY.fast_exp2() >= 0.0);
    }

    #[test]
    fn sdpa_forward_matches_naive_reference() {
        // Lq ≠ Lk both ways, lengths that are not multiples of any block size, D ≠ Dv.
        let shapes = [
            dims(2, 2, 37, 53, 5, 7),
            dims(1, 3, 53, 37, 8, 4),
            dims(1, 1, 1, 1, 3, 2),
            dims(1, 2, 300, 270, 16, 16),
        ];
        for (si, &dm) in shapes.iter().enumerate() {
            for dt in [DType::F32, DType::F64] {
                let (q, k, v, g) = inputs(10 * si as u64, dm, dt);
                let scale = 1.0 / (dm.d as f64).sqrt();
                for causal in [false, true] {
                    let want = naive(&v64(&q), &v64(&k), &v64(&v), &v64(&g), dm, scale, causal);
                    for blocks in [BLOCKS, TINY] {
                        let (out, lse) =
                            sdpa_fwd_blocks(&q, &k, &v, scale, causal, blocks).unwrap();
                        let tol = if dt == DType::F32 { 2e-5 } else { 1e-12 };
                        let what = format!("{dm:?} {dt} causal={causal} {blocks:?}");
                        assert_close(&format!("out {what}"), &v64(&out), &want.out, tol, tol);
                        assert_close(&format!("lse {what}"), &v64(&lse), &want.lse, tol, tol);
                    }
                }
            }
        }
    }

    #[test]
    fn sdpa_reads_strided_and_broadcast_inputs_in_place() {
        let dm = dims(2, 3, 19, 23, 6, 5);
        let q = rand(1, &[2, 19, 3, 6], DType::F32)
            .permute(&[0, 2, 1, 3])
            .unwrap(); // [B, L, H, D] layout
        let k = rand(2, &[2, 1, 23, 6], DType::F32)
            .broadcast_to(&[2, 3, 23, 6])
            .unwrap(); // shared over heads
        let v = rand(3, &[2, 3, 5, 23], DType::F32).transpose(2, 3).unwrap(); // column-major rows
        let g = rand(4, &[2, 3, 19, 5], DType::F32);
        let want = naive(&v64(&q), &v64(&k), &v64(&v), &v64(&g), dm, 0.4, true);
        let (out, lse) = sdpa_fwd_blocks(&q, &k, &v, 0.4, true, TINY).unwrap();
        assert_close("strided out", &v64(&out), &want.out, 2e-5, 2e-5);
        let (dq, dk, dv) =
            sdpa_backward_blocks(&q, &k, &v, &out, &lse, &g, 0.4, true, TINY).unwrap();
        assert_close("strided dq", &v64(&dq), &want.dq, 1e-4, 1e-5);
        assert_close("strided dk", &v64(&dk), &want.dk, 1e-4, 1e-5);
        assert_close("strided dv", &v64(&dv), &want.dv, 1e-4, 1e-5);
    }

    #[test]
    fn sdpa_backward_matches_finite_differences() {
        for dm in [dims(1, 2, 5, 7, 3, 4), dims(1, 1, 7, 4, 2, 3)] {
            for causal in [false, true] {
                let (q, k, v, u) = inputs(40, dm, DType::F64);
                let scale = 0.7;
                let (out, lse) = sdpa_fwd_blocks(&q, &k, &v, scale, causal, TINY).unwrap();
                let (dq, dk, dv) =
                    sdpa_backward_blocks(&q, &k, &v, &out, &lse, &u, scale, causal, TINY).unwrap();
                let uv = v64(&u);
                let base = [v64(&q), v64(&k), v64(&v)];
                let shapes = [q.shape().to_vec(), k.shape().to_vec(), v.shape().to_vec()];
                let loss = |p: &[Vec<f64>]| -> f64 {
                    let t: Vec<Tensor> = p
                        .iter()
                        .zip(&shapes)
                        .map(|(x, s)| Tensor::from_slice(x, s).unwrap())
                        .collect();
                    let o = sdpa_fwd_blocks(&t[0], &t[1], &t[2], scale, causal, TINY)
                        .unwrap()
                        .0;
                    v64(&o).iter().zip(&uv).map(|(a, b)| a * b).sum()
                };
                for (which, (name, got)) in [("dq", &dq), ("dk", &dk), ("dv", &dv)]
                    .into_iter()
                    .enumerate()
                {
                    let fd: Vec<f64> = (0..base[which].len())
                        .map(|i| {
                            let mut p = base.to_vec();
                            p[which][i] += 1e-6;
                            let lp = loss(&p);
                            p[which][i] -= 2e-6;
                            (lp - loss(&p)) / 2e-6
                        })
                        .collect();
                    assert_close(
                        &format!("{name} vs finite differences {dm:?} causal={causal}"),
                        &v64(got),
                        &fd,
                        1e-6,
                        1e-8,
                    );
                }
            }
        }
    }

    #[test]
    fn sdpa_backward_matches_naive_analytic_reference() {
        // f32 at moderate size with the default blocks and with small ones (several key chunks
        // per head with causal work balancing); f64 with tiny blocks at tight tolerance.
        let small = Blocks {
            fwd_q: 16,
            fwd_k: 32,
            bwd_q: 16,
            bwd_k: 24,
        };
        let cases = [
            (dims(1, 3, 150, 200, 16, 24), DType::F32, BLOCKS),
            (dims(1, 3, 150, 200, 16, 24), DType::F32, small),
            (dims(2, 2, 45, 70, 6, 5), DType::F64, TINY),
        ];
        for (dm, dt, blocks) in cases {
            let (q, k, v, g) = inputs(60, dm, dt);
            for causal in [false, true] {
                let want = naive(&v64(&q), &v64(&k), &v64(&v), &v64(&g), dm, 0.3, causal);
                let (out, lse) = sdpa_fwd_blocks(&q, &k, &v, 0.3, causal, blocks).unwrap();
                let (dq, dk, dv) =
                    sdpa_backward_blocks(&q, &k, &v, &out, &lse, &g, 0.3, causal, blocks).unwrap();
                let (rtol, atol) = if dt == DType::F32 {
                    (1e-4, 1e-5)
                } else {
                    (1e-11, 1e-12)
                };
                let what = format!("{dm:?} {dt} causal={causal} {blocks:?}");
                assert_close(&format!("dq {what}"), &v64(&dq), &want.dq, rtol, atol);
                assert_close(&format!("dk {what}"), &v64(&dk), &want.dk, rtol, atol);
                assert_close(&format!("dv {what}"), &v64(&dv), &want.dv, rtol, atol);
            }
        }
    }

    #[test]
    fn backward_key_chunks_partition_the_key_blocks() {
        let blocks = Blocks {
            fwd_q: 64,
            fwd_k: 256,
            bwd_q: 64,
            bwd_k: 128,
        };
        for causal in [false, true] {
            let b = key_chunks(dims(1, 5, 4096, 4096, 64, 64), blocks, causal, 4);
            assert_eq!((b[0], *b.last().unwrap(), b.len()), (0, 32, 5), "{b:?}");
            assert!(b.windows(2).all(|w| w[0] < w[1]), "{b:?}");
            if causal {
                // Early key blocks meet more query blocks, so the first chunk is the shortest.
                assert!(b[1] < 8 && b[4] - b[3] > 8, "{b:?}");
            }
        }
        // Enough heads: one chunk per head, dq written in place.
        assert_eq!(
            key_chunks(dims(4, 8, 512, 512, 64, 64), blocks, false, 4),
            vec![0, 4]
        );
    }

    #[test]
    fn sdpa_is_bit_identical_across_thread_counts() {
        let dm = dims(1, 2, 100, 90, 8, 8);
        let (q, k, v, g) = inputs(70, dm, DType::F32);
        let small = Blocks {
            fwd_q: 16,
            fwd_k: 32,
            bwd_q: 16,
            bwd_k: 24,
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let (o, l) = sdpa_fwd_blocks(&q, &k, &v, 0.5, true, small).unwrap();
                let (a, b, c) =
                    sdpa_backward_blocks(&q, &k, &v, &o, &l, &g, 0.5, true, small).unwrap();
                [o, l, a, b, c].map(|t| t.to_vec::<f32>().unwrap())
            })
        };
        let (one, three) = (run(1), run(3));
        for (i, (a, b)) in one.iter().zip(&three).enumerate() {
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert!(
                bits(a) == bits(b),
                "output {i} differs between 1 and 3 threads"
            );
        }
    }

    #[test]
    fn sdpa_half_computes_in_f32() {
        let dm = dims(1, 2, 9, 11, 4, 4);
        let (q, k, v, _) = inputs(80, dm, DType::F32);
        let want = sdpa(&q, &k, &v, 0.5, false).unwrap();
        let h = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
        let (out, lse) = sdpa_fwd(&h(&q), &h(&k), &h(&v), 0.5, false).unwrap();
        assert_eq!((out.dtype(), lse.dtype()), (DType::BF16, DType::F32));
        assert_close("sdpa bf16", &v64(&out), &v64(&want), 3e-2, 3e-2);
    }

    #[test]
    fn sdpa_rejects_bad_shapes() {
        let f = DType::F32;
        let (q, k, v) = (
            rand(1, &[1, 2, 5, 4], f),
            rand(2, &[1, 2, 6, 4], f),
            rand(3, &[1, 2, 6, 3], f),
        );
        let e = sdpa(&q, &k, &rand(4, &[1, 2, 7, 3], f), 1.0, false)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sdpa") && e.contains("v [1, 2, 7, 3]") && e.contains("[B, H, Lk, Dv]"),
            "{e}"
        );
        let e = sdpa(&q, &rand(5, &[1, 2, 6, 5], f), &v, 1.0, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("k [1, 2, 6, 5]"), "{e}");
        let e = sdpa(&rand(6, &[2, 5, 4], f), &k, &v, 1.0, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("q [2, 5, 4]"), "{e}");
        let e = sdpa(&q, &k.to_dtype(DType::F64).unwrap(), &v, 1.0, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("f32 vs f64"), "{e}");
        let e = sdpa(
            &q,
            &rand(7, &[1, 2, 0, 4], f),
            &rand(8, &[1, 2, 0, 3], f),
            1.0,
            false,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("at least one key"), "{e}");
        let (o, lse) = sdpa_fwd(&q, &k, &v, 1.0, false).unwrap();
        let e = sdpa_backward(
            &q,
            &k,
            &v,
            &o,
            &lse.reshape(&[2, 5]).unwrap(),
            &o,
            1.0,
            false,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("sdpa_backward") && e.contains("lse [2, 5]"),
            "{e}"
        );
        let e = sdpa_backward(&q, &k, &v, &o, &lse, &rand(9, &[1, 2, 5, 4], f), 1.0, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("grad_out [1, 2, 5, 4]"), "{e}");
    }
}
