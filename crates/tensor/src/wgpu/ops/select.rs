//! Comparisons and `where` (shaders/select.wgsl) on inputs already broadcast to the output shape.
//! f32 and u32 are read as raw words (u32 compares as integers, so values past 2^24 stay exact);
//! f16/bf16 are widened to f32 first, which is exact, and `where` narrows its result back.

use super::split::{outer_dim, split1_rec, Join};
use super::{elementwise_params, f32_compute, storage, tensor, ELEM_WG};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::SELECT;
use crate::wgpu::WgpuDevice;
use crate::{CmpOp, DType, Result, Tensor};

/// `src_kind` of select.wgsl for a 32-bit operand, widening half types to f32.
fn words(op: &'static str, t: &Tensor) -> Result<(Tensor, u32)> {
    match t.dtype() {
        DType::U32 => Ok((t.clone(), 1)),
        _ => Ok((f32_compute(op, t)?.0, 0)),
    }
}

fn cmp_code(op: CmpOp) -> u32 {
    match op {
        CmpOp::Eq => 0,
        CmpOp::Ne => 1,
        CmpOp::Lt => 2,
        CmpOp::Le => 3,
        CmpOp::Gt => 4,
        CmpOp::Ge => 5,
    }
}

/// `(a op b)` as a u32 0/1 mask; `a` and `b` have one dtype and shape (validated by the caller).
pub fn cmp(d: &WgpuDevice, a: &Tensor, b: &Tensor, op: CmpOp) -> Result<Tensor> {
    let k = outer_dim(a.shape(), &[]);
    split1_rec(
        d,
        "cmp",
        &[(a, k), (b, k)],
        Join::Cat(k.unwrap_or(0)),
        |x| cmp_whole(d, &x[0], &x[1], op),
        |x| cmp(d, &x[0], &x[1], op),
    )
}

fn cmp_whole(d: &WgpuDevice, a: &Tensor, b: &Tensor, op: CmpOp) -> Result<Tensor> {
    let name = "cmp";
    let (a, kind) = words(name, a)?;
    let (b, _) = words(name, b)?;
    let (sa, sb) = (storage(d, &a, name)?, storage(d, &b, name)?);
    let n = a.numel();
    let out = d.alloc(name, n * 4)?;
    if n > 0 {
        let mut p = elementwise_params(name, a.shape(), &[(0, a.layout()), (1, b.layout())])?;
        p.op = cmp_code(op);
        p.src_kind = kind;
        d.dispatch(
            &SELECT,
            "compare",
            bytemuck::bytes_of(&p),
            &[Bind(1, sa.buffer()), Bind(2, sb.buffer())],
            &[Bind(4, &out)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    Ok(tensor(d, out, DType::U32, a.shape()))
}

/// `cond ≠ 0 ? a : b` elementwise; all three have one shape, `a` and `b` one dtype.
pub fn where_cond(d: &WgpuDevice, cond: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let k = outer_dim(a.shape(), &[]);
    let ins = [(cond, k), (a, k), (b, k)];
    split1_rec(
        d,
        "where",
        &ins,
        Join::Cat(k.unwrap_or(0)),
        |x| where_whole(d, &x[0], &x[1], &x[2]),
        |x| where_cond(d, &x[0], &x[1], &x[2]),
    )
}

fn where_whole(d: &WgpuDevice, cond: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let name = "where";
    let dt = a.dtype();
    let (c, kind) = words(name, cond)?;
    let (a, _) = words(name, a)?;
    let (b, _) = words(name, b)?;
    let (sa, sb, sc) = (
        storage(d, &a, name)?,
        storage(d, &b, name)?,
        storage(d, &c, name)?,
    );
    let n = a.numel();
    let out = d.alloc(name, n * 4)?;
    if n > 0 {
        let mut p = elementwise_params(
            name,
            a.shape(),
            &[(0, a.layout()), (1, b.layout()), (2, c.layout())],
        )?;
        p.src_kind = kind;
        d.dispatch(
            &SELECT,
            "select_where",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, sa.buffer()),
                Bind(2, sb.buffer()),
                Bind(3, sc.buffer()),
            ],
            &[Bind(4, &out)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    let word = if dt == DType::U32 {
        DType::U32
    } else {
        DType::F32
    };
    tensor(d, out, word, a.shape()).to_dtype(dt)
}

/// The first index of each row's maximum along `axis` (NaN counts as maximal) as u32, for a
/// float tensor whose `axis` is non-empty (validated by the caller).
pub fn argmax(d: &WgpuDevice, x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    let k = outer_dim(x.shape(), &[axis]);
    let out_k = k.map(|k| if !keepdim && k > axis { k - 1 } else { k });
    split1_rec(
        d,
        "argmax",
        &[(x, k)],
        Join::Cat(out_k.unwrap_or(0)),
        |a| argmax_whole(d, &a[0], axis, keepdim),
        |a| argmax(d, &a[0], axis, keepdim),
    )
}

fn argmax_whole(d: &WgpuDevice, x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    let name = "argmax";
    let (x, _) = f32_compute(name, x)?;
    let sx = storage(d, &x, name)?;
    let len = x.shape()[axis];
    let first = x.narrow(axis, 0, 1)?;
    let n = first.numel();
    let out = d.alloc(name, n * 4)?;
    if n > 0 {
        let mut p = elementwise_params(name, first.shape(), &[(0, first.layout())])?;
        p.op = super::u32_of(name, "axis length", len)?;
        p.src_kind = super::u32_of(name, "stride", x.layout().strides()[axis])?;
        d.dispatch(
            &SELECT,
            "argmax_axis",
            bytemuck::bytes_of(&p),
            &[Bind(5, sx.buffer())],
            &[Bind(4, &out)],
            d.grid(n.div_ceil(ELEM_WG))?,
        )?;
    }
    let mut shape = x.shape().to_vec();
    if keepdim {
        shape[axis] = 1;
    } else {
        shape.remove(axis);
    }
    Ok(tensor(d, out, DType::U32, &shape))
}
