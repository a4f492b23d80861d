//! Binary elementwise ops with explicit broadcasting, comparisons, and `where`.
//!
//! `add`/`mul`/… require equal shapes; the `broadcast_*` forms broadcast with numpy rules. Keeping the
//! two apart makes shape bugs surface at the call site.

use crate::cpu::{map2, map3};
use crate::dtype::FloatElem;
use crate::layout::broadcast_shapes;
use crate::{DType, Element, Error, Result, Tensor};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
    Maximum,
    Minimum,
    Pow,
}

impl BinaryOp {
    pub fn name(&self) -> &'static str {
        match self {
            BinaryOp::Add => "add",
            BinaryOp::Sub => "sub",
            BinaryOp::Mul => "mul",
            BinaryOp::Div => "div",
            BinaryOp::Maximum => "maximum",
            BinaryOp::Minimum => "minimum",
            BinaryOp::Pow => "pow",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CmpOp {
    Eq,
    Ne,
    Lt,
    Le,
    Gt,
    Ge,
}

#[inline]
pub fn apply<T: FloatElem>(op: BinaryOp, a: T, b: T) -> T {
    match op {
        BinaryOp::Add => a + b,
        BinaryOp::Sub => a - b,
        BinaryOp::Mul => a * b,
        BinaryOp::Div => a / b,
        // NaN propagates, as torch.maximum/minimum.
        BinaryOp::Maximum => {
            if a.is_nan() || b.is_nan() {
                T::nan()
            } else if a >= b {
                a
            } else {
                b
            }
        }
        BinaryOp::Minimum => {
            if a.is_nan() || b.is_nan() {
                T::nan()
            } else if a <= b {
                a
            } else {
                b
            }
        }
        BinaryOp::Pow => a.powf(b),
    }
}

/// `(∂/∂a, ∂/∂b)` times `g`, torch's conventions: ties of maximum/minimum split the gradient in half;
/// `pow`'s exponent gradient is 0 where `a = 0` and `b ≥ 0`.
#[inline]
pub fn derivative<T: FloatElem>(op: BinaryOp, a: T, b: T, g: T) -> (T, T) {
    let half = T::cast_f64(0.5);
    match op {
        BinaryOp::Add => (g, g),
        BinaryOp::Sub => (g, -g),
        BinaryOp::Mul => (g * b, g * a),
        BinaryOp::Div => (g / b, -g * a / (b * b)),
        BinaryOp::Maximum | BinaryOp::Minimum => {
            let first = if op == BinaryOp::Maximum {
                a > b
            } else {
                a < b
            };
            if a == b {
                (g * half, g * half)
            } else if first {
                (g, T::zero())
            } else {
                (T::zero(), g)
            }
        }
        BinaryOp::Pow => {
            let da = if b == T::zero() {
                T::zero()
            } else {
                g * b * a.powf(b - T::one())
            };
            let db = if a == T::zero() && b >= T::zero() {
                T::zero()
            } else {
                g * a.powf(b) * a.ln()
            };
            (da, db)
        }
    }
}

fn check_pair(op: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.dtype() != b.dtype() {
        return Err(Error::DTypeMismatch {
            op,
            lhs: a.dtype(),
            rhs: b.dtype(),
        });
    }
    if !a.device().same(b.device()) {
        return Err(Error::DeviceMismatch {
            op,
            lhs: a.device().to_string(),
            rhs: b.device().to_string(),
        });
    }
    Ok(())
}

impl Tensor {
    /// Elementwise `op` on tensors of equal shape.
    pub fn binary(&self, rhs: &Tensor, op: BinaryOp) -> Result<Tensor> {
        if self.shape() != rhs.shape() {
            return Err(Error::shape(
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

    /// Elementwise `op` with numpy broadcasting.
    pub fn broadcast_binary(&self, rhs: &Tensor, op: BinaryOp) -> Result<Tensor> {
        let [lhs, rhs] = Tensor::widen_mixed([self, rhs])?;
        let (this, rhs) = (&lhs, &rhs);
        check_pair(op.name(), this, rhs)?;
        let shape = broadcast_shapes(op.name(), this.shape(), rhs.shape())?;
        crate::backend::dispatch(op.name(), &[this, rhs])?.binary(
            &this.broadcast_to(&shape)?,
            &rhs.broadcast_to(&shape)?,
            op,
        )
    }

    /// Fused backward: the gradients of `op(a, b)` with respect to both inputs at the broadcast
    /// shape of `grad` (reduce them to the input shapes with `sum_to_shape`).
    pub fn binary_backward(
        a: &Tensor,
        b: &Tensor,
        op: BinaryOp,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let [a, b] = Tensor::widen_mixed([a, b])?;
        let (a, b) = (&a, &b);
        check_pair(op.name(), a, b)?;
        let shape = grad.shape().to_vec();
        crate::backend::dispatch(op.name(), &[a, b, grad])?.binary_backward(
            &a.broadcast_to(&shape)?,
            &b.broadcast_to(&shape)?,
            op,
            grad,
        )
    }

    pub fn add(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Add)
    }
    pub fn sub(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Sub)
    }
    pub fn mul(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Mul)
    }
    pub fn div(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Div)
    }
    pub fn maximum(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Maximum)
    }
    pub fn minimum(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Minimum)
    }
    pub fn pow(&self, rhs: &Tensor) -> Result<Tensor> {
        self.binary(rhs, BinaryOp::Pow)
    }
    pub fn broadcast_add(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Add)
    }
    pub fn broadcast_sub(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Sub)
    }
    pub fn broadcast_mul(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Mul)
    }
    pub fn broadcast_div(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Div)
    }
    pub fn broadcast_maximum(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Maximum)
    }
    pub fn broadcast_minimum(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Minimum)
    }
    pub fn broadcast_pow(&self, rhs: &Tensor) -> Result<Tensor> {
        self.broadcast_binary(rhs, BinaryOp::Pow)
    }

    /// Elementwise comparison with broadcasting; the result is a `u32` mask of 0/1.
    pub fn cmp(&self, rhs: &Tensor, op: CmpOp) -> Result<Tensor> {
        check_pair("cmp", self, rhs)?;
        let shape = broadcast_shapes("cmp", self.shape(), rhs.shape())?;
        crate::backend::dispatch("cmp", &[self, rhs])?.cmp(
            &self.broadcast_to(&shape)?,
            &rhs.broadcast_to(&shape)?,
            op,
        )
    }

    /// `cond ? on_true : on_false`, broadcasting all three; `cond` is any dtype, nonzero = true.
    /// The condition is never moved behind the caller's back: a mask on another device is an
    /// error that says to move it (`to_device`) first.
    pub fn where_cond(cond: &Tensor, on_true: &Tensor, on_false: &Tensor) -> Result<Tensor> {
        let [on_true, on_false] = Tensor::widen_mixed([on_true, on_false])?;
        let (on_true, on_false) = (&on_true, &on_false);
        check_pair("where", on_true, on_false)?;
        let s = broadcast_shapes("where", on_true.shape(), on_false.shape())?;
        let shape = broadcast_shapes("where", cond.shape(), &s)?;
        crate::backend::dispatch("where", &[on_true, on_false, cond])?.where_cond(
            &cond.broadcast_to(&shape)?,
            &on_true.broadcast_to(&shape)?,
            &on_false.broadcast_to(&shape)?,
        )
    }

    /// Set elements where `mask` (broadcast) is nonzero to `value`.
    pub fn masked_fill(&self, mask: &Tensor, value: f64) -> Result<Tensor> {
        let fill = Tensor::full(value, &[], self.dtype(), self.device())?;
        let out = Tensor::where_cond(mask, &fill, self)?;
        if out.shape() != self.shape() {
            return Err(Error::shape(
                "masked_fill",
                format!(
                    "mask {:?} does not broadcast to {:?}",
                    mask.shape(),
                    self.shape()
                ),
            ));
        }
        Ok(out)
    }
}

/// The CPU kernel of [`Tensor::broadcast_binary`] (operands broadcast to the output shape).
pub(crate) fn binary_cpu(this: &Tensor, rhs: &Tensor, op: BinaryOp) -> Result<Tensor> {
    let shape = this.shape().to_vec();
    let dt = this.dtype();
    let (a, b) = (
        this.to_dtype(dt.compute_dtype())?,
        rhs.to_dtype(dt.compute_dtype())?,
    );
    let (la, lb) = (
        a.layout().broadcast_to(&shape)?,
        b.layout().broadcast_to(&shape)?,
    );
    let (sa, sb) = (a.cpu(op.name())?, b.cpu(op.name())?);
    let out = match a.dtype() {
        DType::F32 => Tensor::from_vec(
            map2(sa.slice::<f32>()?, &la, sb.slice::<f32>()?, &lb, |x, y| {
                apply(op, x, y)
            }),
            &shape,
        )?,
        DType::F64 => Tensor::from_vec(
            map2(sa.slice::<f64>()?, &la, sb.slice::<f64>()?, &lb, |x, y| {
                apply(op, x, y)
            }),
            &shape,
        )?,
        d => return Err(Error::dtype(op.name(), d)),
    };
    out.to_dtype(dt)
}

/// The CPU kernel of [`Tensor::binary_backward`].
pub(crate) fn binary_backward_cpu(
    a: &Tensor,
    b: &Tensor,
    op: BinaryOp,
    grad: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let shape = grad.shape().to_vec();
    let dt = a.dtype();
    let cd = dt.compute_dtype();
    let (a, b, g) = (a.to_dtype(cd)?, b.to_dtype(cd)?, grad.to_dtype(cd)?);
    let (la, lb) = (
        a.layout().broadcast_to(&shape)?,
        b.layout().broadcast_to(&shape)?,
    );
    fn run<T: FloatElem>(
        op: BinaryOp,
        a: &Tensor,
        la: &crate::Layout,
        b: &Tensor,
        lb: &crate::Layout,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (sa, sb, sg) = (
            a.cpu("binary_backward")?.slice::<T>()?,
            b.cpu("binary_backward")?.slice::<T>()?,
            g.cpu("binary_backward")?.slice::<T>()?,
        );
        let pairs: Vec<(T, T)> = map3((sa, la), (sb, lb), (sg, g.layout()), |x, y, g| {
            derivative(op, x, y, g)
        });
        let (ga, gb): (Vec<T>, Vec<T>) = pairs.into_iter().unzip();
        Ok((
            Tensor::from_vec(ga, g.shape())?,
            Tensor::from_vec(gb, g.shape())?,
        ))
    }
    let (ga, gb) = match cd {
        DType::F32 => run::<f32>(op, &a, &la, &b, &lb, &g)?,
        DType::F64 => run::<f64>(op, &a, &la, &b, &lb, &g)?,
        d => return Err(Error::dtype(op.name(), d)),
    };
    Ok((ga.to_dtype(dt)?, gb.to_dtype(dt)?))
}

/// The CPU kernel of [`Tensor::cmp`] (operands broadcast to the output shape).
pub(crate) fn cmp_cpu(a: &Tensor, b: &Tensor, op: CmpOp) -> Result<Tensor> {
    let f = move |x: f64, y: f64| -> u32 {
        let r = match op {
            CmpOp::Eq => x == y,
            CmpOp::Ne => x != y,
            CmpOp::Lt => x < y,
            CmpOp::Le => x <= y,
            CmpOp::Gt => x > y,
            CmpOp::Ge => x >= y,
        };
        r as u32
    };
    let (sa, sb) = (a.cpu("cmp")?, b.cpu("cmp")?);
    let out: Vec<u32> = crate::with_dtype!(a.dtype(), T => {
        map2(sa.slice::<T>()?, a.layout(), sb.slice::<T>()?, b.layout(), |x: T, y: T| f(x.as_f64(), y.as_f64()))
    });
    Tensor::from_vec(out, a.shape())
}

/// The CPU kernel of [`Tensor::where_cond`] (operands broadcast to the output shape).
pub(crate) fn where_cpu(cond: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = cond.to_dtype(DType::F64)?;
    let sc = c.cpu("where")?.slice::<f64>()?;
    let out = crate::with_dtype!(a.dtype(), T => {
        let v: Vec<T> = map3((sc, c.layout()), (a.cpu("where")?.slice::<T>()?, a.layout()), (b.cpu("where")?.slice::<T>()?, b.layout()),
            |c: f64, x: T, y: T| if c != 0.0 { x } else { y });
        Tensor::from_vec(v, a.shape())?
    });
    Ok(out)
}
