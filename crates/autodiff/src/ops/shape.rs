//! Views and data movement: their gradients are the inverse views (permute, reshape), sums
//! (broadcast), zero-padding (narrow) and scatters (index_select, gather).

use crate::Var;
use lgaa_tensor::{DType, Error, Result, Tensor};

impl Var {
    pub fn reshape(&self, shape: &[usize]) -> Result<Var> {
        let y = self.value().reshape(shape)?;
        let s = self.shape().to_vec();
        Ok(Var::from_op("reshape", y, &[self], move |g| {
            Ok(vec![Some(g.reshape(&s)?)])
        }))
    }

    pub fn flatten_all(&self) -> Result<Var> {
        self.reshape(&[self.value().numel()])
    }

    pub fn unsqueeze(&self, dim: usize) -> Result<Var> {
        let mut s = self.shape().to_vec();
        if dim > s.len() {
            return Err(Error::shape(
                "unsqueeze",
                format!("dim {dim} for shape {s:?}"),
            ));
        }
        s.insert(dim, 1);
        self.reshape(&s)
    }

    pub fn squeeze(&self, dim: usize) -> Result<Var> {
        let y = self.value().squeeze(dim)?;
        let s = y.shape().to_vec();
        self.reshape(&s)
    }

    pub fn permute(&self, dims: &[usize]) -> Result<Var> {
        let y = self.value().permute(dims)?;
        let mut inv = vec![0; dims.len()];
        for (i, &d) in dims.iter().enumerate() {
            inv[d] = i;
        }
        Ok(Var::from_op("permute", y, &[self], move |g| {
            Ok(vec![Some(g.permute(&inv)?)])
        }))
    }

    pub fn transpose(&self, a: usize, b: usize) -> Result<Var> {
        let mut dims: Vec<usize> = (0..self.shape().len()).collect();
        if a >= dims.len() || b >= dims.len() {
            return Err(Error::shape(
                "transpose",
                format!("dims {a}, {b} of shape {:?}", self.shape()),
            ));
        }
        dims.swap(a, b);
        self.permute(&dims)
    }

    pub fn t(&self) -> Result<Var> {
        let r = self.shape().len();
        if r < 2 {
            return Err(Error::shape(
                "t",
                format!("needs rank ≥ 2, got {:?}", self.shape()),
            ));
        }
        self.transpose(r - 2, r - 1)
    }

    pub fn contiguous(&self) -> Result<Var> {
        let y = self.value().contiguous()?;
        Ok(Var::from_op("contiguous", y, &[self], |g| {
            Ok(vec![Some(g.clone())])
        }))
    }

    pub fn broadcast_to(&self, shape: &[usize]) -> Result<Var> {
        let y = self.value().broadcast_to(shape)?;
        let s = self.shape().to_vec();
        Ok(Var::from_op("broadcast_to", y, &[self], move |g| {
            Ok(vec![Some(g.sum_to_shape(&s)?)])
        }))
    }

    pub fn narrow(&self, dim: usize, start: usize, len: usize) -> Result<Var> {
        let y = self.value().narrow(dim, start, len)?;
        let s = self.shape().to_vec();
        Ok(Var::from_op("narrow", y, &[self], move |g| {
            Ok(vec![Some(pad_along(g, &s, dim, start)?)])
        }))
    }

    pub fn cat(vars: &[&Var], dim: usize) -> Result<Var> {
        let ts: Vec<&Tensor> = vars.iter().map(|v| v.value()).collect();
        let y = Tensor::cat(&ts, dim)?;
        let sizes: Vec<usize> = vars.iter().map(|v| v.shape()[dim]).collect();
        Ok(Var::from_op("cat", y, vars, move |g| {
            g.split(&sizes, dim)?
                .into_iter()
                .map(|p| p.contiguous().map(Some))
                .collect::<Result<_>>()
        }))
    }

    pub fn stack(vars: &[&Var], dim: usize) -> Result<Var> {
        let us: Vec<Var> = vars
            .iter()
            .map(|v| v.unsqueeze(dim))
            .collect::<Result<_>>()?;
        Var::cat(&us.iter().collect::<Vec<_>>(), dim)
    }

    pub fn split(&self, sizes: &[usize], dim: usize) -> Result<Vec<Var>> {
        let mut start = 0;
        sizes
            .iter()
            .map(|&s| {
                let v = self.narrow(dim, start, s);
                start += s;
                v
            })
            .collect()
    }

    pub fn chunk(&self, n: usize, dim: usize) -> Result<Vec<Var>> {
        let sizes: Vec<usize> = self
            .value()
            .chunk(n, dim)?
            .iter()
            .map(|t| t.shape()[dim])
            .collect();
        self.split(&sizes, dim)
    }

    pub fn index_select(&self, idx: &Tensor, dim: usize) -> Result<Var> {
        let y = self.value().index_select(idx, dim)?;
        let (s, idx) = (self.shape().to_vec(), idx.clone());
        let dt = self.value().dtype();
        Ok(Var::from_op("index_select", y, &[self], move |g| {
            // index_add: expand the index along `dim` to the gradient's shape and scatter.
            let mut ishape = vec![1; g.rank()];
            ishape[dim] = idx.numel();
            let full = index_on(&idx, g)?
                .reshape(&ishape)?
                .broadcast_to(g.shape())?
                .contiguous()?;
            Ok(vec![Some(
                Tensor::zeros(&s, dt, g.device())?.scatter_add(&full, g, dim)?,
            )])
        }))
    }

    pub fn gather(&self, idx: &Tensor, dim: usize) -> Result<Var> {
        let y = self.value().gather(idx, dim)?;
        let (s, idx) = (self.shape().to_vec(), idx.clone());
        let dt = self.value().dtype();
        Ok(Var::from_op("gather", y, &[self], move |g| {
            Ok(vec![Some(Tensor::zeros(&s, dt, g.device())?.scatter_add(
                &index_on(&idx, g)?,
                &g.contiguous()?,
                dim,
            )?)])
        }))
    }

    pub fn scatter_add(&self, idx: &Tensor, src: &Var, dim: usize) -> Result<Var> {
        let y = self.value().scatter_add(idx, src.value(), dim)?;
        let idx = idx.clone();
        Ok(Var::from_op("scatter_add", y, &[self, src], move |g| {
            Ok(vec![Some(g.clone()), Some(g.gather(&idx, dim)?)])
        }))
    }
}

/// Embed `g` into zeros of `shape` at offset `start` along `dim` (the backward of narrow).
pub(crate) fn pad_along(g: &Tensor, shape: &[usize], dim: usize, start: usize) -> Result<Tensor> {
    let mut parts = Vec::with_capacity(3);
    let mut before = shape.to_vec();
    before[dim] = start;
    let mut after = shape.to_vec();
    after[dim] = shape[dim] - start - g.shape()[dim];
    let zb = Tensor::zeros(&before, g.dtype(), g.device())?;
    let za = Tensor::zeros(&after, g.dtype(), g.device())?;
    if start > 0 {
        parts.push(&zb);
    }
    parts.push(g);
    if after[dim] > 0 {
        parts.push(&za);
    }
    Tensor::cat(&parts, dim)
}

/// An index for a scatter into `g`'s device, moved there explicitly (u32: the index dtype
/// every backend stores).
fn index_on(idx: &Tensor, g: &Tensor) -> lgaa_tensor::Result<Tensor> {
    idx.to_dtype(DType::U32)?.to_device(g.device())
}
