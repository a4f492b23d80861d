//! The deferred-shading loss of stage 2 (docs/facts.md §7, docs/architecture.md §6).

use lgaa_autodiff::Var;
use lgaa_shading::{shade_srgb, BrdfLut, EnvLight, GBuffer};
use lgaa_tensor::{Result, Tensor};
use std::sync::Arc;

/// The rendered G-buffers `g` (with their alpha) shaded by [`shade_srgb`] under the instance's
/// recovered environment and per-view occlusion and indirect images, against the ground-truth RGB
/// `target [B, 3, H, W]` composited on the same background; the (optionally weighted, as
/// [`crate::mse`]) mean squared error.
pub fn deferred_shading_loss(
    g: &GBuffer,
    env: &EnvLight,
    lut: &Arc<BrdfLut>,
    background: [f64; 3],
    target: &Var,
    weight: Option<&Tensor>,
) -> Result<Var> {
    let pred = shade_srgb(g, env, lut, background)?;
    crate::mse(&pred, target, weight)
}
