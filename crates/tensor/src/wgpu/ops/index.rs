//! index_select, gather (shaders/index.wgsl) and scatter_add (shaders/scatter.wgsl). Shapes are
//! validated by `crate::ops::index`. Indices are u32 on the device; indices given on the CPU (u32
//! or i64) are range-checked there and uploaded, indices already on the device are checked by the
//! kernel and reported at the next synchronisation point (see `WgpuDevice::defer_check`).

use super::split::{outer_dim, split1_rec, Join};
use super::{elementwise_params, f32_compute, kind, storage, tensor, u32_of, ELEM_WG};
use crate::layout::contiguous_strides;
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::{INDEX, SCATTER};
use crate::wgpu::WgpuDevice;
use crate::{DType, Device, Error, Layout, Result, Tensor};

/// The index as a u32 tensor on `d`, and whether its range is still to be checked on the device.
fn device_index(
    d: &WgpuDevice,
    op: &'static str,
    idx: &Tensor,
    bound: usize,
) -> Result<(Tensor, bool)> {
    match idx.device() {
        Device::Cpu => {
            let v = crate::ops::index::indices(op, idx, bound)?;
            u32_of(op, "index bound", bound)?;
            let v: Vec<u32> = v.into_iter().map(|i| i as u32).collect();
            Ok((
                Tensor::from_vec(v, idx.shape())?.to_device(&Device::Wgpu(d.clone()))?,
                false,
            ))
        }
        Device::Wgpu(_) => {
            storage(d, idx, op)?;
            if idx.dtype() != DType::U32 {
                return Err(Error::DType {
                    op,
                    dtype: idx.dtype(),
                    details: " for indices on wgpu (must be u32)".into(),
                });
            }
            Ok((idx.clone(), true))
        }
    }
}

/// `out[e] = x[view of e with coordinate idx[view of e] along dim]` over `out_shape`, every dtype
/// bit for bit. `idx_view` maps output positions to index elements.
#[allow(clippy::too_many_arguments)]
fn gather_along(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    idx: &Tensor,
    idx_view: &Layout,
    dim: usize,
    out_shape: &[usize],
    check: bool,
) -> Result<Tensor> {
    let dt = x.dtype();
    let k = kind(op, dt)?;
    let n: usize = out_shape.iter().product();
    let half = dt.size_in_bytes() == 2;
    let out = d.alloc(op, if half { n.div_ceil(2) * 4 } else { n * 4 })?;
    if n == 0 {
        return Ok(tensor(d, out, dt, out_shape));
    }
    let bound = x.shape()[dim];
    u32_of(op, "storage extent", x.layout().storage_extent())?;
    let mut st = x.layout().strides().to_vec();
    let dim_stride = std::mem::replace(&mut st[dim], 0);
    let src_view = Layout::new(out_shape.to_vec(), st, x.layout().offset());
    let mut p = elementwise_params(op, out_shape, &[(0, &src_view), (1, idx_view)])?;
    p.op = u32_of(op, "stride", dim_stride)?;
    p.src_kind = k;
    p.dst_kind = u32_of(op, "index bound", bound)?;
    let flags = d.check_flags()?;
    d.dispatch(
        &INDEX,
        "gather",
        bytemuck::bytes_of(&p),
        &[
            Bind(1, storage(d, x, op)?.buffer()),
            Bind(2, storage(d, idx, op)?.buffer()),
        ],
        &[Bind(3, &out), Bind(4, &flags)],
        d.grid((if half { n.div_ceil(2) } else { n }).div_ceil(ELEM_WG))?,
    )?;
    if check {
        d.defer_check(flags, op, bound);
    }
    Ok(tensor(d, out, dt, out_shape))
}

/// Rows of `dim` picked by a 1-D index (see `Tensor::index_select`). A table past the binding
/// limit (e.g. a large vocabulary's embeddings) is picked from in chunks along another dim.
pub fn index_select(d: &WgpuDevice, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
    let op = "index_select";
    storage(d, x, op)?;
    let (ix, check) = device_index(d, op, idx, x.shape()[dim])?;
    select(d, x, &ix, dim, check)
}

fn select(d: &WgpuDevice, x: &Tensor, ix: &Tensor, dim: usize, check: bool) -> Result<Tensor> {
    let k = outer_dim(x.shape(), &[dim]);
    split1_rec(
        d,
        "index_select",
        &[(x, k), (ix, None)],
        Join::Cat(k.unwrap_or(0)),
        |a| select_whole(d, &a[0], &a[1], dim, check),
        // Every chunk checks a device index (the same verdict: one error at the next read).
        |a| select(d, &a[0], &a[1], dim, check),
    )
}

fn select_whole(
    d: &WgpuDevice,
    x: &Tensor,
    ix: &Tensor,
    dim: usize,
    check: bool,
) -> Result<Tensor> {
    let op = "index_select";
    let mut out_shape = x.shape().to_vec();
    out_shape[dim] = ix.numel();
    // The 1-D index broadcast over every other dim.
    let mut st = vec![0; out_shape.len()];
    st[dim] = ix.layout().strides()[0];
    let view = Layout::new(out_shape.clone(), st, ix.layout().offset());
    gather_along(d, op, x, ix, &view, dim, &out_shape, check)
}

/// torch.gather along `dim` (see `Tensor::gather`); the output has the index's shape.
pub fn gather(d: &WgpuDevice, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
    let op = "gather";
    storage(d, x, op)?;
    let (ix, check) = device_index(d, op, idx, x.shape()[dim])?;
    let view = ix.layout().clone();
    gather_along(d, op, x, &ix, &view, dim, idx.shape(), check)
}

/// `Scatter` in scatter.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ScatterParams {
    n: u32,
    rank: u32,
    dim: u32,
    kind: u32,
    self_offset: u32,
    idx_offset: u32,
    src_offset: u32,
    len: u32,
    shape: [u32; 8],
    idx_shape: [u32; 8],
    idx_strides: [u32; 8],
}

/// torch.scatter_add (see `Tensor::scatter_add`): f32 and u32 sum in the kernel, f16/bf16 sum in
/// f32 and are rounded once (the CPU rounds after every addition).
pub fn scatter_add(
    d: &WgpuDevice,
    x: &Tensor,
    idx: &Tensor,
    src: &Tensor,
    dim: usize,
) -> Result<Tensor> {
    let op = "scatter_add";
    storage(d, x, op)?;
    storage(d, src, op)?;
    let dt = x.dtype();
    if dt.size_in_bytes() == 2 {
        let (xf, _) = f32_compute(op, x)?;
        let (sf, _) = f32_compute(op, src)?;
        return scatter_add(d, &xf, idx, &sf, dim)?.to_dtype(dt);
    }
    let kind = match dt {
        DType::F32 => 0,
        DType::U32 => 1,
        _ => return Err(Error::dtype(op, dt)),
    };
    let r = x.rank();
    if r > 8 {
        return Err(Error::shape(
            op,
            format!("rank {r} of {:?} (wgpu supports 8)", x.shape()),
        ));
    }
    let bound = x.shape()[dim];
    let n = x.numel();
    if n == 0 {
        // Nothing to write; the CPU still validates the indices.
        crate::ops::index::indices(op, idx, bound)?;
        return Ok(x.clone());
    }
    let (ix, check) = device_index(d, op, idx, bound)?;
    let (xc, ic, sc) = (x.contiguous()?, ix.contiguous()?, src.contiguous()?);
    let mut p = ScatterParams {
        n: u32_of(op, "element count", n)?,
        rank: r as u32,
        dim: dim as u32,
        kind,
        self_offset: u32_of(op, "offset", xc.layout().offset())?,
        idx_offset: u32_of(op, "offset", ic.layout().offset())?,
        src_offset: u32_of(op, "offset", sc.layout().offset())?,
        len: u32_of(op, "index length", idx.shape()[dim])?,
        ..bytemuck::Zeroable::zeroed()
    };
    u32_of(op, "index size", idx.numel())?;
    for (k, (&s, (&is, st))) in x
        .shape()
        .iter()
        .zip(idx.shape().iter().zip(contiguous_strides(idx.shape())))
        .enumerate()
    {
        p.shape[k] = s as u32;
        p.idx_shape[k] = is as u32;
        p.idx_strides[k] = st as u32;
    }
    let out = d.alloc(op, n * 4)?;
    let flags = d.check_flags()?;
    d.dispatch(
        &SCATTER,
        "scatter_add",
        bytemuck::bytes_of(&p),
        &[
            Bind(1, storage(d, &xc, op)?.buffer()),
            Bind(2, storage(d, &ic, op)?.buffer()),
            Bind(3, storage(d, &sc, op)?.buffer()),
        ],
        &[Bind(4, &flags), Bind(5, &out)],
        d.grid(n.div_ceil(ELEM_WG))?,
    )?;
    if check {
        d.defer_check(flags, op, bound);
    }
    Ok(tensor(d, out, dt, x.shape()))
}
