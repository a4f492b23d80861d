//! Unary and binary elementwise ops. Backward uses the tensor crate's fused kernels
//! (`unary_backward`, `binary_backward`); broadcast gradients are summed back to input shapes.

use crate::Var;
use lgaa_tensor::{BinaryOp, Result, Tensor, UnaryOp};

impl Var {
    pub fn unary(&self, op: UnaryOp) -> Result<Var> {
        let y = self.value().unary(op)?;
        let x = self.value().clone();
        Ok(Var::from_op(op.name(), y, &[self], move |g| {
            if !op.has_grad() {
                return Ok(vec![Some(g.zeros_like()?)]);
            }
            Ok(vec![Some(x.unary_backward(op, g)?)])
        }))
    }

    /// Elementwise op with numpy broadcasting.
    pub fn broadcast_binary(&self, rhs: &Var, op: BinaryOp) -> Result<Var> {
        let y = self.value().broadcast_binary(rhs.value(), op)?;
        let (a, b) = (self.value().clone(), rhs.value().clone());
        let (ta, tb) = (self.is_tracked(), rhs.is_tracked());
        Ok(Var::from_op(op.name(), y, &[self, rhs], move |g| {
            let (ga, gb) = match op {
                // Rules that need at most one product each: compute only the tracked side.
                BinaryOp::Add => (ta.then(|| g.clone()), tb.then(|| g.clone())),
                BinaryOp::Sub => (
                    ta.then(|| g.clone()),
                    if tb { Some(g.neg()?) } else { None },
                ),
                BinaryOp::Mul => (
                    if ta { Some(g.broadcast_mul(&b)?) } else { None },
                    if tb { Some(g.broadcast_mul(&a)?) } else { None },
                ),
                BinaryOp::Div if !tb => (Some(g.broadcast_div(&b)?), None),
                _ => {
                    let (ga, gb) = Tensor::binary_backward(&a, &b, op, g)?;
                    (ta.then_some(ga), tb.then_some(gb))
                }
            };
            Ok(vec![
                match ga {
                    Some(ga) => Some(ga.sum_to_shape(a.shape())?),
                    None => None,
                },
                match gb {
                    Some(gb) => Some(gb.sum_to_shape(b.shape())?),
                    None => None,
                },
            ])
        }))
    }

    /// Elementwise op on equal shapes.
    pub fn binary(&self, rhs: &Var, op: BinaryOp) -> Result<Var> {
        if self.shape() != rhs.shape() {
            return Err(lgaa_tensor::Error::shape(
                op.name(),
                format!(
                    "{:?} vs {:?} (use broadcast_{} to broadcast)",
                    self.shape(),
                    rhs.shape(),
                    op.name()
                ),
            ));
        }
        self.broadcast_binary(rhs, op)
    }
}

macro_rules! unary_methods {
    ($($name:ident => $op:expr),* $(,)?) => {
        impl Var { $(pub fn $name(&self) -> Result<Var> { self.unary($op) })* }
    };
}

unary_methods!(
    neg => UnaryOp::Neg, abs => UnaryOp::Abs, exp => UnaryOp::Exp, log => UnaryOp::Log,
    sqrt => UnaryOp::Sqrt, rsqrt => UnaryOp::Rsqrt, sin => UnaryOp::Sin, cos => UnaryOp::Cos,
    tanh => UnaryOp::Tanh, sigmoid => UnaryOp::Sigmoid, relu => UnaryOp::Relu, silu => UnaryOp::Silu,
    gelu => UnaryOp::GeluErf, gelu_tanh => UnaryOp::GeluTanh,
    softplus => UnaryOp::Softplus { beta: 1.0, threshold: 20.0 }, sign => UnaryOp::Sign,
);

macro_rules! binary_methods {
    ($($name:ident, $bname:ident => $op:expr),* $(,)?) => {
        impl Var {
            $(
                pub fn $name(&self, rhs: &Var) -> Result<Var> { self.binary(rhs, $op) }
                pub fn $bname(&self, rhs: &Var) -> Result<Var> { self.broadcast_binary(rhs, $op) }
            )*
        }
    };
}

binary_methods!(
    add, broadcast_add => BinaryOp::Add, sub, broadcast_sub => BinaryOp::Sub,
    mul, broadcast_mul => BinaryOp::Mul, div, broadcast_div => BinaryOp::Div,
    maximum, broadcast_maximum => BinaryOp::Maximum, minimum, broadcast_minimum => BinaryOp::Minimum,
    pow, broadcast_pow => BinaryOp::Pow,
);

impl Var {
    pub fn clamp(&self, lo: f64, hi: f64) -> Result<Var> {
        if lo > hi {
            return Err(lgaa_tensor::Error::arg(
                "clamp",
                format!("lo {lo} > hi {hi}"),
            ));
        }
        self.unary(UnaryOp::Clamp { lo, hi })
    }
    pub fn powf(&self, e: f64) -> Result<Var> {
        self.unary(UnaryOp::Powf(e))
    }
    pub fn scale(&self, s: f64) -> Result<Var> {
        self.unary(UnaryOp::MulScalar(s))
    }
    pub fn add_scalar(&self, s: f64) -> Result<Var> {
        self.unary(UnaryOp::AddScalar(s))
    }
    pub fn softplus_with(&self, beta: f64, threshold: f64) -> Result<Var> {
        self.unary(UnaryOp::Softplus { beta, threshold })
    }

    /// `cond ? a : b` (cond untracked, broadcast).
    pub fn where_cond(cond: &Tensor, a: &Var, b: &Var) -> Result<Var> {
        let y = Tensor::where_cond(cond, a.value(), b.value())?;
        let (c, sa, sb) = (cond.clone(), a.shape().to_vec(), b.shape().to_vec());
        let (ta, tb) = (a.is_tracked(), b.is_tracked());
        Ok(Var::from_op("where", y, &[a, b], move |g| {
            let zero = Tensor::zeros(&[], g.dtype(), g.device())?;
            Ok(vec![
                if ta {
                    Some(Tensor::where_cond(&c, g, &zero)?.sum_to_shape(&sa)?)
                } else {
                    None
                },
                if tb {
                    Some(Tensor::where_cond(&c, &zero, g)?.sum_to_shape(&sb)?)
                } else {
                    None
                },
            ])
        }))
    }

    pub fn masked_fill(&self, mask: &Tensor, value: f64) -> Result<Var> {
        let y = self.value().masked_fill(mask, value)?;
        let m = mask.clone();
        Ok(Var::from_op("masked_fill", y, &[self], move |g| {
            Ok(vec![Some(g.masked_fill(&m, 0.0)?)])
        }))
    }
}
