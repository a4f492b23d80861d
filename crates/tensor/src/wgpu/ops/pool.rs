//! 2-D max and average pooling and their backward (shaders/pool.wgsl). The geometry is validated
//! (and the output size computed) by `crate::ops::pool`; half inputs compute in f32.

use super::split::{split1, Join};
use super::{contiguous, f32_compute, storage, tensor, u32_of, ELEM_WG};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::POOL;
use crate::wgpu::WgpuDevice;
use crate::{DType, Pool2dParams, Result, Tensor};

/// `Pool` in pool.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PoolParams {
    planes: u32,
    h: u32,
    w: u32,
    oh: u32,
    ow: u32,
    kh: u32,
    kw: u32,
    sh: u32,
    sw: u32,
    ph: u32,
    pw: u32,
    flags: u32,
    total: u32,
    x_offset: u32,
    g_offset: u32,
    _pad: u32,
}

fn params(
    op: &'static str,
    shape: &[usize],
    p: Pool2dParams,
    (oh, ow): (usize, usize),
    total: usize,
) -> Result<PoolParams> {
    Ok(PoolParams {
        planes: u32_of(op, "planes", shape[0] * shape[1])?,
        h: shape[2] as u32,
        w: shape[3] as u32,
        oh: oh as u32,
        ow: ow as u32,
        kh: u32_of(op, "kernel", p.kernel.0)?,
        kw: u32_of(op, "kernel", p.kernel.1)?,
        sh: u32_of(op, "stride", p.stride.0)?,
        sw: u32_of(op, "stride", p.stride.1)?,
        ph: p.padding.0 as u32,
        pw: p.padding.1 as u32,
        total: u32_of(op, "element count", total)?,
        ..bytemuck::Zeroable::zeroed()
    })
}

/// The pooled values `[N, C, oh, ow]` (f32) and, for max pooling, each window's argmax (u32,
/// the position in its plane).
fn forward(
    d: &WgpuDevice,
    op: &'static str,
    entry: &'static str,
    x: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
    flags: u32,
) -> Result<(Tensor, crate::wgpu::device::DeviceBuffer)> {
    let xc = contiguous(d, &f32_compute(op, x)?.0)?;
    let s = x.shape();
    let oshape = [s[0], s[1], out_hw.0, out_hw.1];
    let total = oshape.iter().product::<usize>();
    let out = d.alloc(op, total * 4)?;
    let index = d.alloc(op, if entry == "max_pool2d" { total * 4 } else { 4 })?;
    let mut pp = params(op, s, p, out_hw, total)?;
    pp.flags = flags;
    pp.x_offset = u32_of(op, "offset", xc.layout().offset())?;
    let mut writes = vec![Bind(4, &out)];
    if entry == "max_pool2d" {
        writes.push(Bind(5, &index));
    }
    d.dispatch(
        &POOL,
        entry,
        bytemuck::bytes_of(&pp),
        &[Bind(1, storage(d, &xc, op)?.buffer())],
        &writes,
        d.grid(total.div_ceil(ELEM_WG))?,
    )?;
    Ok((tensor(d, out, DType::F32, &oshape), index))
}

/// torch `max_pool2d` (see `Tensor::max_pool2d`); `out_hw` is the output size.
pub fn max_pool2d(
    d: &WgpuDevice,
    x: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
) -> Result<Tensor> {
    by_planes(d, "max_pool2d", &[x], out_hw, |a| {
        let (y, _) = forward(d, "max_pool2d", "max_pool2d", &a[0], p, out_hw, 0)?;
        y.to_dtype(a[0].dtype())
    })
}

/// `f` on `ts` (`[N, C, H, W]` tensors with one N, C) seen as `[N·C, 1, H, W]`, through `split` over
/// the planes (which pool independently), its result reshaped to `[N, C, out_hw]`.
fn by_planes(
    d: &WgpuDevice,
    op: &'static str,
    ts: &[&Tensor],
    out_hw: (usize, usize),
    f: impl Fn(&[Tensor]) -> Result<Tensor>,
) -> Result<Tensor> {
    let s = ts[0].shape();
    if s.len() != 4 || ts.iter().any(|t| t.rank() != 4 || t.shape()[..2] != s[..2]) {
        let whole: Vec<Tensor> = ts.iter().map(|t| (*t).clone()).collect();
        return f(&whole);
    }
    let (n, c) = (s[0], s[1]);
    let flat = ts
        .iter()
        .map(|t| t.reshape(&[n * c, 1, t.shape()[2], t.shape()[3]]))
        .collect::<Result<Vec<_>>>()?;
    let k = (n * c > 1).then_some(0);
    let ins: Vec<(&Tensor, Option<usize>)> = flat.iter().map(|t| (t, k)).collect();
    split1(d, op, &ins, Join::Cat(0), f)?.reshape(&[n, c, out_hw.0, out_hw.1])
}

/// torch `avg_pool2d` (see `Tensor::avg_pool2d`).
pub fn avg_pool2d(
    d: &WgpuDevice,
    x: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
    count_include_pad: bool,
) -> Result<Tensor> {
    let flags = count_include_pad as u32;
    by_planes(d, "avg_pool2d", &[x], out_hw, |a| {
        let (y, _) = forward(d, "avg_pool2d", "avg_pool2d", &a[0], p, out_hw, flags)?;
        y.to_dtype(a[0].dtype())
    })
}

/// Gradient of `max_pool2d`: the argmax is recomputed from `x`, then every input position
/// gathers the gradients of the windows whose maximum it is.
pub fn max_pool2d_backward(
    d: &WgpuDevice,
    x: &Tensor,
    grad_out: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
) -> Result<Tensor> {
    let s = x.shape().to_vec();
    let hw = (
        s.get(2).copied().unwrap_or(0),
        s.get(3).copied().unwrap_or(0),
    );
    by_planes(d, "max_pool2d_backward", &[x, grad_out], hw, |a| {
        max_pool2d_backward_whole(d, &a[0], &a[1], p, out_hw)
    })
}

fn max_pool2d_backward_whole(
    d: &WgpuDevice,
    x: &Tensor,
    grad_out: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
) -> Result<Tensor> {
    let op = "max_pool2d_backward";
    storage(d, grad_out, op)?;
    let (_, index) = forward(d, op, "max_pool2d", x, p, out_hw, 0)?;
    let g = contiguous(d, &f32_compute(op, grad_out)?.0)?;
    let total = x.numel();
    let out = d.alloc(op, total * 4)?;
    let mut pp = params(op, x.shape(), p, out_hw, total)?;
    pp.g_offset = u32_of(op, "offset", g.layout().offset())?;
    d.dispatch(
        &POOL,
        "max_pool2d_backward",
        bytemuck::bytes_of(&pp),
        &[Bind(2, storage(d, &g, op)?.buffer()), Bind(3, &index)],
        &[Bind(4, &out)],
        d.grid(total.div_ceil(ELEM_WG))?,
    )?;
    tensor(d, out, DType::F32, x.shape()).to_dtype(x.dtype())
}

/// Gradient of `avg_pool2d` for an input of `input_shape`.
pub fn avg_pool2d_backward(
    d: &WgpuDevice,
    input_shape: &[usize],
    grad_out: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
    count_include_pad: bool,
) -> Result<Tensor> {
    if input_shape.len() != 4 {
        return avg_pool2d_backward_whole(d, input_shape, grad_out, p, out_hw, count_include_pad);
    }
    let hw = (input_shape[2], input_shape[3]);
    by_planes(d, "avg_pool2d_backward", &[grad_out], hw, |a| {
        let shape = [a[0].shape()[0], 1, hw.0, hw.1];
        avg_pool2d_backward_whole(d, &shape, &a[0], p, out_hw, count_include_pad)
    })
}

fn avg_pool2d_backward_whole(
    d: &WgpuDevice,
    input_shape: &[usize],
    grad_out: &Tensor,
    p: Pool2dParams,
    out_hw: (usize, usize),
    count_include_pad: bool,
) -> Result<Tensor> {
    let op = "avg_pool2d_backward";
    storage(d, grad_out, op)?;
    let (g, dt) = f32_compute(op, grad_out)?;
    let g = contiguous(d, &g)?;
    let total = input_shape.iter().product::<usize>();
    let out = d.alloc(op, total * 4)?;
    let mut pp = params(op, input_shape, p, out_hw, total)?;
    pp.flags = count_include_pad as u32;
    pp.g_offset = u32_of(op, "offset", g.layout().offset())?;
    let sg = storage(d, &g, op)?;
    // The shared backward function names the argmax binding; the average never reads it.
    d.dispatch(
        &POOL,
        "avg_pool2d_backward",
        bytemuck::bytes_of(&pp),
        &[Bind(2, sg.buffer()), Bind(3, sg.buffer())],
        &[Bind(4, &out)],
        d.grid(total.div_ceil(ELEM_WG))?,
    )?;
    tensor(d, out, DType::F32, input_shape).to_dtype(dt)
}
