//! Group norm and layer norm (torch semantics: biased variance, per-channel / per-element affine),
//! each with a forward that also returns the saved statistics and a fused single-pass backward.
//!
//! Statistics are accumulated in f64 whatever the data type (two passes: mean, then the sum of
//! squared deviations, so there is no `E[x²] − E[x]²` cancellation). Work is split by (sample,
//! group) or by row, and every reduction runs in a fixed order, so results are bit-identical for
//! any thread count.

use crate::dtype::FloatElem;
use crate::ops::unary::float_compute;
use crate::{DType, Error, Result, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Gradients of a normalisation layer. `grad_weight` and `grad_bias` are always computed: the
/// per-channel sums they are made of are needed for `grad_input` anyway. Drop the ones you do not
/// need (e.g. `grad_weight` when the layer had no weight).
#[derive(Debug, Clone)]
pub struct NormGrads {
    pub grad_input: Tensor,
    /// Shape of the weight (`[C]` for group norm, the normalised shape for layer norm).
    pub grad_weight: Tensor,
    pub grad_bias: Tensor,
}

/// Lanes of the f64 accumulators: 32 independent sums (four AVX-512 registers) hide the add
/// latency (~8% faster backward than 16). Fixed, so the summation order never depends on the
/// SIMD width.
const LANES: usize = 32;

/// `Σ x` in f64 with a fixed order (lane-wise, then lanes folded in index order).
#[inline(always)]
fn sum_f64<T: FloatElem>(x: &[T]) -> f64 {
    let mut acc = [0f64; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for l in 0..LANES {
            acc[l] += c[l].as_f64();
        }
    }
    let mut s = 0.0;
    for (l, v) in it.remainder().iter().enumerate() {
        acc[l] += v.as_f64();
    }
    for a in acc {
        s += a;
    }
    s
}

/// `Σ (x − m)²` in f64.
#[inline(always)]
fn sum_sq_dev<T: FloatElem>(x: &[T], m: f64) -> f64 {
    let mut acc = [0f64; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for l in 0..LANES {
            let d = c[l].as_f64() - m;
            acc[l] += d * d;
        }
    }
    for (l, v) in it.remainder().iter().enumerate() {
        let d = v.as_f64() - m;
        acc[l] += d * d;
    }
    acc.iter().sum()
}

/// `(Σ dy, Σ dy·(x − m))` in f64. Centering with the saved mean (rather than `Σ dy·x − m Σ dy`)
/// avoids cancellation when |mean| ≫ std.
#[inline(always)]
fn sum_dy_dyx<T: FloatElem>(dy: &[T], x: &[T], m: f64) -> (f64, f64) {
    let mut a = [0f64; LANES];
    let mut b = [0f64; LANES];
    let mut ity = dy.chunks_exact(LANES);
    let mut itx = x.chunks_exact(LANES);
    for (cy, cx) in (&mut ity).zip(&mut itx) {
        for l in 0..LANES {
            let g = cy[l].as_f64();
            a[l] += g;
            b[l] += g * (cx[l].as_f64() - m);
        }
    }
    for (l, (g, x)) in ity.remainder().iter().zip(itx.remainder()).enumerate() {
        let g = g.as_f64();
        a[l] += g;
        b[l] += g * (x.as_f64() - m);
    }
    (a.iter().sum(), b.iter().sum())
}

/// `(Σ dy·w, Σ dy·w·(x − m))` in f64.
#[inline(always)]
fn sum_dyw_dywx<T: FloatElem>(dy: &[T], w: &[T], x: &[T], m: f64) -> (f64, f64) {
    let mut a = [0f64; LANES];
    let mut b = [0f64; LANES];
    let (mut ity, mut itw, mut itx) = (
        dy.chunks_exact(LANES),
        w.chunks_exact(LANES),
        x.chunks_exact(LANES),
    );
    for ((cy, cw), cx) in (&mut ity).zip(&mut itw).zip(&mut itx) {
        for l in 0..LANES {
            let g = cy[l].as_f64() * cw[l].as_f64();
            a[l] += g;
            b[l] += g * (cx[l].as_f64() - m);
        }
    }
    for (l, ((g, w), x)) in ity
        .remainder()
        .iter()
        .zip(itw.remainder())
        .zip(itx.remainder())
        .enumerate()
    {
        let g = g.as_f64() * w.as_f64();
        a[l] += g;
        b[l] += g * (x.as_f64() - m);
    }
    (a.iter().sum(), b.iter().sum())
}

/// Mean and `1/sqrt(var + eps)` of a block, biased variance (torch).
#[inline(always)]
fn moments<T: FloatElem>(x: &[T], eps: f64) -> (f64, f64) {
    let n = x.len().max(1) as f64;
    let mean = sum_f64(x) / n;
    let var = sum_sq_dev(x, mean) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

simd_kernel! {
    /// One (sample, group) block of group norm: `x`, `y` hold `w.len()` channels of `s` elements.
    /// Returns (mean, rstd).
    fn group_norm_block<T: FloatElem>(x: &[T], y: &mut [MaybeUninit<T>], s: usize, cpg: usize, w: Option<&[T]>, b: Option<&[T]>, eps: f64) -> (f64, f64) {
        let (mean, rstd) = moments(x, eps);
        for c in 0..cpg {
            // y = x·a + shift with a = rstd·w, shift = b − mean·a (torch's fused form).
            let a = rstd * w.map_or(1.0, |w| w[c].as_f64());
            let shift = b.map_or(0.0, |b| b[c].as_f64()) - mean * a;
            let (a, shift) = (T::cast_f64(a), T::cast_f64(shift));
            for (y, &x) in y[c * s..(c + 1) * s].iter_mut().zip(&x[c * s..(c + 1) * s]) {
                *y = MaybeUninit::new(x * a + shift);
            }
        }
        (mean, rstd)
    }
}

simd_kernel! {
    /// Backward of one (sample, group) block. With `g = dy·w` and `x̂ = (x − mean)·rstd` over the
    /// block's M elements: `dx = rstd·(g − mean(g) − x̂·mean(g·x̂))`. Writes the block's per-channel
    /// `Σ dy·x̂` and `Σ dy` into `dw`, `db`.
    fn group_norm_block_backward<T: FloatElem>(
        x: &[T], dy: &[T], dx: &mut [MaybeUninit<T>], s: usize, cpg: usize, w: Option<&[T]>, mean: f64, rstd: f64,
        dw: &mut [f64], db: &mut [f64],
    ) {
        let m = (cpg * s).max(1) as f64;
        let (mut sg, mut sgx) = (0.0, 0.0);
        for c in 0..cpg {
            let r = c * s..(c + 1) * s;
            let (sdy, sdyx) = sum_dy_dyx(&dy[r.clone()], &x[r], mean);
            db[c] = sdy;
            dw[c] = sdyx * rstd;
            let wc = w.map_or(1.0, |w| w[c].as_f64());
            sg += wc * sdy;
            sgx += wc * sdyx * rstd;
        }
        let (mg, mgx) = (sg / m, sgx / m);
        // dx = (rstd·w)·dy + (−rstd²·mean(g·x̂))·(x − mean) − rstd·mean(g)
        let bcoef = T::cast_f64(-rstd * rstd * mgx);
        let ccoef = T::cast_f64(-rstd * mg);
        let mt = T::cast_f64(mean);
        for c in 0..cpg {
            let a = T::cast_f64(rstd * w.map_or(1.0, |w| w[c].as_f64()));
            let r = c * s..(c + 1) * s;
            for ((dx, &g), &x) in dx[r.clone()].iter_mut().zip(&dy[r.clone()]).zip(&x[r]) {
                *dx = MaybeUninit::new(a * g + bcoef * (x - mt) + ccoef);
            }
        }
    }
}

simd_kernel! {
    /// One row of layer norm; returns (mean, rstd).
    fn layer_norm_row<T: FloatElem>(x: &[T], y: &mut [MaybeUninit<T>], w: Option<&[T]>, b: Option<&[T]>, eps: f64) -> (f64, f64) {
        let (mean, rstd) = moments(x, eps);
        let (mt, rt) = (T::cast_f64(mean), T::cast_f64(rstd));
        match (w, b) {
            (Some(w), Some(b)) => {
                for (((y, &x), &w), &b) in y.iter_mut().zip(x).zip(w).zip(b) {
                    *y = MaybeUninit::new((x - mt) * rt * w + b);
                }
            }
            (Some(w), None) => y.iter_mut().zip(x).zip(w).for_each(|((y, &x), &w)| *y = MaybeUninit::new((x - mt) * rt * w)),
            (None, Some(b)) => y.iter_mut().zip(x).zip(b).for_each(|((y, &x), &b)| *y = MaybeUninit::new((x - mt) * rt + b)),
            (None, None) => y.iter_mut().zip(x).for_each(|(y, &x)| *y = MaybeUninit::new((x - mt) * rt)),
        }
        (mean, rstd)
    }
}

simd_kernel! {
    /// Backward of one layer-norm row (the input gradient only; see `layer_norm_weight_grads`).
    fn layer_norm_row_backward<T: FloatElem>(x: &[T], dy: &[T], dx: &mut [MaybeUninit<T>], w: Option<&[T]>, mean: f64, rstd: f64) {
        let n = x.len().max(1) as f64;
        let (sg, sgx) = match w {
            Some(w) => sum_dyw_dywx(dy, w, x, mean),
            None => sum_dy_dyx(dy, x, mean),
        };
        let (mg, mgx) = (sg / n, sgx * rstd / n);
        let bcoef = T::cast_f64(-rstd * rstd * mgx);
        let ccoef = T::cast_f64(-rstd * mg);
        let (mt, rt) = (T::cast_f64(mean), T::cast_f64(rstd));
        match w {
            Some(w) => {
                for (((dx, &g), &x), &w) in dx.iter_mut().zip(dy).zip(x).zip(w) {
                    *dx = MaybeUninit::new(rt * w * g + bcoef * (x - mt) + ccoef);
                }
            }
            None => {
                for ((dx, &g), &x) in dx.iter_mut().zip(dy).zip(x) {
                    *dx = MaybeUninit::new(rt * g + bcoef * (x - mt) + ccoef);
                }
            }
        }
    }
}

simd_kernel! {
    /// `Σ_rows dy·x̂` and `Σ_rows dy` for the columns `c0..c0 + dw.len()`, rows in order (a fixed
    /// order per column, so no partial buffers and no thread-count dependence).
    fn layer_norm_weight_grads<T: FloatElem>(
        x: &[T], dy: &[T], len: usize, c0: usize, mean: &[f64], rstd: &[f64], dw: &mut [f64], db: &mut [f64],
    ) {
        let cols = dw.len();
        for (r, (&m, &rs)) in mean.iter().zip(rstd).enumerate() {
            let o = r * len + c0;
            for (((dw, db), &g), &x) in dw.iter_mut().zip(db.iter_mut()).zip(&dy[o..o + cols]).zip(&x[o..o + cols]) {
                let g = g.as_f64();
                *db += g;
                *dw += g * (x.as_f64() - m) * rs;
            }
        }
    }
}

/// A vector of `n` elements filled by `fill`, without the zero-fill pass of `vec![0; n]` (for a
/// memory-bound kernel that pass is a third of the traffic: an extra full write of the output).
///
/// # Safety
/// `fill` must write every element of the slice it is given.
unsafe fn vec_written_by<T: Copy>(n: usize, fill: impl FnOnce(&mut [MaybeUninit<T>])) -> Vec<T> {
    let mut v = Vec::with_capacity(n);
    fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: the caller guarantees all n elements were initialised; T: Copy has no drop glue.
    unsafe { v.set_len(n) };
    v
}

/// Columns per task of `layer_norm_weight_grads`: 64 f32 are four cache lines per row visit.
const WGRAD_COLS: usize = 64;

fn check_float_same(op: &'static str, x: &Tensor, other: &Tensor, what: &str) -> Result<()> {
    if other.dtype() != x.dtype() {
        return Err(Error::DType {
            op,
            dtype: other.dtype(),
            details: format!(" for {what} (input is {}; cast it first)", x.dtype()),
        });
    }
    if !other.device().same(x.device()) {
        return Err(Error::DeviceMismatch {
            op,
            lhs: x.device().to_string(),
            rhs: other.device().to_string(),
        });
    }
    Ok(())
}

fn check_affine(
    op: &'static str,
    x: &Tensor,
    p: Option<&Tensor>,
    what: &str,
    shape: &[usize],
) -> Result<()> {
    if let Some(p) = p {
        if p.shape() != shape {
            return Err(Error::shape(
                op,
                format!(
                    "{what} {:?} for input {:?}: expected {shape:?}",
                    p.shape(),
                    x.shape()
                ),
            ));
        }
        check_float_same(op, x, p, what)?;
    }
    Ok(())
}

/// Checks saved statistics (any float dtype) against the expected shape.
fn check_stats(op: &'static str, t: &Tensor, what: &str, shape: &[usize]) -> Result<()> {
    if t.shape() != shape {
        return Err(Error::shape(
            op,
            format!("{what} {:?}: expected {shape:?}", t.shape()),
        ));
    }
    if !t.dtype().is_float() {
        return Err(Error::DType {
            op,
            dtype: t.dtype(),
            details: format!(" for {what} (needs a float tensor)"),
        });
    }
    Ok(())
}

/// Contiguous compute-dtype copies (views when already so) of an optional affine parameter.
fn compute_param(op: &'static str, p: Option<&Tensor>) -> Result<Option<Tensor>> {
    p.map(|p| float_compute(op, p).map(|(t, _)| t))
        .transpose()?
        .map(|t| t.contiguous())
        .transpose()
}

impl Tensor {
    /// Group norm over `[N, C, *]` (any number of spatial dims, including none): channels are
    /// split into `groups` groups and each (sample, group) is normalised with its mean and biased
    /// variance, then scaled and shifted per channel (torch `F.group_norm`).
    pub fn group_norm(
        &self,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<Tensor> {
        Ok(self.group_norm_fwd(groups, weight, bias, eps)?.0)
    }

    /// [`Tensor::group_norm`] that also returns the statistics its backward needs:
    /// `(out, mean [N, G], rstd [N, G])`, with `rstd = 1/sqrt(var + eps)`. The statistics are in
    /// the compute dtype (f32 for half inputs) so the backward does not see them rounded to half.
    pub fn group_norm_fwd(
        &self,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let op = "group_norm";
        let (_, c, _) = group_norm_dims(op, self, groups)?;
        check_affine(op, self, weight, "weight", &[c])?;
        check_affine(op, self, bias, "bias", &[c])?;
        if !(eps >= 0.0 && eps.is_finite()) {
            return Err(Error::arg(op, format!("eps {eps} must be finite and ≥ 0")));
        }
        let operands: Vec<&Tensor> = [self].into_iter().chain(weight).chain(bias).collect();
        crate::backend::dispatch(op, &operands)?.group_norm(self, groups, weight, bias, eps)
    }

    /// Fused backward of [`Tensor::group_norm_fwd`] (`self` is the forward input `x`), one pass per
    /// (sample, group) block. `grad_weight` and `grad_bias` (shape `[C]`, dtype of `x`) are
    /// `Σ dy·x̂` and `Σ dy` over samples and spatial positions.
    pub fn group_norm_backward(
        &self,
        weight: Option<&Tensor>,
        mean: &Tensor,
        rstd: &Tensor,
        grad_out: &Tensor,
        groups: usize,
    ) -> Result<NormGrads> {
        let op = "group_norm_backward";
        let (n, c, _) = group_norm_dims(op, self, groups)?;
        check_affine(op, self, weight, "weight", &[c])?;
        if grad_out.shape() != self.shape() {
            return Err(Error::shape(
                op,
                format!(
                    "grad_out {:?} vs input {:?}",
                    grad_out.shape(),
                    self.shape()
                ),
            ));
        }
        check_float_same(op, self, grad_out, "grad_out")?;
        check_stats(op, mean, "mean", &[n, groups])?;
        check_stats(op, rstd, "rstd", &[n, groups])?;
        let operands: Vec<&Tensor> = [self, mean, rstd, grad_out]
            .into_iter()
            .chain(weight)
            .collect();
        crate::backend::dispatch(op, &operands)?
            .group_norm_backward(self, weight, mean, rstd, grad_out, groups)
    }

    /// Layer norm over the trailing dimensions whose sizes multiply to `normalized_len` (torch
    /// `F.layer_norm` with `normalized_shape` = those dims). `weight` and `bias` have the
    /// normalised shape (their shape must equal the trailing dims of the input).
    pub fn layer_norm(
        &self,
        normalized_len: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<Tensor> {
        Ok(self.layer_norm_fwd(normalized_len, weight, bias, eps)?.0)
    }

    /// [`Tensor::layer_norm`] that also returns `(mean, rstd)`, each with the leading
    /// (un-normalised) dims of the input, in the compute dtype.
    pub fn layer_norm_fwd(
        &self,
        normalized_len: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let op = "layer_norm";
        let lead = layer_norm_split(op, self, normalized_len)?;
        check_layer_norm_param(op, self, weight, "weight", normalized_len)?;
        check_layer_norm_param(op, self, bias, "bias", normalized_len)?;
        if !(eps >= 0.0 && eps.is_finite()) {
            return Err(Error::arg(op, format!("eps {eps} must be finite and ≥ 0")));
        }
        let operands: Vec<&Tensor> = [self].into_iter().chain(weight).chain(bias).collect();
        crate::backend::dispatch(op, &operands)?.layer_norm(
            self,
            normalized_len,
            &lead,
            weight,
            bias,
            eps,
        )
    }

    /// Fused backward of [`Tensor::layer_norm_fwd`] (`self` is the forward input): one pass over
    /// rows for the input gradient, one over column blocks for `grad_weight = Σ dy·x̂` and
    /// `grad_bias = Σ dy` (shape of the normalised dims, or `[normalized_len]` without a weight).
    pub fn layer_norm_backward(
        &self,
        weight: Option<&Tensor>,
        mean: &Tensor,
        rstd: &Tensor,
        grad_out: &Tensor,
        normalized_len: usize,
    ) -> Result<NormGrads> {
        let op = "layer_norm_backward";
        let lead = layer_norm_split(op, self, normalized_len)?;
        check_layer_norm_param(op, self, weight, "weight", normalized_len)?;
        if grad_out.shape() != self.shape() {
            return Err(Error::shape(
                op,
                format!(
                    "grad_out {:?} vs input {:?}",
                    grad_out.shape(),
                    self.shape()
                ),
            ));
        }
        check_float_same(op, self, grad_out, "grad_out")?;
        check_stats(op, mean, "mean", &lead)?;
        check_stats(op, rstd, "rstd", &lead)?;
        let param_shape = weight.map_or(vec![normalized_len], |w| w.shape().to_vec());
        let operands: Vec<&Tensor> = [self, mean, rstd, grad_out]
            .into_iter()
            .chain(weight)
            .collect();
        crate::backend::dispatch(op, &operands)?.layer_norm_backward(
            self,
            weight,
            mean,
            rstd,
            grad_out,
            normalized_len,
            &param_shape,
        )
    }
}

/// (N, C, spatial size) of a group-norm input, checking rank and divisibility.
fn group_norm_dims(op: &'static str, x: &Tensor, groups: usize) -> Result<(usize, usize, usize)> {
    if x.rank() < 2 {
        return Err(Error::shape(
            op,
            format!("input {:?}: expected [N, C, *]", x.shape()),
        ));
    }
    let (n, c) = (x.shape()[0], x.shape()[1]);
    if groups == 0 || c % groups != 0 {
        return Err(Error::arg(
            op,
            format!(
                "{c} channels of input {:?} are not divisible into {groups} groups",
                x.shape()
            ),
        ));
    }
    if !x.dtype().is_float() {
        return Err(Error::DType {
            op,
            dtype: x.dtype(),
            details: " (needs a float tensor)".into(),
        });
    }
    Ok((n, c, x.shape()[2..].iter().product()))
}

/// The leading (un-normalised) dims: the shortest suffix of the shape whose product is
/// `normalized_len` is normalised.
fn layer_norm_split(op: &'static str, x: &Tensor, len: usize) -> Result<Vec<usize>> {
    if !x.dtype().is_float() {
        return Err(Error::DType {
            op,
            dtype: x.dtype(),
            details: " (needs a float tensor)".into(),
        });
    }
    let shape = x.shape();
    let mut prod = 1usize;
    for k in (0..shape.len()).rev() {
        prod *= shape[k];
        if prod == len && len > 0 {
            return Ok(shape[..k].to_vec());
        }
        if prod > len {
            break;
        }
    }
    Err(Error::shape(
        op,
        format!(
            "normalized_len {len} is not the product of trailing dims of input {:?}",
            shape
        ),
    ))
}

fn check_layer_norm_param(
    op: &'static str,
    x: &Tensor,
    p: Option<&Tensor>,
    what: &str,
    len: usize,
) -> Result<()> {
    if let Some(p) = p {
        let r = p.rank();
        if p.numel() != len || r > x.rank() || p.shape() != &x.shape()[x.rank() - r..] {
            return Err(Error::shape(
                op,
                format!(
                    "{what} {:?} for input {:?}: expected the trailing dims with {len} elements",
                    p.shape(),
                    x.shape()
                ),
            ));
        }
        check_float_same(op, x, p, what)?;
    }
    Ok(())
}

/// The CPU kernel of [`Tensor::group_norm_fwd`].
pub(crate) fn group_norm_cpu(
    t: &Tensor,
    groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "group_norm";
    let (n, c, s) = group_norm_dims(op, t, groups)?;
    let (x, dt) = float_compute(op, t)?;
    let x = x.contiguous()?;
    let (w, b) = (compute_param(op, weight)?, compute_param(op, bias)?);
    fn run<T: FloatElem>(
        x: &Tensor,
        w: Option<&Tensor>,
        b: Option<&Tensor>,
        (n, c, s, g): (usize, usize, usize, usize),
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let op = "group_norm";
        let xs = x.cpu_data::<T>(op)?;
        let ws = w.map(|w| w.cpu_data::<T>(op)).transpose()?;
        let bs = b.map(|b| b.cpu_data::<T>(op)).transpose()?;
        let cpg = c / g;
        let blk = (cpg * s).max(1);
        let mut mean = vec![T::zero(); n * g];
        let mut rstd = vec![T::zero(); n * g];
        // SAFETY: the (sample, group) blocks partition y and each kernel call writes its
        // whole block (every channel's `s` elements); an empty y has nothing to write.
        let y = unsafe {
            vec_written_by(n * c * s, |y| {
                if y.is_empty() {
                    return;
                }
                y.par_chunks_mut(blk)
                    .zip(xs.par_chunks(blk))
                    .zip(mean.par_iter_mut().zip(rstd.par_iter_mut()))
                    .enumerate()
                    .for_each(|(ng, ((y, x), (m, r)))| {
                        let ch = (ng % g) * cpg..(ng % g + 1) * cpg;
                        let wg = ws.as_deref().map(|w| &w[ch.clone()]);
                        let bg = bs.as_deref().map(|b| &b[ch]);
                        let (mu, rs) = group_norm_block(x, y, s, cpg, wg, bg, eps);
                        (*m, *r) = (T::cast_f64(mu), T::cast_f64(rs));
                    });
            })
        };
        Ok((
            Tensor::from_vec(y, x.shape())?,
            Tensor::from_vec(mean, &[n, g])?,
            Tensor::from_vec(rstd, &[n, g])?,
        ))
    }
    let dims = (n, c, s, groups);
    let (y, mean, rstd) = match x.dtype() {
        DType::F32 => run::<f32>(&x, w.as_ref(), b.as_ref(), dims, eps)?,
        DType::F64 => run::<f64>(&x, w.as_ref(), b.as_ref(), dims, eps)?,
        d => return Err(Error::dtype(op, d)),
    };
    Ok((y.to_dtype(dt)?, mean, rstd))
}

/// The CPU kernel of [`Tensor::group_norm_backward`].
pub(crate) fn group_norm_backward_cpu(
    t: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
    groups: usize,
) -> Result<NormGrads> {
    let op = "group_norm_backward";
    let (n, c, s) = group_norm_dims(op, t, groups)?;
    let (mean, rstd) = (mean.to_vec_f64()?, rstd.to_vec_f64()?);
    let (x, dt) = float_compute(op, t)?;
    let x = x.contiguous()?;
    let dy = grad_out.to_dtype(x.dtype())?.contiguous()?;
    let w = compute_param(op, weight)?;
    fn run<T: FloatElem>(
        x: &Tensor,
        dy: &Tensor,
        w: Option<&Tensor>,
        mean: &[f64],
        rstd: &[f64],
        (n, c, s, g): (usize, usize, usize, usize),
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let op = "group_norm_backward";
        let (xs, dys) = (x.cpu_data::<T>(op)?, dy.cpu_data::<T>(op)?);
        let ws = w.map(|w| w.cpu_data::<T>(op)).transpose()?;
        let cpg = c / g;
        let blk = (cpg * s).max(1);
        // Per-(sample, channel) partial sums, reduced over samples in order below.
        let mut dw_part = vec![0f64; n * c];
        let mut db_part = vec![0f64; n * c];
        // SAFETY: as in the forward, the blocks partition dx and each call writes its block.
        let dx = unsafe {
            vec_written_by(n * c * s, |dx| {
                if dx.is_empty() {
                    return;
                }
                dx.par_chunks_mut(blk)
                    .zip(xs.par_chunks(blk).zip(dys.par_chunks(blk)))
                    .zip(dw_part.par_chunks_mut(cpg).zip(db_part.par_chunks_mut(cpg)))
                    .enumerate()
                    .for_each(|(ng, ((dx, (x, dy)), (dw, db)))| {
                        let ch = (ng % g) * cpg..(ng % g + 1) * cpg;
                        let wg = ws.as_deref().map(|w| &w[ch]);
                        group_norm_block_backward(
                            x, dy, dx, s, cpg, wg, mean[ng], rstd[ng], dw, db,
                        );
                    });
            })
        };
        let sum_over_n = |part: &[f64]| -> Vec<T> {
            (0..c)
                .map(|ch| T::cast_f64((0..n).map(|i| part[i * c + ch]).fold(0.0, |a, v| a + v)))
                .collect()
        };
        Ok((
            Tensor::from_vec(dx, x.shape())?,
            Tensor::from_vec(sum_over_n(&dw_part), &[c])?,
            Tensor::from_vec(sum_over_n(&db_part), &[c])?,
        ))
    }
    let dims = (n, c, s, groups);
    let (dx, dw, db) = match x.dtype() {
        DType::F32 => run::<f32>(&x, &dy, w.as_ref(), &mean, &rstd, dims)?,
        DType::F64 => run::<f64>(&x, &dy, w.as_ref(), &mean, &rstd, dims)?,
        d => return Err(Error::dtype(op, d)),
    };
    Ok(NormGrads {
        grad_input: dx.to_dtype(dt)?,
        grad_weight: dw.to_dtype(dt)?,
        grad_bias: db.to_dtype(dt)?,
    })
}

/// The CPU kernel of [`Tensor::layer_norm_fwd`].
pub(crate) fn layer_norm_cpu(
    t: &Tensor,
    normalized_len: usize,
    lead: &[usize],
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "layer_norm";
    let lead = lead.to_vec();
    let (x, dt) = float_compute(op, t)?;
    let x = x.contiguous()?;
    let (w, b) = (compute_param(op, weight)?, compute_param(op, bias)?);
    fn run<T: FloatElem>(
        x: &Tensor,
        w: Option<&Tensor>,
        b: Option<&Tensor>,
        len: usize,
        lead: &[usize],
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let op = "layer_norm";
        let xs = x.cpu_data::<T>(op)?;
        let ws = w.map(|w| w.cpu_data::<T>(op)).transpose()?;
        let bs = b.map(|b| b.cpu_data::<T>(op)).transpose()?;
        let rows = crate::layout::numel(lead);
        let mut mean = vec![T::zero(); rows];
        let mut rstd = vec![T::zero(); rows];
        // SAFETY: the rows partition y and each kernel call writes its whole row.
        let y = unsafe {
            vec_written_by(rows * len, |y| {
                if y.is_empty() {
                    return;
                }
                // Short rows are batched so each rayon task gets ~16k elements.
                let min_rows = (16384 / len).max(1);
                y.par_chunks_mut(len)
                    .zip(xs.par_chunks(len))
                    .zip(mean.par_iter_mut().zip(rstd.par_iter_mut()))
                    .with_min_len(min_rows)
                    .for_each(|((y, x), (m, r))| {
                        let (mu, rs) = layer_norm_row(x, y, ws.as_deref(), bs.as_deref(), eps);
                        (*m, *r) = (T::cast_f64(mu), T::cast_f64(rs));
                    });
            })
        };
        Ok((
            Tensor::from_vec(y, x.shape())?,
            Tensor::from_vec(mean, lead)?,
            Tensor::from_vec(rstd, lead)?,
        ))
    }
    let (y, mean, rstd) = match x.dtype() {
        DType::F32 => run::<f32>(&x, w.as_ref(), b.as_ref(), normalized_len, &lead, eps)?,
        DType::F64 => run::<f64>(&x, w.as_ref(), b.as_ref(), normalized_len, &lead, eps)?,
        d => return Err(Error::dtype(op, d)),
    };
    Ok((y.to_dtype(dt)?, mean, rstd))
}

/// The CPU kernel of [`Tensor::layer_norm_backward`].
pub(crate) fn layer_norm_backward_cpu(
    t: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
    normalized_len: usize,
    param_shape: &[usize],
) -> Result<NormGrads> {
    let op = "layer_norm_backward";
    let param_shape = param_shape.to_vec();
    let (mean, rstd) = (mean.to_vec_f64()?, rstd.to_vec_f64()?);
    let (x, dt) = float_compute(op, t)?;
    let x = x.contiguous()?;
    let dy = grad_out.to_dtype(x.dtype())?.contiguous()?;
    let w = compute_param(op, weight)?;
    fn run<T: FloatElem>(
        x: &Tensor,
        dy: &Tensor,
        w: Option<&Tensor>,
        mean: &[f64],
        rstd: &[f64],
        len: usize,
        pshape: &[usize],
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let op = "layer_norm_backward";
        let (xs, dys) = (x.cpu_data::<T>(op)?, dy.cpu_data::<T>(op)?);
        let ws = w.map(|w| w.cpu_data::<T>(op)).transpose()?;
        let rows = mean.len();
        let mut dw = vec![0f64; len];
        let mut db = vec![0f64; len];
        // SAFETY: the rows partition dx and each kernel call writes its whole row.
        let dx = unsafe {
            vec_written_by(rows * len, |dx| {
                if dx.is_empty() {
                    return;
                }
                let min_rows = (16384 / len).max(1);
                dx.par_chunks_mut(len)
                    .zip(xs.par_chunks(len).zip(dys.par_chunks(len)))
                    .zip(mean.par_iter().zip(rstd.par_iter()))
                    .with_min_len(min_rows)
                    .for_each(|((dx, (x, dy)), (&m, &r))| {
                        layer_norm_row_backward(x, dy, dx, ws.as_deref(), m, r)
                    });
            })
        };
        if rows * len > 0 {
            dw.par_chunks_mut(WGRAD_COLS)
                .zip(db.par_chunks_mut(WGRAD_COLS))
                .enumerate()
                .for_each(|(i, (dw, db))| {
                    layer_norm_weight_grads(&xs, &dys, len, i * WGRAD_COLS, mean, rstd, dw, db);
                });
        }
        let cast = |v: Vec<f64>| -> Vec<T> { v.into_iter().map(T::cast_f64).collect() };
        Ok((
            Tensor::from_vec(dx, x.shape())?,
            Tensor::from_vec(cast(dw), pshape)?,
            Tensor::from_vec(cast(db), pshape)?,
        ))
    }
    let (dx, dw, db) = match x.dtype() {
        DType::F32 => run::<f32>(
            &x,
            &dy,
            w.as_ref(),
            &mean,
            &rstd,
            normalized_len,
            &param_shape,
        )?,
        DType::F64 => run::<f64>(
            &x,
            &dy,
            w.as_ref(),
            &mean,
            &rstd,
            normalized_len,
            &param_shape,
        )?,
        d => return Err(Error::dtype(op, d)),
    };
    Ok(NormGrads {
        grad_input: dx.to_dtype(dt)?,
        grad_weight: dw.to_dtype(dt)?,
        grad_bias: db.to_dtype(dt)?,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Fails with the worst element's index and both values when `|got − want| > atol + rtol·|want|`.
    #[track_caller]
    pub(crate) fn assert_close(what: &str, got: &[f64], want: &[f64], rtol: f64, atol: f64) {
        assert_eq!(
            got.len(),
            want.len(),
            "{what}: length {} vs {}",
            got.len(),
            want.len()
        );
        let mut worst = (0usize, 0f64);
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let r = (g - w).abs() / (atol + rtol * w.abs());
            if r > worst.1 || r.is_nan() {
                worst = (i, if r.is_nan() { f64::INFINITY } else { r });
            }
        }
        let i = worst.0;
        assert!(
            worst.1 <= 1.0,
            "{what}: worst element {i}: got {} want {} (|diff| {:e}, {:.2}× tolerance)",
            got[i],
            want[i],
            (got[i] - want[i]).abs(),
            worst.1
        );
    }

    fn rand(seed: u64, shape: &[usize], dt: DType) -> Tensor {
        Tensor::randn(seed, 0.3, 1.2, shape, dt, &crate::Device::Cpu).unwrap()
    }

    /// Naive group norm over [n, c, s] in f64: per (sample, group) mean/biased var, then affine.
    fn group_norm_ref(
        x: &[f64],
        (n, c, s): (usize, usize, usize),
        g: usize,
        w: Option<&[f64]>,
        b: Option<&[f64]>,
        eps: f64,
    ) -> Vec<f64> {
        let cpg = c / g;
        let mut y = vec![0.0; x.len()];
        for i in 0..n {
            for gi in 0..g {
                let idx: Vec<usize> = (gi * cpg..(gi + 1) * cpg)
                    .flat_map(|ch| (0..s).map(move |p| (i * c + ch) * s + p))
                    .collect();
                let m = idx.iter().map(|&k| x[k]).sum::<f64>() / idx.len() as f64;
                let v = idx.iter().map(|&k| (x[k] - m).powi(2)).sum::<f64>() / idx.len() as f64;
                for &k in &idx {
                    let ch = (k / s) % c;
                    y[k] = (x[k] - m) / (v + eps).sqrt() * w.map_or(1.0, |w| w[ch])
                        + b.map_or(0.0, |b| b[ch]);
                }
            }
        }
        y
    }

    /// Naive layer norm over rows of `len` in f64.
    fn layer_norm_ref(
        x: &[f64],
        len: usize,
        w: Option<&[f64]>,
        b: Option<&[f64]>,
        eps: f64,
    ) -> Vec<f64> {
        let mut y = vec![0.0; x.len()];
        for (row, yr) in x.chunks(len).zip(y.chunks_mut(len)) {
            let m = row.iter().sum::<f64>() / len as f64;
            let v = row.iter().map(|x| (x - m).powi(2)).sum::<f64>() / len as f64;
            for j in 0..len {
                yr[j] = (row[j] - m) / (v + eps).sqrt() * w.map_or(1.0, |w| w[j])
                    + b.map_or(0.0, |b| b[j]);
            }
        }
        y
    }

    fn v64(t: &Tensor) -> Vec<f64> {
        t.to_vec_f64().unwrap()
    }

    #[test]
    fn group_norm_matches_naive_reference() {
        // A permuted (strided) input, spatial dims, affine; and a 2-D input without affine.
        for dt in [DType::F32, DType::F64] {
            let x = rand(1, &[2, 5, 3, 6], dt).permute(&[0, 3, 2, 1]).unwrap(); // [2, 6, 3, 5]
            let (w, b) = (rand(2, &[6], dt), rand(3, &[6], dt));
            let y = x.group_norm(3, Some(&w), Some(&b), 1e-5).unwrap();
            assert_eq!(y.shape(), &[2, 6, 3, 5]);
            let want = group_norm_ref(
                &v64(&x),
                (2, 6, 15),
                3,
                Some(&v64(&w)),
                Some(&v64(&b)),
                1e-5,
            );
            let tol = if dt == DType::F32 { 1e-5 } else { 1e-12 };
            assert_close(&format!("group_norm {dt}"), &v64(&y), &want, tol, tol);

            let x2 = rand(4, &[3, 4], dt);
            let (y2, mean, rstd) = x2.group_norm_fwd(2, None, None, 1e-3).unwrap();
            assert_eq!(
                (mean.shape(), rstd.shape()),
                (&[3usize, 2][..], &[3usize, 2][..])
            );
            assert_close(
                &format!("group_norm 2-D {dt}"),
                &v64(&y2),
                &group_norm_ref(&v64(&x2), (3, 4, 1), 2, None, None, 1e-3),
                tol,
                tol,
            );
        }
    }

    #[test]
    fn group_norm_statistics_are_accurate_for_large_offsets() {
        // mean ≫ std: the two-pass f64 statistics must not lose the variance.
        let x = Tensor::randn(
            9,
            1000.0,
            1e-2,
            &[1, 4, 256],
            DType::F32,
            &crate::Device::Cpu,
        )
        .unwrap();
        let (_, mean, rstd) = x.group_norm_fwd(1, None, None, 0.0).unwrap();
        let xs = v64(&x);
        let m = xs.iter().sum::<f64>() / xs.len() as f64;
        let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64;
        assert_close("mean", &v64(&mean), &[m], 1e-7, 0.0);
        assert_close("rstd", &v64(&rstd), &[1.0 / v.sqrt()], 1e-6, 0.0);
    }

    /// Central differences of `loss = Σ f(inputs)·u` with respect to every element of input `which`.
    fn finite_diff(
        inputs: &[Vec<f64>],
        which: usize,
        u: &[f64],
        f: &dyn Fn(&[Vec<f64>]) -> Vec<f64>,
    ) -> Vec<f64> {
        let h = 1e-6;
        (0..inputs[which].len())
            .map(|i| {
                let mut p = inputs.to_vec();
                p[which][i] += h;
                let lp: f64 = f(&p).iter().zip(u).map(|(a, b)| a * b).sum();
                p[which][i] -= 2.0 * h;
                let lm: f64 = f(&p).iter().zip(u).map(|(a, b)| a * b).sum();
                (lp - lm) / (2.0 * h)
            })
            .collect()
    }

    #[test]
    fn group_norm_backward_matches_finite_differences() {
        let (n, c, s, g) = (2, 4, 3, 2);
        let x = rand(10, &[n, c, s], DType::F64);
        let (w, b) = (rand(11, &[c], DType::F64), rand(12, &[c], DType::F64));
        let u = rand(13, &[n, c, s], DType::F64);
        let (_, mean, rstd) = x.group_norm_fwd(g, Some(&w), Some(&b), 1e-5).unwrap();
        let grads = x
            .group_norm_backward(Some(&w), &mean, &rstd, &u, g)
            .unwrap();
        let f =
            |p: &[Vec<f64>]| group_norm_ref(&p[0], (n, c, s), g, Some(&p[1]), Some(&p[2]), 1e-5);
        let inputs = vec![v64(&x), v64(&w), v64(&b)];
        let uv = v64(&u);
        for (i, (name, got)) in [
            ("dx", &grads.grad_input),
            ("dw", &grads.grad_weight),
            ("db", &grads.grad_bias),
        ]
        .into_iter()
        .enumerate()
        {
            assert_close(
                &format!("group_norm {name} vs finite differences"),
                &v64(got),
                &finite_diff(&inputs, i, &uv, &f),
                1e-6,
                1e-7,
            );
        }
    }

    /// Analytic group-norm backward from the definition, in f64, for moderate sizes.
    fn group_norm_backward_ref(
        x: &[f64],
        dy: &[f64],
        (n, c, s): (usize, usize, usize),
        g: usize,
        w: &[f64],
        eps: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let cpg = c / g;
        let (mut dx, mut dw, mut db) = (vec![0.0; x.len()], vec![0.0; c], vec![0.0; c]);
        for i in 0..n {
            for gi in 0..g {
                let idx: Vec<usize> = (gi * cpg..(gi + 1) * cpg)
                    .flat_map(|ch| (0..s).map(move |p| (i * c + ch) * s + p))
                    .collect();
                let mm = idx.len() as f64;
                let m = idx.iter().map(|&k| x[k]).sum::<f64>() / mm;
                let r =
                    1.0 / (idx.iter().map(|&k| (x[k] - m).powi(2)).sum::<f64>() / mm + eps).sqrt();
                let xh = |k: usize| (x[k] - m) * r;
                let gg = |k: usize| dy[k] * w[(k / s) % c];
                let sg: f64 = idx.iter().map(|&k| gg(k)).sum();
                let sgx: f64 = idx.iter().map(|&k| gg(k) * xh(k)).sum();
                for &k in &idx {
                    dx[k] = r * (gg(k) - sg / mm - xh(k) * sgx / mm);
                    dw[(k / s) % c] += dy[k] * xh(k);
                    db[(k / s) % c] += dy[k];
                }
            }
        }
        (dx, dw, db)
    }

    #[test]
    fn group_norm_backward_matches_analytic_reference() {
        let (n, c, s, g) = (3, 32, 50, 8);
        let x = rand(20, &[n, c, 5, 10], DType::F32);
        let w = rand(21, &[c], DType::F32);
        let dy = rand(22, &[n, c, 5, 10], DType::F32);
        let (_, mean, rstd) = x.group_norm_fwd(g, Some(&w), None, 1e-6).unwrap();
        let gr = x
            .group_norm_backward(Some(&w), &mean, &rstd, &dy, g)
            .unwrap();
        let (dx, dw, db) =
            group_norm_backward_ref(&v64(&x), &v64(&dy), (n, c, s), g, &v64(&w), 1e-6);
        assert_close("group_norm dx", &v64(&gr.grad_input), &dx, 1e-4, 1e-5);
        assert_close("group_norm dw", &v64(&gr.grad_weight), &dw, 1e-5, 1e-5);
        assert_close("group_norm db", &v64(&gr.grad_bias), &db, 1e-5, 1e-5);
        // No weight: the reference with w = 1.
        let (_, mean, rstd) = x.group_norm_fwd(g, None, None, 1e-6).unwrap();
        let gr = x.group_norm_backward(None, &mean, &rstd, &dy, g).unwrap();
        let (dx, _, _) =
            group_norm_backward_ref(&v64(&x), &v64(&dy), (n, c, s), g, &vec![1.0; c], 1e-6);
        assert_close(
            "group_norm dx (no weight)",
            &v64(&gr.grad_input),
            &dx,
            1e-4,
            1e-5,
        );
    }

    #[test]
    fn group_norm_half_computes_in_f32() {
        let x = rand(30, &[2, 8, 7], DType::F32);
        let w = rand(31, &[8], DType::F32);
        let want = x.group_norm(4, Some(&w), None, 1e-5).unwrap();
        let (xh, wh) = (
            x.to_dtype(DType::F16).unwrap(),
            w.to_dtype(DType::F16).unwrap(),
        );
        let (y, mean, _) = xh.group_norm_fwd(4, Some(&wh), None, 1e-5).unwrap();
        assert_eq!((y.dtype(), mean.dtype()), (DType::F16, DType::F32));
        assert_close("group_norm f16", &v64(&y), &v64(&want), 1e-2, 1e-2);
    }

    #[test]
    fn group_norm_rejects_bad_shapes() {
        let x = rand(40, &[2, 6, 4], DType::F32);
        let e = x.group_norm(4, None, None, 1e-5).unwrap_err().to_string();
        assert!(
            e.contains("group_norm") && e.contains("divisible") && e.contains("[2, 6, 4]"),
            "{e}"
        );
        let w = rand(41, &[5], DType::F32);
        let e = x
            .group_norm(3, Some(&w), None, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("weight [5]") && e.contains("[6]"), "{e}");
        let e = rand(42, &[6], DType::F32)
            .group_norm(3, None, None, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("[N, C, *]"), "{e}");
        let e = x
            .group_norm(3, Some(&rand(43, &[6], DType::F64)), None, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("f64") && e.contains("weight"), "{e}");
        let (_, m, r) = x.group_norm_fwd(3, None, None, 1e-5).unwrap();
        let e = x
            .group_norm_backward(None, &m, &r, &rand(44, &[2, 6, 5], DType::F32), 3)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("group_norm_backward") && e.contains("grad_out"),
            "{e}"
        );
        let e = x
            .group_norm_backward(None, &m, &r, &x, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("mean [2, 3]"), "{e}");
    }

    #[test]
    fn layer_norm_matches_naive_reference() {
        for dt in [DType::F32, DType::F64] {
            let tol = if dt == DType::F32 { 1e-5 } else { 1e-12 };
            // Normalise the last dim of a transposed view, with affine.
            let x = rand(50, &[3, 10, 4], dt).transpose(1, 2).unwrap(); // [3, 4, 10]
            let (w, b) = (rand(51, &[10], dt), rand(52, &[10], dt));
            let (y, mean, _) = x.layer_norm_fwd(10, Some(&w), Some(&b), 1e-5).unwrap();
            assert_eq!(mean.shape(), &[3, 4]);
            assert_close(
                &format!("layer_norm {dt}"),
                &v64(&y),
                &layer_norm_ref(&v64(&x), 10, Some(&v64(&w)), Some(&v64(&b)), 1e-5),
                tol,
                tol,
            );
            // Two normalised dims, weight of the normalised shape, no bias.
            let w2 = rand(53, &[4, 10], dt);
            let y2 = x.layer_norm(40, Some(&w2), None, 1e-5).unwrap();
            assert_close(
                &format!("layer_norm 2 dims {dt}"),
                &v64(&y2),
                &layer_norm_ref(&v64(&x), 40, Some(&v64(&w2)), None, 1e-5),
                tol,
                tol,
            );
        }
    }

    #[test]
    fn layer_norm_backward_matches_finite_differences() {
        let (rows, len) = (3, 5);
        let x = rand(60, &[rows, len], DType::F64);
        let (w, b) = (rand(61, &[len], DType::F64), rand(62, &[len], DType::F64));
        let u = rand(63, &[rows, len], DType::F64);
        let (_, mean, rstd) = x.layer_norm_fwd(len, Some(&w), Some(&b), 1e-5).unwrap();
        let grads = x
            .layer_norm_backward(Some(&w), &mean, &rstd, &u, len)
            .unwrap();
        let f = |p: &[Vec<f64>]| layer_norm_ref(&p[0], len, Some(&p[1]), Some(&p[2]), 1e-5);
        let inputs = vec![v64(&x), v64(&w), v64(&b)];
        let uv = v64(&u);
        for (i, (name, got)) in [
            ("dx", &grads.grad_input),
            ("dw", &grads.grad_weight),
            ("db", &grads.grad_bias),
        ]
        .into_iter()
        .enumerate()
        {
            assert_close(
                &format!("layer_norm {name} vs finite differences"),
                &v64(got),
                &finite_diff(&inputs, i, &uv, &f),
                1e-6,
                1e-7,
            );
        }
        // Without weight the input gradient is the w = 1 one.
        let (_, mean, rstd) = x.layer_norm_fwd(len, None, None, 1e-5).unwrap();
        let g0 = x.layer_norm_backward(None, &mean, &rstd, &u, len).unwrap();
        let f0 = |p: &[Vec<f64>]| layer_norm_ref(&p[0], len, None, None, 1e-5);
        assert_close(
            "layer_norm dx (no weight) vs finite differences",
            &v64(&g0.grad_input),
            &finite_diff(&inputs, 0, &uv, &f0),
            1e-6,
            1e-7,
        );
    }

    #[test]
    fn layer_norm_backward_matches_analytic_reference() {
        // 150 columns span several weight-gradient column blocks; f32 against the f64 definition.
        let (rows, len) = (70, 150);
        let x = rand(70, &[rows, len], DType::F32);
        let w = rand(71, &[len], DType::F32);
        let dy = rand(72, &[rows, len], DType::F32);
        let (_, mean, rstd) = x.layer_norm_fwd(len, Some(&w), None, 1e-5).unwrap();
        let gr = x
            .layer_norm_backward(Some(&w), &mean, &rstd, &dy, len)
            .unwrap();
        let (xs, dys, ws) = (v64(&x), v64(&dy), v64(&w));
        let (mut dx, mut dw, mut db) = (vec![0.0; rows * len], vec![0.0; len], vec![0.0; len]);
        for r in 0..rows {
            let row = &xs[r * len..(r + 1) * len];
            let m = row.iter().sum::<f64>() / len as f64;
            let rs =
                1.0 / (row.iter().map(|x| (x - m).powi(2)).sum::<f64>() / len as f64 + 1e-5).sqrt();
            let xh: Vec<f64> = row.iter().map(|x| (x - m) * rs).collect();
            let g: Vec<f64> = (0..len).map(|j| dys[r * len + j] * ws[j]).collect();
            let sg: f64 = g.iter().sum();
            let sgx: f64 = g.iter().zip(&xh).map(|(a, b)| a * b).sum();
            for j in 0..len {
                dx[r * len + j] = rs * (g[j] - sg / len as f64 - xh[j] * sgx / len as f64);
                dw[j] += dys[r * len + j] * xh[j];
                db[j] += dys[r * len + j];
            }
        }
        assert_close("layer_norm dx", &v64(&gr.grad_input), &dx, 1e-4, 1e-5);
        assert_close("layer_norm dw", &v64(&gr.grad_weight), &dw, 1e-5, 1e-5);
        assert_close("layer_norm db", &v64(&gr.grad_bias), &db, 1e-5, 1e-5);
    }

    #[test]
    fn layer_norm_rejects_bad_shapes() {
        let x = rand(80, &[2, 3, 4], DType::F32);
        let e = x.layer_norm(5, None, None, 1e-5).unwrap_err().to_string();
        assert!(
            e.contains("layer_norm") && e.contains("normalized_len 5") && e.contains("[2, 3, 4]"),
            "{e}"
        );
        let e = x
            .layer_norm(12, Some(&rand(81, &[12], DType::F32)), None, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("weight [12]"), "{e}");
        let e = x
            .layer_norm(4, None, Some(&rand(82, &[3], DType::F32)), 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("bias [3]"), "{e}");
    }
}
