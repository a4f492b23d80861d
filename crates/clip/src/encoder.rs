//! The conditions of an LGAA run: the CLIP tokenizer and the text tower stored with the priors
//! (`cond_stage_model.model.*`), sized for the run's model config, as a
//! [`TextEncoder`](lgaa_models::generate::TextEncoder); and the CLIP image tower whose features
//! ImageDream's Resampler reads ([`ClipImageEncoder`]). Shared by `lgaa generate` and
//! `lgaa-train` (caption embeddings, ImageDream's reference view).

use std::path::Path;

use lgaa_models::generate::TextEncoder;
use lgaa_models::VarBuilder;
use lgaa_tensor::{Error, Result, Tensor};

use crate::tokenizer::{ClipTokenizer, CONTEXT_LENGTH};
use crate::{ClipConfig, TextConfig, TextTransformer, VisionConfig, VisionTransformer, LDM_PREFIX};

/// The text tower's size for a run's `model.config` and the prior's context width: `paper` is
/// OpenCLIP ViT-H/14 (which must match the prior's context width); anything else is a 2-layer tower
/// as wide as the prior's context (heads of width ≥ 8 where the width allows), for tiny runs with
/// random priors.
pub fn text_config(model_config: &str, context_dim: usize) -> Result<TextConfig> {
    match model_config {
        "paper" => {
            let c = ClipConfig::vit_h14().text;
            if c.width != context_dim {
                return Err(Error::arg(
                    "text encoder",
                    format!(
                        "the prior's context_dim is {context_dim}, OpenCLIP ViT-H/14's text width {}",
                        c.width
                    ),
                ));
            }
            Ok(c)
        }
        _ => {
            let heads = (1..=(context_dim / 8).max(1))
                .rev()
                .find(|h| context_dim.is_multiple_of(*h))
                .unwrap_or(1);
            Ok(TextConfig {
                context_length: CONTEXT_LENGTH,
                vocab_size: 49408,
                width: context_dim,
                heads,
                layers: 2,
                output_dim: context_dim,
            })
        }
    }
}

/// The CLIP tokenizer and text tower (penultimate layer, SD-2.x's context `[1, 77, width]`).
pub struct ClipTextEncoder {
    pub tokenizer: ClipTokenizer,
    pub tower: TextTransformer,
}

impl ClipTextEncoder {
    /// The tower under `frozen` (the priors' frozen root; weights at `cond_stage_model.model.*`)
    /// and the tokenizer from the merges file `vocab` ([`crate::vocab::vocab_or_fetch`]).
    pub fn build(frozen: &VarBuilder, config: &TextConfig, vocab: &Path) -> Result<Self> {
        let vb = LDM_PREFIX.split('.').fold(frozen.clone(), |vb, p| vb.pp(p));
        let tower = TextTransformer::new(config, &vb)?;
        Ok(ClipTextEncoder {
            tokenizer: ClipTokenizer::from_file(vocab)?,
            tower,
        })
    }

    /// Embeddings `[N, 77, width]` of several prompts in one batch.
    pub fn encode_batch(&self, prompts: &[&str]) -> Result<Tensor> {
        let (tokens, _) = self.tokenizer.tokenize_batch(prompts)?;
        Ok(lgaa_autodiff::no_grad(|| self.tower.penultimate(&tokens))?.into_value())
    }
}

impl TextEncoder for ClipTextEncoder {
    fn encode(&self, prompt: &str) -> Result<Tensor> {
        self.encode_batch(&[prompt])
    }
}

/// The image tower's size for a run's `model.config` and ImageDream's Resampler input width
/// (`embedding_dim`, the width of the tower's hidden states): `paper` is OpenCLIP ViT-H/14 (whose
/// width 1280 must match); anything else is a 2-layer tower of that width over 28² images in 7²
/// patches (heads of width ≥ 8 where the width allows), for tiny runs with random priors.
pub fn vision_config(model_config: &str, embedding_dim: usize) -> Result<VisionConfig> {
    match model_config {
        "paper" => {
            let c = ClipConfig::vit_h14().vision;
            if c.width != embedding_dim {
                return Err(Error::arg(
                    "image encoder",
                    format!(
                        "ImageDream's Resampler reads {embedding_dim}-wide features, OpenCLIP ViT-H/14's image width is {}",
                        c.width
                    ),
                ));
            }
            Ok(c)
        }
        _ => {
            let heads = (1..=(embedding_dim / 8).max(1))
                .rev()
                .find(|h| embedding_dim.is_multiple_of(*h))
                .unwrap_or(1);
            Ok(VisionConfig {
                image_size: 28,
                patch_size: 7,
                width: embedding_dim,
                heads,
                layers: 2,
                output_dim: embedding_dim,
            })
        }
    }
}

/// Where the image tower lives in the priors' parameter store: open_clip's `visual.` under the
/// text tower's ldm prefix (the same open_clip model), `cond_stage_model.model.visual.*`.
pub const VISION_PREFIX: &str = "cond_stage_model.model.visual";

/// ImageDream's image condition: open_clip's preprocessing and the CLIP image tower's penultimate
/// hidden states (all `1 + g²` tokens), which the prior's Resampler turns into image tokens.
pub struct ClipImageEncoder {
    pub tower: VisionTransformer,
}

impl ClipImageEncoder {
    /// The tower under `frozen` (the priors' frozen root; weights at [`VISION_PREFIX`]).
    pub fn build(frozen: &VarBuilder, config: &VisionConfig) -> Result<Self> {
        let vb = VISION_PREFIX
            .split('.')
            .fold(frozen.clone(), |vb, p| vb.pp(p));
        Ok(ClipImageEncoder {
            tower: VisionTransformer::new(config, &vb)?,
        })
    }

    /// Interleaved 8-bit RGB images (data, width, height) → features `[N, 1 + g², width]`.
    pub fn encode_rgb8(&self, images: &[(&[u8], usize, usize)]) -> Result<Tensor> {
        let pixels = crate::preprocess::preprocess_batch(images, self.tower.config.image_size)?;
        Ok(
            lgaa_autodiff::no_grad(|| self.tower.forward(&lgaa_autodiff::Var::constant(pixels)))?
                .penultimate
                .into_value(),
        )
    }

    /// Images `[N, 3, H, W]` in [0, 1] (e.g. dataset views), quantised to 8 bits (round to
    /// nearest) as a PNG of them would be, then [`ClipImageEncoder::encode_rgb8`].
    pub fn encode_unit(&self, images: &Tensor) -> Result<Tensor> {
        let (n, h, w) = match images.shape() {
            &[n, 3, h, w] => (n, h, w),
            s => {
                return Err(Error::shape(
                    "ClipImageEncoder",
                    format!("images {s:?}: expected [N, 3, H, W]"),
                ))
            }
        };
        let v = images.to_vec_f64()?;
        let rgb: Vec<Vec<u8>> = (0..n)
            .map(|i| {
                let mut out = vec![0u8; h * w * 3];
                for c in 0..3 {
                    for p in 0..h * w {
                        let x = v[(i * 3 + c) * h * w + p];
                        out[p * 3 + c] = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                }
                out
            })
            .collect();
        let refs: Vec<(&[u8], usize, usize)> = rgb.iter().map(|d| (d.as_slice(), w, h)).collect();
        self.encode_rgb8(&refs)
    }
}
