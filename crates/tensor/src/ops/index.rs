//! Joining, splitting and indexing: cat, stack, split/chunk, index_select, gather, scatter_add.
//! Index tensors are i64 or u32; out-of-range indices are errors naming the bad value.

use crate::{with_dtype, DType, Element, Error, Result, Tensor};

/// The index values (i64 or u32, on any device) as usize, each checked against `bound`.
pub(crate) fn indices(op: &'static str, idx: &Tensor, bound: usize) -> Result<Vec<usize>> {
    let v: Vec<i64> = match idx.dtype() {
        DType::I64 => idx.to_vec::<i64>()?,
        DType::U32 => idx.to_vec::<u32>()?.into_iter().map(|v| v as i64).collect(),
        d => {
            return Err(Error::DType {
                op,
                dtype: d,
                details: " (indices must be i64 or u32)".into(),
            })
        }
    };
    v.into_iter()
        .map(|i| {
            if i < 0 || i as usize >= bound {
                Err(Error::arg(
                    op,
                    format!("index {i} out of range for size {bound}"),
                ))
            } else {
                Ok(i as usize)
            }
        })
        .collect()
}

/// (outer, dim, inner) extents around `dim` of a contiguous shape.
fn split3(shape: &[usize], dim: usize) -> (usize, usize, usize) {
    (
        shape[..dim].iter().product(),
        shape[dim],
        shape[dim + 1..].iter().product(),
    )
}

impl Tensor {
    /// Concatenate along `dim`; all other dims must agree.
    pub fn cat(tensors: &[&Tensor], dim: usize) -> Result<Tensor> {
        let first = *tensors
            .first()
            .ok_or_else(|| Error::arg("cat", "no tensors"))?;
        // Half-precision parts next to f32/f64 ones are widened (see `DType::mixed_with`).
        if let Some(dt) = tensors
            .iter()
            .try_fold(first.dtype(), |d, t| d.mixed_with(t.dtype()))
            .filter(|&dt| tensors.iter().any(|t| t.dtype() != dt))
        {
            let wide = tensors
                .iter()
                .map(|t| t.to_dtype(dt))
                .collect::<Result<Vec<_>>>()?;
            return Tensor::cat(&wide.iter().collect::<Vec<_>>(), dim);
        }
        if dim >= first.rank() {
            return Err(Error::shape(
                "cat",
                format!("dim {dim} for shape {:?}", first.shape()),
            ));
        }
        for t in tensors {
            let ok = t.rank() == first.rank()
                && t.dtype() == first.dtype()
                && (0..t.rank()).all(|d| d == dim || t.shape()[d] == first.shape()[d]);
            if !ok {
                let shapes: Vec<_> = tensors
                    .iter()
                    .map(|t| (t.shape().to_vec(), t.dtype()))
                    .collect();
                return Err(Error::shape(
                    "cat",
                    format!("incompatible inputs along dim {dim}: {shapes:?}"),
                ));
            }
        }
        let mut shape = first.shape().to_vec();
        shape[dim] = tensors.iter().map(|t| t.shape()[dim]).sum();
        crate::backend::dispatch("cat", tensors)?.cat(tensors, dim)
    }

    pub fn stack(tensors: &[&Tensor], dim: usize) -> Result<Tensor> {
        let us: Vec<Tensor> = tensors
            .iter()
            .map(|t| t.unsqueeze(dim))
            .collect::<Result<_>>()?;
        Tensor::cat(&us.iter().collect::<Vec<_>>(), dim)
    }

    /// Views of consecutive pieces of the given sizes along `dim`.
    pub fn split(&self, sizes: &[usize], dim: usize) -> Result<Vec<Tensor>> {
        if dim >= self.rank() || sizes.iter().sum::<usize>() != self.shape()[dim] {
            return Err(Error::shape(
                "split",
                format!("sizes {sizes:?} along dim {dim} of {:?}", self.shape()),
            ));
        }
        let mut start = 0;
        sizes
            .iter()
            .map(|&s| {
                let t = self.narrow(dim, start, s);
                start += s;
                t
            })
            .collect()
    }

    /// `n` views of (nearly) equal size along `dim`, as torch.chunk.
    pub fn chunk(&self, n: usize, dim: usize) -> Result<Vec<Tensor>> {
        if n == 0 || dim >= self.rank() {
            return Err(Error::arg(
                "chunk",
                format!("{n} chunks along dim {dim} of {:?}", self.shape()),
            ));
        }
        let d = self.shape()[dim];
        let step = d.div_ceil(n).max(1);
        let mut sizes = vec![];
        let mut left = d;
        while left > 0 {
            let s = step.min(left);
            sizes.push(s);
            left -= s;
        }
        self.split(&sizes, dim)
    }

    /// Rows of `dim` picked by a 1-D index tensor.
    pub fn index_select(&self, idx: &Tensor, dim: usize) -> Result<Tensor> {
        if dim >= self.rank() || idx.rank() != 1 {
            return Err(Error::shape(
                "index_select",
                format!(
                    "dim {dim} of {:?} with index {:?}",
                    self.shape(),
                    idx.shape()
                ),
            ));
        }
        crate::backend::dispatch("index_select", &[self, idx])?.index_select(self, idx, dim)
    }

    /// torch.gather: `out[..., j, ...] = self[..., idx[..., j, ...], ...]` along `dim`; `idx` has the
    /// rank of `self` and no larger extents elsewhere.
    pub fn gather(&self, idx: &Tensor, dim: usize) -> Result<Tensor> {
        let ok = dim < self.rank()
            && idx.rank() == self.rank()
            && (0..self.rank()).all(|d| d == dim || idx.shape()[d] <= self.shape()[d]);
        if !ok {
            return Err(Error::shape(
                "gather",
                format!(
                    "dim {dim} of {:?} with index {:?}",
                    self.shape(),
                    idx.shape()
                ),
            ));
        }
        crate::backend::dispatch("gather", &[self, idx])?.gather(self, idx, dim)
    }

    /// torch.scatter_add: a copy of `self` with `src[..., j, ...]` added at `idx[..., j, ...]` along
    /// `dim`. Additions happen in index order, so the result is deterministic.
    pub fn scatter_add(&self, idx: &Tensor, src: &Tensor, dim: usize) -> Result<Tensor> {
        let ok = dim < self.rank()
            && idx.shape() == src.shape()
            && idx.rank() == self.rank()
            && (0..self.rank()).all(|d| d == dim || idx.shape()[d] <= self.shape()[d]);
        if !ok || src.dtype() != self.dtype() {
            return Err(Error::shape(
                "scatter_add",
                format!(
                    "dim {dim}: self {:?} {}, index {:?}, src {:?} {}",
                    self.shape(),
                    self.dtype(),
                    idx.shape(),
                    src.shape(),
                    src.dtype()
                ),
            ));
        }
        // Index and source are never moved behind the caller's back.
        for (what, t) in [("index", idx), ("source", src)] {
            if !t.device().same(self.device()) {
                return Err(Error::DeviceMismatch {
                    op: "scatter_add",
                    lhs: format!("target on {}", self.device()),
                    rhs: format!("{what} on {} (move it with to_device first)", t.device()),
                });
            }
        }
        crate::backend::dispatch("scatter_add", &[self, idx, src])?.scatter_add(self, idx, src, dim)
    }
}

/// Visits every coordinate of `shape` in row-major order with the matching flat index value.
fn for_each_index<U>(
    shape: &[usize],
    ix: &[usize],
    mut f: impl FnMut(&[usize], usize) -> U,
) -> Vec<U> {
    let mut coord = vec![0usize; shape.len()];
    let mut out = Vec::with_capacity(ix.len());
    for &i in ix {
        out.push(f(&coord, i));
        for d in (0..shape.len()).rev() {
            coord[d] += 1;
            if coord[d] < shape[d] {
                break;
            }
            coord[d] = 0;
        }
    }
    out
}

/// The CPU kernel of [`Tensor::cat`].
pub(crate) fn cat_cpu(tensors: &[&Tensor], dim: usize) -> Result<Tensor> {
    let first = tensors[0];
    let mut shape = first.shape().to_vec();
    shape[dim] = tensors.iter().map(|t| t.shape()[dim]).sum();
    let (outer, total, inner) = split3(&shape, dim);
    with_dtype!(first.dtype(), T => {
        let parts: Vec<_> = tensors.iter().map(|t| t.cpu_data::<T>("cat")).collect::<Result<_>>()?;
        let mut out: Vec<T> = Vec::with_capacity(outer * total * inner);
        for o in 0..outer {
            for (p, t) in parts.iter().zip(tensors) {
                let w = t.shape()[dim] * inner;
                out.extend_from_slice(&p[o * w..(o + 1) * w]);
            }
        }
        Tensor::from_vec(out, &shape)
    })
}

/// The CPU kernel of [`Tensor::index_select`].
pub(crate) fn index_select_cpu(t: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
    let ix = indices("index_select", idx, t.shape()[dim])?;
    let (outer, d, inner) = split3(t.shape(), dim);
    let mut shape = t.shape().to_vec();
    shape[dim] = ix.len();
    let x = t;
    with_dtype!(x.dtype(), T => {
        let s = x.cpu_data::<T>("index_select")?;
        let mut out: Vec<T> = Vec::with_capacity(outer * ix.len() * inner);
        for o in 0..outer {
            for &i in &ix {
                let b = (o * d + i) * inner;
                out.extend_from_slice(&s[b..b + inner]);
            }
        }
        Tensor::from_vec(out, &shape)
    })
}

/// The CPU kernel of [`Tensor::gather`].
pub(crate) fn gather_cpu(t: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
    let ix = indices("gather", idx, t.shape()[dim])?;
    let x = t;
    let strides = crate::layout::contiguous_strides(t.shape());
    let ishape = idx.shape().to_vec();
    with_dtype!(x.dtype(), T => {
        let s = x.cpu_data::<T>("gather")?;
        let out: Vec<T> = for_each_index(&ishape, &ix, |coord, i| {
            let mut off = 0;
            for (d, &c) in coord.iter().enumerate() {
                off += if d == dim { i } else { c } * strides[d];
            }
            s[off]
        });
        Tensor::from_vec(out, &ishape)
    })
}

/// The CPU kernel of [`Tensor::scatter_add`].
pub(crate) fn scatter_add_cpu(
    t: &Tensor,
    idx: &Tensor,
    src: &Tensor,
    dim: usize,
) -> Result<Tensor> {
    let ix = indices("scatter_add", idx, t.shape()[dim])?;
    let x = t;
    let strides = crate::layout::contiguous_strides(t.shape());
    let ishape = idx.shape().to_vec();
    with_dtype!(x.dtype(), T => {
        let mut out: Vec<T> = x.cpu_data::<T>("scatter_add")?.into_owned();
        let sv = src.cpu_data::<T>("scatter_add")?.into_owned();
        let targets: Vec<usize> = for_each_index(&ishape, &ix, |coord, i| {
            coord.iter().enumerate().map(|(d, &c)| if d == dim { i } else { c } * strides[d]).sum()
        });
        for (t, v) in targets.into_iter().zip(sv) {
            out[t] = T::cast_f64(out[t].as_f64() + v.as_f64());
        }
        Tensor::from_vec(out, t.shape())
    })
}
