//! `lgaa-losses`: the image losses and metrics LGAA trains and evaluates with (docs/facts.md §7).
//!
//! - [`pixel`]: MSE, L1 (with optional per-pixel weights/masks), BCE with torch's exact clamping and
//!   gradient, BCE-with-logits, PSNR.
//! - [`ssim`]: SSIM as a fused op with an analytic backward, in the two named variants
//!   ([`SsimVariant::Gs3d`], [`SsimVariant::Kornia`]).
//! - [`shading`]: split-sum deferred shading with image-based lighting (HDR environments, cube maps,
//!   the generated BRDF LUT).

pub mod filter;
pub mod lpips;
pub mod pixel;
pub mod shading;
pub mod ssim;
pub mod weights;

pub use pixel::{bce, bce_with_logits, l1, mse, psnr};
pub use shading::{shade, BrdfLut, EnvLight, EnvOptions, GBuffer};
pub use ssim::{ssim_loss, ssim_map, SsimVariant};
