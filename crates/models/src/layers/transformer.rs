//! MVDream's `SpatialTransformer3D` and `BasicTransformerBlock3D` (docs/facts.md §1): self-attention over
//! the tokens of all views together, cross-attention to the text per view, GEGLU feed-forward;
//! with ImageDream's image prompt and IDArb's cross-domain / cross-view attention as options.

use super::{Cape, CrossAttention, GroupNorm, LayerNorm, Linear, Rotary};
use crate::params::VarBuilder;
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result, Tensor};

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

/// What a transformer block adds to SD's: ImageDream's image prompt, IDArb's domains.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TransformerOptions {
    /// `(num_tokens, weight)`: ImageDream's `to_k_ip`/`to_v_ip` in the cross-attention.
    pub image_prompt: Option<(usize, f64)>,
    /// IDArb: `attn1` attends across this many consecutive images (the domains of one view) and a
    /// cross-view attention `attn_mv` (after `norm_mv`) across the views of one domain, with CaPE.
    pub num_domains: Option<usize>,
}

/// SD's `BasicTransformerBlock` with the multi-view variants:
///
/// - MVDream (`num_domains = None`): `attn1` is self-attention over the tokens of all `F` views of
///   an object together, `(b·f, l, c) → (b, f·l, c)`;
/// - IDArb (`num_domains = Some(T)`, batch order (object, view, domain)): `attn1` attends across
///   the `T` domains of one view, `(b·m·t, l, c) → (b·m, t·l, c)`; then `x += attn_mv(norm_mv(x))`
///   across the `M` views of one domain, `(b·m·t, l, c) → (b·t, m·l, c)`, with the camera poses
///   encoded by [`Cape`](super::Cape) on its queries and keys when given.
///
/// Then cross-attention to the context (per image) and the GEGLU feed-forward, pre-norm residual.
#[derive(Clone, Debug)]
pub struct BasicTransformerBlock {
    pub attn1: CrossAttention,
    pub attn2: CrossAttention,
    pub ff: FeedForward,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub norm3: LayerNorm,
    /// IDArb's cross-view attention (`norm_mv`, `attn_mv`).
    pub cross_view: Option<(LayerNorm, CrossAttention)>,
    pub num_domains: Option<usize>,
}

impl BasicTransformerBlock {
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        dim_head: usize,
        context_dim: usize,
    ) -> Result<BasicTransformerBlock> {
        BasicTransformerBlock::with_options(
            vb,
            dim,
            heads,
            dim_head,
            context_dim,
            TransformerOptions::default(),
        )
    }

    /// As [`BasicTransformerBlock::new`] with the ImageDream / IDArb additions of `opts`.
    pub fn with_options(
        vb: &VarBuilder,
        dim: usize,
        heads: usize,
        dim_head: usize,
        context_dim: usize,
        opts: TransformerOptions,
    ) -> Result<BasicTransformerBlock> {
        let cross_view = opts
            .num_domains
            .map(|_| -> Result<(LayerNorm, CrossAttention)> {
                Ok((
                    LayerNorm::new(&vb.pp("norm_mv"), dim, 1e-5)?,
                    CrossAttention::new(&vb.pp("attn_mv"), dim, dim, heads, dim_head)?,
                ))
            })
            .transpose()?;
        Ok(BasicTransformerBlock {
            attn1: CrossAttention::new(&vb.pp("attn1"), dim, dim, heads, dim_head)?,
            attn2: CrossAttention::with_image_prompt(
                &vb.pp("attn2"),
                dim,
                context_dim,
                heads,
                dim_head,
                opts.image_prompt,
            )?,
            ff: FeedForward::new(&vb.pp("ff"), dim)?,
            norm1: LayerNorm::new(&vb.pp("norm1"), dim, 1e-5)?,
            norm2: LayerNorm::new(&vb.pp("norm2"), dim, 1e-5)?,
            norm3: LayerNorm::new(&vb.pp("norm3"), dim, 1e-5)?,
            cross_view,
            num_domains: opts.num_domains,
        })
    }

    /// `x [(B·F), L, C]`; `context [(B·F), L_ctx, C_ctx]` (per view); `num_views` = F.
    pub fn forward(&self, x: &Var, context: Option<&Var>, num_views: usize) -> Result<Var> {
        self.forward_with_pose(x, context, num_views, None)
    }

    /// As [`BasicTransformerBlock::forward`]; for IDArb `x` is `[(B·M·T), L, C]`, `num_views` = M
    /// and `pose [B, M, n]` the views' CaPE poses (no encoding when `None`).
    pub fn forward_with_pose(
        &self,
        x: &Var,
        context: Option<&Var>,
        num_views: usize,
        pose: Option<&Tensor>,
    ) -> Result<Var> {
        let (n, l, c) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let group = self.num_domains.unwrap_or(1) * num_views;
        if num_views == 0 || n % group != 0 {
            return Err(Error::shape(
                "BasicTransformerBlock",
                format!(
                    "{n} images are not a multiple of {num_views} views × {} domains",
                    self.num_domains.unwrap_or(1)
                ),
            ));
        }
        // attn1 over the images of one group: the F views (MVDream) or the T domains (IDArb).
        let g = self.num_domains.unwrap_or(num_views);
        let xm = x.reshape(&[n / g, g * l, c])?;
        let xm = self
            .attn1
            .forward(&self.norm1.forward(&xm)?, None)?
            .add(&xm)?;
        let mut x = xm.reshape(&[n, l, c])?;
        if let (Some((norm_mv, attn_mv)), Some(t)) = (&self.cross_view, self.num_domains) {
            let (b, m) = (n / (num_views * t), num_views);
            // (b·m·t, l, c) → (b·t, m·l, c)
            let h = norm_mv
                .forward(&x)?
                .reshape(&[b, m, t, l, c])?
                .permute(&[0, 2, 1, 3, 4])?
                .reshape(&[b * t, m * l, c])?;
            let cape = pose.map(|p| Cape::new(p, c, t, l)).transpose()?;
            if let Some(p) = pose {
                if p.shape()[..2] != [b, m] {
                    return Err(Error::shape(
                        "BasicTransformerBlock",
                        format!("pose {:?} for {b} objects of {m} views", p.shape()),
                    ));
                }
            }
            let rot = cape.as_ref().map(|cp| move |v: &Var| cp.apply(v));
            let a = attn_mv.forward_rotary(&h, None, rot.as_ref().map(|f| f as Rotary<'_>))?;
            let a = a
                .reshape(&[b, t, m, l, c])?
                .permute(&[0, 2, 1, 3, 4])?
                .reshape(&[n, l, c])?;
            x = x.add(&a)?;
        }
        let x = self
            .attn2
            .forward(&self.norm2.forward(&x)?, context)?
            .add(&x)?;
        self.ff.forward(&self.norm3.forward(&x)?)?.add(&x)
    }
}

/// `GroupNorm(groups, C, eps 1e-6) (ldm: 32 groups) → Linear proj_in → blocks → Linear proj_out → + input`.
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
        SpatialTransformer::with_options(
            vb,
            channels,
            heads,
            dim_head,
            depth,
            context_dim,
            32,
            TransformerOptions::default(),
        )
    }

    /// As [`SpatialTransformer::new`] (which uses ldm's 32 groups), with `groups` GroupNorm groups
    /// and every block with the additions of `opts`.
    #[allow(clippy::too_many_arguments)]
    pub fn with_options(
        vb: &VarBuilder,
        channels: usize,
        heads: usize,
        dim_head: usize,
        depth: usize,
        context_dim: usize,
        groups: usize,
        opts: TransformerOptions,
    ) -> Result<SpatialTransformer> {
        let inner = heads * dim_head;
        Ok(SpatialTransformer {
            norm: GroupNorm::new(&vb.pp("norm"), groups, channels, 1e-6)?,
            proj_in: Linear::new(&vb.pp("proj_in"), channels, inner, true)?,
            transformer_blocks: (0..depth)
                .map(|d| {
                    BasicTransformerBlock::with_options(
                        &vb.pp("transformer_blocks").pp(d),
                        inner,
                        heads,
                        dim_head,
                        context_dim,
                        opts,
                    )
                })
                .collect::<Result<_>>()?,
            // ldm zero-initialises proj_out; random here for the same reason as ResBlock.out_conv.
            proj_out: Linear::new(&vb.pp("proj_out"), inner, channels, true)?,
        })
    }

    /// `x [(B·F), C, H, W]` → same shape.
    pub fn forward(&self, x: &Var, context: Option<&Var>, num_views: usize) -> Result<Var> {
        self.forward_with_pose(x, context, num_views, None)
    }

    /// As [`SpatialTransformer::forward`] with IDArb's camera poses (see
    /// [`BasicTransformerBlock::forward_with_pose`]).
    pub fn forward_with_pose(
        &self,
        x: &Var,
        context: Option<&Var>,
        num_views: usize,
        pose: Option<&Tensor>,
    ) -> Result<Var> {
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
            t = b.forward_with_pose(&t, context, num_views, pose)?;
        }
        let t = self.proj_out.forward(&t)?;
        t.reshape(&[n, h, w, c])?.permute(&[0, 3, 1, 2])?.add(x)
    }
}
