//! ImageDream's image-prompt `Resampler` (the IP-Adapter "Plus" perceiver, docs/facts.md §1): learnt query
//! tokens `latents [1, Q, dim]` cross-attend, `depth` times, to the projected CLIP image features
//! (and to themselves), each time followed by a feed-forward; the result is projected to the
//! context width and layer-normed. Names as ImageDream ships them under `image_embed.`:
//! `latents`, `proj_in`, `proj_out`, `norm_out`, `layers.{i}.0.{norm1, norm2, to_q, to_kv, to_out}`
//! (perceiver attention, no biases) and `layers.{i}.1.{0, 1, 3}` (LayerNorm, Linear without bias,
//! exact GELU, Linear without bias). LayerNorm eps 1e-5.

use super::{LayerNorm, Linear};
use crate::params::{Init, VarBuilder};
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result};

/// Shape of a [`Resampler`]; ImageDream: dim 1024, depth 4, 12 heads of 64, 16 queries, CLIP
/// ViT-H/14 features of width 1280, output 1024, ff_mult 4.
#[derive(Clone, Debug, PartialEq)]
pub struct ResamplerConfig {
    pub dim: usize,
    pub depth: usize,
    pub dim_head: usize,
    pub heads: usize,
    pub num_queries: usize,
    pub embedding_dim: usize,
    pub output_dim: usize,
    pub ff_mult: usize,
}

impl ResamplerConfig {
    /// ImageDream's `image_embed`.
    pub fn imagedream() -> ResamplerConfig {
        ResamplerConfig {
            dim: 1024,
            depth: 4,
            dim_head: 64,
            heads: 12,
            num_queries: 16,
            embedding_dim: 1280,
            output_dim: 1024,
            ff_mult: 4,
        }
    }
}

/// Attention of the queries to `[features; queries]`; scale `dim_head^-0.5` (applied as
/// `dim_head^-1/4` on each side in the original, the same product).
#[derive(Clone, Debug)]
pub struct PerceiverAttention {
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub to_q: Linear,
    pub to_kv: Linear,
    pub to_out: Linear,
    pub heads: usize,
    pub dim_head: usize,
}

impl PerceiverAttention {
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        dim_head: usize,
    ) -> Result<PerceiverAttention> {
        let inner = heads * dim_head;
        Ok(PerceiverAttention {
            norm1: LayerNorm::new(&vb.pp("norm1"), dim, 1e-5)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), dim, 1e-5)?,
            to_q: Linear::new(&vb.pp("to_q"), dim, inner, false)?,
            to_kv: Linear::new(&vb.pp("to_kv"), dim, 2 * inner, false)?,
            to_out: Linear::new(&vb.pp("to_out"), inner, dim, false)?,
            heads,
            dim_head,
        })
    }

    /// `x [B, L, dim]` (projected features), `latents [B, Q, dim]` → `[B, Q, dim]`.
    pub fn forward(&self, x: &Var, latents: &Var) -> Result<Var> {
        let (b, q_len) = (latents.shape()[0], latents.shape()[1]);
        let (h, d) = (self.heads, self.dim_head);
        let x = self.norm1.forward(x)?;
        let lat = self.norm2.forward(latents)?;
        let q = self.to_q.forward(&lat)?;
        let kv = self.to_kv.forward(&Var::cat(&[&x, &lat], 1)?)?;
        let last = kv.shape().len() - 1;
        let kv = kv.chunk(2, last)?;
        let split = |t: &Var| {
            let l = t.shape()[1];
            t.reshape(&[b, l, h, d])?.permute(&[0, 2, 1, 3])
        };
        let o = Var::sdpa(
            &split(&q)?,
            &split(&kv[0])?,
            &split(&kv[1])?,
            (d as f64).powf(-0.5),
            false,
        )?;
        self.to_out
            .forward(&o.permute(&[0, 2, 1, 3])?.reshape(&[b, q_len, h * d])?)
    }
}

/// `Sequential(LayerNorm, Linear(dim, mult·dim, no bias), GELU, Linear(mult·dim, dim, no bias))`.
#[derive(Clone, Debug)]
pub struct ResamplerFeedForward {
    pub norm: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
}

impl ResamplerFeedForward {
    pub fn new(vb: &VarBuilder, dim: usize, mult: usize) -> Result<ResamplerFeedForward> {
        Ok(ResamplerFeedForward {
            norm: LayerNorm::new(&vb.pp(0), dim, 1e-5)?,
            fc1: Linear::new(&vb.pp(1), dim, mult * dim, false)?,
            fc2: Linear::new(&vb.pp(3), mult * dim, dim, false)?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        self.fc2
            .forward(&self.fc1.forward(&self.norm.forward(x)?)?.gelu()?)
    }
}

#[derive(Clone, Debug)]
pub struct Resampler {
    pub config: ResamplerConfig,
    /// `[1, num_queries, dim]`.
    pub latents: Var,
    pub proj_in: Linear,
    pub layers: Vec<(PerceiverAttention, ResamplerFeedForward)>,
    pub proj_out: Linear,
    pub norm_out: LayerNorm,
}

impl Resampler {
    pub fn new(vb: &VarBuilder, cfg: &ResamplerConfig) -> Result<Resampler> {
        let latents = vb.get(
            &[1, cfg.num_queries, cfg.dim],
            "latents",
            Init::Normal {
                mean: 0.0,
                std: (cfg.dim as f64).powf(-0.5),
            },
        )?;
        let layers = (0..cfg.depth)
            .map(|i| {
                let l = vb.pp("layers").pp(i);
                Ok((
                    PerceiverAttention::new(&l.pp(0), cfg.dim, cfg.heads, cfg.dim_head)?,
                    ResamplerFeedForward::new(&l.pp(1), cfg.dim, cfg.ff_mult)?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(Resampler {
            config: cfg.clone(),
            latents,
            proj_in: Linear::new(&vb.pp("proj_in"), cfg.embedding_dim, cfg.dim, true)?,
            layers,
            proj_out: Linear::new(&vb.pp("proj_out"), cfg.dim, cfg.output_dim, true)?,
            norm_out: LayerNorm::new(&vb.pp("norm_out"), cfg.output_dim, 1e-5)?,
        })
    }

    /// CLIP image features `[B, L, embedding_dim]` → image tokens `[B, num_queries, output_dim]`.
    pub fn forward(&self, features: &Var) -> Result<Var> {
        let c = &self.config;
        match features.shape() {
            &[_, _, e] if e == c.embedding_dim => {}
            s => {
                return Err(Error::shape(
                    "Resampler",
                    format!("features {s:?}, expected [B, L, {}]", c.embedding_dim),
                ))
            }
        }
        let b = features.shape()[0];
        let x = self.proj_in.forward(features)?;
        let mut lat = self
            .latents
            .broadcast_to(&[b, c.num_queries, c.dim])?
            .contiguous()?;
        for (attn, ff) in &self.layers {
            lat = attn.forward(&x, &lat)?.add(&lat)?;
            lat = ff.forward(&lat)?.add(&lat)?;
        }
        self.norm_out.forward(&self.proj_out.forward(&lat)?)
    }
}
