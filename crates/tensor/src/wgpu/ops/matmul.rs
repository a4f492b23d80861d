//! Batched matmul with broadcast batch dims (shaders/matmul.wgsl): 64×64 tiles with 4×4 register
//! blocks, or one invocation per output for skinny products.

use super::split::{outer_dim, over_limit, split1, split1_rec, Join};
use super::{contiguous, f32_compute, storage, tensor, u32_of, ELEM_WG};
use crate::layout::numel;
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::MATMUL;
use crate::wgpu::WgpuDevice;
use crate::{DType, Error, Result, Tensor};

const TILE: usize = 64;
/// Below this m or n, `matmul_small` (one invocation per output) beats mostly idle tiles.
const SKINNY: usize = 16;
const MAX_BATCH_RANK: usize = 4;

/// `Matmul` in matmul.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    batch_rank: u32,
    a_row_stride: u32,
    a_col_stride: u32,
    b_row_stride: u32,
    b_col_stride: u32,
    a_offset: u32,
    b_offset: u32,
    batch_base: u32,
    total: u32,
    batch_shape: [u32; 4],
    a_batch_strides: [u32; 4],
    b_batch_strides: [u32; 4],
}

/// Batch dims with both operands' strides, size-1 dims dropped and mergeable neighbours merged
/// (the output is contiguous, so a merge must keep it so too, which it always does).
fn batch_dims(batch: &[usize], sa: &[usize], sb: &[usize]) -> Vec<(usize, usize, usize)> {
    let mut dims: Vec<(usize, usize, usize)> = vec![];
    for i in 0..batch.len() {
        if batch[i] == 1 {
            continue;
        }
        match dims.last_mut() {
            Some((e, pa, pb)) if *pa == sa[i] * batch[i] && *pb == sb[i] * batch[i] => {
                *e *= batch[i];
                *pa = sa[i];
                *pb = sb[i];
            }
            _ => dims.push((batch[i], sa[i], sb[i])),
        }
    }
    dims
}

/// `[…, m, k] @ […, k, n]` with the batch dims `batch` (shapes checked by `Tensor::matmul`).
/// Past the binding limit, the products run in chunks of the columns of a 2-D `b` too big to bind,
/// else of the batch, or of the rows of `a` (the columns of `b` for a single row) when there is
/// one product.
pub fn matmul(d: &WgpuDevice, a: &Tensor, b: &Tensor, batch: &[usize]) -> Result<Tensor> {
    let (ra, rb) = (a.rank(), b.rank());
    if ra < 2 || rb < 2 {
        return matmul_whole(d, a, b, batch);
    }
    let (m, k, n) = (a.shape()[ra - 2], a.shape()[ra - 1], b.shape()[rb - 1]);
    let full = |t: &Tensor, rows: usize, cols: usize| {
        let shape: Vec<usize> = batch.iter().copied().chain([rows, cols]).collect();
        t.broadcast_to(&shape)
    };
    let (Ok(fa), Ok(fb)) = (full(a, m, k), full(b, b.shape()[rb - 2], n)) else {
        return matmul_whole(d, a, b, batch);
    };
    let nb = batch.len();
    if rb == 2 && n > 1 && over_limit(d, &[b]) {
        // A weight past the limit: chunks of its columns, each a product of its own.
        return split1(
            d,
            "matmul",
            &[(a, None), (b, Some(1))],
            Join::Cat(nb + 1),
            |x| matmul(d, &x[0], &x[1], batch),
        );
    }
    if let Some(j) = outer_dim(batch, &[]) {
        let chunk_batch = |x: &[Tensor]| {
            let mut bt = batch.to_vec();
            bt[j] = x[0].shape()[j];
            bt
        };
        return split1_rec(
            d,
            "matmul",
            &[(&fa, Some(j)), (&fb, Some(j))],
            Join::Cat(j),
            |x| matmul_whole(d, &x[0], &x[1], &chunk_batch(x)),
            |x| matmul(d, &x[0], &x[1], &chunk_batch(x)),
        );
    }
    // One product: chunks of the rows of `a`, or of the columns of `b` when `b` is what does not
    // fit (then `a` may split in turn).
    let (ins, at) = if m > 1 && !(n > 1 && over_limit(d, &[&fb])) {
        ([(&fa, Some(nb)), (&fb, None)], nb)
    } else {
        ([(&fa, None), (&fb, Some(nb + 1))], nb + 1)
    };
    split1_rec(
        d,
        "matmul",
        &ins,
        Join::Cat(at),
        |x| matmul_whole(d, &x[0], &x[1], batch),
        |x| matmul(d, &x[0], &x[1], batch),
    )
}

fn matmul_whole(d: &WgpuDevice, a: &Tensor, b: &Tensor, batch: &[usize]) -> Result<Tensor> {
    let op = "matmul";
    storage(d, b, op)?;
    let (a, dt) = f32_compute(op, a)?;
    let (b, _) = f32_compute(op, b)?;
    let (ra, rb) = (a.rank(), b.rank());
    let (m, k, n) = (a.shape()[ra - 2], a.shape()[ra - 1], b.shape()[rb - 1]);
    if b.shape()[rb - 2] != k {
        return Err(Error::shape(
            op,
            format!("inner dims differ: {:?} @ {:?}", a.shape(), b.shape()),
        ));
    }
    let sa: Vec<usize> = batch.iter().copied().chain([m, k]).collect();
    let sb: Vec<usize> = batch.iter().copied().chain([k, n]).collect();
    let (mut a, mut b) = (a.broadcast_to(&sa)?, b.broadcast_to(&sb)?);
    let mut dims = batch_dims(
        batch,
        &a.layout().strides()[..batch.len()],
        &b.layout().strides()[..batch.len()],
    );
    if dims.len() > MAX_BATCH_RANK {
        // Materialising makes the batch dims mergeable.
        (a, b) = (contiguous(d, &a)?, contiguous(d, &b)?);
        dims = batch_dims(
            batch,
            &a.layout().strides()[..batch.len()],
            &b.layout().strides()[..batch.len()],
        );
    }
    let out_shape: Vec<usize> = batch.iter().copied().chain([m, n]).collect();
    let nb = numel(batch);
    // New buffers are zeroed: the k = 0 product.
    let out = d.alloc(op, numel(&out_shape) * 4)?;
    if nb * m * n > 0 && k > 0 {
        let (la, lb) = (a.layout(), b.layout());
        let r = la.rank();
        u32_of(op, "output size", numel(&out_shape))?;
        u32_of(
            op,
            "storage extent",
            la.storage_extent().max(lb.storage_extent()),
        )?;
        let mut p = MatmulParams {
            m: m as u32,
            n: n as u32,
            k: k as u32,
            batch_rank: dims.len() as u32,
            a_row_stride: la.strides()[r - 2] as u32,
            a_col_stride: la.strides()[r - 1] as u32,
            b_row_stride: lb.strides()[r - 2] as u32,
            b_col_stride: lb.strides()[r - 1] as u32,
            a_offset: la.offset() as u32,
            b_offset: lb.offset() as u32,
            ..bytemuck::Zeroable::zeroed()
        };
        for (i, &(e, xa, xb)) in dims.iter().enumerate() {
            (p.batch_shape[i], p.a_batch_strides[i], p.b_batch_strides[i]) =
                (e as u32, xa as u32, xb as u32);
        }
        let (s_a, s_b) = (storage(d, &a, op)?, storage(d, &b, op)?);
        let binds = [Bind(1, s_a.buffer()), Bind(2, s_b.buffer())];
        if m < SKINNY || n < SKINNY {
            p.total = u32_of(op, "output size", nb * m * n)?;
            let grid = d.grid((nb * m * n).div_ceil(ELEM_WG))?;
            d.dispatch(
                &MATMUL,
                "matmul_small",
                bytemuck::bytes_of(&p),
                &binds,
                &[Bind(3, &out)],
                grid,
            )?;
            return tensor(d, out, DType::F32, &out_shape).to_dtype(dt);
        }
        let max_z = d.limits().max_compute_workgroups_per_dimension as usize;
        let mut base = 0;
        while base < nb {
            let z = (nb - base).min(max_z);
            p.batch_base = base as u32;
            let groups = [n.div_ceil(TILE) as u32, m.div_ceil(TILE) as u32, z as u32];
            d.dispatch(
                &MATMUL,
                "matmul",
                bytemuck::bytes_of(&p),
                &binds,
                &[Bind(3, &out)],
                groups,
            )?;
            base += z;
        }
    }
    tensor(d, out, DType::F32, &out_shape).to_dtype(dt)
}
