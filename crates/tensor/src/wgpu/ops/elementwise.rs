//! Unary and binary elementwise ops and their fused backward kernels (shaders/unary.wgsl,
//! shaders/binary.wgsl). Inputs may be strided or broadcast views; outputs are contiguous f32,
//! narrowed back to the input dtype.

use super::split::{outer_dim, outputs, split1_rec, split_rec, Join};
use super::{elementwise_params, f32_compute, storage, tensor, ELEM_WG};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::{BINARY, UNARY};
use crate::wgpu::WgpuDevice;
use crate::{BinaryOp, DType, Error, Result, Tensor, UnaryOp};

/// The op code of unary.wgsl and its two parameters.
fn unary_code(op: UnaryOp) -> (u32, f32, f32) {
    match op {
        UnaryOp::Neg => (0, 0.0, 0.0),
        UnaryOp::Abs => (1, 0.0, 0.0),
        UnaryOp::Exp => (2, 0.0, 0.0),
        UnaryOp::Log => (3, 0.0, 0.0),
        UnaryOp::Sqrt => (4, 0.0, 0.0),
        UnaryOp::Rsqrt => (5, 0.0, 0.0),
        UnaryOp::Sin => (6, 0.0, 0.0),
        UnaryOp::Cos => (7, 0.0, 0.0),
        UnaryOp::Tanh => (8, 0.0, 0.0),
        UnaryOp::Sigmoid => (9, 0.0, 0.0),
        UnaryOp::Relu => (10, 0.0, 0.0),
        UnaryOp::Silu => (11, 0.0, 0.0),
        UnaryOp::GeluErf => (12, 0.0, 0.0),
        UnaryOp::GeluTanh => (13, 0.0, 0.0),
        UnaryOp::Softplus { beta, threshold } => (14, beta as f32, threshold as f32),
        UnaryOp::Clamp { lo, hi } => (15, lo as f32, hi as f32),
        UnaryOp::Powf(e) => (16, e as f32, 0.0),
        UnaryOp::Sign => (17, 0.0, 0.0),
        UnaryOp::AddScalar(s) => (18, s as f32, 0.0),
        UnaryOp::MulScalar(s) => (19, s as f32, 0.0),
    }
}

fn binary_code(op: BinaryOp) -> u32 {
    match op {
        BinaryOp::Add => 0,
        BinaryOp::Sub => 1,
        BinaryOp::Mul => 2,
        BinaryOp::Div => 3,
        BinaryOp::Maximum => 4,
        BinaryOp::Minimum => 5,
        BinaryOp::Pow => 6,
    }
}

fn same_shape(op: &'static str, a: &Tensor, b: &Tensor) -> Result<()> {
    if a.shape() != b.shape() {
        return Err(Error::shape(
            op,
            format!(
                "{:?} vs {:?} (wgpu kernels take inputs broadcast to the output shape)",
                a.shape(),
                b.shape()
            ),
        ));
    }
    Ok(())
}

pub fn unary(d: &WgpuDevice, t: &Tensor, op: UnaryOp) -> Result<Tensor> {
    let k = outer_dim(t.shape(), &[]);
    split1_rec(
        d,
        op.name(),
        &[(t, k)],
        Join::Cat(k.unwrap_or(0)),
        |a| unary_whole(d, &a[0], op),
        |a| unary(d, &a[0], op),
    )
}

fn unary_whole(d: &WgpuDevice, t: &Tensor, op: UnaryOp) -> Result<Tensor> {
    let (x, dt) = f32_compute(op.name(), t)?;
    let sx = storage(d, &x, op.name())?;
    let n = x.numel();
    let out = d.alloc(op.name(), n * 4)?;
    if n > 0 {
        let (code, p0, p1) = unary_code(op);
        let mut p = elementwise_params(op.name(), x.shape(), &[(0, x.layout())])?;
        (p.op, p.p0, p.p1) = (code, p0, p1);
        d.dispatch(
            &UNARY,
            "unary",
            bytemuck::bytes_of(&p),
            &[Bind(1, sx.buffer())],
            &[Bind(3, &out)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    tensor(d, out, DType::F32, x.shape()).to_dtype(dt)
}

/// `grad · f'(t)`.
pub fn unary_backward(d: &WgpuDevice, t: &Tensor, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
    same_shape(op.name(), t, grad)?;
    let k = outer_dim(t.shape(), &[]);
    split1_rec(
        d,
        op.name(),
        &[(t, k), (grad, k)],
        Join::Cat(k.unwrap_or(0)),
        |a| unary_backward_whole(d, &a[0], op, &a[1]),
        |a| unary_backward(d, &a[0], op, &a[1]),
    )
}

fn unary_backward_whole(d: &WgpuDevice, t: &Tensor, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
    let (x, dt) = f32_compute(op.name(), t)?;
    let g = grad.to_dtype(DType::F32)?;
    let (sx, sg) = (storage(d, &x, op.name())?, storage(d, &g, op.name())?);
    let n = x.numel();
    let out = d.alloc(op.name(), n * 4)?;
    if n > 0 {
        let (code, p0, p1) = unary_code(op);
        let mut p = elementwise_params(op.name(), x.shape(), &[(0, x.layout()), (1, g.layout())])?;
        (p.op, p.p0, p.p1) = (code, p0, p1);
        d.dispatch(
            &UNARY,
            "unary_backward",
            bytemuck::bytes_of(&p),
            &[Bind(1, sx.buffer()), Bind(2, sg.buffer())],
            &[Bind(3, &out)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    tensor(d, out, DType::F32, x.shape()).to_dtype(dt)
}

/// `op(a, b)` for inputs already broadcast to one shape.
pub fn binary(d: &WgpuDevice, a: &Tensor, b: &Tensor, op: BinaryOp) -> Result<Tensor> {
    same_shape(op.name(), a, b)?;
    let k = outer_dim(a.shape(), &[]);
    split1_rec(
        d,
        op.name(),
        &[(a, k), (b, k)],
        Join::Cat(k.unwrap_or(0)),
        |x| binary_whole(d, &x[0], &x[1], op),
        |x| binary(d, &x[0], &x[1], op),
    )
}

fn binary_whole(d: &WgpuDevice, a: &Tensor, b: &Tensor, op: BinaryOp) -> Result<Tensor> {
    let (a, dt) = f32_compute(op.name(), a)?;
    let (b, _) = f32_compute(op.name(), b)?;
    let (sa, sb) = (storage(d, &a, op.name())?, storage(d, &b, op.name())?);
    let n = a.numel();
    let out = d.alloc(op.name(), n * 4)?;
    if n > 0 {
        let mut p = elementwise_params(op.name(), a.shape(), &[(0, a.layout()), (1, b.layout())])?;
        p.op = binary_code(op);
        d.dispatch(
            &BINARY,
            "binary",
            bytemuck::bytes_of(&p),
            &[Bind(1, sa.buffer()), Bind(2, sb.buffer())],
            &[Bind(4, &out)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    tensor(d, out, DType::F32, a.shape()).to_dtype(dt)
}

/// Both gradients of `op(a, b)` at the full (broadcast) shape of `grad`, from one kernel.
pub fn binary_backward(
    d: &WgpuDevice,
    a: &Tensor,
    b: &Tensor,
    op: BinaryOp,
    grad: &Tensor,
) -> Result<(Tensor, Tensor)> {
    same_shape(op.name(), a, b)?;
    same_shape(op.name(), a, grad)?;
    let k = outer_dim(a.shape(), &[]);
    let j = Join::Cat(k.unwrap_or(0));
    let run = |whole: bool| {
        move |x: &[Tensor]| {
            let (ga, gb) = match whole {
                true => binary_backward_whole(d, &x[0], &x[1], op, &x[2])?,
                false => binary_backward(d, &x[0], &x[1], op, &x[2])?,
            };
            Ok(vec![ga, gb])
        }
    };
    let ins = [(a, k), (b, k), (grad, k)];
    let g = split_rec(d, op.name(), &ins, &[j, j], &run(true), &run(false))?;
    let [ga, gb] = outputs(op.name(), g)?;
    Ok((ga, gb))
}

fn binary_backward_whole(
    d: &WgpuDevice,
    a: &Tensor,
    b: &Tensor,
    op: BinaryOp,
    grad: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (a, dt) = f32_compute(op.name(), a)?;
    let (b, _) = f32_compute(op.name(), b)?;
    let g = grad.to_dtype(DType::F32)?;
    let (sa, sb, sg) = (
        storage(d, &a, op.name())?,
        storage(d, &b, op.name())?,
        storage(d, &g, op.name())?,
    );
    let n = a.numel();
    let (out_a, out_b) = (d.alloc(op.name(), n * 4)?, d.alloc(op.name(), n * 4)?);
    if n > 0 {
        let mut p = elementwise_params(
            op.name(),
            a.shape(),
            &[(0, a.layout()), (1, b.layout()), (2, g.layout())],
        )?;
        p.op = binary_code(op);
        d.dispatch(
            &BINARY,
            "binary_backward",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, sa.buffer()),
                Bind(2, sb.buffer()),
                Bind(3, sg.buffer()),
            ],
            &[Bind(4, &out_a), Bind(5, &out_b)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    let shape = a.shape();
    Ok((
        tensor(d, out_a, DType::F32, shape).to_dtype(dt)?,
        tensor(d, out_b, DType::F32, shape).to_dtype(dt)?,
    ))
}
