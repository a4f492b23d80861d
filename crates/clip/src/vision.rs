//! The OpenCLIP image tower (`visual.` in open_clip's state_dict): `conv1` patch embedding
//! (no bias, stride = kernel = patch), `class_embedding` prepended, `positional_embedding`,
//! `ln_pre`, `transformer.resblocks` (no mask), `ln_post`, `proj [W, E]` applied to the class
//! token (`tok` pooling, LayerNorm before pooling).
//!
//! [`VisionTransformer::forward`] returns, for normalised pixels `[B, 3, S, S]`
//! (see [`crate::preprocess`]):
//! - `pooled [B, E]`: open_clip `encode_image` (not normalised);
//! - `tokens [B, 1 + g², W]`: the whole sequence after `ln_post`, before pooling (token 0 is the
//!   class token that `pooled` projects; open_clip's `output_tokens` returns tokens 1..);
//! - `penultimate [B, 1 + g², W]`: the output of the second-to-last block, no `ln_post`:
//!   ImageDream's "local" image features (`encode_image_with_transformer`, `hidden[-2]`), which its
//!   Resampler reads.

use crate::block::Transformer;
use crate::config::VisionConfig;
use lgaa_autodiff::Var;
use lgaa_models::layers::LayerNorm;
use lgaa_models::{Init, VarBuilder};
use lgaa_tensor::{Conv2dParams, Error, Result};

#[derive(Clone, Debug)]
pub struct VisionTransformer {
    pub conv1: Var,
    pub class_embedding: Var,
    pub positional_embedding: Var,
    pub ln_pre: LayerNorm,
    pub transformer: Transformer,
    pub ln_post: LayerNorm,
    pub proj: Var,
    pub config: VisionConfig,
}

/// What the image tower returns (shapes in the module doc).
#[derive(Clone, Debug)]
pub struct VisionOutput {
    pub pooled: Var,
    pub tokens: Var,
    pub penultimate: Var,
}

impl VisionTransformer {
    /// `vb` at the tower (`vb.pp("visual")` of a CLIP model). Unloaded parameters start as
    /// open_clip initialises the embeddings (`W^-0.5 · N(0, 1)`).
    pub fn new(config: &VisionConfig, vb: &VarBuilder) -> Result<VisionTransformer> {
        let c = config;
        if c.patch_size == 0 || !c.image_size.is_multiple_of(c.patch_size) || c.layers < 2 {
            return Err(Error::arg(
                "VisionTransformer",
                format!(
                    "image {} in patches of {} with {} layers: expected a whole number of patches and at least 2 layers",
                    c.image_size, c.patch_size, c.layers
                ),
            ));
        }
        let scale = Init::Normal {
            mean: 0.0,
            std: (c.width as f64).powf(-0.5),
        };
        let p = c.patch_size;
        Ok(VisionTransformer {
            conv1: vb.pp("conv1").get_weight(
                &[c.width, 3, p, p],
                "weight",
                Init::torch_default(3 * p * p),
            )?,
            class_embedding: vb.get(&[c.width], "class_embedding", scale)?,
            positional_embedding: vb.get(
                &[c.num_tokens(), c.width],
                "positional_embedding",
                scale,
            )?,
            ln_pre: LayerNorm::new(&vb.pp("ln_pre"), c.width, 1e-5)?,
            transformer: Transformer::new(&vb.pp("transformer"), c.width, c.heads, c.layers)?,
            ln_post: LayerNorm::new(&vb.pp("ln_post"), c.width, 1e-5)?,
            proj: vb.get_weight(&[c.width, c.output_dim], "proj", scale)?,
            config: c.clone(),
        })
    }

    pub fn forward(&self, pixels: &Var) -> Result<VisionOutput> {
        let c = &self.config;
        let b = match pixels.shape() {
            &[b, 3, h, w] if h == c.image_size && w == c.image_size && b >= 1 => b,
            s => {
                return Err(Error::shape(
                    "VisionTransformer",
                    format!(
                        "pixels {s:?}: expected [B, 3, {0}, {0}] (see lgaa_clip::preprocess)",
                        c.image_size
                    ),
                ))
            }
        };
        let (g, w, n) = (c.grid(), c.width, c.num_tokens());
        let params = Conv2dParams {
            stride: (c.patch_size, c.patch_size),
            ..Default::default()
        };
        let patches = pixels
            .conv2d(&self.conv1, None, params)?
            .reshape(&[b, w, g * g])?
            .permute(&[0, 2, 1])?;
        let cls = self
            .class_embedding
            .reshape(&[1, 1, w])?
            .broadcast_to(&[b, 1, w])?;
        let x = Var::cat(&[&cls, &patches], 1)?.broadcast_add(&self.positional_embedding)?;
        let x = self.ln_pre.forward(&x)?;
        let layers = self.transformer.resblocks.len();
        let mut penultimate = None;
        let x = self.transformer.forward_blocks(&x, layers, false, |i, h| {
            if i + 2 == layers {
                penultimate = Some(h.clone());
            }
        })?;
        // invariant: new() requires at least 2 layers
        let penultimate = penultimate.unwrap();
        let tokens = self.ln_post.forward(&x)?;
        let pooled = tokens
            .narrow(1, 0, 1)?
            .reshape(&[b, w])?
            .matmul(&self.proj)?;
        debug_assert_eq!(tokens.shape(), &[b, n, w]);
        Ok(VisionOutput {
            pooled,
            tokens,
            penultimate,
        })
    }
}
