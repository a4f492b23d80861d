//! Reductions over any set of axes, softmax and log-softmax with fused backward.
//!
//! f32 sums accumulate in f64 per output element, in a fixed order, so results do not depend on the
//! thread count.

use crate::dtype::FloatElem;
use crate::{DType, Error, Result, Tensor};
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ReduceOp {
    Sum,
    Mean,
    Max,
    Min,
    /// Variance; `unbiased` divides by n − 1 (torch's default `correction=1`).
    Var {
        unbiased: bool,
    },
    LogSumExp,
}

impl ReduceOp {
    pub fn name(&self) -> &'static str {
        match self {
            ReduceOp::Sum => "sum",
            ReduceOp::Mean => "mean",
            ReduceOp::Max => "max",
            ReduceOp::Min => "min",
            ReduceOp::Var { .. } => "var",
            ReduceOp::LogSumExp => "logsumexp",
        }
    }
}

fn reduce_row<T: FloatElem>(op: ReduceOp, row: &[T]) -> T {
    let n = row.len();
    match op {
        ReduceOp::Sum => T::cast_f64(row.iter().map(|v| v.as_f64()).sum::<f64>()),
        ReduceOp::Mean => T::cast_f64(row.iter().map(|v| v.as_f64()).sum::<f64>() / n as f64),
        ReduceOp::Max => {
            row.iter().copied().fold(
                T::neg_infinity(),
                |m, v| if v > m || v.is_nan() { v } else { m },
            )
        }
        ReduceOp::Min => {
            row.iter().copied().fold(
                T::infinity(),
                |m, v| if v < m || v.is_nan() { v } else { m },
            )
        }
        ReduceOp::Var { unbiased } => {
            let mean = row.iter().map(|v| v.as_f64()).sum::<f64>() / n as f64;
            let ss: f64 = row.iter().map(|v| (v.as_f64() - mean).powi(2)).sum();
            let d = if unbiased { n as f64 - 1.0 } else { n as f64 };
            T::cast_f64(ss / d)
        }
        ReduceOp::LogSumExp => {
            let m = row
                .iter()
                .copied()
                .fold(T::neg_infinity(), |m, v| if v > m { v } else { m });
            if m.is_infinite() {
                return m;
            }
            let s: f64 = row.iter().map(|v| (v.as_f64() - m.as_f64()).exp()).sum();
            T::cast_f64(m.as_f64() + s.ln())
        }
    }
}

impl Tensor {
    /// Permute `axes` to the end and return the contiguous tensor plus (outer shape, row length).
    fn rows_over(&self, op: &'static str, axes: &[usize]) -> Result<(Tensor, Vec<usize>, usize)> {
        let r = self.rank();
        let mut seen = vec![false; r];
        for &a in axes {
            if a >= r || std::mem::replace(&mut seen[a], true) {
                return Err(Error::shape(
                    op,
                    format!("bad axes {axes:?} for shape {:?}", self.shape()),
                ));
            }
        }
        let keep: Vec<usize> = (0..r).filter(|d| !seen[*d]).collect();
        let perm: Vec<usize> = keep.iter().copied().chain(axes.iter().copied()).collect();
        let t = self.permute(&perm)?.contiguous()?;
        let outer: Vec<usize> = keep.iter().map(|&d| self.shape()[d]).collect();
        let len = axes.iter().map(|&a| self.shape()[a]).product();
        Ok((t, outer, len))
    }

    fn reduced_shape(&self, axes: &[usize], keepdim: bool) -> Vec<usize> {
        (0..self.rank())
            .filter_map(|d| {
                if axes.contains(&d) {
                    keepdim.then_some(1)
                } else {
                    Some(self.shape()[d])
                }
            })
            .collect()
    }

    pub fn reduce(&self, op: ReduceOp, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        self.device().backend().reduce(self, op, axes, keepdim)
    }

    pub fn sum(&self, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        self.reduce(ReduceOp::Sum, axes, keepdim)
    }
    pub fn mean(&self, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        self.reduce(ReduceOp::Mean, axes, keepdim)
    }
    pub fn max(&self, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        self.reduce(ReduceOp::Max, axes, keepdim)
    }
    pub fn min(&self, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        self.reduce(ReduceOp::Min, axes, keepdim)
    }
    pub fn var(&self, axes: &[usize], keepdim: bool, unbiased: bool) -> Result<Tensor> {
        self.reduce(ReduceOp::Var { unbiased }, axes, keepdim)
    }
    pub fn logsumexp(&self, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        self.reduce(ReduceOp::LogSumExp, axes, keepdim)
    }
    pub fn sum_all(&self) -> Result<Tensor> {
        let axes: Vec<usize> = (0..self.rank()).collect();
        self.sum(&axes, false)
    }
    pub fn mean_all(&self) -> Result<Tensor> {
        let axes: Vec<usize> = (0..self.rank()).collect();
        self.mean(&axes, false)
    }

    /// Checks that every element lies in `[lo, hi]` (a NaN does not), with the same verdict on
    /// every device: on the CPU now; on wgpu the test runs there and is judged at the next
    /// synchronisation (a training step's single read), whose error is then this one. The error
    /// names `op`, the range and the first offending element (its value on the CPU).
    pub fn check_range(&self, op: &'static str, lo: f64, hi: f64) -> Result<()> {
        let describe = move |i: usize, v: Option<f64>| {
            let got = v.map(|v| format!("{v} at element {i}")).unwrap_or_else(|| {
                format!("element {i} outside it (found on the device; reported at the next synchronisation)")
            });
            Error::arg(op, format!("values must lie in [{lo}, {hi}], got {got}"))
        };
        self.device()
            .backend()
            .check_range(self, op, lo, hi, Box::new(describe))
    }

    /// Index of the first maximum along `axis` (NaN counts as maximal, as torch), as i64 on the
    /// CPU and u32 on wgpu (which has no i64; a float input is required there).
    pub fn argmax(&self, axis: usize, keepdim: bool) -> Result<Tensor> {
        if axis >= self.rank() || self.shape()[axis] == 0 {
            return Err(Error::shape(
                "argmax",
                format!("axis {axis} of {:?} is missing or empty", self.shape()),
            ));
        }
        self.device().backend().argmax(self, axis, keepdim)
    }

    /// Sum a broadcast gradient back to `shape` (the backward of `broadcast_to`).
    pub fn sum_to_shape(&self, shape: &[usize]) -> Result<Tensor> {
        if self.shape() == shape {
            return Ok(self.clone());
        }
        let r = self.rank();
        if shape.len() > r {
            return Err(Error::shape(
                "sum_to_shape",
                format!("{:?} to {shape:?}", self.shape()),
            ));
        }
        let lead = r - shape.len();
        let mut axes: Vec<usize> = (0..lead).collect();
        for (i, &d) in shape.iter().enumerate() {
            if d == 1 && self.shape()[lead + i] != 1 {
                axes.push(lead + i);
            } else if d != self.shape()[lead + i] {
                return Err(Error::shape(
                    "sum_to_shape",
                    format!("{:?} to {shape:?}", self.shape()),
                ));
            }
        }
        self.sum(&axes, true)?.reshape(shape)
    }

    /// Softmax along `axis` (max-subtracted).
    pub fn softmax(&self, axis: usize) -> Result<Tensor> {
        self.softmax_impl(axis, false)
    }

    pub fn log_softmax(&self, axis: usize) -> Result<Tensor> {
        self.softmax_impl(axis, true)
    }

    fn softmax_impl(&self, axis: usize, log: bool) -> Result<Tensor> {
        self.device().backend().softmax(self, axis, log)
    }

    /// Fused softmax backward from the output `y`: `y ⊙ (g − Σ g⊙y)`; for log-softmax
    /// `g − exp(y) Σ g`.
    pub fn softmax_backward(y: &Tensor, grad: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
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
        crate::backend::dispatch(name, &[y, grad])?.softmax_backward(y, grad, axis, log)
    }
}

/// The CPU kernel of [`Tensor::reduce`].
pub(crate) fn reduce_cpu(
    t_in: &Tensor,
    op: ReduceOp,
    axes: &[usize],
    keepdim: bool,
) -> Result<Tensor> {
    let (x, dt) = crate::ops::unary::float_compute(op.name(), t_in)?;
    if x.numel() == 0 && !matches!(op, ReduceOp::Sum) {
        return Err(Error::shape(
            op.name(),
            format!("reduction of an empty tensor {:?}", t_in.shape()),
        ));
    }
    let (t, _outer, len) = x.rows_over(op.name(), axes)?;
    let out_shape = x.reduced_shape(axes, keepdim);
    fn run<T: FloatElem>(op: ReduceOp, t: &Tensor, len: usize, shape: &[usize]) -> Result<Tensor> {
        let s = t.cpu_data::<T>("reduce")?;
        // An empty reduced axis still gives one (zero) value per output element.
        let rows = s
            .len()
            .checked_div(len)
            .unwrap_or_else(|| crate::layout::numel(shape));
        let v: Vec<T> = if len == 0 {
            vec![T::zero(); rows]
        } else {
            s.par_chunks(len)
                .with_min_len(64)
                .map(|row| reduce_row(op, row))
                .collect()
        };
        Tensor::from_vec(v, shape)
    }
    let out = match x.dtype() {
        DType::F32 => run::<f32>(op, &t, len, &out_shape)?,
        DType::F64 => run::<f64>(op, &t, len, &out_shape)?,
        d => return Err(Error::dtype(op.name(), d)),
    };
    out.to_dtype(dt)
}

/// The CPU kernel of [`Tensor::softmax`] and [`Tensor::log_softmax`].
pub(crate) fn softmax_cpu(t: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
    let name = if log { "log_softmax" } else { "softmax" };
    let (x, dt) = crate::ops::unary::float_compute(name, t)?;
    let last = x
        .rank()
        .checked_sub(1)
        .ok_or_else(|| Error::shape(name, "scalar input"))?;
    let xt = x.transpose(axis, last)?.contiguous()?;
    let len = xt.shape()[last];
    fn run<T: FloatElem>(t: &Tensor, len: usize, log: bool) -> Result<Vec<T>> {
        let s = t.cpu_data::<T>("softmax")?;
        let mut out = vec![T::zero(); s.len()];
        if len == 0 {
            return Ok(out);
        }
        out.par_chunks_mut(len)
            .zip(s.par_chunks(len))
            .with_min_len(16)
            .for_each(|(o, row)| {
                let m = row
                    .iter()
                    .copied()
                    .fold(T::neg_infinity(), |m, v| if v > m { v } else { m });
                // Accumulate in f64: rows can be long (attention, LPIPS) and f32 sums drift.
                let mut sum = 0.0f64;
                for (o, &v) in o.iter_mut().zip(row) {
                    *o = (v - m).exp();
                    sum += o.as_f64();
                }
                let sum = T::cast_f64(sum);
                if log {
                    let ls = sum.ln();
                    o.iter_mut().zip(row).for_each(|(o, &v)| *o = v - m - ls);
                } else {
                    let inv = T::one() / sum;
                    o.iter_mut().for_each(|o| *o = *o * inv);
                }
            });
        Ok(out)
    }
    let v = match x.dtype() {
        DType::F32 => Tensor::from_vec(run::<f32>(&xt, len, log)?, xt.shape())?,
        DType::F64 => Tensor::from_vec(run::<f64>(&xt, len, log)?, xt.shape())?,
        d => return Err(Error::dtype(name, d)),
    };
    v.transpose(axis, last)?.contiguous()?.to_dtype(dt)
}

/// The CPU kernel of [`Tensor::softmax_backward`].
pub(crate) fn softmax_backward_cpu(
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
    let (yc, dt) = crate::ops::unary::float_compute(name, y)?;
    let g = grad.to_dtype(yc.dtype())?;
    let last = yc.rank() - 1;
    let yt = yc.transpose(axis, last)?.contiguous()?;
    let gt = g.transpose(axis, last)?.contiguous()?;
    let len = yt.shape()[last];
    fn run<T: FloatElem>(y: &Tensor, g: &Tensor, len: usize, log: bool) -> Result<Vec<T>> {
        let (ys, gs) = (
            y.cpu_data::<T>("softmax_backward")?,
            g.cpu_data::<T>("softmax_backward")?,
        );
        let mut out = vec![T::zero(); ys.len()];
        if len == 0 {
            return Ok(out);
        }
        out.par_chunks_mut(len)
            .zip(ys.par_chunks(len).zip(gs.par_chunks(len)))
            .with_min_len(16)
            .for_each(|(o, (y, g))| {
                if log {
                    let s = T::cast_f64(g.iter().map(|g| g.as_f64()).sum::<f64>());
                    o.iter_mut()
                        .zip(y.iter().zip(g))
                        .for_each(|(o, (&y, &g))| *o = g - y.exp() * s);
                } else {
                    let s = T::cast_f64(
                        y.iter()
                            .zip(g)
                            .map(|(&y, &g)| y.as_f64() * g.as_f64())
                            .sum::<f64>(),
                    );
                    o.iter_mut()
                        .zip(y.iter().zip(g))
                        .for_each(|(o, (&y, &g))| *o = y * (g - s));
                }
            });
        Ok(out)
    }
    let v = match yc.dtype() {
        DType::F32 => Tensor::from_vec(run::<f32>(&yt, &gt, len, log)?, yt.shape())?,
        DType::F64 => Tensor::from_vec(run::<f64>(&yt, &gt, len, log)?, yt.shape())?,
        d => return Err(Error::dtype(name, d)),
    };
    v.transpose(axis, last)?.contiguous()?.to_dtype(dt)
}

/// The CPU kernel of [`Tensor::argmax`] (i64 indices).
pub(crate) fn argmax_cpu(t: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    let x = t.to_dtype(DType::F64)?;
    let (rows, _outer, len) = x.rows_over("argmax", &[axis])?;
    let s = rows.cpu_data::<f64>("argmax")?;
    let v: Vec<i64> = s
        .chunks(len)
        .map(|row| {
            let mut best = 0;
            for (i, &v) in row.iter().enumerate() {
                if row[best].is_nan() {
                    break;
                }
                if v > row[best] || v.is_nan() {
                    best = i;
                }
            }
            best as i64
        })
        .collect();
    Tensor::from_vec(v, &x.reduced_shape(&[axis], keepdim))
}
