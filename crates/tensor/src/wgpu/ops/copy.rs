//! Data movement (shaders/copy.wgsl): host transfers, `contiguous`, `to_dtype` and `cat`.

use super::split::{cat_by_copies, outer_dim, split1_rec, Join};
use super::{elementwise_params, f32_compute, kind, storage, tensor, ELEM_WG};
use crate::layout::contiguous_strides;
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::COPY;
use crate::wgpu::WgpuDevice;
use crate::{with_dtype, DType, Error, Layout, Result, Tensor};

/// A contiguous CPU tensor to a new buffer.
pub fn upload(d: &WgpuDevice, t: &Tensor) -> Result<Tensor> {
    let dt = t.dtype();
    kind("to_device", dt)?;
    let t = t.contiguous()?;
    let es = dt.size_in_bytes();
    let off = t.layout().offset();
    let bytes = &t.cpu("to_device")?.bytes()[off * es..(off + t.numel()) * es];
    Ok(tensor(d, d.upload(bytes)?, dt, t.shape()))
}

/// The elements of a wgpu tensor as a contiguous CPU tensor (waits for pending work).
pub fn download(d: &WgpuDevice, t: &Tensor) -> Result<Tensor> {
    let t = contiguous(d, t)?;
    let s = storage(d, &t, "to_device")?;
    let es = t.dtype().size_in_bytes();
    let bytes = d.read(
        s.buffer(),
        (t.layout().offset() * es) as u64,
        (t.numel() * es) as u64,
    )?;
    with_dtype!(t.dtype(), T => Tensor::from_vec(bytemuck::pod_collect_to_vec::<u8, T>(&bytes), t.shape()))
}

/// Strided gather into a new contiguous buffer of dtype `dst`, converting on the way.
fn gather(d: &WgpuDevice, t: &Tensor, dst: DType, op: &'static str) -> Result<Tensor> {
    let k = outer_dim(t.shape(), &[]);
    split1_rec(
        d,
        op,
        &[(t, k)],
        Join::Cat(k.unwrap_or(0)),
        |a| gather_whole(d, &a[0], dst, op),
        |a| gather(d, &a[0], dst, op),
    )
}

fn gather_whole(d: &WgpuDevice, t: &Tensor, dst: DType, op: &'static str) -> Result<Tensor> {
    let (src_kind, dst_kind) = (kind(op, t.dtype())?, kind(op, dst)?);
    let s = storage(d, t, op)?;
    let n = t.numel();
    let out = d.alloc(op, n * dst.size_in_bytes())?;
    if n > 0 {
        let mut p = elementwise_params(op, t.shape(), &[(0, t.layout())])?;
        p.src_kind = src_kind;
        p.dst_kind = dst_kind;
        // 16-bit outputs: one invocation per packed word.
        let words = if dst.size_in_bytes() == 2 {
            n.div_ceil(2)
        } else {
            n
        };
        d.dispatch(
            &COPY,
            "gather",
            bytemuck::bytes_of(&p),
            &[Bind(1, s.buffer())],
            &[Bind(2, &out)],
            d.grid(words.div_ceil(ELEM_WG))?,
        )?;
    }
    Ok(tensor(d, out, dst, t.shape()))
}

pub fn contiguous(d: &WgpuDevice, t: &Tensor) -> Result<Tensor> {
    if t.is_contiguous() {
        storage(d, t, "contiguous")?;
        return Ok(t.clone());
    }
    gather(d, t, t.dtype(), "contiguous")
}

/// Casts as the CPU does: round-to-nearest-even between floats, truncation toward zero (saturating,
/// NaN → 0) from float to u32.
pub fn to_dtype(d: &WgpuDevice, t: &Tensor, dt: DType) -> Result<Tensor> {
    if dt == t.dtype() {
        return Ok(t.clone());
    }
    gather(d, t, dt, "to_dtype")
}

/// Concatenation along `dim` (shapes and dtypes checked by `Tensor::cat`): each input is scattered
/// into its window of the output. Half types go through f32 (the scatter moves 32-bit words). When
/// the output or an input is past the binding limit, buffer copies place the inputs instead.
pub fn cat(d: &WgpuDevice, tensors: &[&Tensor], dim: usize) -> Result<Tensor> {
    match cat_whole(d, tensors, dim) {
        Err(Error::BindingLimit { .. })
            if tensors.iter().all(|t| t.dtype().size_in_bytes() == 4) =>
        {
            let owned: Vec<Tensor> = tensors.iter().map(|t| (*t).clone()).collect();
            cat_by_copies(d, "cat", &owned, dim)
        }
        r => r,
    }
}

fn cat_whole(d: &WgpuDevice, tensors: &[&Tensor], dim: usize) -> Result<Tensor> {
    let first = tensors
        .first()
        .ok_or_else(|| Error::arg("cat", "no tensors"))?;
    let dt = first.dtype();
    if dt.size_in_bytes() == 2 {
        let wide: Vec<Tensor> = tensors
            .iter()
            .map(|t| f32_compute("cat", t).map(|(t, _)| t))
            .collect::<Result<_>>()?;
        return cat(d, &wide.iter().collect::<Vec<_>>(), dim)?.to_dtype(dt);
    }
    kind("cat", dt)?;
    let mut shape = first.shape().to_vec();
    shape[dim] = tensors.iter().map(|t| t.shape()[dim]).sum();
    let strides = contiguous_strides(&shape);
    let out = d.alloc("cat", crate::layout::numel(&shape) * dt.size_in_bytes())?;
    let mut start = 0;
    for t in tensors {
        let s = storage(d, t, "cat")?;
        let window = Layout::new(t.shape().to_vec(), strides.clone(), start * strides[dim]);
        start += t.shape()[dim];
        if t.numel() == 0 {
            continue;
        }
        let p = elementwise_params("cat", t.shape(), &[(0, t.layout()), (3, &window)])?;
        d.dispatch(
            &COPY,
            "scatter32",
            bytemuck::bytes_of(&p),
            &[Bind(1, s.buffer())],
            &[Bind(2, &out)],
            d.grid(t.numel().div_ceil(ELEM_WG))?,
        )?;
    }
    Ok(tensor(d, out, dt, &shape))
}
