//! `lgaa-losses`: the image losses and metrics LGAA trains and evaluates with (docs/facts.md §7).
//!
//! - [`pixel`]: MSE, L1 (with optional per-pixel weights/masks), BCE with torch's exact clamping and
//!   gradient, BCE-with-logits, PSNR.
//! - [`ssim`]: SSIM as a fused op with an analytic backward, in the two named variants
//!   ([`SsimVariant::Gs3d`], [`SsimVariant::Kornia`]).
//! - [`lpips`]: LPIPS with the VGG16 and AlexNet trunks.
//! - [`deferred`]: the stage-2 deferred-shading loss (the shading itself is `lgaa-shading`).

pub mod deferred;
pub mod filter;
pub mod lpips;
pub mod pixel;
pub mod ssim;

pub use deferred::deferred_shading_loss;
pub use pixel::{bce, bce_with_logits, l1, mse, psnr};
pub use ssim::{ssim_loss, ssim_map, SsimVariant};
