//! The CPU backend: each method calls the CPU kernel that sits in its op's file in `crate::ops`
//! (one op family per file, front end and CPU kernel together), threaded by rayon, SIMD by `gemm`.

use super::{Backend, CustomOp};
use crate::ops::binary::{BinaryOp, CmpOp};
use crate::ops::conv::{Conv2dParams, ConvGrads, ConvTranspose2dParams};
use crate::ops::norm::NormGrads;
use crate::ops::optim::{self, AdamWStep};
use crate::ops::pad::PadMode;
use crate::ops::pool::Pool2dParams;
use crate::ops::reduce::ReduceOp;
use crate::ops::unary::UnaryOp;
use crate::ops::{
    attention, binary, conv, index, matmul, norm, pad, pool, reduce, resample, unary,
};
use crate::{DType, Error, Result, Tensor};

/// The host processor.
pub struct CpuBackend;

#[allow(clippy::too_many_arguments)]
impl Backend for CpuBackend {
    fn name(&self) -> String {
        "cpu".into()
    }
    fn widest_float(&self) -> DType {
        DType::F64
    }

    // Host tensors are CPU tensors already: `to_device` never asks the CPU to move data.
    fn upload(&self, host: &Tensor) -> Result<Tensor> {
        Ok(host.clone())
    }
    fn download(&self, t: &Tensor) -> Result<Tensor> {
        Ok(t.clone())
    }
    fn contiguous(&self, t: &Tensor) -> Result<Tensor> {
        crate::tensor::contiguous_cpu(t)
    }
    fn to_dtype(&self, t: &Tensor, dtype: DType) -> Result<Tensor> {
        crate::tensor::to_dtype_cpu(t, dtype)
    }
    fn cat(&self, ts: &[&Tensor], dim: usize) -> Result<Tensor> {
        index::cat_cpu(ts, dim)
    }

    fn unary(&self, t: &Tensor, op: UnaryOp) -> Result<Tensor> {
        unary::unary_cpu(t, op)
    }
    fn unary_backward(&self, t: &Tensor, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
        unary::unary_backward_cpu(t, op, grad)
    }
    fn binary(&self, a: &Tensor, b: &Tensor, op: BinaryOp) -> Result<Tensor> {
        binary::binary_cpu(a, b, op)
    }
    fn binary_backward(
        &self,
        a: &Tensor,
        b: &Tensor,
        op: BinaryOp,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        binary::binary_backward_cpu(a, b, op, grad)
    }
    fn cmp(&self, a: &Tensor, b: &Tensor, op: CmpOp) -> Result<Tensor> {
        binary::cmp_cpu(a, b, op)
    }
    fn where_cond(&self, cond: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        binary::where_cpu(cond, a, b)
    }

    fn reduce(&self, t: &Tensor, op: ReduceOp, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        reduce::reduce_cpu(t, op, axes, keepdim)
    }
    fn softmax(&self, t: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
        reduce::softmax_cpu(t, axis, log)
    }
    fn softmax_backward(
        &self,
        y: &Tensor,
        grad: &Tensor,
        axis: usize,
        log: bool,
    ) -> Result<Tensor> {
        reduce::softmax_backward_cpu(y, grad, axis, log)
    }
    fn argmax(&self, t: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
        reduce::argmax_cpu(t, axis, keepdim)
    }
    fn check_range(
        &self,
        t: &Tensor,
        _op: &'static str,
        lo: f64,
        hi: f64,
        describe: Box<dyn Fn(usize, Option<f64>) -> Error + Send + Sync>,
    ) -> Result<()> {
        match t
            .to_vec_f64()?
            .into_iter()
            .enumerate()
            .find(|(_, v)| !(lo..=hi).contains(v))
        {
            Some((i, v)) => Err(describe(i, Some(v))),
            None => Ok(()),
        }
    }

    fn matmul(&self, a: &Tensor, b: &Tensor, batch: &[usize]) -> Result<Tensor> {
        matmul::matmul_cpu(a, b, batch)
    }
    fn conv2d(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2dParams,
    ) -> Result<Tensor> {
        conv::conv2d_cpu(x, w, bias, p)
    }
    fn conv2d_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad_out: &Tensor,
        p: Conv2dParams,
        need: (bool, bool, bool),
    ) -> Result<ConvGrads> {
        conv::conv2d_backward_cpu(x, w, grad_out, p, need)
    }
    fn conv_transpose2d(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        p: ConvTranspose2dParams,
    ) -> Result<Tensor> {
        conv::conv_transpose2d_cpu(x, w, bias, p)
    }
    fn conv_transpose2d_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad_out: &Tensor,
        p: ConvTranspose2dParams,
        need: (bool, bool, bool),
    ) -> Result<ConvGrads> {
        conv::conv_transpose2d_backward_cpu(x, w, grad_out, p, need)
    }
    fn group_norm(
        &self,
        x: &Tensor,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        norm::group_norm_cpu(x, groups, weight, bias, eps)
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
        norm::group_norm_backward_cpu(x, weight, mean, rstd, grad_out, groups)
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
        norm::layer_norm_cpu(x, len, lead, weight, bias, eps)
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
        norm::layer_norm_backward_cpu(x, weight, mean, rstd, grad_out, len, param_shape)
    }

    fn max_pool2d(&self, x: &Tensor, p: Pool2dParams) -> Result<Tensor> {
        pool::max_pool2d_cpu(x, p)
    }
    fn avg_pool2d(&self, x: &Tensor, p: Pool2dParams, count_include_pad: bool) -> Result<Tensor> {
        pool::avg_pool2d_cpu(x, p, count_include_pad)
    }
    fn max_pool2d_backward(
        &self,
        x: &Tensor,
        grad_out: &Tensor,
        p: Pool2dParams,
    ) -> Result<Tensor> {
        pool::max_pool2d_backward_cpu(x, grad_out, p)
    }
    fn avg_pool2d_backward(
        &self,
        input_shape: &[usize],
        grad_out: &Tensor,
        p: Pool2dParams,
        count_include_pad: bool,
    ) -> Result<Tensor> {
        pool::avg_pool2d_backward_cpu(input_shape, grad_out, p, count_include_pad)
    }
    fn upsample_nearest2x(&self, x: &Tensor) -> Result<Tensor> {
        resample::upsample_nearest2x_cpu(x)
    }
    fn upsample_nearest2x_backward(&self, grad_out: &Tensor) -> Result<Tensor> {
        resample::upsample_nearest2x_backward_cpu(grad_out)
    }
    fn resize_bilinear(&self, x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
        resample::resize_bilinear_cpu(x, out_h, out_w)
    }
    fn resize_bilinear_backward(&self, input_shape: &[usize], grad_out: &Tensor) -> Result<Tensor> {
        resample::resize_bilinear_backward_cpu(input_shape, grad_out)
    }
    fn pad2d(&self, x: &Tensor, pad: [usize; 4], mode: PadMode) -> Result<Tensor> {
        pad::pad2d_cpu(x, pad, mode)
    }
    fn pad2d_backward(&self, grad_out: &Tensor, pad: [usize; 4], mode: PadMode) -> Result<Tensor> {
        pad::pad2d_backward_cpu(grad_out, pad, mode)
    }

    fn index_select(&self, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
        index::index_select_cpu(x, idx, dim)
    }
    fn gather(&self, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
        index::gather_cpu(x, idx, dim)
    }
    fn scatter_add(&self, x: &Tensor, idx: &Tensor, src: &Tensor, dim: usize) -> Result<Tensor> {
        index::scatter_add_cpu(x, idx, src, dim)
    }

    fn sdpa_fwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        scale: f64,
        causal: bool,
    ) -> Result<(Tensor, Tensor)> {
        attention::sdpa_fwd_cpu(q, k, v, scale, causal, attention::BLOCKS)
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
        attention::sdpa_backward_cpu(
            q,
            k,
            v,
            out,
            lse,
            grad_out,
            scale,
            causal,
            attention::BLOCKS,
        )
    }

    fn adamw(
        &self,
        p: &mut Tensor,
        m: &mut Tensor,
        v: &mut Tensor,
        g: &Tensor,
        s: AdamWStep,
    ) -> Result<()> {
        optim::adamw_cpu(p, m, v, g, s)
    }

    fn custom_forward(&self, op: &dyn CustomOp, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        op.cpu_forward(inputs)
    }
    fn custom_backward(
        &self,
        op: &dyn CustomOp,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        op.cpu_backward(inputs, outputs, grad_outputs)
    }
}
