//! Matmul and batched matmul through the `gemm` crate. Transposed (or otherwise strided) views are
//! passed to gemm as strides; nothing is copied.

use crate::layout::broadcast_shapes;
use crate::{DType, Error, Result, Tensor};
use rayon::prelude::*;

/// A strided matrix operand: element (i, j) is at `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub struct MatRef<'a, T> {
    pub data: &'a [T],
    pub rs: isize,
    pub cs: isize,
}

/// Float types gemm handles natively.
pub trait GemmElem: crate::FloatElem {}
impl GemmElem for f32 {}
impl GemmElem for f64 {}

/// `dst = (accumulate ? dst : 0) + lhs · rhs` for an m×k by k×n product; dst row-major with row
/// stride `dst_rs`. `threads > 1` lets gemm split the product over rayon.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into<T: GemmElem>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    dst_rs: usize,
    accumulate: bool,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        dst.len() >= (m - 1) * dst_rs + n,
        "gemm_into: destination too small (internal invariant)"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * dst_rs..i * dst_rs + n]
                    .iter_mut()
                    .for_each(|v| *v = T::zero());
            }
        }
        return;
    }
    let extent = |r: MatRef<'_, T>, rows: usize, cols: usize| {
        ((rows - 1) as isize * r.rs + (cols - 1) as isize * r.cs) as usize
    };
    assert!(
        extent(lhs, m, k) < lhs.data.len() && extent(rhs, k, n) < rhs.data.len(),
        "gemm_into: operand out of range (internal invariant)"
    );
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the extents of all three operands were checked above; dst is uniquely borrowed.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs,
            lhs.rs,
            rhs.data.as_ptr(),
            rhs.cs,
            rhs.rs,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        );
    }
}

impl Tensor {
    /// `[…, m, k] @ […, k, n] → […, m, n]`, batch dimensions broadcast. 1-D operands are not
    /// promoted: use `unsqueeze`.
    pub fn matmul(&self, rhs: &Tensor) -> Result<Tensor> {
        let op = "matmul";
        let [lhs, rhs] = Tensor::widen_mixed([self, rhs])?;
        let (this, rhs) = (&lhs, &rhs);
        if this.rank() < 2 || rhs.rank() < 2 {
            return Err(Error::shape(
                op,
                format!("needs rank ≥ 2: {:?} @ {:?}", this.shape(), rhs.shape()),
            ));
        }
        if this.dtype() != rhs.dtype() {
            return Err(Error::DTypeMismatch {
                op,
                lhs: this.dtype(),
                rhs: rhs.dtype(),
            });
        }
        let (ra, rb) = (this.rank(), rhs.rank());
        if this.shape()[ra - 1] != rhs.shape()[rb - 2] {
            return Err(Error::shape(
                op,
                format!("inner dims differ: {:?} @ {:?}", this.shape(), rhs.shape()),
            ));
        }
        let batch = broadcast_shapes(op, &this.shape()[..ra - 2], &rhs.shape()[..rb - 2])?;
        crate::backend::dispatch(op, &[this, rhs])?.matmul(this, rhs, &batch)
    }
}

/// The CPU kernel of [`Tensor::matmul`].
pub(crate) fn matmul_cpu(this: &Tensor, rhs: &Tensor, batch: &[usize]) -> Result<Tensor> {
    let op = "matmul";
    let batch = batch.to_vec();
    let (ra, rb) = (this.rank(), rhs.rank());
    let (m, k, n) = (
        this.shape()[ra - 2],
        this.shape()[ra - 1],
        rhs.shape()[rb - 1],
    );
    let dt = this.dtype();
    let (a, b) = (
        this.to_dtype(dt.compute_dtype())?,
        rhs.to_dtype(dt.compute_dtype())?,
    );
    let mut sa = batch.clone();
    sa.extend([m, k]);
    let mut sb = batch.clone();
    sb.extend([k, n]);
    let (la, lb) = (a.layout().broadcast_to(&sa)?, b.layout().broadcast_to(&sb)?);
    let nb: usize = batch.iter().product();
    let mut out_shape = batch.clone();
    out_shape.extend([m, n]);
    // Each operand travels with its broadcast layout; bundling them would only rename them.
    #[allow(clippy::too_many_arguments)]
    fn run<T: GemmElem>(
        a: &Tensor,
        la: &crate::Layout,
        b: &Tensor,
        lb: &crate::Layout,
        nb: usize,
        m: usize,
        n: usize,
        k: usize,
    ) -> Result<Vec<T>> {
        let da = a.cpu("matmul")?.slice::<T>()?;
        let db = b.cpu("matmul")?.slice::<T>()?;
        let mut out = vec![T::zero(); nb * m * n];
        let r = la.rank();
        let offs = |l: &crate::Layout, mut bi: usize| {
            let mut off = l.offset();
            for d in (0..r - 2).rev() {
                off += (bi % l.shape()[d]) * l.strides()[d];
                bi /= l.shape()[d];
            }
            off
        };
        fn mat<'a, T>(l: &crate::Layout, data: &'a [T], off: usize) -> MatRef<'a, T> {
            let r = l.rank();
            MatRef {
                data: &data[off..],
                rs: l.strides()[r - 2] as isize,
                cs: l.strides()[r - 1] as isize,
            }
        }
        let threads = rayon::current_num_threads();
        let flops = m * n * k;
        if nb >= threads && flops < (1 << 22) {
            out.par_chunks_mut((m * n).max(1))
                .enumerate()
                .for_each(|(bi, o)| {
                    gemm_into(
                        m,
                        n,
                        k,
                        o,
                        n,
                        false,
                        mat(la, da, offs(la, bi)),
                        mat(lb, db, offs(lb, bi)),
                        1,
                    );
                });
        } else {
            for (bi, o) in out.chunks_mut((m * n).max(1)).enumerate() {
                gemm_into(
                    m,
                    n,
                    k,
                    o,
                    n,
                    false,
                    mat(la, da, offs(la, bi)),
                    mat(lb, db, offs(lb, bi)),
                    threads,
                );
            }
        }
        Ok(out)
    }
    let out = match a.dtype() {
        DType::F32 => Tensor::from_vec(run::<f32>(&a, &la, &b, &lb, nb, m, n, k)?, &out_shape)?,
        DType::F64 => Tensor::from_vec(run::<f64>(&a, &la, &b, &lb, nb, m, n, k)?, &out_shape)?,
        d => return Err(Error::dtype(op, d)),
    };
    out.to_dtype(dt)
}
