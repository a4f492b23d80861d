//! conv2d forward and backward (shaders/conv2d.wgsl) as im2col + the tiled matmul, PyTorch layouts:
//! input [N, C, H, W], weight [O, C/groups, kh, kw], output [N, O, Ho, Wo].
//!
//! The columns [N, C·kh·kw, Ho·Wo] are [N, groups, K, P] with K = C/groups·kh·kw and P = Ho·Wo, so one
//! batched matmul `W[1, groups, O/groups, K] @ cols[N, groups, K, P]` covers every group. Columns
//! are built for a chunk of samples at a time to bound their memory. Past the binding limit, the
//! whole op runs on chunks of samples (`split`), the weight and bias gradients summed over them.

use super::split::{outputs, over_limit, split, split1, Join};
use super::{contiguous, f32_compute, storage, tensor, u32_of, ELEM_WG};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::CONV2D;
use crate::wgpu::WgpuDevice;
use crate::{DType, Error, Result, Tensor};

/// Upper bound on one chunk's column buffer.
const COLUMN_BYTES: usize = 256 << 20;

/// `Conv` in conv2d.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ConvParams {
    n: u32,
    c: u32,
    h: u32,
    w: u32,
    kh: u32,
    kw: u32,
    stride_h: u32,
    stride_w: u32,
    pad_h: u32,
    pad_w: u32,
    dil_h: u32,
    dil_w: u32,
    ho: u32,
    wo: u32,
    total: u32,
    x_offset: u32,
    row0: u32,
    rows: u32,
    _pad: [u32; 2],
}

/// One piece of the column work: samples `start..start + n`, output rows `row0..row0 + rows`.
#[derive(Clone, Copy, Debug)]
struct Piece {
    start: usize,
    n: usize,
    row0: usize,
    rows: usize,
}

struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    groups: usize,
    kh: usize,
    kw: usize,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn new(
        op: &'static str,
        x: &[usize],
        w: &[usize],
        stride: (usize, usize),
        padding: (usize, usize),
        dilation: (usize, usize),
        groups: usize,
    ) -> Result<Geometry> {
        if x.len() != 4 || w.len() != 4 {
            return Err(Error::shape(
                op,
                format!(
                    "input {x:?} and weight {w:?} must be [N, C, H, W] and [O, C/groups, kh, kw]"
                ),
            ));
        }
        if groups == 0 || stride.0 == 0 || stride.1 == 0 || dilation.0 == 0 || dilation.1 == 0 {
            return Err(Error::arg(
                op,
                format!(
                    "groups {groups}, stride {stride:?}, dilation {dilation:?} must be positive"
                ),
            ));
        }
        let (n, c, h, wd) = (x[0], x[1], x[2], x[3]);
        let (o, cg, kh, kw) = (w[0], w[1], w[2], w[3]);
        if c != cg * groups || o % groups != 0 {
            return Err(Error::shape(
                op,
                format!("input {x:?}, weight {w:?}, groups {groups}: need C = weight[1]·groups and O divisible by groups"),
            ));
        }
        let out = |size: usize, k: usize, s: usize, p: usize, d: usize| -> Result<usize> {
            let span = d * (k.max(1) - 1) + 1;
            if size + 2 * p < span || k == 0 {
                return Err(Error::shape(
                    op,
                    format!("kernel {w:?} (dilation {dilation:?}) exceeds padded input {x:?} (padding {padding:?})"),
                ));
            }
            Ok((size + 2 * p - span) / s + 1)
        };
        let ho = out(h, kh, stride.0, padding.0, dilation.0)?;
        let wo = out(wd, kw, stride.1, padding.1, dilation.1)?;
        Ok(Geometry {
            n,
            c,
            h,
            w: wd,
            o,
            groups,
            kh,
            kw,
            stride,
            padding,
            dilation,
            ho,
            wo,
        })
    }

    fn k(&self) -> usize {
        self.c / self.groups * self.kh * self.kw
    }

    #[cfg(test)]
    fn p(&self) -> usize {
        self.ho * self.wo
    }

    /// Pieces whose columns and outputs fit `budget` bytes (and the adapter's binding limit): runs
    /// of whole samples, or, when one sample's do not fit, bands of its output rows.
    fn pieces(&self, d: &WgpuDevice, budget: usize) -> Vec<Piece> {
        let row = ((self.c * self.kh * self.kw).max(self.o) * self.wo * 4).max(1);
        let per_sample = row * self.ho;
        let budget = budget.min(d.binding_limit() as usize);
        if per_sample <= budget || self.ho <= 1 {
            let step = (budget / per_sample.max(1)).max(1);
            return (0..self.n)
                .step_by(step)
                .map(|s| Piece {
                    start: s,
                    n: step.min(self.n - s),
                    row0: 0,
                    rows: self.ho,
                })
                .collect();
        }
        let band = (budget / row).max(1);
        (0..self.n)
            .flat_map(|s| {
                (0..self.ho).step_by(band).map(move |r| Piece {
                    start: s,
                    n: 1,
                    row0: r,
                    rows: band.min(self.ho - r),
                })
            })
            .collect()
    }

    fn params(
        &self,
        op: &'static str,
        piece: Piece,
        total: usize,
        offset: usize,
    ) -> Result<ConvParams> {
        let n = piece.n;
        Ok(ConvParams {
            n: n as u32,
            c: self.c as u32,
            h: self.h as u32,
            w: self.w as u32,
            kh: self.kh as u32,
            kw: self.kw as u32,
            stride_h: self.stride.0 as u32,
            stride_w: self.stride.1 as u32,
            pad_h: self.padding.0 as u32,
            pad_w: self.padding.1 as u32,
            dil_h: self.dilation.0 as u32,
            dil_w: self.dilation.1 as u32,
            ho: self.ho as u32,
            wo: self.wo as u32,
            total: u32_of(op, "element count", total)?,
            x_offset: u32_of(op, "offset", offset)?,
            row0: piece.row0 as u32,
            rows: piece.rows as u32,
            _pad: [0; 2],
        })
    }
}

/// Columns [n, groups, K, rows·Wo] of the piece's output rows, from the contiguous f32 input
/// `x` [N, C, H, W] (the piece's samples are read from `piece.start`).
fn im2col(
    d: &WgpuDevice,
    x: &Tensor,
    g: &Geometry,
    piece: Piece,
    op: &'static str,
) -> Result<Tensor> {
    let x = x.narrow(0, piece.start, piece.n)?;
    let n = piece.n;
    let cols = piece.rows * g.wo;
    let total = n * g.c * g.kh * g.kw * cols;
    let out = d.alloc(op, total * 4)?;
    if total > 0 {
        let p = g.params(op, piece, total, x.layout().offset())?;
        let sx = storage(d, &x, op)?;
        d.dispatch(
            &CONV2D,
            "im2col",
            bytemuck::bytes_of(&p),
            &[Bind(1, sx.buffer())],
            &[Bind(2, &out)],
            d.grid(total.div_ceil(ELEM_WG))?,
        )?;
    }
    Ok(tensor(d, out, DType::F32, &[n, g.groups, g.k(), cols]))
}

/// The adjoint of `im2col`: the input gradient [n, C, H, W] from the column gradients
/// [n, groups, K, rows·Wo] of the piece's output rows.
fn col2im(
    d: &WgpuDevice,
    cols: &Tensor,
    g: &Geometry,
    piece: Piece,
    op: &'static str,
) -> Result<Tensor> {
    let cols = contiguous(d, cols)?;
    let n = piece.n;
    let total = n * g.c * g.h * g.w;
    let out = d.alloc(op, total * 4)?;
    if total > 0 {
        let p = g.params(op, piece, total, cols.layout().offset())?;
        let sc = storage(d, &cols, op)?;
        d.dispatch(
            &CONV2D,
            "col2im",
            bytemuck::bytes_of(&p),
            &[Bind(1, sc.buffer())],
            &[Bind(2, &out)],
            d.grid(total.div_ceil(ELEM_WG))?,
        )?;
    }
    Ok(tensor(d, out, DType::F32, &[n, g.c, g.h, g.w]))
}

fn check_dtypes(op: &'static str, x: &Tensor, others: &[&Tensor]) -> Result<()> {
    for t in others {
        if t.dtype() != x.dtype() {
            return Err(Error::DTypeMismatch {
                op,
                lhs: x.dtype(),
                rhs: t.dtype(),
            });
        }
    }
    Ok(())
}

fn join(parts: Vec<Tensor>) -> Result<Tensor> {
    if parts.len() == 1 {
        return Ok(parts.into_iter().next().unwrap()); // invariant: one element
    }
    Tensor::cat(&parts.iter().collect::<Vec<_>>(), 0)
}

/// The output rows of a piece of `t` [N, O, Ho, Wo].
fn rows_of(t: &Tensor, pc: Piece) -> Result<Tensor> {
    t.narrow(0, pc.start, pc.n)?.narrow(2, pc.row0, pc.rows)
}

/// Per-piece outputs [n, O, rows, Wo] put together: the bands of a sample along the rows, then
/// the samples.
fn join_pieces(g: &Geometry, pieces: &[Piece], parts: Vec<Tensor>) -> Result<Tensor> {
    if pieces.iter().all(|p| p.rows == g.ho) {
        return join(parts);
    }
    let mut samples = vec![];
    let mut band: Vec<Tensor> = vec![];
    for (i, t) in parts.into_iter().enumerate() {
        band.push(t);
        let last = i + 1 == pieces.len() || pieces[i + 1].start != pieces[i].start;
        if last {
            samples.push(Tensor::cat(&band.iter().collect::<Vec<_>>(), 2)?);
            band.clear();
        }
    }
    join(samples)
}

/// 2-D convolution (cross-correlation, as torch.nn.functional.conv2d).
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
) -> Result<Tensor> {
    if groups == 1 && over_limit(d, &[w]) {
        // A weight past the limit: chunks of output channels, each a convolution of its own.
        let ins = by_out_channels(x, w, 0, bias);
        return split1(d, "conv2d", &ins, Join::Cat(1), |a| {
            conv2d(d, &a[0], &a[1], a.get(2), stride, padding, dilation, 1)
        });
    }
    if groups == 1 && sample_past_limit(d, x) {
        // One sample past the limit: chunks of input channels, whose convolutions add up.
        let ins = [(x, Some(1)), (w, Some(1))];
        let out = split1(d, "conv2d", &ins, Join::Sum, |a| {
            conv2d(d, &a[0], &a[1], None, stride, padding, dilation, 1)
        })?;
        return match bias {
            Some(b) => out.broadcast_add(&b.reshape(&[1, b.numel(), 1, 1])?),
            None => Ok(out),
        };
    }
    let ins = conv_inputs(x, w, bias);
    split1(d, "conv2d", &ins, Join::Cat(0), |a| {
        let (x, w, b) = (&a[0], &a[1], a.get(2));
        conv2d_chunked(d, x, w, b, stride, padding, dilation, groups, COLUMN_BYTES)
    })
}

/// Whether one sample of `x` [N, C, H, W] (C > 1) is past the binding limit, so that splitting
/// samples cannot help and input channels must be split.
fn sample_past_limit(d: &WgpuDevice, x: &Tensor) -> bool {
    let s = x.shape();
    s.len() == 4
        && s[1] > 1
        && (s[1] * s[2] * s[3] * x.dtype().size_in_bytes()) as u64 > d.binding_limit()
}

/// The inputs of a convolution for [`split`] over output channels: `x` whole, `w` split along
/// `dim` (its output channels) and the bias along its one dim.
fn by_out_channels<'a>(
    x: &'a Tensor,
    w: &'a Tensor,
    dim: usize,
    bias: Option<&'a Tensor>,
) -> Vec<(&'a Tensor, Option<usize>)> {
    let mut ins = vec![(x, None), (w, Some(dim))];
    ins.extend(bias.map(|b| (b, Some(0))));
    ins
}

/// A convolution backward through [`split`] over output channels (a weight past the limit): the
/// weight (its output channels at `dim`) and `grad_out` split, the input gradients summed, the
/// weight and bias gradients concatenated.
fn backward_by_out_channels(
    d: &WgpuDevice,
    op: &'static str,
    (x, w, grad_out): (&Tensor, &Tensor, &Tensor),
    dim: usize,
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Result<(Tensor, Tensor, Tensor)>,
) -> Result<(Tensor, Tensor, Tensor)> {
    let ins = [(x, None), (w, Some(dim)), (grad_out, Some(1))];
    let joins = [Join::Sum, Join::Cat(dim), Join::Cat(0)];
    let out = split(d, op, &ins, &joins, |a| {
        let (gx, gw, gb) = f(&a[0], &a[1], &a[2])?;
        Ok(vec![gx, gw, gb])
    })?;
    let [gx, gw, gb] = outputs(op, out)?;
    Ok((gx, gw, gb))
}

/// Dim 0 of `x` when it has more than one sample to split.
fn samples_dim(x: &Tensor) -> Option<usize> {
    x.shape().first().filter(|&&n| n > 1).map(|_| 0)
}

/// The inputs of a convolution for [`split`]: `x` split along its samples, `w` (and the bias)
/// whole.
fn conv_inputs<'a>(
    x: &'a Tensor,
    w: &'a Tensor,
    bias: Option<&'a Tensor>,
) -> Vec<(&'a Tensor, Option<usize>)> {
    let mut ins = vec![(x, samples_dim(x)), (w, None)];
    ins.extend(bias.map(|b| (b, None)));
    ins
}

/// A convolution backward through [`split`]: `x` and `grad_out` split along their samples, the
/// weight and bias gradients summed over the chunks.
fn split_conv_backward(
    d: &WgpuDevice,
    op: &'static str,
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Result<(Tensor, Tensor, Tensor)>,
) -> Result<(Tensor, Tensor, Tensor)> {
    let k = samples_dim(x).filter(|_| grad_out.shape().first() == x.shape().first());
    let ins = [(x, k), (w, None), (grad_out, k)];
    let joins = [Join::Cat(0), Join::Sum, Join::Sum];
    let out = split(d, op, &ins, &joins, |a| {
        let (gx, gw, gb) = f(&a[0], &a[1], &a[2])?;
        Ok(vec![gx, gw, gb])
    })?;
    let [gx, gw, gb] = outputs(op, out)?;
    Ok((gx, gw, gb))
}

#[allow(clippy::too_many_arguments)]
fn conv2d_chunked(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    budget: usize,
) -> Result<Tensor> {
    let op = "conv2d";
    let g = Geometry::new(op, x.shape(), w.shape(), stride, padding, dilation, groups)?;
    check_dtypes(op, x, &[w])?;
    if let Some(b) = bias {
        check_dtypes(op, x, &[b])?;
        if b.shape() != [g.o] {
            return Err(Error::shape(
                op,
                format!("bias {:?} for {} output channels", b.shape(), g.o),
            ));
        }
    }
    storage(d, w, op)?;
    let (x, dt) = f32_compute(op, x)?;
    let x = contiguous(d, &x)?;
    let (w, _) = f32_compute(op, w)?;
    let og = g.o / g.groups;
    let wm = w.reshape(&[1, g.groups, og, g.k()])?;
    let mut out = if g.n == 0 {
        Tensor::zeros(&[0, g.o, g.ho, g.wo], DType::F32, x.device())?
    } else {
        let pieces = g.pieces(d, budget);
        let parts = pieces
            .iter()
            .map(|&pc| {
                let cols = im2col(d, &x, &g, pc, op)?;
                wm.matmul(&cols)?.reshape(&[pc.n, g.o, pc.rows, g.wo])
            })
            .collect::<Result<Vec<_>>>()?;
        join_pieces(&g, &pieces, parts)?
    };
    if let Some(b) = bias {
        out = out.broadcast_add(&f32_compute(op, b)?.0.reshape(&[1, g.o, 1, 1])?)?;
    }
    out.to_dtype(dt)
}

/// Gradients of `conv2d` with respect to the input, the weight and the bias, given the output
/// gradient: `grad_x = col2im(Wᵀ @ grad)`, `grad_w = Σ_n grad @ colsᵀ`, `grad_bias = Σ_{n,y,x} grad`.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_backward(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
) -> Result<(Tensor, Tensor, Tensor)> {
    if groups == 1 && over_limit(d, &[w]) {
        let op = "conv2d_backward";
        return backward_by_out_channels(d, op, (x, w, grad_out), 0, |x, w, g| {
            conv2d_backward(d, x, w, g, stride, padding, dilation, 1)
        });
    }
    if groups == 1 && sample_past_limit(d, x) {
        // Chunks of input channels: their input and weight gradients side by side; the bias
        // gradient from the output gradient alone.
        let op = "conv2d_backward";
        let ins = [(x, Some(1)), (w, Some(1)), (grad_out, None)];
        let out = split(d, op, &ins, &[Join::Cat(1), Join::Cat(1)], |a| {
            let (gx, gw, _) =
                conv2d_backward(d, &a[0], &a[1], &a[2], stride, padding, dilation, 1)?;
            Ok(vec![gx, gw])
        })?;
        let [gx, gw] = outputs(op, out)?;
        let gb = grad_out.sum(&[0, 2, 3], false)?;
        return Ok((gx, gw, gb));
    }
    split_conv_backward(d, "conv2d_backward", x, w, grad_out, |x, w, g| {
        conv2d_backward_chunked(d, x, w, g, stride, padding, dilation, groups, COLUMN_BYTES)
    })
}

#[allow(clippy::too_many_arguments)]
fn conv2d_backward_chunked(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    budget: usize,
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "conv2d_backward";
    let g = Geometry::new(op, x.shape(), w.shape(), stride, padding, dilation, groups)?;
    check_dtypes(op, x, &[w, grad_out])?;
    if grad_out.shape() != [g.n, g.o, g.ho, g.wo] {
        return Err(Error::shape(
            op,
            format!(
                "grad {:?}, expected {:?}",
                grad_out.shape(),
                [g.n, g.o, g.ho, g.wo]
            ),
        ));
    }
    storage(d, w, op)?;
    storage(d, grad_out, op)?;
    let (x, dt) = f32_compute(op, x)?;
    let x = contiguous(d, &x)?;
    let (w, _) = f32_compute(op, w)?;
    let gout = contiguous(d, &f32_compute(op, grad_out)?.0)?;
    let og = g.o / g.groups;
    let wt = w.reshape(&[1, g.groups, og, g.k()])?.transpose(2, 3)?;
    let mut grad_w: Option<Tensor> = None;
    let mut grad_x: Vec<Tensor> = vec![];
    let pieces = g.pieces(d, budget);
    for (i, &pc) in pieces.iter().enumerate() {
        let cols = im2col(d, &x, &g, pc, op)?;
        let gs = rows_of(&gout, pc)?.reshape(&[pc.n, g.groups, og, pc.rows * g.wo])?;
        let gw = gs.matmul(&cols.transpose(2, 3)?)?.sum(&[0], false)?;
        grad_w = Some(match grad_w {
            Some(acc) => acc.add(&gw)?,
            None => gw,
        });
        let gx = col2im(d, &wt.matmul(&gs)?, &g, pc, op)?;
        // Bands of one sample add up to its input gradient.
        match grad_x.last_mut() {
            Some(acc) if i > 0 && pieces[i - 1].start == pc.start => *acc = acc.add(&gx)?,
            _ => grad_x.push(gx),
        }
    }
    let dev = x.device().clone();
    let grad_x = if g.n == 0 {
        Tensor::zeros(&[0, g.c, g.h, g.w], DType::F32, &dev)?
    } else {
        join(grad_x)?
    };
    let grad_w = match grad_w {
        Some(gw) => gw.reshape(&[g.o, g.c / g.groups, g.kh, g.kw])?,
        None => Tensor::zeros(w.shape(), DType::F32, &dev)?,
    };
    let grad_b = gout.sum(&[0, 2, 3], false)?;
    Ok((
        grad_x.to_dtype(dt)?,
        grad_w.to_dtype(dt)?,
        grad_b.to_dtype(dt)?,
    ))
}

/// The conv2d whose input gradient is a transposed convolution of input `x` `[N, C_in, H, W]` and
/// weight `w` `[C_in, C_out/groups, kh, kw]` with output size `out_hw`: conv2d input = the transposed
/// output `[N, C_out, H_out, W_out]`, conv2d output = `x`, and `w` read as a conv2d weight (as on
/// the CPU, `crate::ops::conv`, which validated the shapes and computed `out_hw`).
#[allow(clippy::too_many_arguments)]
fn transposed_geometry(
    x: &[usize],
    w: &[usize],
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    out_hw: (usize, usize),
) -> Geometry {
    Geometry {
        n: x[0],
        c: w[1] * groups,
        h: out_hw.0,
        w: out_hw.1,
        o: x[1],
        groups,
        kh: w[2],
        kw: w[3],
        stride,
        padding,
        dilation,
        ho: x[2],
        wo: x[3],
    }
}

/// Transposed 2-D convolution (torch.nn.functional.conv_transpose2d) of `x` `[N, C_in, H, W]` with
/// `w` `[C_in, C_out/groups, kh, kw]` into `[N, C_out, out_hw]`: conv2d's input gradient,
/// `col2im(Wᵀ @ x)`, plus the bias. Shapes were validated by `crate::ops::conv`.
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    out_hw: (usize, usize),
) -> Result<Tensor> {
    if groups == 1 && over_limit(d, &[w]) {
        let ins = by_out_channels(x, w, 1, bias);
        return split1(d, "conv_transpose2d", &ins, Join::Cat(1), |a| {
            conv_transpose2d(
                d,
                &a[0],
                &a[1],
                a.get(2),
                stride,
                padding,
                dilation,
                1,
                out_hw,
            )
        });
    }
    let ins = conv_inputs(x, w, bias);
    split1(d, "conv_transpose2d", &ins, Join::Cat(0), |a| {
        let (x, w, b) = (&a[0], &a[1], a.get(2));
        conv_transpose2d_whole(d, x, w, b, stride, padding, dilation, groups, out_hw)
    })
}

#[allow(clippy::too_many_arguments)]
fn conv_transpose2d_whole(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    out_hw: (usize, usize),
) -> Result<Tensor> {
    let op = "conv_transpose2d";
    let g = transposed_geometry(
        x.shape(),
        w.shape(),
        stride,
        padding,
        dilation,
        groups,
        out_hw,
    );
    check_dtypes(op, x, &[w])?;
    if let Some(b) = bias {
        check_dtypes(op, x, &[b])?;
        storage(d, b, op)?;
    }
    storage(d, w, op)?;
    let (x, dt) = f32_compute(op, x)?;
    let x = contiguous(d, &x)?;
    let (w, _) = f32_compute(op, w)?;
    let og = g.o / g.groups;
    let wt = w.reshape(&[1, g.groups, og, g.k()])?.transpose(2, 3)?;
    let mut parts: Vec<Tensor> = vec![];
    let pieces = g.pieces(d, COLUMN_BYTES);
    for (i, &pc) in pieces.iter().enumerate() {
        let xs = rows_of(&x, pc)?.reshape(&[pc.n, g.groups, og, pc.rows * g.wo])?;
        let part = col2im(d, &wt.matmul(&xs)?, &g, pc, op)?;
        match parts.last_mut() {
            Some(acc) if i > 0 && pieces[i - 1].start == pc.start => *acc = acc.add(&part)?,
            _ => parts.push(part),
        }
    }
    let mut out = join(parts)?;
    if let Some(b) = bias {
        out = out.broadcast_add(&f32_compute(op, b)?.0.reshape(&[1, g.c, 1, 1])?)?;
    }
    out.to_dtype(dt)
}

/// Gradients of [`conv_transpose2d`] with respect to `x`, `w` and the bias: the input gradient is a
/// conv2d forward of `grad_out` (`W @ im2col(grad_out)`), the weight gradient conv2d's weight
/// gradient with `grad_out` as the conv2d input and `x` as its output gradient, the bias gradient
/// `Σ_{n,y,x} grad_out`.
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d_backward(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    out_hw: (usize, usize),
) -> Result<(Tensor, Tensor, Tensor)> {
    if groups == 1 && over_limit(d, &[w]) {
        let op = "conv_transpose2d_backward";
        return backward_by_out_channels(d, op, (x, w, grad_out), 1, |x, w, g| {
            conv_transpose2d_backward(d, x, w, g, stride, padding, dilation, 1, out_hw)
        });
    }
    split_conv_backward(d, "conv_transpose2d_backward", x, w, grad_out, |x, w, g| {
        conv_transpose2d_backward_whole(d, x, w, g, stride, padding, dilation, groups, out_hw)
    })
}

#[allow(clippy::too_many_arguments)]
fn conv_transpose2d_backward_whole(
    d: &WgpuDevice,
    x: &Tensor,
    w: &Tensor,
    grad_out: &Tensor,
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
    out_hw: (usize, usize),
) -> Result<(Tensor, Tensor, Tensor)> {
    let op = "conv_transpose2d_backward";
    let g = transposed_geometry(
        x.shape(),
        w.shape(),
        stride,
        padding,
        dilation,
        groups,
        out_hw,
    );
    check_dtypes(op, x, &[w, grad_out])?;
    storage(d, w, op)?;
    storage(d, grad_out, op)?;
    let (x, dt) = f32_compute(op, x)?;
    let x = contiguous(d, &x)?;
    let (w, _) = f32_compute(op, w)?;
    let gout = contiguous(d, &f32_compute(op, grad_out)?.0)?;
    let og = g.o / g.groups;
    let wm = w.reshape(&[1, g.groups, og, g.k()])?;
    let mut grad_w: Option<Tensor> = None;
    let mut grad_x = vec![];
    let pieces = g.pieces(d, COLUMN_BYTES);
    for &pc in &pieces {
        let cols = im2col(d, &gout, &g, pc, op)?;
        grad_x.push(wm.matmul(&cols)?.reshape(&[pc.n, g.o, pc.rows, g.wo])?);
        let xs = rows_of(&x, pc)?.reshape(&[pc.n, g.groups, og, pc.rows * g.wo])?;
        let gw = xs.matmul(&cols.transpose(2, 3)?)?.sum(&[0], false)?;
        grad_w = Some(match grad_w {
            Some(acc) => acc.add(&gw)?,
            None => gw,
        });
    }
    let grad_x = join_pieces(&g, &pieces, grad_x)?;
    let grad_w = match grad_w {
        Some(gw) => gw.reshape(&[g.o, g.c / g.groups, g.kh, g.kw])?,
        None => Tensor::zeros(w.shape(), DType::F32, x.device())?,
    };
    let grad_b = gout.sum(&[0, 2, 3], false)?;
    Ok((
        grad_x.to_dtype(dt)?,
        grad_w.to_dtype(dt)?,
        grad_b.to_dtype(dt)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Device;

    #[test]
    fn chunked_columns_give_the_unchunked_result() {
        // Needs an adapter, as the parity tests (which say how to install lavapipe).
        let d = WgpuDevice::default_device()
            .expect("a wgpu adapter (apt-get install mesa-vulkan-drivers)");
        let dev = Device::Wgpu(d.clone());
        let x = Tensor::randn(1, 0.0, 1.0, &[5, 4, 6, 7], DType::F32, &dev).unwrap();
        let w = Tensor::randn(2, 0.0, 1.0, &[6, 2, 3, 3], DType::F32, &dev).unwrap();
        let b = Tensor::randn(3, 0.0, 1.0, &[6], DType::F32, &dev).unwrap();
        let args = ((2, 1), (1, 1), (1, 2), 2);
        let full = conv2d(&d, &x, &w, Some(&b), args.0, args.1, args.2, args.3).unwrap();
        let g = Tensor::randn(4, 0.0, 1.0, full.shape(), DType::F32, &dev).unwrap();
        let (gx, gw, gb) = conv2d_backward(&d, &x, &w, &g, args.0, args.1, args.2, args.3).unwrap();
        let close = |what: &str, a: &Tensor, b: &Tensor, tol: f32| {
            let (a, b) = (a.to_vec::<f32>().unwrap(), b.to_vec::<f32>().unwrap());
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}: {x} vs {y}");
            }
        };
        let geo = Geometry::new("t", x.shape(), w.shape(), args.0, args.1, args.2, args.3).unwrap();
        let one_sample = geo.c * geo.kh * geo.kw * geo.p() * 4;
        // One sample per chunk: the same products, bit for bit (grad_w sums in another order);
        // a 1-byte budget: one band of output rows per chunk (the input gradient sums the bands).
        for (budget, tol) in [(one_sample, 0.0), (1, 1e-5)] {
            let pieces = geo.pieces(&d, budget);
            assert_eq!(
                pieces.len(),
                if budget == 1 { 5 * geo.ho } else { 5 },
                "{pieces:?}"
            );
            let chunked =
                conv2d_chunked(&d, &x, &w, Some(&b), args.0, args.1, args.2, args.3, budget)
                    .unwrap();
            close("forward", &full, &chunked, tol);
            let (cx, cw, cb) =
                conv2d_backward_chunked(&d, &x, &w, &g, args.0, args.1, args.2, args.3, budget)
                    .unwrap();
            close("grad_x", &gx, &cx, tol);
            close("grad_b", &gb, &cb, tol);
            close("grad_w", &gw, &cw, 1e-5);
        }
    }
}
