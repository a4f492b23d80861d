//! Ops defined outside the engine with a kernel per backend (the 2DGS rasterizer, the fused SSIM,
//! the shading lookups): the op implements the kernels it has, the engine picks the one for its
//! operands' device ([`super::dispatch`], then the backend's `custom_forward`/`custom_backward`).
//! A backend the op has no kernel for is the default: an error naming the op and the device.

use crate::{Error, Result, Tensor};

fn no_kernel<T>(op: &'static str, device: &str) -> Result<T> {
    Err(Error::NotOnDevice {
        op,
        device: device.to_string(),
    })
}

/// A fused op with its own kernels and backward, recorded as one graph node by the autodiff
/// crate's `apply_custom`. Backward kernels get the forward inputs, its outputs and the outputs'
/// gradients (`None` for outputs that did not reach the loss) and return one gradient per input
/// (`None` for inputs without one).
pub trait CustomOp: Send + Sync {
    fn name(&self) -> &'static str;

    /// The CPU forward.
    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let _ = inputs;
        no_kernel(self.name(), "cpu")
    }
    /// The CPU backward.
    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let _ = (inputs, outputs, grad_outputs);
        no_kernel(self.name(), "cpu")
    }
    /// The forward on a wgpu device.
    #[cfg(feature = "wgpu")]
    fn wgpu_forward(&self, d: &crate::wgpu::WgpuDevice, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let _ = inputs;
        no_kernel(self.name(), &format!("wgpu:{}", d.name()))
    }
    /// The backward on a wgpu device.
    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &crate::wgpu::WgpuDevice,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let _ = (inputs, outputs, grad_outputs);
        no_kernel(self.name(), &format!("wgpu:{}", d.name()))
    }
}

/// `op`'s forward on its inputs' device.
pub fn custom_forward(op: &dyn CustomOp, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
    super::dispatch(op.name(), inputs)?.custom_forward(op, inputs)
}

/// `op`'s backward on its inputs' device (the outputs and their gradients live there too).
pub fn custom_backward(
    op: &dyn CustomOp,
    inputs: &[Tensor],
    outputs: &[Tensor],
    grad_outputs: &[Option<Tensor>],
) -> Result<Vec<Option<Tensor>>> {
    let all: Vec<&Tensor> = inputs
        .iter()
        .chain(outputs)
        .chain(grad_outputs.iter().flatten())
        .collect();
    super::dispatch(op.name(), &all)?.custom_backward(op, inputs, outputs, grad_outputs)
}
