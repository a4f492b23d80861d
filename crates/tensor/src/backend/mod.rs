//! The device backends. Every op of the engine is written once in `crate::ops`: it checks shapes,
//! dtypes and arguments, then hands validated operands to the [`Backend`] of their device, which
//! [`dispatch`] picks — the one place where the engine looks at which device a tensor lives on.
//! The CPU ([`CpuBackend`], kernels in the op files beside their front ends) and wgpu
//! (`WgpuDevice`, kernels in `crate::wgpu::ops` and `shaders/`) implement the trait; a third
//! backend implements it too and touches nothing else. An op a backend lacks is the trait's
//! default: an error naming the op and the device.
//!
//! Operands of one call are on one device: [`dispatch`] refuses a mix (nothing is copied behind
//! the caller's back); data moves between devices only through [`Tensor::to_device`], by the
//! backends' `upload` and `download`.

mod cpu;
pub mod custom;

pub use cpu::CpuBackend;
pub use custom::CustomOp;

use crate::ops::binary::{BinaryOp, CmpOp};
use crate::ops::conv::{Conv2dParams, ConvGrads, ConvTranspose2dParams};
use crate::ops::norm::NormGrads;
use crate::ops::optim::AdamWStep;
use crate::ops::pad::PadMode;
use crate::ops::pool::Pool2dParams;
use crate::ops::reduce::ReduceOp;
use crate::ops::unary::UnaryOp;
use crate::{DType, Device, Error, Result, Tensor};

/// The error of an op a backend does not implement.
fn unsupported<T>(op: &'static str, device: String) -> Result<T> {
    Err(Error::NotOnDevice { op, device })
}

/// One device's kernels. Arguments arrive validated by the op's front end in `crate::ops`
/// (shapes agree, parameters in range, operands on this backend's device); each method documents
/// only what its front end guarantees beyond that. Half-precision inputs are the backend's to widen.
#[allow(clippy::too_many_arguments)]
pub trait Backend: Send + Sync {
    /// The device's name in messages (`cpu`, `wgpu:<adapter>`).
    fn name(&self) -> String;

    /// The widest float dtype the device stores: what accumulations that must not lose precision
    /// (a gradient norm over millions of elements) are carried out in.
    fn widest_float(&self) -> DType {
        DType::F32
    }

    // ----- data movement --------------------------------------------------------------------

    /// A copy of the contiguous CPU tensor `host` on this device.
    fn upload(&self, host: &Tensor) -> Result<Tensor> {
        let _ = host;
        unsupported("to_device (upload)", self.name())
    }
    /// A CPU copy of `t` (on this device).
    fn download(&self, t: &Tensor) -> Result<Tensor> {
        let _ = t;
        unsupported("to_device (download)", self.name())
    }
    /// `t` (not contiguous) as a contiguous tensor.
    fn contiguous(&self, t: &Tensor) -> Result<Tensor> {
        let _ = t;
        unsupported("contiguous", self.name())
    }
    /// `t` cast to `dtype` (not its own).
    fn to_dtype(&self, t: &Tensor, dtype: DType) -> Result<Tensor> {
        let _ = (t, dtype);
        unsupported("to_dtype", self.name())
    }
    /// Concatenation along `dim` of tensors of one dtype whose other dims agree.
    fn cat(&self, ts: &[&Tensor], dim: usize) -> Result<Tensor> {
        let _ = (ts, dim);
        unsupported("cat", self.name())
    }

    // ----- elementwise ----------------------------------------------------------------------

    fn unary(&self, t: &Tensor, op: UnaryOp) -> Result<Tensor> {
        let _ = (t, op);
        unsupported(op.name(), self.name())
    }
    /// `grad · f'(t)`; `grad` has `t`'s shape.
    fn unary_backward(&self, t: &Tensor, op: UnaryOp, grad: &Tensor) -> Result<Tensor> {
        let _ = (t, grad);
        unsupported(op.name(), self.name())
    }
    /// `op(a, b)` elementwise; `a` and `b` are views broadcast to the output shape, of one dtype.
    fn binary(&self, a: &Tensor, b: &Tensor, op: BinaryOp) -> Result<Tensor> {
        let _ = (a, b);
        unsupported(op.name(), self.name())
    }
    /// Both inputs' gradients at the broadcast shape of `grad` (`a`, `b` broadcast to it).
    fn binary_backward(
        &self,
        a: &Tensor,
        b: &Tensor,
        op: BinaryOp,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let _ = (a, b, grad);
        unsupported(op.name(), self.name())
    }
    /// A u32 0/1 mask; `a`, `b` broadcast to the output shape.
    fn cmp(&self, a: &Tensor, b: &Tensor, op: CmpOp) -> Result<Tensor> {
        let _ = (a, b, op);
        unsupported("cmp", self.name())
    }
    /// `cond ? a : b`; all three broadcast to the output shape, `a` and `b` of one dtype.
    fn where_cond(&self, cond: &Tensor, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let _ = (cond, a, b);
        unsupported("where", self.name())
    }

    // ----- reductions -----------------------------------------------------------------------

    fn reduce(&self, t: &Tensor, op: ReduceOp, axes: &[usize], keepdim: bool) -> Result<Tensor> {
        let _ = (t, axes, keepdim);
        unsupported(op.name(), self.name())
    }
    /// Softmax (or log-softmax) along `axis`.
    fn softmax(&self, t: &Tensor, axis: usize, log: bool) -> Result<Tensor> {
        let _ = (t, axis, log);
        unsupported("softmax", self.name())
    }
    /// The input gradient of softmax (or log-softmax) from its output `y`.
    fn softmax_backward(
        &self,
        y: &Tensor,
        grad: &Tensor,
        axis: usize,
        log: bool,
    ) -> Result<Tensor> {
        let _ = (y, grad, axis, log);
        unsupported("softmax_backward", self.name())
    }
    /// Index of the first maximum along `axis` (i64 on the CPU, u32 where i64 has no storage).
    fn argmax(&self, t: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
        let _ = (t, axis, keepdim);
        unsupported("argmax", self.name())
    }
    /// Ok when every element lies in `[lo, hi]`; otherwise (now, or at the device's next
    /// synchronisation) the error `describe(first offending index, its value if known)`.
    fn check_range(
        &self,
        t: &Tensor,
        op: &'static str,
        lo: f64,
        hi: f64,
        describe: Box<dyn Fn(usize, Option<f64>) -> Error + Send + Sync>,
    ) -> Result<()> {
        let _ = (t, lo, hi, describe);
        unsupported(op, self.name())
    }

    // ----- linear algebra, convolution, normalisation ---------------------------------------

    /// Batched `a @ b` with `batch` the broadcast batch dims; `a`, `b` of one dtype.
    fn matmul(&self, a: &Tensor, b: &Tensor, batch: &[usize]) -> Result<Tensor> {
        let _ = (a, b, batch);
        unsupported("matmul", self.name())
    }
    fn conv2d(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        p: Conv2dParams,
    ) -> Result<Tensor> {
        let _ = (x, w, bias, p);
        unsupported("conv2d", self.name())
    }
    /// The gradients asked for in `need` (input, weight, bias).
    fn conv2d_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad_out: &Tensor,
        p: Conv2dParams,
        need: (bool, bool, bool),
    ) -> Result<ConvGrads> {
        let _ = (x, w, grad_out, p, need);
        unsupported("conv2d_backward", self.name())
    }
    fn conv_transpose2d(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        p: ConvTranspose2dParams,
    ) -> Result<Tensor> {
        let _ = (x, w, bias, p);
        unsupported("conv_transpose2d", self.name())
    }
    fn conv_transpose2d_backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        grad_out: &Tensor,
        p: ConvTranspose2dParams,
        need: (bool, bool, bool),
    ) -> Result<ConvGrads> {
        let _ = (x, w, grad_out, p, need);
        unsupported("conv_transpose2d_backward", self.name())
    }
    /// `(out, mean [N, G], rstd [N, G])`, the statistics in the compute dtype.
    fn group_norm(
        &self,
        x: &Tensor,
        groups: usize,
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let _ = (x, groups, weight, bias, eps);
        unsupported("group_norm", self.name())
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
        let _ = (x, weight, mean, rstd, grad_out, groups);
        unsupported("group_norm_backward", self.name())
    }
    /// Over the trailing `len` elements; `lead` is the shape of the other dims.
    fn layer_norm(
        &self,
        x: &Tensor,
        len: usize,
        lead: &[usize],
        weight: Option<&Tensor>,
        bias: Option<&Tensor>,
        eps: f64,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let _ = (x, len, lead, weight, bias, eps);
        unsupported("layer_norm", self.name())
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
        let _ = (x, weight, mean, rstd, grad_out, len, param_shape);
        unsupported("layer_norm_backward", self.name())
    }

    // ----- pooling, resampling, padding -----------------------------------------------------

    fn max_pool2d(&self, x: &Tensor, p: Pool2dParams) -> Result<Tensor> {
        let _ = (x, p);
        unsupported("max_pool2d", self.name())
    }
    fn avg_pool2d(&self, x: &Tensor, p: Pool2dParams, count_include_pad: bool) -> Result<Tensor> {
        let _ = (x, p, count_include_pad);
        unsupported("avg_pool2d", self.name())
    }
    fn max_pool2d_backward(
        &self,
        x: &Tensor,
        grad_out: &Tensor,
        p: Pool2dParams,
    ) -> Result<Tensor> {
        let _ = (x, grad_out, p);
        unsupported("max_pool2d_backward", self.name())
    }
    fn avg_pool2d_backward(
        &self,
        input_shape: &[usize],
        grad_out: &Tensor,
        p: Pool2dParams,
        count_include_pad: bool,
    ) -> Result<Tensor> {
        let _ = (input_shape, grad_out, p, count_include_pad);
        unsupported("avg_pool2d_backward", self.name())
    }
    fn upsample_nearest2x(&self, x: &Tensor) -> Result<Tensor> {
        let _ = x;
        unsupported("upsample_nearest2x", self.name())
    }
    /// `grad_out` has even height and width.
    fn upsample_nearest2x_backward(&self, grad_out: &Tensor) -> Result<Tensor> {
        let _ = grad_out;
        unsupported("upsample_nearest2x_backward", self.name())
    }
    fn resize_bilinear(&self, x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
        let _ = (x, out_h, out_w);
        unsupported("resize_bilinear", self.name())
    }
    fn resize_bilinear_backward(&self, input_shape: &[usize], grad_out: &Tensor) -> Result<Tensor> {
        let _ = (input_shape, grad_out);
        unsupported("resize_bilinear_backward", self.name())
    }
    /// Padding of the last two dims by `(left, right, top, bottom)`.
    fn pad2d(&self, x: &Tensor, pad: [usize; 4], mode: PadMode) -> Result<Tensor> {
        let _ = (x, pad, mode);
        unsupported("pad2d", self.name())
    }
    fn pad2d_backward(&self, grad_out: &Tensor, pad: [usize; 4], mode: PadMode) -> Result<Tensor> {
        let _ = (grad_out, pad, mode);
        unsupported("pad2d_backward", self.name())
    }

    // ----- indexing -------------------------------------------------------------------------

    fn index_select(&self, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
        let _ = (x, idx, dim);
        unsupported("index_select", self.name())
    }
    fn gather(&self, x: &Tensor, idx: &Tensor, dim: usize) -> Result<Tensor> {
        let _ = (x, idx, dim);
        unsupported("gather", self.name())
    }
    fn scatter_add(&self, x: &Tensor, idx: &Tensor, src: &Tensor, dim: usize) -> Result<Tensor> {
        let _ = (x, idx, src, dim);
        unsupported("scatter_add", self.name())
    }

    // ----- attention ------------------------------------------------------------------------

    /// `(out, lse)` of scaled dot-product attention.
    fn sdpa_fwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        scale: f64,
        causal: bool,
    ) -> Result<(Tensor, Tensor)> {
        let _ = (q, k, v, scale, causal);
        unsupported("sdpa", self.name())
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
        let _ = (q, k, v, out, lse, grad_out, scale, causal);
        unsupported("sdpa_backward", self.name())
    }

    // ----- optimizers ----------------------------------------------------------------------

    /// One AdamW update of `p`, `m`, `v` from `g` (validated: one shape, dtype and device). The
    /// default is the update in engine ops; a backend with a fused kernel overrides it.
    fn adamw(
        &self,
        p: &mut Tensor,
        m: &mut Tensor,
        v: &mut Tensor,
        g: &Tensor,
        s: AdamWStep,
    ) -> Result<()> {
        crate::ops::optim::adamw_composite(p, m, v, g, s)
    }

    // ----- ops defined outside the engine ---------------------------------------------------

    /// The forward kernel `op` has for this backend.
    fn custom_forward(&self, op: &dyn CustomOp, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let _ = inputs;
        unsupported(op.name(), self.name())
    }
    /// The backward kernel `op` has for this backend.
    fn custom_backward(
        &self,
        op: &dyn CustomOp,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let _ = (inputs, outputs, grad_outputs);
        unsupported(op.name(), self.name())
    }
}

impl Device {
    /// The backend that runs ops on this device.
    pub fn backend(&self) -> &dyn Backend {
        match self {
            Device::Cpu => &CpuBackend,
            #[cfg(feature = "wgpu")]
            Device::Wgpu(d) => d,
        }
    }
}

/// The backend of `op`'s operands, which must all live on one device: a tensor elsewhere is an
/// error naming the op and both devices (move it with `to_device` first).
pub fn dispatch<'a>(op: &'static str, operands: &[&'a Tensor]) -> Result<&'a dyn Backend> {
    let first = operands
        .first()
        .ok_or_else(|| Error::arg(op, "no operands"))?;
    let device = first.device();
    if let Some((i, other)) = operands
        .iter()
        .enumerate()
        .find(|(_, t)| !t.device().same(device))
    {
        return Err(Error::DeviceMismatch {
            op,
            lhs: format!("operand 0 on {device}"),
            rhs: format!(
                "operand {i} on {} (move it with to_device first)",
                other.device()
            ),
        });
    }
    Ok(device.backend())
}
