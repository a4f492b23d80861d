//! Reductions over any axes and softmax / log-softmax with their fused backward
//! (shaders/reduce.wgsl): a power-of-two group of lanes per row, tree reduction in workgroup memory.

use super::split::{outer_dim, over_limit, split1, split1_rec, Join};
use super::{contiguous, f32_compute, storage, tensor, u32_of};
use crate::ops::reduce::ReduceOp;
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::REDUCE;
use crate::wgpu::WgpuDevice;
use crate::{DType, Error, Result, Tensor};

/// `Rows` in reduce.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RowsParams {
    rows: u32,
    len: u32,
    op: u32,
    extra: u32,
    x_offset: u32,
    g_offset: u32,
    lanes: u32,
    _pad: u32,
}

const WG: usize = 256;

/// Invocations per row: enough that each folds about 4 elements before the tree reduction, a
/// power of two so rows tile the 256-invocation workgroup.
pub(super) fn lanes(len: usize) -> usize {
    len.div_ceil(4).next_power_of_two().min(WG)
}

/// Parameters and the workgroup grid for `rows` rows of `len`.
fn rows_params(
    d: &WgpuDevice,
    name: &'static str,
    rows: usize,
    len: usize,
    op: u32,
    extra: usize,
) -> Result<(RowsParams, [u32; 3])> {
    let lanes = lanes(len);
    let p = RowsParams {
        rows: u32_of(name, "rows", rows)?,
        len: u32_of(name, "row length", len)?,
        op,
        extra: u32_of(name, "inner size", extra)?,
        x_offset: 0,
        g_offset: 0,
        lanes: lanes as u32,
        _pad: 0,
    };
    Ok((p, d.grid(rows.div_ceil(WG / lanes))?))
}

fn reduce_name(op: ReduceOp) -> &'static str {
    match op {
        ReduceOp::Sum => "sum",
        ReduceOp::Mean => "mean",
        ReduceOp::Max => "max",
        ReduceOp::Min => "min",
        ReduceOp::Var { .. } => "var",
        ReduceOp::LogSumExp => "logsumexp",
    }
}

fn reduce_code(op: ReduceOp) -> (u32, u32) {
    match op {
        ReduceOp::Sum => (0, 0),
        ReduceOp::Mean => (1, 0),
        ReduceOp::Max => (2, 0),
        ReduceOp::Min => (3, 0),
        ReduceOp::Var { unbiased } => (4, unbiased as u32),
        ReduceOp::LogSumExp => (5, 0),
    }
}

/// The reduction `op` over `axes`. Past the binding limit it runs in chunks along a kept dim, or,
/// when every dim longer than 1 is reduced, as a reduction of per-chunk partial results (sum, max,
/// min, logsumexp), a sum over the count (mean), or mean then squared deviations (var).
pub fn reduce(
    d: &WgpuDevice,
    t: &Tensor,
    op: ReduceOp,
    axes: &[usize],
    keepdim: bool,
) -> Result<Tensor> {
    let name = reduce_name(op);
    if axes.iter().any(|&a| a >= t.rank()) {
        // Bad axes: the direct path names them.
        return reduce_whole(d, t, op, axes, keepdim);
    }
    if let Some(k) = outer_dim(t.shape(), axes) {
        let before = axes.iter().filter(|&&a| a < k).count();
        let out_k = if keepdim { k } else { k - before };
        return split1_rec(
            d,
            name,
            &[(t, Some(k))],
            Join::Cat(out_k),
            |a| reduce_whole(d, &a[0], op, axes, keepdim),
            |a| reduce(d, &a[0], op, axes, keepdim),
        );
    }
    // Every dim longer than 1 is reduced.
    if !over_limit(d, &[t]) {
        match reduce_whole(d, t, op, axes, keepdim) {
            Err(Error::BindingLimit { .. }) => {}
            r => return r,
        }
    }
    let k = outer_dim(t.shape(), &[]);
    let (x, dt) = f32_compute(name, t)?;
    let count: usize = axes.iter().map(|&a| x.shape()[a]).product();
    let out = match op {
        ReduceOp::Mean => reduce(d, &x, ReduceOp::Sum, axes, keepdim)?.scale(1.0 / count as f64)?,
        ReduceOp::Var { unbiased } => {
            let mean = reduce(d, &x, ReduceOp::Mean, axes, true)?;
            let dev = x.broadcast_sub(&mean)?;
            let ss = reduce(d, &dev.mul(&dev)?, ReduceOp::Sum, axes, keepdim)?;
            ss.scale(1.0 / (count as f64 - u8::from(unbiased) as f64))?
        }
        _ => {
            let partial = split1(d, name, &[(&x, k)], Join::Cat(k.unwrap_or(0)), |a| {
                reduce_whole(d, &a[0], op, axes, true)
            })?;
            reduce_whole(d, &partial, op, axes, keepdim)?
        }
    };
    out.to_dtype(dt)
}

fn reduce_whole(
    d: &WgpuDevice,
    t: &Tensor,
    op: ReduceOp,
    axes: &[usize],
    keepdim: bool,
) -> Result<Tensor> {
    let name = reduce_name(op);
    let (x, dt) = f32_compute(name, t)?;
    if x.numel() == 0 && op != ReduceOp::Sum {
        return Err(Error::shape(
            name,
            format!("reduction of an empty tensor {:?}", t.shape()),
        ));
    }
    let r = x.rank();
    let mut reduced = vec![false; r];
    for &a in axes {
        if a >= r || std::mem::replace(&mut reduced[a], true) {
            return Err(Error::shape(
                name,
                format!("bad axes {axes:?} for shape {:?}", t.shape()),
            ));
        }
    }
    // Reduced axes last, then contiguous: every output element reduces one row.
    let keep: Vec<usize> = (0..r).filter(|&a| !reduced[a]).collect();
    let perm: Vec<usize> = keep.iter().copied().chain(axes.iter().copied()).collect();
    let xt = contiguous(d, &x.permute(&perm)?)?;
    let rows: usize = keep.iter().map(|&a| x.shape()[a]).product();
    let len: usize = axes.iter().map(|&a| x.shape()[a]).product();
    let out_shape: Vec<usize> = (0..r)
        .filter_map(|a| {
            if reduced[a] {
                keepdim.then_some(1)
            } else {
                Some(x.shape()[a])
            }
        })
        .collect();
    // New buffers are zeroed, which is the sum over an empty axis.
    let out = d.alloc(name, rows * 4)?;
    if rows > 0 && len > 0 {
        let (code, extra) = reduce_code(op);
        let (mut p, grid) = rows_params(d, name, rows, len, code, extra as usize)?;
        p.x_offset = u32_of(name, "offset", xt.layout().offset())?;
        let sx = storage(d, &xt, name)?;
        d.dispatch(
            &REDUCE,
            "reduce",
            bytemuck::bytes_of(&p),
            &[Bind(1, sx.buffer())],
            &[Bind(3, &out)],
            grid,
        )?;
    }
    tensor(d, out, DType::F32, &out_shape).to_dtype(dt)
}

/// (rows, len, inner) of a softmax along `axis`: the contiguous layout [outer, len, inner].
fn softmax_rows(name: &'static str, shape: &[usize], axis: usize) -> Result<(usize, usize, usize)> {
    if shape.is_empty() {
        return Err(Error::shape(name, "scalar input"));
    }
    if axis >= shape.len() {
        return Err(Error::shape(
            name,
            format!("axis {axis} out of range for shape {shape:?}"),
        ));
    }
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    Ok((outer * inner, shape[axis], inner))
}

pub fn softmax(d: &WgpuDevice, t: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
    let name = if log { "log_softmax" } else { "softmax" };
    let k = outer_dim(t.shape(), &[axis]);
    split1_rec(
        d,
        name,
        &[(t, k)],
        Join::Cat(k.unwrap_or(0)),
        |a| softmax_whole(d, &a[0], axis, log),
        |a| softmax(d, &a[0], axis, log),
    )
}

fn softmax_whole(d: &WgpuDevice, t: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
    let name = if log { "log_softmax" } else { "softmax" };
    let (x, dt) = f32_compute(name, t)?;
    let (rows, len, inner) = softmax_rows(name, x.shape(), axis)?;
    let x = contiguous(d, &x)?;
    let out = d.alloc(name, x.numel() * 4)?;
    if rows > 0 && len > 0 {
        let (mut p, grid) = rows_params(d, name, rows, len, log as u32, inner)?;
        p.x_offset = u32_of(name, "offset", x.layout().offset())?;
        let sx = storage(d, &x, name)?;
        d.dispatch(
            &REDUCE,
            "softmax",
            bytemuck::bytes_of(&p),
            &[Bind(1, sx.buffer())],
            &[Bind(3, &out)],
            grid,
        )?;
    }
    tensor(d, out, DType::F32, x.shape()).to_dtype(dt)
}

pub fn softmax_backward(
    d: &WgpuDevice,
    y: &Tensor,
    grad: &Tensor,
    axis: usize,
    log: bool,
) -> Result<Tensor> {
    let name = if log {
        "log_softmax_backward"
    } else {
        "softmax_backward"
    };
    if y.shape() != grad.shape() {
        return Err(Error::shape(
            name,
            format!("y {:?} vs grad {:?}", y.shape(), grad.shape()),
        ));
    }
    let k = outer_dim(y.shape(), &[axis]);
    split1_rec(
        d,
        name,
        &[(y, k), (grad, k)],
        Join::Cat(k.unwrap_or(0)),
        |a| softmax_backward_whole(d, &a[0], &a[1], axis, log, name),
        |a| softmax_backward(d, &a[0], &a[1], axis, log),
    )
}

fn softmax_backward_whole(
    d: &WgpuDevice,
    y: &Tensor,
    grad: &Tensor,
    axis: usize,
    log: bool,
    name: &'static str,
) -> Result<Tensor> {
    let (yc, dt) = f32_compute(name, y)?;
    let (rows, len, inner) = softmax_rows(name, yc.shape(), axis)?;
    let yc = contiguous(d, &yc)?;
    let g = contiguous(d, &grad.to_dtype(DType::F32)?)?;
    let out = d.alloc(name, yc.numel() * 4)?;
    if rows > 0 && len > 0 {
        let (mut p, grid) = rows_params(d, name, rows, len, log as u32, inner)?;
        p.x_offset = u32_of(name, "offset", yc.layout().offset())?;
        p.g_offset = u32_of(name, "offset", g.layout().offset())?;
        let (sy, sg) = (storage(d, &yc, name)?, storage(d, &g, name)?);
        d.dispatch(
            &REDUCE,
            "softmax_backward",
            bytemuck::bytes_of(&p),
            &[Bind(1, sy.buffer()), Bind(2, sg.buffer())],
            &[Bind(3, &out)],
            grid,
        )?;
    }
    tensor(d, out, DType::F32, yc.shape()).to_dtype(dt)
}
