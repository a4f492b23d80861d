//! The extension point for fused ops with their own kernels (2DGS rasterizer, SSIM, shading
//! lookups): a [`CustomOp`] (defined in the engine, which picks its kernel for the operands'
//! device) recorded as one graph node with any number of outputs.

use crate::Var;
use lgaa_tensor::backend::custom::{custom_backward, custom_forward};
pub use lgaa_tensor::backend::CustomOp;
use lgaa_tensor::{Error, Result, Tensor};
use std::sync::Arc;

/// Runs `op` on `inputs`, recording a node when any input is tracked.
pub fn apply_custom(op: Arc<dyn CustomOp>, inputs: &[&Var]) -> Result<Vec<Var>> {
    let xs: Vec<Tensor> = inputs.iter().map(|v| v.value().clone()).collect();
    let refs: Vec<&Tensor> = xs.iter().collect();
    let ys = custom_forward(&*op, &refs)?;
    let saved_out = ys.clone();
    let name = op.name();
    let n_in = xs.len();
    Ok(Var::from_op_multi(name, ys, inputs, move |g| {
        let grads = custom_backward(&*op, &xs, &saved_out, g)?;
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
