//! MVDream's `SpatialTransformer3D` and `BasicTransformerBlock3D` (FACTS §1): self-attention over
//! the tokens of all views together, cross-attention to the text per view, GEGLU feed-forward.

use super::{CrossAttention, GroupNorm, LayerNorm, Linear};
use crate::params::VarBuilder;
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result};

/// `net.0 = GEGLU(C, 4C)` (`proj: Linear(C, 8C)`, value·gelu(gate)), `net.2 = Linear(4C, C)`.
#[derive(Clone, Debug)]
pub struct FeedForward {
    pub proj: Linear,
    pub out: Linear,
}

impl FeedForward {
    pub fn new(vb: &VarBuilder, dim: usize) -> Result<FeedForward> {
        let inner = 4 * dim;
        Ok(FeedForward {
            proj: Linear::new(&vb.pp("net").pp(0).pp("proj"), dim, 2 * inner, true)?,
            out: Linear::new(&vb.pp("net").pp(2), inner, dim, true)?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        let h = self.proj.forward(x)?;
        let last = h.shape().len() - 1;
        let parts = h.chunk(2, last)?;
        // torch GEGLU: `x, gate = proj(x).chunk(2, -1); x * gelu(gate)` with the exact (erf) GELU.
        self.out.forward(&parts[0].mul(&parts[1].gelu()?)?)
    }
}

#[derive(Clone, Debug)]
pub struct BasicTransformerBlock {
    pub attn1: CrossAttention,
    pub attn2: CrossAttention,
    pub ff: FeedForward,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub norm3: LayerNorm,
}

impl BasicTransformerBlock {
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        dim_head: usize,
        context_dim: usize,
    ) -> Result<BasicTransformerBlock> {
        BasicTransformerBlock::with_image_prompt(vb, dim, heads, dim_head, context_dim, None)
    }

    /// As [`BasicTransformerBlock::new`]; `ip = (num_tokens, weight)` gives the cross-attention
    /// ImageDream's image-prompt projections (the self-attention has none).
    pub fn with_image_prompt(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        dim_head: usize,
        context_dim: usize,
        ip: Option<(usize, f64)>,
    ) -> Result<BasicTransformerBlock> {
        Ok(BasicTransformerBlock {
            attn1: CrossAttention::new(&vb.pp("attn1"), dim, dim, heads, dim_head)?,
            attn2: CrossAttention::with_image_prompt(
                &vb.pp("attn2"),
                dim,
                context_dim,
                heads,
                dim_head,
                ip,
            )?,
            ff: FeedForward::new(&vb.pp("ff"), dim)?,
            norm1: LayerNorm::new(&vb.pp("norm1"), dim, 1e-5)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), dim, 1e-5)?,
            norm3: LayerNorm::new(&vb.pp("norm3"), dim, 1e-5)?,
        })
    }

    /// `x [(B·F), L, C]`; `context [(B·F), L_ctx, C_ctx]` (per view); `num_views` = F.
    pub fn forward(&self, x: &Var, context: Option<&Var>, num_views: usize) -> Result<Var> {
        let (bf, l, c) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        if num_views == 0 || bf % num_views != 0 {
            return Err(Error::shape(
                "BasicTransformerBlock",
                format!("{bf} images are not a multiple of {num_views} views"),
            ));
        }
        // Multi-view self-attention: (b·f, l, c) → (b, f·l, c).
        let xm = x.reshape(&[bf / num_views, num_views * l, c])?;
        let xm = self
            .attn1
            .forward(&self.norm1.forward(&xm)?, None)?
            .add(&xm)?;
        let x = xm.reshape(&[bf, l, c])?;
        let x = self
            .attn2
            .forward(&self.norm2.forward(&x)?, context)?
            .add(&x)?;
        self.ff.forward(&self.norm3.forward(&x)?)?.add(&x)
    }
}

/// `GroupNorm(32, C, eps 1e-6) → Linear proj_in → blocks → Linear proj_out → + input`.
#[derive(Clone, Debug)]
pub struct SpatialTransformer {
    pub norm: GroupNorm,
    pub proj_in: Linear,
    pub transformer_blocks: Vec<BasicTransformerBlock>,
    pub proj_out: Linear,
}

impl SpatialTransformer {
    pub fn new(
        vb: &VarBuilder,
        channels: usize,
        heads: usize,
        dim_head: usize,
        depth: usize,
        context_dim: usize,
    ) -> Result<SpatialTransformer> {
        SpatialTransformer::with_image_prompt(
            vb,
            channels,
            heads,
            dim_head,
            depth,
            context_dim,
            None,
        )
    }

    /// As [`SpatialTransformer::new`], every block's cross-attention with ImageDream's
    /// image-prompt projections when `ip = (num_tokens, weight)`.
    pub fn with_image_prompt(
        vb: &VarBuilder,
        channels: usize,
        heads: usize,
        dim_head: usize,
        depth: usize,
        context_dim: usize,
        ip: Option<(usize, f64)>,
    ) -> Result<SpatialTransformer> {
        let inner = heads * dim_head;
        Ok(SpatialTransformer {
            norm: GroupNorm::new(&vb.pp("norm"), 32, channels, 1e-6)?,
            proj_in: Linear::new(&vb.pp("proj_in"), channels, inner, true)?,
            transformer_blocks: (0..depth)
                .map(|d| {
                    BasicTransformerBlock::with_image_prompt(
                        &vb.pp("transformer_blocks").pp(d),
                        inner,
                        heads,
                        dim_head,
                        context_dim,
                        ip,
                    )
                })
                .collect::<Result<_>>()?,
            // ldm zero-initialises proj_out; random here for the same reason as ResBlock.out_conv.
            proj_out: Linear::new(&vb.pp("proj_out"), inner, channels, true)?,
        })
    }

    /// `x [(B·F), C, H, W]` → same shape.
    pub fn forward(&self, x: &Var, context: Option<&Var>, num_views: usize) -> Result<Var> {
        let (n, c, h, w) = match x.shape() {
            &[n, c, h, w] => (n, c, h, w),
            s => {
                return Err(Error::shape(
                    "SpatialTransformer",
                    format!("input {s:?}, expected [N, C, H, W]"),
                ))
            }
        };
        let t = self
            .norm
            .forward(x)?
            .permute(&[0, 2, 3, 1])?
            .reshape(&[n, h * w, c])?;
        let mut t = self.proj_in.forward(&t)?;
        for b in &self.transformer_blocks {
            t = b.forward(&t, context, num_views)?;
        }
        let t = self.proj_out.forward(&t)?;
        t.reshape(&[n, h, w, c])?.permute(&[0, 3, 1, 2])?.add(x)
    }
}
