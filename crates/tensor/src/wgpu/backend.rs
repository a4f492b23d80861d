//! The wgpu backend: each method runs the host side of a kernel family in `ops` (the WGSL beside
//! it in `shaders/`). Resampling and padding share two kernels driven by per-axis tap tables
//! (`AxisTaps`): a copy and a weighted sum, whose transposes are the backward passes.

use super::{ops, WgpuDevice};
use crate::backend::{Backend, CustomOp};
use crate::ops::binary::{BinaryOp, CmpOp};
use crate::ops::conv::{Conv2dParams, ConvGrads, ConvTranspose2dParams};
use crate::ops::norm::NormGrads;
use crate::ops::pad::{self, PadMode};
use crate::ops::pool::Pool2dParams;
use crate::ops::reduce::ReduceOp;
use crate::ops::resample::AxisTaps;
use crate::ops::unary::UnaryOp;
use crate::{DType, Error, Result, Tensor};

/// The gradients of a fused backward that computes all three, as asked for.
fn needed(grads: (Tensor, Tensor, Tensor), need: (bool, bool, bool)) -> ConvGrads {
    (
        need.0.then_some(grads.0),
        need.1.then_some(grads.1),
        need.2.then_some(grads.2),
    )
}

/// The last two dims of `shape`.
fn hw(shape: &[usize]) -> (usize, usize) {
    let r = shape.len();
    (shape[r - 2], shape[r - 1])
}

#[allow(clippy::too_many_arguments)]
impl Backend for WgpuDevice {
    fn name(&self) -> String {
        format!("wgpu:{}", WgpuDevice::name(self))
    }

    fn upload(&self, host: &Tensor) -> Result<Tensor> {
        ops::upload(self, host)
    }
    fn download(&self, t: &Tensor) -> Result<Tensor> {
        ops::download(self, t)
    }
    fn contiguous(&self, t: &Tensor) -> Result<Tensor> {
        ops::contiguous(self, t)
    }
    fn to_dtype(&self, t: &Tensor, dtype: DType) -> Result<Tensor> {
        ops::to_dtype(self, t, dtype)
    }
    fn cat(&self, ts: &[&Tensor], dim: usize) -> Result<Tensor> {
        ops::cat(self, ts, dim)
    }

    fn unary(&self, t: &Tensor, op: UnaryOp) -> Result<Tensor> {
        ops::unary(self, t, op)
    }
    fn unary_backward(&self, t: &Tensor, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
        ops::unary_backward(self, t, op, grad)
    }
    fn binary(&self, a: &Tensor, b: &Tensor, op: BinaryOp) -> Result<Tensor> {
        ops::binary(self, a, b, op)
    }
    fn binary_backward(
        &self,
        a: &Tensor,
        b: &Tensor,
        op: BinaryOp,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        ops::binary_backward(self, a, b, op, grad)
    }
    fn cmp(&self, a: &Tensor, b: &Tensor, op: CmpOp) -> Result<Tensor> {
        ops::cmp(self, a, b, op)
    }
    fn where_cond(&self, cond: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        ops::where_cond(self, cond, a, b)
    }

    fn reduce(&self, t: &Tensor, op: ReduceOp, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        ops::reduce(self, t, op, axes, keepdim)
    }
    fn softmax(&self, t: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
        ops::softmax(self, t, axis, log)
    }
    fn softmax_backward(
        &self,
        y: &Tensor,
        grad: &Tensor,
        axis: usize,
        log: bool,
    ) -> Result<Tensor> {
        ops::softmax_backward(self, y, grad, axis, log)
    }
    fn argmax(&self, t: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
        ops::argmax(self, t, axis, keepdim)
    }
    /// The test runs on the device and is judged at the next synchronisation (a training step's
    /// single read): two words, "any element outside" and the first such index, copied into the
    /// device's check buffer.
    fn check_range(
        &self,
        t: &Tensor,
        op: &'static str,
        lo: f64,
        hi: f64,
        describe: Box<dyn Fn(usize, Option<f64>) -> Error + Send + Sync>,
    ) -> Result<()> {
        if t.numel() == 0 {
            return Ok(());
        }
        let flat = t.to_dtype(DType::F32)?.reshape(&[t.numel()])?;
        let bound = |v: f64| Tensor::full(v, &[], DType::F32, t.device());
        // 1 inside, 0 outside or NaN (every comparison with NaN is false).
        let inside = flat
            .cmp(&bound(lo)?, CmpOp::Ge)?
            .to_dtype(DType::F32)?
            .mul(&flat.cmp(&bound(hi)?, CmpOp::Le)?.to_dtype(DType::F32)?)?;
        let outside = inside.scale(-1.0)?.add_scalar(1.0)?;
        let any = outside.max(&[0], true)?.to_dtype(DType::U32)?;
        let first = outside.argmax(0, true)?.to_dtype(DType::U32)?;
        let words = Tensor::cat(&[&any, &first], 0)?.contiguous()?;
        let flags = self.check_flags()?;
        let (buf, offset) = super::tensor_buffer(self, &words, op)?;
        self.copy(buf, 4 * offset as u64, &flags, 0, 8);
        self.defer_verdict(
            flags,
            Box::new(move |w| {
                if w[0] == 0 {
                    Ok(())
                } else {
                    Err(describe(w[1] as usize, None))
                }
            }),
        );
        Ok(())
    }

    fn matmul(&self, a: &Tensor, b: &Tensor, batch: &[usize]) -> Result<Tensor> {
        ops::matmul(self, a, b, batch)
    }
    fn conv2d(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2dParams,
    ) -> Result<Tensor> {
        ops::conv2d(self, x, w, bias, p.stride, p.padding, p.dilation, p.groups)
    }
    fn conv2d_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad_out: &Tensor,
        p: Conv2dParams,
        need: (bool, bool, bool),
    ) -> Result<ConvGrads> {
        let g = ops::conv2d_backward(
            self, x, w, grad_out, p.stride, p.padding, p.dilation, p.groups,
        )?;
        Ok(needed(g, need))
    }
    fn conv_transpose2d(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        p: ConvTranspose2dParams,
    ) -> Result<Tensor> {
        let out_hw = crate::ops::conv::conv_transpose2d_out_hw(x.shape(), w.shape(), p)?;
        ops::conv_transpose2d(
            self, x, w, bias, p.stride, p.padding, p.dilation, p.groups, out_hw,
        )
    }
    fn conv_transpose2d_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad_out: &Tensor,
        p: ConvTranspose2dParams,
        need: (bool, bool, bool),
    ) -> Result<ConvGrads> {
        let out_hw = crate::ops::conv::conv_transpose2d_out_hw(x.shape(), w.shape(), p)?;
        let g = ops::conv_transpose2d_backward(
            self, x, w, grad_out, p.stride, p.padding, p.dilation, p.groups, out_hw,
        )?;
        Ok(needed(g, need))
    }
    fn group_norm(
        &self,
        x: &Tensor,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        ops::group_norm(self, x, groups, weight, bias, eps)
    }
    fn group_norm_backward(
        &self,
        x: &Tensor,
        weight: Option<&Tensor>,
        mean: &Tensor,
        rstd: &Tensor,
        grad_out: &Tensor,
        groups: usize,
    ) -> Result<NormGrads> {
        ops::group_norm_backward(self, x, weight, mean, rstd, grad_out, groups)
    }
    fn layer_norm(
        &self,
        x: &Tensor,
        len: usize,
        lead: &[usize],
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        ops::layer_norm(self, x, len, lead, weight, bias, eps)
    }
    fn layer_norm_backward(
        &self,
        x: &Tensor,
        weight: Option<&Tensor>,
        mean: &Tensor,
        rstd: &Tensor,
        grad_out: &Tensor,
        len: usize,
        param_shape: &[usize],
    ) -> Result<NormGrads> {
        ops::layer_norm_backward(self, x, weight, mean, rstd, grad_out, len, param_shape)
    }

    fn max_pool2d(&self, x: &Tensor, p: Pool2dParams) -> Result<Tensor> {
        let g = crate::ops::pool::pool_geom("max_pool2d", x.shape(), p)?;
        ops::max_pool2d(self, x, p, (g.oh, g.ow))
    }
    fn avg_pool2d(&self, x: &Tensor, p: Pool2dParams, count_include_pad: bool) -> Result<Tensor> {
        let g = crate::ops::pool::pool_geom("avg_pool2d", x.shape(), p)?;
        ops::avg_pool2d(self, x, p, (g.oh, g.ow), count_include_pad)
    }
    fn max_pool2d_backward(
        &self,
        x: &Tensor,
        grad_out: &Tensor,
        p: Pool2dParams,
    ) -> Result<Tensor> {
        let g = crate::ops::pool::pool_geom("max_pool2d_backward", x.shape(), p)?;
        ops::max_pool2d_backward(self, x, grad_out, p, (g.oh, g.ow))
    }
    fn avg_pool2d_backward(
        &self,
        input_shape: &[usize],
        grad_out: &Tensor,
        p: Pool2dParams,
        count_include_pad: bool,
    ) -> Result<Tensor> {
        let g = crate::ops::pool::pool_geom("avg_pool2d_backward", input_shape, p)?;
        ops::avg_pool2d_backward(
            self,
            input_shape,
            grad_out,
            p,
            (g.oh, g.ow),
            count_include_pad,
        )
    }
    fn upsample_nearest2x(&self, x: &Tensor) -> Result<Tensor> {
        let (h, w) = hw(x.shape());
        let (rows, cols) = (AxisTaps::nearest2x(h), AxisTaps::nearest2x(w));
        ops::resample_copy(self, "upsample_nearest2x", x, &rows, &cols)
    }
    fn upsample_nearest2x_backward(&self, grad_out: &Tensor) -> Result<Tensor> {
        let (h, w) = hw(grad_out.shape());
        let (rows, cols) = (AxisTaps::nearest2x(h / 2), AxisTaps::nearest2x(w / 2));
        let op = "upsample_nearest2x_backward";
        ops::resample_weighted(self, op, grad_out, &rows.transpose(), &cols.transpose())
    }
    fn resize_bilinear(&self, x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
        let (h, w) = hw(x.shape());
        let (rows, cols) = (AxisTaps::bilinear(h, out_h), AxisTaps::bilinear(w, out_w));
        ops::resample_weighted(self, "resize_bilinear", x, &rows, &cols)
    }
    fn resize_bilinear_backward(&self, input_shape: &[usize], grad_out: &Tensor) -> Result<Tensor> {
        let ((h, w), (oh, ow)) = (hw(input_shape), hw(grad_out.shape()));
        let (rows, cols) = (AxisTaps::bilinear(h, oh), AxisTaps::bilinear(w, ow));
        let op = "resize_bilinear_backward";
        ops::resample_weighted(self, op, grad_out, &rows.transpose(), &cols.transpose())
    }
    fn pad2d(
        &self,
        x: &Tensor,
        [left, right, top, bottom]: [usize; 4],
        mode: PadMode,
    ) -> Result<Tensor> {
        let (h, w) = hw(x.shape());
        let rows = AxisTaps::from_sources(h, &pad::source_index(h, top, bottom, mode));
        let cols = AxisTaps::from_sources(w, &pad::source_index(w, left, right, mode));
        ops::resample_copy(self, "pad2d", x, &rows, &cols)
    }
    fn pad2d_backward(
        &self,
        grad_out: &Tensor,
        [left, right, top, bottom]: [usize; 4],
        mode: PadMode,
    ) -> Result<Tensor> {
        let (oh, ow) = hw(grad_out.shape());
        let (h, w) = (oh - top - bottom, ow - left - right);
        let rows = AxisTaps::from_sources(h, &pad::source_index(h, top, bottom, mode));
        let cols = AxisTaps::from_sources(w, &pad::source_index(w, left, right, mode));
        let op = "pad2d_backward";
        ops::resample_weighted(self, op, grad_out, &rows.transpose(), &cols.transpose())
    }

    fn index_select(&self, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
        ops::index_select(self, x, idx, dim)
    }
    fn gather(&self, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
        ops::gather(self, x, idx, dim)
    }
    fn scatter_add(&self, x: &Tensor, idx: &Tensor, src: &Tensor, dim: usize) -> Result<Tensor> {
        ops::scatter_add(self, x, idx, src, dim)
    }

    fn sdpa_fwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        scale: f64,
        causal: bool,
    ) -> Result<(Tensor, Tensor)> {
        ops::sdpa_fwd(self, q, k, v, scale, causal)
    }
    fn sdpa_backward(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        out: &Tensor,
        lse: &Tensor,
        grad_out: &Tensor,
        scale: f64,
        causal: bool,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        ops::sdpa_backward(self, q, k, v, out, lse, grad_out, scale, causal)
    }

    fn custom_forward(&self, op: &dyn CustomOp, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        op.wgpu_forward(self, inputs)
    }
    fn custom_backward(
        &self,
        op: &dyn CustomOp,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        op.wgpu_backward(self, inputs, outputs, grad_outputs)
    }
}
