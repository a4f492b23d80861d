//! The OpenCLIP text tower: `token_embedding` + `positional_embedding`, causal
//! `transformer.resblocks`, `ln_final`, `text_projection [W, E]` (used as `x @ proj`).
//!
//! Parameter names are open_clip's `CLIP` state_dict names (the text tower's modules sit at the
//! model root there). SD-2.x / MVDream ldm checkpoints hold the same names under
//! [`LDM_PREFIX`] (`cond_stage_model.model.`), with `logit_scale` beside them and no visual tower.
//!
//! Outputs, for token ids `[B, L]` (`L` ≤ the context length; CLIP always uses 77):
//! - [`TextTransformer::penultimate`]: `[B, L, W]`, SD-2.x's cross-attention context (ldm
//!   `FrozenOpenCLIPEmbedder`, layer "penultimate": all blocks but the last, then `ln_final`);
//! - [`TextTransformer::last`]: `[B, L, W]`, layer "last" (every block, then `ln_final`);
//! - [`TextTransformer::encode`]: `[B, E]`, open_clip `encode_text`: `last` at the position of
//!   the largest id of each row (the end token), times `text_projection`.

use crate::block::Transformer;
use crate::config::TextConfig;
use lgaa_autodiff::Var;
use lgaa_models::layers::LayerNorm;
use lgaa_models::{Init, VarBuilder};
use lgaa_tensor::{DType, Error, Result, Tensor};

/// Where ldm checkpoints (SD-2.x, MVDream, ImageDream) keep the OpenCLIP text tower.
pub const LDM_PREFIX: &str = "cond_stage_model.model";

/// Which hidden state [`TextTransformer::forward`] returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TextLayer {
    /// All blocks but the last, then `ln_final` (SD-2.x, MVDream).
    Penultimate,
    /// Every block, then `ln_final`.
    Last,
}

#[derive(Clone, Debug)]
pub struct TextTransformer {
    pub token_embedding: Var,
    pub positional_embedding: Var,
    pub transformer: Transformer,
    pub ln_final: LayerNorm,
    pub text_projection: Var,
    pub config: TextConfig,
}

impl TextTransformer {
    /// `vb` at the model root (`vb.pp("cond_stage_model").pp("model")` for ldm checkpoints).
    /// Unloaded parameters start as open_clip initialises them.
    pub fn new(config: &TextConfig, vb: &VarBuilder) -> Result<TextTransformer> {
        let c = config;
        Ok(TextTransformer {
            token_embedding: vb.pp("token_embedding").get(
                &[c.vocab_size, c.width],
                "weight",
                Init::Normal {
                    mean: 0.0,
                    std: 0.02,
                },
            )?,
            positional_embedding: vb.get(
                &[c.context_length, c.width],
                "positional_embedding",
                Init::Normal {
                    mean: 0.0,
                    std: 0.01,
                },
            )?,
            transformer: Transformer::new(&vb.pp("transformer"), c.width, c.heads, c.layers)?,
            ln_final: LayerNorm::new(&vb.pp("ln_final"), c.width, 1e-5)?,
            text_projection: vb.get_weight(
                &[c.width, c.output_dim],
                "text_projection",
                Init::Normal {
                    mean: 0.0,
                    std: (c.width as f64).powf(-0.5),
                },
            )?,
            config: c.clone(),
        })
    }

    /// Checks `[B, L]` integer ids below the vocabulary size; returns (B, L, ids as i64).
    fn check_tokens(&self, tokens: &Tensor) -> Result<(usize, usize, Vec<i64>)> {
        let c = &self.config;
        let (b, l) = match tokens.shape() {
            &[b, l] if l >= 1 && l <= c.context_length && b >= 1 => (b, l),
            s => {
                return Err(Error::shape(
                    "TextTransformer",
                    format!(
                        "token ids {s:?}: expected [B, L] with 1 ≤ L ≤ {}",
                        c.context_length
                    ),
                ))
            }
        };
        if !matches!(tokens.dtype(), DType::I64 | DType::U32) {
            return Err(Error::dtype("TextTransformer (token ids)", tokens.dtype()));
        }
        let ids = tokens.to_dtype(DType::I64)?.to_vec::<i64>()?;
        if let Some((i, &bad)) = ids
            .iter()
            .enumerate()
            .find(|(_, &t)| t < 0 || t as usize >= c.vocab_size)
        {
            return Err(Error::arg(
                "TextTransformer",
                format!(
                    "token id {bad} at row {}, position {} is outside the vocabulary of {}",
                    i / l,
                    i % l,
                    c.vocab_size
                ),
            ));
        }
        Ok((b, l, ids))
    }

    /// The first `n` blocks over token + positional embeddings, before `ln_final`.
    fn hidden(&self, b: usize, l: usize, ids: &[i64], n: usize) -> Result<Var> {
        let w = self.config.width;
        let idx = Tensor::from_vec(ids.to_vec(), &[b * l])?;
        let x = self
            .token_embedding
            .index_select(&idx, 0)?
            .reshape(&[b, l, w])?
            .broadcast_add(&self.positional_embedding.narrow(0, 0, l)?)?;
        self.transformer.forward_blocks(&x, n, true, |_, _| {})
    }

    /// `[B, L, W]` features of `layer` (see the module doc).
    pub fn forward(&self, tokens: &Tensor, layer: TextLayer) -> Result<Var> {
        let (b, l, ids) = self.check_tokens(tokens)?;
        let n = self.transformer.resblocks.len();
        let n = match layer {
            TextLayer::Penultimate => n.checked_sub(1).ok_or_else(|| {
                Error::arg(
                    "TextTransformer",
                    "a tower without blocks has no penultimate layer",
                )
            })?,
            TextLayer::Last => n,
        };
        self.ln_final.forward(&self.hidden(b, l, &ids, n)?)
    }

    /// SD-2.x's text context `[B, L, W]`.
    pub fn penultimate(&self, tokens: &Tensor) -> Result<Var> {
        self.forward(tokens, TextLayer::Penultimate)
    }

    /// The last layer's features `[B, L, W]`.
    pub fn last(&self, tokens: &Tensor) -> Result<Var> {
        self.forward(tokens, TextLayer::Last)
    }

    /// open_clip `encode_text` (not normalised): `[B, E]`.
    pub fn encode(&self, tokens: &Tensor) -> Result<Var> {
        let (b, l, ids) = self.check_tokens(tokens)?;
        let n = self.transformer.resblocks.len();
        let x = self.ln_final.forward(&self.hidden(b, l, &ids, n)?)?;
        // The first position of each row's largest id (torch `argmax`): the end token.
        let rows: Vec<i64> = (0..b)
            .map(|r| {
                let row = &ids[r * l..(r + 1) * l];
                let m = *row.iter().max().unwrap_or(&0); // invariant: l ≥ 1
                (r * l + row.iter().position(|&t| t == m).unwrap_or(0)) as i64
            })
            .collect();
        let w = self.config.width;
        x.reshape(&[b * l, w])?
            .index_select(&Tensor::from_vec(rows, &[b])?, 0)?
            .matmul(&self.text_projection)
    }
}
