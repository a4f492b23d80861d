//! Host side of the wgpu kernels, one file per family (`shaders/<family>.wgsl` beside it). The
//! device-generic ops in `crate::ops` validate shapes and dtypes and dispatch here.
//!
//! On wgpu: transfers, `contiguous`, `to_dtype` (f32, u32, f16, bf16 in any direction), `cat`,
//! every `UnaryOp` and `BinaryOp` with their fused backward, `reduce` (sum, mean, max, min, var,
//! logsumexp over any axes), softmax / log-softmax and their backward, batched broadcast `matmul`,
//! `conv2d` with its backward, group norm and layer norm with their fused backward, max/avg
//! pooling, nearest 2× upsampling, bilinear resize and `pad2d` with their backward,
//! `index_select`, `gather`, `scatter_add`, the memory-efficient attention forward (`sdpa_fwd`)
//! and backward (`sdpa_backward`), `conv_transpose2d` with its backward (through the conv2d
//! im2col/col2im kernels), comparisons, `where` / `masked_fill` and `argmax` (u32 indices).
//!
//! Half types (f16/bf16) are widened to f32 around every compute kernel and the result is rounded
//! back once, as on the CPU.
//!
//! Past the per-binding limit (`split.rs`): elementwise ops, casts and `contiguous` split along any
//! dim, `cat` by buffer copies, reductions along a kept dim (or as partial results), softmax and
//! argmax along a dim other than the axis, matmul along the batch, the rows of `a` or the columns
//! of `b`, convolutions along samples, output rows, output or input channels, group norm along
//! samples or groups, layer norm along a leading dim, pooling and resampling along planes,
//! attention along batch and heads, `index_select` along a dim other than the indexed one.
//! `gather` and `scatter_add` do not split.

mod attention;
mod conv;
mod copy;
mod elementwise;
mod index;
mod matmul;
mod norm;
mod pool;
mod reduce;
mod resample;
mod select;
pub(crate) mod split;
pub use split::split_ops;

pub use attention::{sdpa_backward, sdpa_fwd};
pub use conv::{conv2d, conv2d_backward, conv_transpose2d, conv_transpose2d_backward};
pub use copy::{cat, contiguous, download, to_dtype, upload};
pub use elementwise::{binary, binary_backward, unary, unary_backward};
pub use index::{gather, index_select, scatter_add};
pub use matmul::matmul;
pub use norm::{group_norm, group_norm_backward, layer_norm, layer_norm_backward};
pub use pool::{avg_pool2d, avg_pool2d_backward, max_pool2d, max_pool2d_backward};
pub use reduce::{reduce, softmax, softmax_backward};
pub(crate) use resample::{resample_copy, resample_weighted};
pub use select::{argmax, cmp, where_cond};

use super::device::DeviceBuffer;
use super::{WgpuDevice, WgpuStorage};
use crate::layout::numel;
use crate::{DType, Device, Error, Layout, Result, Storage, Tensor};
use std::sync::Arc;

/// Threads per workgroup of the one-thread-per-element kernels (`ELEM_WG` in common.wgsl).
pub(crate) const ELEM_WG: usize = 256;

/// The buffer of a tensor that must live on `d`.
pub(crate) fn storage<'a>(
    d: &WgpuDevice,
    t: &'a Tensor,
    op: &'static str,
) -> Result<&'a WgpuStorage> {
    match (t.device(), &**t.storage()) {
        (Device::Wgpu(td), Storage::Wgpu(s)) if td.same(d) => Ok(s),
        _ => Err(Error::DeviceMismatch {
            op,
            lhs: Device::Wgpu(d.clone()).to_string(),
            rhs: t.device().to_string(),
        }),
    }
}

/// A contiguous tensor over a whole buffer.
pub(crate) fn tensor(
    d: &WgpuDevice,
    buffer: DeviceBuffer,
    dtype: DType,
    shape: &[usize],
) -> Tensor {
    let storage = WgpuStorage::new(buffer, dtype, numel(shape));
    Tensor::from_storage(
        Arc::new(Storage::Wgpu(storage)),
        Layout::contiguous(shape),
        Device::Wgpu(d.clone()),
    )
}

/// The shaders' dtype code (copy.wgsl); f64 and i64 have no wgpu storage.
pub(crate) fn kind(op: &'static str, dt: DType) -> Result<u32> {
    match dt {
        DType::F32 => Ok(0),
        DType::U32 => Ok(1),
        DType::F16 => Ok(2),
        DType::BF16 => Ok(3),
        DType::F64 | DType::I64 => Err(Error::DType {
            op,
            dtype: dt,
            details: " on wgpu (f64 and i64 are CPU-only: compute in f32, index with u32)".into(),
        }),
    }
}

/// The f32 version of a float tensor and its original dtype (f16/bf16 compute in f32).
pub(crate) fn f32_compute(op: &'static str, t: &Tensor) -> Result<(Tensor, DType)> {
    match t.dtype() {
        DType::F32 => Ok((t.clone(), DType::F32)),
        dt @ (DType::F16 | DType::BF16) => Ok((t.to_dtype(DType::F32)?, dt)),
        dt => Err(Error::DType {
            op,
            dtype: dt,
            details: " (wgpu kernels compute on f32, f16 and bf16 tensors)".into(),
        }),
    }
}

/// `v` as a shader index; the kernels address with u32.
pub(crate) fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| {
        Error::arg(
            op,
            format!("{what} {v} exceeds the 2^32 − 1 elements a wgpu kernel can address"),
        )
    })
}

/// `Elementwise` in common.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct ElementwiseParams {
    n: u32,
    rank: u32,
    pub op: u32,
    contiguous: u32,
    pub p0: f32,
    pub p1: f32,
    pub src_kind: u32,
    pub dst_kind: u32,
    offset: [u32; 4],
    shape: [u32; 8],
    strides: [[u32; 8]; 4],
}

const MAX_RANK: usize = 8;

/// Parameters for views of one `shape`, given as (operand slot 0..=3, layout). Size-1 dims are
/// dropped and neighbouring dims that are contiguous for every view are merged, so only layouts
/// with more than 8 genuinely strided dims are refused.
pub(crate) fn elementwise_params(
    op: &'static str,
    shape: &[usize],
    views: &[(usize, &Layout)],
) -> Result<ElementwiseParams> {
    let n = numel(shape);
    let mut p = ElementwiseParams {
        n: u32_of(op, "element count", n)?,
        ..bytemuck::Zeroable::zeroed()
    };
    let mut dims: Vec<(usize, [usize; 4])> = vec![];
    for d in 0..shape.len() {
        if shape[d] == 1 {
            continue;
        }
        let mut st = [0usize; 4];
        for &(slot, l) in views {
            debug_assert_eq!(
                l.shape(),
                shape,
                "elementwise views share the shape (internal invariant)"
            );
            st[slot] = l.strides()[d];
        }
        match dims.last_mut() {
            Some((extent, prev)) if views.iter().all(|&(k, _)| prev[k] == st[k] * shape[d]) => {
                *extent *= shape[d];
                *prev = st;
            }
            _ => dims.push((shape[d], st)),
        }
    }
    if dims.len() > MAX_RANK {
        return Err(Error::shape(
            op,
            format!(
                "{} strided dims after merging (wgpu supports {MAX_RANK}) for shape {shape:?}",
                dims.len()
            ),
        ));
    }
    p.rank = dims.len() as u32;
    for (i, (extent, st)) in dims.iter().enumerate() {
        p.shape[i] = *extent as u32;
        for &(k, _) in views {
            p.strides[k][i] = u32_of(op, "stride", st[k])?;
        }
    }
    for &(k, l) in views {
        u32_of(op, "storage extent", l.storage_extent())?;
        p.offset[k] = l.offset() as u32;
        if l.is_contiguous() {
            p.contiguous |= 1 << k;
        }
    }
    Ok(p)
}
