//! Group norm and layer norm with their fused backward (shaders/norm.wgsl). Shapes, dtypes and
//! devices are validated by the device-generic ops in `crate::ops::norm`; this file only lays out
//! the blocks. Half inputs compute in f32; the statistics are f32 (as the CPU's for half inputs).

use super::reduce::lanes;
use super::split::{outer_dim, outputs, split1, split_rec, Join};
use super::{contiguous, f32_compute, storage, tensor, u32_of};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::NORM;
use crate::wgpu::WgpuDevice;
use crate::{DType, NormGrads, Result, Tensor};

/// `Norm` in norm.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NormParams {
    blocks: u32,
    len: u32,
    inner: u32,
    groups: u32,
    cpg: u32,
    flags: u32,
    eps: f32,
    lanes: u32,
    x_offset: u32,
    g_offset: u32,
    w_offset: u32,
    b_offset: u32,
    chunk: u32,
    channels: u32,
    m_offset: u32,
    r_offset: u32,
}

const WG: usize = 256;

/// Rows per invocation of the layer-norm column sums: enough work per invocation, and enough
/// (chunk, column) pairs to fill a GPU for the usual few thousand rows.
const COLUMN_CHUNK: usize = 64;

/// How elements map to blocks and parameters: `blocks` blocks of `len`; group norm has `inner` = S
/// elements per channel, `groups` groups of `cpg` channels; layer norm has `inner` = 0.
#[derive(Clone, Copy)]
struct Blocks {
    blocks: usize,
    len: usize,
    inner: usize,
    groups: usize,
    cpg: usize,
}

impl Blocks {
    fn params(&self, op: &'static str, lanes_for: usize) -> Result<NormParams> {
        Ok(NormParams {
            blocks: u32_of(op, "blocks", self.blocks)?,
            len: u32_of(op, "block length", self.len)?,
            inner: u32_of(op, "spatial size", self.inner)?,
            groups: self.groups as u32,
            cpg: self.cpg as u32,
            lanes: lanes(lanes_for) as u32,
            ..bytemuck::Zeroable::zeroed()
        })
    }
}

/// A float tensor as contiguous f32 on `d` (its dtype is checked by the caller).
fn f32_contiguous(d: &WgpuDevice, t: &Tensor, op: &'static str) -> Result<Tensor> {
    storage(d, t, op)?;
    contiguous(d, &f32_compute(op, t)?.0)
}

fn offset(op: &'static str, t: &Tensor) -> Result<u32> {
    u32_of(op, "offset", t.layout().offset())
}

fn grid_for(d: &WgpuDevice, count: usize, lanes_for: usize) -> Result<[u32; 3]> {
    d.grid(count.div_ceil(WG / lanes(lanes_for)))
}

#[allow(clippy::too_many_arguments)]
fn forward(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    geo: Blocks,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
    stats_shape: &[usize],
) -> Result<(Tensor, Tensor, Tensor)> {
    let dt = x.dtype();
    let xc = f32_contiguous(d, x, op)?;
    let w = weight.map(|w| f32_contiguous(d, w, op)).transpose()?;
    let b = bias.map(|b| f32_contiguous(d, b, op)).transpose()?;
    let n = xc.numel();
    let out = d.alloc(op, n * 4)?;
    let mean = d.alloc(op, geo.blocks * 4)?;
    let rstd = d.alloc(op, geo.blocks * 4)?;
    if geo.blocks > 0 {
        let mut p = geo.params(op, geo.len)?;
        p.eps = eps as f32;
        p.x_offset = offset(op, &xc)?;
        let sx = storage(d, &xc, op)?;
        // A missing parameter binds x in its slot (never read: the flag is clear).
        let mut sw = sx;
        let mut sb = sx;
        if let Some(w) = &w {
            p.flags |= 1;
            p.w_offset = offset(op, w)?;
            sw = storage(d, w, op)?;
        }
        if let Some(b) = &b {
            p.flags |= 2;
            p.b_offset = offset(op, b)?;
            sb = storage(d, b, op)?;
        }
        d.dispatch(
            &NORM,
            "norm_forward",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, sx.buffer()),
                Bind(3, sw.buffer()),
                Bind(4, sb.buffer()),
            ],
            &[Bind(7, &out), Bind(8, &mean), Bind(9, &rstd)],
            grid_for(d, geo.blocks, geo.len)?,
        )?;
    }
    Ok((
        tensor(d, out, DType::F32, x.shape()).to_dtype(dt)?,
        tensor(d, mean, DType::F32, stats_shape),
        tensor(d, rstd, DType::F32, stats_shape),
    ))
}

/// Inputs of a backward pass as contiguous f32: (x, dy, weight, mean, rstd).
type BackwardInputs = (Tensor, Tensor, Option<Tensor>, Tensor, Tensor);

fn backward_inputs(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
) -> Result<BackwardInputs> {
    Ok((
        f32_contiguous(d, x, op)?,
        f32_contiguous(d, grad_out, op)?,
        weight.map(|w| f32_contiguous(d, w, op)).transpose()?,
        f32_contiguous(d, mean, op)?,
        f32_contiguous(d, rstd, op)?,
    ))
}

/// The input gradient [x's shape] of either norm.
fn grad_input(
    d: &WgpuDevice,
    op: &'static str,
    geo: Blocks,
    (x, dy, w, mean, rstd): &BackwardInputs,
) -> Result<Tensor> {
    let out = d.alloc(op, x.numel() * 4)?;
    if geo.blocks > 0 {
        let mut p = geo.params(op, geo.len)?;
        p.x_offset = offset(op, x)?;
        p.g_offset = offset(op, dy)?;
        let sx = storage(d, x, op)?;
        let mut sw = sx;
        if let Some(w) = w {
            p.flags |= 1;
            p.w_offset = offset(op, w)?;
            sw = storage(d, w, op)?;
        }
        p.m_offset = offset(op, mean)?;
        p.r_offset = offset(op, rstd)?;
        d.dispatch(
            &NORM,
            "norm_backward",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, sx.buffer()),
                Bind(2, storage(d, dy, op)?.buffer()),
                Bind(3, sw.buffer()),
                Bind(5, storage(d, mean, op)?.buffer()),
                Bind(6, storage(d, rstd, op)?.buffer()),
            ],
            &[Bind(7, &out)],
            grid_for(d, geo.blocks, geo.len)?,
        )?;
    }
    Ok(tensor(d, out, DType::F32, x.shape()))
}

/// `x` split along `k`, then the optional weight and bias passed whole (see [`affine_of`]).
fn norm_inputs<'a>(
    x: &'a Tensor,
    k: Option<usize>,
    weight: Option<&'a Tensor>,
    bias: Option<&'a Tensor>,
) -> Vec<(&'a Tensor, Option<usize>)> {
    let mut ins = vec![(x, k)];
    ins.extend(weight.map(|w| (w, None)));
    ins.extend(bias.map(|b| (b, None)));
    ins
}

/// The weight and bias among a chunk's inputs laid out by [`norm_inputs`] (from `at`).
fn affine_of(a: &[Tensor], at: usize, w: bool, b: bool) -> (Option<&Tensor>, Option<&Tensor>) {
    (w.then(|| &a[at]), b.then(|| &a[at + w as usize]))
}

/// Runs a norm forward (three outputs, all split along `k`) through [`split_rec`]; `f` takes the
/// inputs and whether it runs the direct path (else a chunk's).
fn split_forward(
    d: &WgpuDevice,
    op: &'static str,
    ins: &[(&Tensor, Option<usize>)],
    k: Option<usize>,
    f: impl Fn(&[Tensor], bool) -> Result<(Tensor, Tensor, Tensor)>,
) -> Result<(Tensor, Tensor, Tensor)> {
    let j = Join::Cat(k.unwrap_or(0));
    let run = |direct: bool| {
        let f = &f;
        move |a: &[Tensor]| {
            let (y, m, r) = f(a, direct)?;
            Ok(vec![y, m, r])
        }
    };
    let out = split_rec(d, op, ins, &[j, j, j], &run(true), &run(false))?;
    let [y, m, r] = outputs(op, out)?;
    Ok((y, m, r))
}

/// Runs a norm backward (input gradient split along `k`, parameter gradients summed) through
/// [`split_rec`]; `f` as for [`split_forward`].
fn split_backward(
    d: &WgpuDevice,
    op: &'static str,
    ins: &[(&Tensor, Option<usize>)],
    k: Option<usize>,
    f: impl Fn(&[Tensor], bool) -> Result<NormGrads>,
) -> Result<NormGrads> {
    let joins = [Join::Cat(k.unwrap_or(0)), Join::Sum, Join::Sum];
    let run = |direct: bool| {
        let f = &f;
        move |a: &[Tensor]| {
            let g = f(a, direct)?;
            Ok(vec![g.grad_input, g.grad_weight, g.grad_bias])
        }
    };
    let out = split_rec(d, op, ins, &joins, &run(true), &run(false))?;
    let [grad_input, grad_weight, grad_bias] = outputs(op, out)?;
    Ok(NormGrads {
        grad_input,
        grad_weight,
        grad_bias,
    })
}

/// Group norm over `[N, C, *]` (see `Tensor::group_norm_fwd`): `(out, mean [N, G], rstd [N, G])`.
/// Past the binding limit, samples are normalised in chunks.
pub fn group_norm(
    d: &WgpuDevice,
    x: &Tensor,
    groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    if let Some(xr) = by_groups(d, x, groups)? {
        return group_norm_by_groups(d, x, &xr, weight, bias, eps);
    }
    let k = (x.shape()[0] > 1).then_some(0);
    let ins = norm_inputs(x, k, weight, bias);
    let (hw, hb) = (weight.is_some(), bias.is_some());
    split_forward(d, "group_norm", &ins, k, |a, _| {
        let (w, b) = affine_of(a, 1, hw, hb);
        group_norm_whole(d, &a[0], groups, w, b, eps)
    })
}

/// When one sample of `x` [N, C, *] is past the binding limit and there are several groups: `x` in
/// f32 as `[N, G, C/G·S]`, each group one "channel", so that groups can be normalised in chunks
/// (the per-channel affine is then applied, and differentiated, by elementwise ops).
fn by_groups(d: &WgpuDevice, x: &Tensor, groups: usize) -> Result<Option<Tensor>> {
    let s = x.shape();
    if s.len() < 2 || groups < 2 || s[0] == 0 || s[1] % groups != 0 {
        return Ok(None);
    }
    let per_sample = (x.numel() / s[0] * x.dtype().size_in_bytes()) as u64;
    if per_sample <= d.binding_limit() {
        return Ok(None);
    }
    let xf = f32_compute("group_norm", x)?.0;
    Ok(Some(xf.reshape(&[
        s[0],
        groups,
        x.numel() / s[0] / groups,
    ])?))
}

/// `w` (per channel, `[C]`) shaped to broadcast against `x` [N, C, *], in f32.
fn per_channel(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let mut shape = vec![1; x.rank()];
    shape[1] = x.shape()[1];
    f32_compute("group_norm", w)?.0.reshape(&shape)
}

/// The axes a per-channel parameter gradient sums over: all but the channels.
fn all_but_channels(x: &Tensor) -> Vec<usize> {
    (0..x.rank()).filter(|&a| a != 1).collect()
}

fn group_norm_by_groups(
    d: &WgpuDevice,
    x: &Tensor,
    xr: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (y, mean, rstd) = split_forward(d, "group_norm", &[(xr, Some(1))], Some(1), |a, _| {
        group_norm_whole(d, &a[0], a[0].shape()[1], None, None, eps)
    })?;
    let mut y = y.reshape(x.shape())?;
    if let Some(w) = weight {
        y = y.broadcast_mul(&per_channel(x, w)?)?;
    }
    if let Some(b) = bias {
        y = y.broadcast_add(&per_channel(x, b)?)?;
    }
    Ok((y.to_dtype(x.dtype())?, mean, rstd))
}

fn group_norm_whole(
    d: &WgpuDevice,
    x: &Tensor,
    groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let geo = group_geometry(x, groups);
    let n = x.shape()[0];
    forward(d, "group_norm", x, geo, weight, bias, eps, &[n, groups])
}

fn group_geometry(x: &Tensor, groups: usize) -> Blocks {
    let (n, c) = (x.shape()[0], x.shape()[1]);
    let s: usize = x.shape()[2..].iter().product();
    let cpg = c / groups;
    Blocks {
        blocks: n * groups,
        len: cpg * s,
        // A group norm without spatial dims has one element per channel.
        inner: s.max(1),
        groups,
        cpg,
    }
}

/// Fused backward of `group_norm` (see `Tensor::group_norm_backward`).
pub fn group_norm_backward(
    d: &WgpuDevice,
    x: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
    groups: usize,
) -> Result<NormGrads> {
    if let Some(xr) = by_groups(d, x, groups)? {
        return group_norm_backward_by_groups(d, x, &xr, weight, mean, rstd, grad_out);
    }
    let k = (x.shape()[0] > 1 && mean.rank() == 2 && rstd.rank() == 2).then_some(0);
    let mut ins = vec![(x, k), (mean, k), (rstd, k), (grad_out, k)];
    ins.extend(weight.map(|w| (w, None)));
    let hw = weight.is_some();
    split_backward(d, "group_norm_backward", &ins, k, |a, _| {
        let (w, _) = affine_of(a, 4, hw, false);
        group_norm_backward_whole(d, &a[0], w, &a[1], &a[2], &a[3], groups)
    })
}

/// The backward of [`group_norm_by_groups`]: the input gradient of the normalisation in chunks of
/// groups (from the output gradient times the weight), the weight and bias gradients as sums of
/// `grad · x̂` and `grad` over all but the channels.
fn group_norm_backward_by_groups(
    d: &WgpuDevice,
    x: &Tensor,
    xr: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
) -> Result<NormGrads> {
    let op = "group_norm_backward";
    let dt = x.dtype();
    let g = f32_compute(op, grad_out)?.0;
    let (mean, rstd) = (f32_compute(op, mean)?.0, f32_compute(op, rstd)?.0);
    let g_hat = match weight {
        Some(w) => g.broadcast_mul(&per_channel(x, w)?)?,
        None => g.clone(),
    };
    let g_hat = g_hat.reshape(xr.shape())?;
    let ins = [
        (xr, Some(1)),
        (&mean, Some(1)),
        (&rstd, Some(1)),
        (&g_hat, Some(1)),
    ];
    let dx = split1(d, op, &ins, Join::Cat(1), |a| {
        let groups = a[0].shape()[1];
        Ok(group_norm_backward_whole(d, &a[0], None, &a[1], &a[2], &a[3], groups)?.grad_input)
    })?;
    let stat = |t: &Tensor| t.reshape(&[mean.shape()[0], mean.shape()[1], 1]);
    let x_hat = xr
        .broadcast_sub(&stat(&mean)?)?
        .broadcast_mul(&stat(&rstd)?)?
        .reshape(x.shape())?;
    let axes = all_but_channels(x);
    Ok(NormGrads {
        grad_input: dx.reshape(x.shape())?.to_dtype(dt)?,
        grad_weight: g.mul(&x_hat)?.sum(&axes, false)?.to_dtype(dt)?,
        grad_bias: g.sum(&axes, false)?.to_dtype(dt)?,
    })
}

fn group_norm_backward_whole(
    d: &WgpuDevice,
    x: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
    groups: usize,
) -> Result<NormGrads> {
    let op = "group_norm_backward";
    let dt = x.dtype();
    let geo = group_geometry(x, groups);
    let inputs = backward_inputs(d, op, x, weight, mean, rstd, grad_out)?;
    let dx = grad_input(d, op, geo, &inputs)?;
    let (xc, dy, _, mean, rstd) = &inputs;
    let (n, c) = (x.shape()[0], x.shape()[1]);
    let s: usize = x.shape()[2..].iter().product();
    // Per-(sample, channel) sums, then the sum over samples.
    let dw = d.alloc(op, n * c * 4)?;
    let db = d.alloc(op, n * c * 4)?;
    if n * c > 0 && s > 0 {
        let mut p = geo.params(op, s)?;
        p.inner = s as u32;
        p.channels = c as u32;
        p.x_offset = offset(op, xc)?;
        p.g_offset = offset(op, dy)?;
        p.m_offset = offset(op, mean)?;
        p.r_offset = offset(op, rstd)?;
        d.dispatch(
            &NORM,
            "group_norm_channel_sums",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, storage(d, xc, op)?.buffer()),
                Bind(2, storage(d, dy, op)?.buffer()),
                Bind(5, storage(d, mean, op)?.buffer()),
                Bind(6, storage(d, rstd, op)?.buffer()),
            ],
            &[Bind(10, &dw), Bind(11, &db)],
            grid_for(d, n * c, s)?,
        )?;
    }
    let sum_n =
        |b: crate::wgpu::device::DeviceBuffer| tensor(d, b, DType::F32, &[n, c]).sum(&[0], false);
    Ok(NormGrads {
        grad_input: dx.to_dtype(dt)?,
        grad_weight: sum_n(dw)?.to_dtype(dt)?,
        grad_bias: sum_n(db)?.to_dtype(dt)?,
    })
}

fn layer_geometry(x: &Tensor, len: usize) -> Blocks {
    Blocks {
        blocks: x.numel() / len,
        len,
        inner: 0,
        groups: 1,
        cpg: 1,
    }
}

/// Layer norm over the trailing `len` elements (see `Tensor::layer_norm_fwd`); `lead` is the
/// shape of the statistics.
pub fn layer_norm(
    d: &WgpuDevice,
    x: &Tensor,
    len: usize,
    lead: &[usize],
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let normalised: Vec<usize> = (lead.len()..x.rank()).collect();
    let k = outer_dim(x.shape(), &normalised);
    let ins = norm_inputs(x, k, weight, bias);
    let (hw, hb) = (weight.is_some(), bias.is_some());
    split_forward(d, "layer_norm", &ins, k, |a, direct| {
        let (w, b) = affine_of(a, 1, hw, hb);
        let lead = &a[0].shape()[..lead.len()];
        match direct {
            true => layer_norm_whole(d, &a[0], len, lead, w, b, eps),
            false => layer_norm(d, &a[0], len, lead, w, b, eps),
        }
    })
}

fn layer_norm_whole(
    d: &WgpuDevice,
    x: &Tensor,
    len: usize,
    lead: &[usize],
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    forward(
        d,
        "layer_norm",
        x,
        layer_geometry(x, len),
        weight,
        bias,
        eps,
        lead,
    )
}

/// Fused backward of `layer_norm` (see `Tensor::layer_norm_backward`); the weight gradients have
/// `param_shape`.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_backward(
    d: &WgpuDevice,
    x: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
    len: usize,
    param_shape: &[usize],
) -> Result<NormGrads> {
    let lead = mean.rank();
    let normalised: Vec<usize> = (lead..x.rank()).collect();
    let k = outer_dim(x.shape(), &normalised).filter(|&k| rstd.rank() > k);
    let mut ins = vec![(x, k), (mean, k), (rstd, k), (grad_out, k)];
    ins.extend(weight.map(|w| (w, None)));
    let hw = weight.is_some();
    split_backward(d, "layer_norm_backward", &ins, k, |a, direct| {
        let (w, _) = affine_of(a, 4, hw, false);
        let f = if direct {
            layer_norm_backward_whole
        } else {
            layer_norm_backward
        };
        f(d, &a[0], w, &a[1], &a[2], &a[3], len, param_shape)
    })
}

#[allow(clippy::too_many_arguments)]
fn layer_norm_backward_whole(
    d: &WgpuDevice,
    x: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    grad_out: &Tensor,
    len: usize,
    param_shape: &[usize],
) -> Result<NormGrads> {
    let op = "layer_norm_backward";
    let dt = x.dtype();
    let geo = layer_geometry(x, len);
    let inputs = backward_inputs(d, op, x, weight, mean, rstd, grad_out)?;
    let dx = grad_input(d, op, geo, &inputs)?;
    let (xc, dy, _, mean, rstd) = &inputs;
    let chunks = geo.blocks.div_ceil(COLUMN_CHUNK);
    let dw = d.alloc(op, chunks * len * 4)?;
    let db = d.alloc(op, chunks * len * 4)?;
    if chunks * len > 0 {
        let mut p = geo.params(op, len)?;
        p.chunk = COLUMN_CHUNK as u32;
        p.x_offset = offset(op, xc)?;
        p.g_offset = offset(op, dy)?;
        p.m_offset = offset(op, mean)?;
        p.r_offset = offset(op, rstd)?;
        let total = u32_of(op, "column sums", chunks * len)? as usize;
        d.dispatch(
            &NORM,
            "layer_norm_column_sums",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, storage(d, xc, op)?.buffer()),
                Bind(2, storage(d, dy, op)?.buffer()),
                Bind(5, storage(d, mean, op)?.buffer()),
                Bind(6, storage(d, rstd, op)?.buffer()),
            ],
            &[Bind(10, &dw), Bind(11, &db)],
            d.grid(total.div_ceil(super::ELEM_WG))?,
        )?;
    }
    let sum_chunks = |b: crate::wgpu::device::DeviceBuffer| -> Result<Tensor> {
        tensor(d, b, DType::F32, &[chunks, len])
            .sum(&[0], false)?
            .reshape(param_shape)?
            .to_dtype(dt)
    };
    Ok(NormGrads {
        grad_input: dx.to_dtype(dt)?,
        grad_weight: sum_chunks(dw)?,
        grad_bias: sum_chunks(db)?,
    })
}
