//! The text condition of an LGAA run: the CLIP tokenizer and the text tower stored with the priors
//! (`cond_stage_model.model.*`), sized for the run's model config, as a
//! [`TextEncoder`](lgaa_models::generate::TextEncoder). Shared by `lgaa generate` and the caption
//! embeddings of `lgaa-train`.

use std::path::Path;

use lgaa_models::generate::TextEncoder;
use lgaa_models::VarBuilder;
use lgaa_tensor::{Error, Result, Tensor};

use crate::tokenizer::{ClipTokenizer, CONTEXT_LENGTH};
use crate::{ClipConfig, TextConfig, TextTransformer, LDM_PREFIX};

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
    /// and the tokenizer from the vocabulary in `weights_dir` (`lgaa weights clip-vocab`).
    pub fn build(frozen: &VarBuilder, config: &TextConfig, weights_dir: &Path) -> Result<Self> {
        let vb = LDM_PREFIX.split('.').fold(frozen.clone(), |vb, p| vb.pp(p));
        let tower = TextTransformer::new(config, &vb)?;
        let vocab = crate::vocab::find_vocab(weights_dir).ok_or_else(|| {
            Error::file(
                weights_dir.display(),
                format!(
                    "no CLIP vocabulary ({}): run `lgaa weights clip-vocab`",
                    crate::tokenizer::VOCAB_FILE
                ),
            )
        })?;
        Ok(ClipTextEncoder {
            tokenizer: ClipTokenizer::from_file(&vocab)?,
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
