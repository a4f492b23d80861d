//! Reductions, softmax and log-softmax (fused backward from the saved output).

use crate::Var;
use lgaa_tensor::ops::reduce::ReduceOp;
use lgaa_tensor::{CmpOp, Result, Tensor};

/// The shape of `x` with `axes` set to 1 (the keepdim shape).
fn keep_shape(x: &[usize], axes: &[usize]) -> Vec<usize> {
    x.iter()
        .enumerate()
        .map(|(d, &s)| if axes.contains(&d) { 1 } else { s })
        .collect()
}

impl Var {
    pub fn reduce(&self, op: ReduceOp, axes: &[usize], keepdim: bool) -> Result<Var> {
        let y = self.value().reduce(op, axes, keepdim)?;
        let x = self.value().clone();
        let axes = axes.to_vec();
        let yk = y.reshape(&keep_shape(x.shape(), &axes))?;
        let n: usize = axes.iter().map(|&a| x.shape()[a]).product();
        let name = op.name();
        Ok(Var::from_op(name, y, &[self], move |g| {
            let gk = g.reshape(&keep_shape(x.shape(), &axes))?;
            let gx = match op {
                // A broadcast view: no copy of the upstream gradient.
                ReduceOp::Sum => gk.broadcast_to(x.shape())?,
                ReduceOp::Mean => gk.scale(1.0 / n as f64)?.broadcast_to(x.shape())?,
                // As torch.amax/amin: ties share the gradient equally.
                ReduceOp::Max | ReduceOp::Min => {
                    let mask = x.cmp(&yk, CmpOp::Eq)?.to_dtype(x.dtype())?;
                    let count = mask.sum(&axes, true)?;
                    mask.broadcast_mul(&gk.div(&count)?)?
                }
                ReduceOp::Var { unbiased } => {
                    let mean = x.mean(&axes, true)?;
                    let d = if unbiased { n as f64 - 1.0 } else { n as f64 };
                    x.broadcast_sub(&mean)?.broadcast_mul(&gk)?.scale(2.0 / d)?
                }
                ReduceOp::LogSumExp => x.broadcast_sub(&yk)?.exp()?.broadcast_mul(&gk)?,
            };
            Ok(vec![Some(gx)])
        }))
    }

    pub fn sum(&self, axes: &[usize], keepdim: bool) -> Result<Var> {
        self.reduce(ReduceOp::Sum, axes, keepdim)
    }
    pub fn mean(&self, axes: &[usize], keepdim: bool) -> Result<Var> {
        self.reduce(ReduceOp::Mean, axes, keepdim)
    }
    pub fn max(&self, axes: &[usize], keepdim: bool) -> Result<Var> {
        self.reduce(ReduceOp::Max, axes, keepdim)
    }
    pub fn min(&self, axes: &[usize], keepdim: bool) -> Result<Var> {
        self.reduce(ReduceOp::Min, axes, keepdim)
    }
    pub fn var(&self, axes: &[usize], keepdim: bool, unbiased: bool) -> Result<Var> {
        self.reduce(ReduceOp::Var { unbiased }, axes, keepdim)
    }
    pub fn logsumexp(&self, axes: &[usize], keepdim: bool) -> Result<Var> {
        self.reduce(ReduceOp::LogSumExp, axes, keepdim)
    }
    pub fn sum_all(&self) -> Result<Var> {
        let axes: Vec<usize> = (0..self.shape().len()).collect();
        self.sum(&axes, false)
    }
    pub fn mean_all(&self) -> Result<Var> {
        let axes: Vec<usize> = (0..self.shape().len()).collect();
        self.mean(&axes, false)
    }

    pub fn softmax(&self, axis: usize) -> Result<Var> {
        self.softmax_impl(axis, false)
    }
    pub fn log_softmax(&self, axis: usize) -> Result<Var> {
        self.softmax_impl(axis, true)
    }

    fn softmax_impl(&self, axis: usize, log: bool) -> Result<Var> {
        let y = if log {
            self.value().log_softmax(axis)?
        } else {
            self.value().softmax(axis)?
        };
        let ys = y.clone();
        Ok(Var::from_op(
            if log { "log_softmax" } else { "softmax" },
            y,
            &[self],
            move |g| Ok(vec![Some(Tensor::softmax_backward(&ys, g, axis, log)?)]),
        ))
    }
}
