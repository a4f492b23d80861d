//! Unary elementwise ops and their fused backward (`grad_in = grad_out · f'(x)`).

use crate::cpu::{map1, map2};
use crate::dtype::FloatElem;
use crate::{DType, Error, Result, Tensor};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum UnaryOp {
    Neg,
    Abs,
    Exp,
    Log,
    Sqrt,
    Rsqrt,
    Sin,
    Cos,
    Tanh,
    Sigmoid,
    Relu,
    Silu,
    /// `x·Φ(x)` with the exact normal CDF (torch `gelu(approximate="none")`).
    GeluErf,
    /// `0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³)))` (torch `gelu(approximate="tanh")`).
    GeluTanh,
    /// torch `softplus(x, beta, threshold)`: linear above `x·beta > threshold`.
    Softplus {
        beta: f64,
        threshold: f64,
    },
    /// Gradient passes where `lo ≤ x ≤ hi` (torch's convention at the bounds).
    Clamp {
        lo: f64,
        hi: f64,
    },
    Powf(f64),
    Sign,
    AddScalar(f64),
    MulScalar(f64),
}

impl UnaryOp {
    pub fn name(&self) -> &'static str {
        match self {
            UnaryOp::Neg => "neg",
            UnaryOp::Abs => "abs",
            UnaryOp::Exp => "exp",
            UnaryOp::Log => "log",
            UnaryOp::Sqrt => "sqrt",
            UnaryOp::Rsqrt => "rsqrt",
            UnaryOp::Sin => "sin",
            UnaryOp::Cos => "cos",
            UnaryOp::Tanh => "tanh",
            UnaryOp::Sigmoid => "sigmoid",
            UnaryOp::Relu => "relu",
            UnaryOp::Silu => "silu",
            UnaryOp::GeluErf => "gelu",
            UnaryOp::GeluTanh => "gelu_tanh",
            UnaryOp::Softplus { .. } => "softplus",
            UnaryOp::Clamp { .. } => "clamp",
            UnaryOp::Powf(_) => "powf",
            UnaryOp::Sign => "sign",
            UnaryOp::AddScalar(_) => "add_scalar",
            UnaryOp::MulScalar(_) => "mul_scalar",
        }
    }

    /// Whether the op is differentiable (sign has zero gradient almost everywhere).
    pub fn has_grad(&self) -> bool {
        !matches!(self, UnaryOp::Sign)
    }
}

const SQRT_2_OVER_PI: f64 = 0.797_884_560_802_865_4;
const INV_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;
const INV_SQRT_2PI: f64 = 0.398_942_280_401_432_7;

fn erf<T: FloatElem>(x: T) -> T {
    if T::DTYPE == DType::F64 {
        T::cast_f64(libm::erf(x.as_f64()))
    } else {
        T::from_f32(libm::erff(x.as_f32()))
    }
}

fn sigmoid<T: FloatElem>(x: T) -> T {
    // Split on the sign so exp never overflows.
    if x >= T::zero() {
        T::one() / (T::one() + (-x).exp())
    } else {
        let e = x.exp();
        e / (T::one() + e)
    }
}

#[inline]
pub fn apply<T: FloatElem>(op: UnaryOp, x: T) -> T {
    let c = |v: f64| T::cast_f64(v);
    match op {
        UnaryOp::Neg => -x,
        UnaryOp::Abs => x.abs(),
        UnaryOp::Exp => x.exp(),
        UnaryOp::Log => x.ln(),
        UnaryOp::Sqrt => x.sqrt(),
        UnaryOp::Rsqrt => T::one() / x.sqrt(),
        UnaryOp::Sin => x.sin(),
        UnaryOp::Cos => x.cos(),
        UnaryOp::Tanh => x.tanh(),
        UnaryOp::Sigmoid => sigmoid(x),
        UnaryOp::Relu => {
            if x > T::zero() {
                x
            } else {
                T::zero()
            }
        }
        UnaryOp::Silu => x * sigmoid(x),
        UnaryOp::GeluErf => c(0.5) * x * (T::one() + erf(x * c(INV_SQRT_2))),
        UnaryOp::GeluTanh => {
            c(0.5) * x * (T::one() + (c(SQRT_2_OVER_PI) * (x + c(0.044715) * x * x * x)).tanh())
        }
        UnaryOp::Softplus { beta, threshold } => {
            let bx = x * c(beta);
            if bx > c(threshold) {
                x
            } else {
                bx.exp().ln_1p() / c(beta)
            }
        }
        UnaryOp::Clamp { lo, hi } => {
            // NaN propagates, as torch.
            if x < c(lo) {
                c(lo)
            } else if x > c(hi) {
                c(hi)
            } else {
                x
            }
        }
        UnaryOp::Powf(e) => x.powf(c(e)),
        UnaryOp::Sign => {
            if x > T::zero() {
                T::one()
            } else if x < T::zero() {
                -T::one()
            } else {
                x * T::zero()
            }
        }
        UnaryOp::AddScalar(s) => x + c(s),
        UnaryOp::MulScalar(s) => x * c(s),
    }
}

/// The gradient `g · f'(x)` of a unary op, as torch computes it: ReLU, clamp and sign *select*
/// (zero where their derivative is zero, whatever `g` is; torch's threshold/where backward), so a
/// NaN or infinite upstream gradient does not leak through a masked-off element as `NaN = ∞ · 0`.
/// ReLU masks `x ≤ 0` as torch's `threshold_backward` does, so a NaN input passes `g`.
#[inline]
pub fn chain<T: FloatElem>(op: UnaryOp, x: T, g: T) -> T {
    match op {
        UnaryOp::Relu => {
            if x <= T::zero() {
                T::zero()
            } else {
                g
            }
        }
        UnaryOp::Clamp { lo, hi } => {
            if x >= T::cast_f64(lo) && x <= T::cast_f64(hi) {
                g
            } else {
                T::zero()
            }
        }
        UnaryOp::Sign => T::zero(),
        _ => g * derivative(op, x),
    }
}

/// `f'(x)`.
#[inline]
pub fn derivative<T: FloatElem>(op: UnaryOp, x: T) -> T {
    let c = |v: f64| T::cast_f64(v);
    let one = T::one();
    match op {
        UnaryOp::Neg => -one,
        UnaryOp::Abs => {
            if x > T::zero() {
                one
            } else if x < T::zero() {
                -one
            } else {
                T::zero()
            }
        }
        UnaryOp::Exp => x.exp(),
        UnaryOp::Log => one / x,
        UnaryOp::Sqrt => c(0.5) / x.sqrt(),
        UnaryOp::Rsqrt => c(-0.5) / (x * x.sqrt()),
        UnaryOp::Sin => x.cos(),
        UnaryOp::Cos => -x.sin(),
        UnaryOp::Tanh => {
            let t = x.tanh();
            one - t * t
        }
        UnaryOp::Sigmoid => {
            let s = sigmoid(x);
            s * (one - s)
        }
        UnaryOp::Relu => {
            if x > T::zero() {
                one
            } else {
                T::zero()
            }
        }
        UnaryOp::Silu => {
            let s = sigmoid(x);
            s * (one + x * (one - s))
        }
        UnaryOp::GeluErf => {
            let cdf = c(0.5) * (one + erf(x * c(INV_SQRT_2)));
            cdf + x * c(INV_SQRT_2PI) * (c(-0.5) * x * x).exp()
        }
        UnaryOp::GeluTanh => {
            let inner = c(SQRT_2_OVER_PI) * (x + c(0.044715) * x * x * x);
            let t = inner.tanh();
            let dinner = c(SQRT_2_OVER_PI) * (one + c(3.0 * 0.044715) * x * x);
            c(0.5) * (one + t) + c(0.5) * x * (one - t * t) * dinner
        }
        UnaryOp::Softplus { beta, threshold } => {
            if x * c(beta) > c(threshold) {
                one
            } else {
                sigmoid(x * c(beta))
            }
        }
        UnaryOp::Clamp { lo, hi } => {
            if x >= c(lo) && x <= c(hi) {
                one
            } else {
                T::zero()
            }
        }
        UnaryOp::Powf(e) => {
            if e == 0.0 {
                T::zero()
            } else {
                c(e) * x.powf(c(e - 1.0))
            }
        }
        UnaryOp::Sign => T::zero(),
        UnaryOp::AddScalar(_) => one,
        UnaryOp::MulScalar(s) => c(s),
    }
}

/// Runs a float kernel in the tensor's compute dtype: f16/bf16 are widened to f32 and the result
/// is narrowed back to the input dtype.
pub(crate) fn float_compute(op: &'static str, t: &Tensor) -> Result<(Tensor, DType)> {
    let dt = t.dtype();
    if !dt.is_float() {
        return Err(Error::DType {
            op,
            dtype: dt,
            details: " (needs a float tensor)".into(),
        });
    }
    Ok((t.to_dtype(dt.compute_dtype())?, dt))
}

impl Tensor {
    pub fn unary(&self, op: UnaryOp) -> Result<Tensor> {
        self.device().backend().unary(self, op)
    }

    /// `grad · f'(self)` for the unary op `op` evaluated at `self` (fused backward kernel).
    pub fn unary_backward(&self, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
        if self.shape() != grad.shape() {
            return Err(Error::shape(
                op.name(),
                format!("backward: x {:?} vs grad {:?}", self.shape(), grad.shape()),
            ));
        }
        crate::backend::dispatch(op.name(), &[self, grad])?.unary_backward(self, op, grad)
    }
}

/// The CPU kernel of [`Tensor::unary`].
pub(crate) fn unary_cpu(t: &Tensor, op: UnaryOp) -> Result<Tensor> {
    let (x, dt) = float_compute(op.name(), t)?;
    let s = x.cpu(op.name())?;
    let out = match x.dtype() {
        DType::F32 => Tensor::from_vec(
            map1(s.slice::<f32>()?, x.layout(), |v| apply(op, v)),
            x.shape(),
        )?,
        DType::F64 => Tensor::from_vec(
            map1(s.slice::<f64>()?, x.layout(), |v| apply(op, v)),
            x.shape(),
        )?,
        d => return Err(Error::dtype(op.name(), d)),
    };
    out.to_dtype(dt)
}

/// The CPU kernel of [`Tensor::unary_backward`].
pub(crate) fn unary_backward_cpu(t: &Tensor, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
    let (x, dt) = float_compute(op.name(), t)?;
    let g = grad.to_dtype(x.dtype())?;
    let (sx, sg) = (x.cpu(op.name())?, g.cpu(op.name())?);
    let out = match x.dtype() {
        DType::F32 => Tensor::from_vec(
            map2(
                sx.slice::<f32>()?,
                x.layout(),
                sg.slice::<f32>()?,
                g.layout(),
                |v, g| chain(op, v, g),
            ),
            x.shape(),
        )?,
        DType::F64 => Tensor::from_vec(
            map2(
                sx.slice::<f64>()?,
                x.layout(),
                sg.slice::<f64>()?,
                g.layout(),
                |v, g| chain(op, v, g),
            ),
            x.shape(),
        )?,
        d => return Err(Error::dtype(op.name(), d)),
    };
    out.to_dtype(dt)
}

impl Tensor {
    pub fn neg(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Neg)
    }
    pub fn abs(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Abs)
    }
    pub fn exp(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Exp)
    }
    pub fn log(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Log)
    }
    pub fn sqrt(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Sqrt)
    }
    pub fn rsqrt(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Rsqrt)
    }
    pub fn sin(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Sin)
    }
    pub fn cos(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Cos)
    }
    pub fn tanh(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Tanh)
    }
    pub fn sigmoid(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Sigmoid)
    }
    pub fn relu(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Relu)
    }
    pub fn silu(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Silu)
    }
    pub fn gelu(&self) -> Result<Tensor> {
        self.unary(UnaryOp::GeluErf)
    }
    pub fn gelu_tanh(&self) -> Result<Tensor> {
        self.unary(UnaryOp::GeluTanh)
    }
    pub fn softplus(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Softplus {
            beta: 1.0,
            threshold: 20.0,
        })
    }
    pub fn clamp(&self, lo: f64, hi: f64) -> Result<Tensor> {
        if lo > hi {
            return Err(Error::arg("clamp", format!("lo {lo} > hi {hi}")));
        }
        self.unary(UnaryOp::Clamp { lo, hi })
    }
    pub fn powf(&self, e: f64) -> Result<Tensor> {
        self.unary(UnaryOp::Powf(e))
    }
    pub fn sign(&self) -> Result<Tensor> {
        self.unary(UnaryOp::Sign)
    }
    pub fn affine(&self, mul: f64, add: f64) -> Result<Tensor> {
        self.unary(UnaryOp::MulScalar(mul))?
            .unary(UnaryOp::AddScalar(add))
    }
    pub fn scale(&self, s: f64) -> Result<Tensor> {
        self.unary(UnaryOp::MulScalar(s))
    }
    pub fn add_scalar(&self, s: f64) -> Result<Tensor> {
        self.unary(UnaryOp::AddScalar(s))
    }
}
