//! Memory-efficient attention forward (shaders/attention.wgsl): tiled online softmax, the
//! device version of `crate::ops::attention::sdpa_fwd` (which validates the shapes). Half inputs
//! compute in f32; the log-sum-exp is f32. The backward (shaders/attention_bwd.wgsl) recomputes the
//! probabilities from that log-sum-exp.

use super::split::{outer_dim, outputs, split_rec, Join};
use super::{f32_compute, storage, tensor, u32_of};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::{ATTENTION, ATTENTION_BWD};
use crate::wgpu::WgpuDevice;
use crate::{DType, Result, Tensor};

/// Query rows per workgroup (`BQ` in attention.wgsl).
const BQ: usize = 16;
/// Largest value head dim: 16 invocations per row × 16 register columns each.
const MAX_DV: usize = 256;

/// `Attention` in attention.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionParams {
    b: u32,
    h: u32,
    lq: u32,
    lk: u32,
    d: u32,
    dv: u32,
    causal: u32,
    c2: f32,
    q_offset: u32,
    k_offset: u32,
    v_offset: u32,
    _pad: u32,
    q_strides: [u32; 4],
    k_strides: [u32; 4],
    v_strides: [u32; 4],
}

fn strides(op: &'static str, t: &Tensor) -> Result<([u32; 4], u32)> {
    u32_of(op, "storage extent", t.layout().storage_extent())?;
    let s = t.layout().strides();
    Ok((
        [s[0] as u32, s[1] as u32, s[2] as u32, s[3] as u32],
        t.layout().offset() as u32,
    ))
}

/// `(out [B, H, Lq, Dv], lse [B, H, Lq])` of `softmax(q·kᵀ·scale [+ causal mask])·v` for q
/// `[B, H, Lq, D]`, k `[B, H, Lk, D]`, v `[B, H, Lk, Dv]` (any strides).
pub fn sdpa_fwd(
    d: &WgpuDevice,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor)> {
    let (dim, ins) = heads_split(q, &[q, k, v]);
    let j = Join::Cat(dim.unwrap_or(0));
    let run = |whole: bool| {
        move |a: &[Tensor]| {
            let (o, lse) = match whole {
                true => sdpa_fwd_whole(d, &a[0], &a[1], &a[2], scale, causal)?,
                false => sdpa_fwd(d, &a[0], &a[1], &a[2], scale, causal)?,
            };
            Ok(vec![o, lse])
        }
    };
    let out = split_rec(d, "sdpa", &ins, &[j, j], &run(true), &run(false))?;
    let [o, lse] = outputs("sdpa", out)?;
    Ok((o, lse))
}

/// Where attention splits work past the binding limit: the batch or head dim of `q` (rows are
/// independent), along which every tensor of `ts` as long as `q` there is split (one of length 1,
/// broadcast, is passed whole).
fn heads_split<'a>(
    q: &Tensor,
    ts: &[&'a Tensor],
) -> (Option<usize>, Vec<(&'a Tensor, Option<usize>)>) {
    let dim = if q.rank() == 4 {
        outer_dim(q.shape(), &[2, 3])
    } else {
        None
    };
    let ins = ts
        .iter()
        .map(|t| {
            (
                *t,
                dim.filter(|&k| t.rank() > k && t.shape()[k] == q.shape()[k]),
            )
        })
        .collect();
    (dim, ins)
}

fn sdpa_fwd_whole(
    d: &WgpuDevice,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor)> {
    let op = "sdpa";
    for t in [q, k, v] {
        storage(d, t, op)?;
    }
    let (qc, dt) = f32_compute(op, q)?;
    let (kc, _) = f32_compute(op, k)?;
    let (vc, _) = f32_compute(op, v)?;
    let (b, h, lq, dh) = (q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]);
    let (lk, dv) = (k.shape()[2], v.shape()[3]);
    if dv > MAX_DV {
        return wide::forward(d, &qc, &kc, &vc, scale, causal, dt);
    }
    let out = d.alloc(op, b * h * lq * dv * 4)?;
    let lse = d.alloc(op, b * h * lq * 4)?;
    let groups = b * h * lq.div_ceil(BQ);
    if groups > 0 {
        let (q_strides, q_offset) = strides(op, &qc)?;
        let (k_strides, k_offset) = strides(op, &kc)?;
        let (v_strides, v_offset) = strides(op, &vc)?;
        u32_of(op, "output size", b * h * lq * dv)?;
        let p = AttentionParams {
            b: b as u32,
            h: h as u32,
            lq: lq as u32,
            lk: u32_of(op, "keys", lk)?,
            d: u32_of(op, "head dim", dh)?,
            dv: dv as u32,
            causal: causal as u32,
            c2: (scale * std::f64::consts::LOG2_E) as f32,
            q_offset,
            k_offset,
            v_offset,
            _pad: 0,
            q_strides,
            k_strides,
            v_strides,
        };
        d.dispatch(
            &ATTENTION,
            "sdpa_forward",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, storage(d, &qc, op)?.buffer()),
                Bind(2, storage(d, &kc, op)?.buffer()),
                Bind(3, storage(d, &vc, op)?.buffer()),
            ],
            &[Bind(4, &out), Bind(5, &lse)],
            d.grid(groups)?,
        )?;
    }
    Ok((
        tensor(d, out, DType::F32, &[b, h, lq, dv]).to_dtype(dt)?,
        tensor(d, lse, DType::F32, &[b, h, lq]),
    ))
}

/// `AttentionBwd` in attention_bwd.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionBwdParams {
    b: u32,
    h: u32,
    lq: u32,
    lk: u32,
    d: u32,
    dv: u32,
    causal: u32,
    c2: f32,
    scale: f32,
    q_offset: u32,
    k_offset: u32,
    v_offset: u32,
    g_offset: u32,
    o_offset: u32,
    l_offset: u32,
    _pad: u32,
    q_strides: [u32; 4],
    k_strides: [u32; 4],
    v_strides: [u32; 4],
    g_strides: [u32; 4],
    o_strides: [u32; 4],
}

/// Rows (queries for dQ, keys for dK/dV) per backward workgroup (`ROWS` in attention_bwd.wgsl).
const BWD_ROWS: usize = 16;

/// `(dq, dk, dv)` of [`sdpa_fwd`] from its inputs, output `out`, log-sum-exp `lse` and the output
/// gradient (shapes validated by `crate::ops::attention::sdpa_backward`). Three passes:
/// `D = rowsum(dO ∘ O)`, then dQ over query tiles and dK/dV over key tiles, each recomputing the
/// probabilities from `lse` (shaders/attention_bwd.wgsl). Deterministic: no atomics.
#[allow(clippy::too_many_arguments)]
pub fn sdpa_backward(
    d: &WgpuDevice,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    grad_out: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (dim, ins) = heads_split(q, &[q, k, v, out, lse, grad_out]);
    let j = Join::Cat(dim.unwrap_or(0));
    let run = |whole: bool| {
        move |a: &[Tensor]| {
            let f = if whole {
                sdpa_backward_whole
            } else {
                sdpa_backward
            };
            let (dq, dk, dv) = f(d, &a[0], &a[1], &a[2], &a[3], &a[4], &a[5], scale, causal)?;
            Ok(vec![dq, dk, dv])
        }
    };
    let r = split_rec(
        d,
        "sdpa_backward",
        &ins,
        &[j, j, j],
        &run(true),
        &run(false),
    )?;
    let [dq, dk, dv] = outputs("sdpa_backward", r)?;
    Ok((dq, dk, dv))
}

#[allow(clippy::too_many_arguments)]
fn sdpa_backward_whole(
    d: &WgpuDevice,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    out: &Tensor,
    lse: &Tensor,
    grad_out: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "sdpa_backward";
    for t in [q, k, v, out, lse, grad_out] {
        storage(d, t, op)?;
    }
    let (qc, dt) = f32_compute(op, q)?;
    let (kc, _) = f32_compute(op, k)?;
    let (vc, _) = f32_compute(op, v)?;
    let (oc, _) = f32_compute(op, out)?;
    let (gc, _) = f32_compute(op, grad_out)?;
    let lc = super::contiguous(d, &f32_compute(op, lse)?.0)?;
    let (b, h, lq, dh) = (q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]);
    let (lk, dv) = (k.shape()[2], v.shape()[3]);
    if dh > MAX_DV || dv > MAX_DV {
        return wide::backward(d, &qc, &kc, &vc, &oc, &lc, &gc, scale, causal, dt);
    }
    let dq = d.alloc(op, b * h * lq * dh * 4)?;
    let dk = d.alloc(op, b * h * lk * dh * 4)?;
    let dvb = d.alloc(op, b * h * lk * dv * 4)?;
    let rows = b * h * lq;
    if rows > 0 {
        let (q_strides, q_offset) = strides(op, &qc)?;
        let (k_strides, k_offset) = strides(op, &kc)?;
        let (v_strides, v_offset) = strides(op, &vc)?;
        let (g_strides, g_offset) = strides(op, &gc)?;
        let (o_strides, o_offset) = strides(op, &oc)?;
        u32_of(op, "gradient size", b * h * lk.max(lq) * dh.max(dv))?;
        let p = AttentionBwdParams {
            b: b as u32,
            h: h as u32,
            lq: lq as u32,
            lk: u32_of(op, "keys", lk)?,
            d: dh as u32,
            dv: dv as u32,
            causal: causal as u32,
            c2: (scale * std::f64::consts::LOG2_E) as f32,
            scale: scale as f32,
            q_offset,
            k_offset,
            v_offset,
            g_offset,
            o_offset,
            l_offset: u32_of(op, "offset", lc.layout().offset())?,
            _pad: 0,
            q_strides,
            k_strides,
            v_strides,
            g_strides,
            o_strides,
        };
        let params = bytemuck::bytes_of(&p);
        let delta = d.alloc(op, rows * 4)?;
        let (sq, sk, sv) = (
            storage(d, &qc, op)?.buffer(),
            storage(d, &kc, op)?.buffer(),
            storage(d, &vc, op)?.buffer(),
        );
        let (sg, so, sl) = (
            storage(d, &gc, op)?.buffer(),
            storage(d, &oc, op)?.buffer(),
            storage(d, &lc, op)?.buffer(),
        );
        d.dispatch(
            &ATTENTION_BWD,
            "sdpa_backward_delta",
            params,
            &[Bind(4, sg), Bind(7, so)],
            &[Bind(8, &delta)],
            d.grid(rows.div_ceil(super::ELEM_WG))?,
        )?;
        let reads = [
            Bind(1, sq),
            Bind(2, sk),
            Bind(3, sv),
            Bind(4, sg),
            Bind(5, sl),
            Bind(6, &delta),
        ];
        d.dispatch(
            &ATTENTION_BWD,
            "sdpa_backward_dq",
            params,
            &reads,
            &[Bind(9, &dq)],
            d.grid(b * h * lq.div_ceil(BWD_ROWS))?,
        )?;
        d.dispatch(
            &ATTENTION_BWD,
            "sdpa_backward_dkdv",
            params,
            &reads,
            &[Bind(10, &dk), Bind(11, &dvb)],
            d.grid(b * h * lk.div_ceil(BWD_ROWS))?,
        )?;
    }
    Ok((
        tensor(d, dq, DType::F32, &[b, h, lq, dh]).to_dtype(dt)?,
        tensor(d, dk, DType::F32, &[b, h, lk, dh]).to_dtype(dt)?,
        tensor(d, dvb, DType::F32, &[b, h, lk, dv]).to_dtype(dt)?,
    ))
}

/// Heads wider than the kernels take (`> MAX_DV`, e.g. the SD VAE's one 512-channel head): the
/// attention composed of the device's batched matmul, log-sum-exp and elementwise kernels, with
/// the `[B, H, Lq, Lk]` scores materialised (these heads come with few tokens). The same results
/// and log-sum-exp as the fused kernels, within float rounding.
mod wide {
    use super::*;

    /// `S = q·kᵀ·scale` (`-inf` above the causal diagonal), f32 `[B, H, Lq, Lk]`.
    fn scores(d: &WgpuDevice, q: &Tensor, k: &Tensor, scale: f64, causal: bool) -> Result<Tensor> {
        let s = q.matmul(&k.transpose(2, 3)?)?.affine(scale, 0.0)?;
        if !causal {
            return Ok(s);
        }
        let (lq, lk) = (s.shape()[2], s.shape()[3]);
        let mask: Vec<f32> = (0..lq * lk)
            .map(|i| {
                if i % lk > i / lk {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let mask =
            Tensor::from_vec(mask, &[1, 1, lq, lk])?.to_device(&crate::Device::Wgpu(d.clone()))?;
        s.broadcast_add(&mask)
    }

    /// `(softmax(S)·v, logsumexp(S))`, the output in `dt`.
    pub(super) fn forward(
        d: &WgpuDevice,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        scale: f64,
        causal: bool,
        dt: DType,
    ) -> Result<(Tensor, Tensor)> {
        let s = scores(d, q, k, scale, causal)?;
        let lse = s.logsumexp(&[3], true)?;
        let p = s.broadcast_sub(&lse)?.exp()?;
        let o = p.matmul(v)?;
        let lse = lse.reshape(&lse.shape()[..3])?;
        Ok((o.to_dtype(dt)?, lse))
    }

    /// `(dq, dk, dv)`: `P = exp(S − lse)`, `dV = Pᵀ·dO`, `dS = P ∘ (dO·vᵀ − rowsum(dO ∘ O))`,
    /// `dQ = dS·k·scale`, `dK = dSᵀ·q·scale`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn backward(
        d: &WgpuDevice,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        out: &Tensor,
        lse: &Tensor,
        grad_out: &Tensor,
        scale: f64,
        causal: bool,
        dt: DType,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let s = scores(d, q, k, scale, causal)?;
        let p = s.broadcast_sub(&lse.unsqueeze(3)?)?.exp()?;
        let dv = p.transpose(2, 3)?.matmul(grad_out)?;
        let dp = grad_out.matmul(&v.transpose(2, 3)?)?;
        let delta = grad_out.mul(out)?.sum(&[3], true)?;
        let ds = p.mul(&dp.broadcast_sub(&delta)?)?;
        let dq = ds.matmul(k)?.affine(scale, 0.0)?;
        let dk = ds.transpose(2, 3)?.matmul(q)?.affine(scale, 0.0)?;
        Ok((dq.to_dtype(dt)?, dk.to_dtype(dt)?, dv.to_dtype(dt)?))
    }
}
