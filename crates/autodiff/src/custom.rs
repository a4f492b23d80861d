//! The extension point for fused ops with their own kernels (2DGS rasterizer, SSIM, LPIPS pieces):
//! a forward per device and a backward, recorded as one graph node with any number of outputs.

use crate::Var;
use lgaa_tensor::{Error, Result, Tensor};
use std::sync::Arc;

pub trait CustomOp: Send + Sync {
    fn name(&self) -> &'static str;

    /// Forward on the inputs' device (dispatch on `inputs[0].device()` inside).
    fn forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>>;

    /// Gradients for each input (`None` for inputs without one) from the gradients of the outputs
    /// (`None` for outputs that did not reach the loss).
    fn backward(
        &self,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>>;
}

/// Runs `op` on `inputs`, recording a node when any input is tracked.
pub fn apply_custom(op: Arc<dyn CustomOp>, inputs: &[&Var]) -> Result<Vec<Var>> {
    let xs: Vec<Tensor> = inputs.iter().map(|v| v.value().clone()).collect();
    let refs: Vec<&Tensor> = xs.iter().collect();
    let ys = op.forward(&refs)?;
    let saved_out = ys.clone();
    let name = op.name();
    let n_in = xs.len();
    Ok(Var::from_op_multi(name, ys, inputs, move |g| {
        let grads = op.backward(&xs, &saved_out, g)?;
        if grads.len() != n_in {
            return Err(Error::arg(
                name,
                format!(
                    "backward returned {} gradients for {n_in} inputs",
                    grads.len()
                ),
            ));
        }
        Ok(grads)
    }))
}
