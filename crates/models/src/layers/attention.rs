//! ldm `CrossAttention` / diffusers `Attention`: `to_q/to_k/to_v` without bias, `to_out.0` with
//! bias, scale `dim_head^-0.5`, computed by the engine's memory-efficient [`Var::sdpa`].
//!
//! ImageDream's decoupled image cross-attention (docs/facts.md §1): with an image prompt the last
//! `num_tokens` tokens of the context are image tokens, attended through their own `to_k_ip` /
//! `to_v_ip` (no bias) with the same queries, and the two attentions are summed before `to_out`:
//! `out = to_out(attn(q, k_txt, v_txt) + weight · attn(q, k_ip, v_ip))`.

use super::Linear;
use crate::params::VarBuilder;
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result};

/// A map applied to the projected queries and keys `[B, L, H·D]` (a rotary position encoding).
pub type Rotary<'a> = &'a dyn Fn(&Var) -> Result<Var>;

/// ImageDream's image-prompt projections of one cross-attention.
#[derive(Clone, Debug)]
pub struct ImagePromptProj {
    pub to_k_ip: Linear,
    pub to_v_ip: Linear,
    /// Image tokens at the end of the context.
    pub num_tokens: usize,
    /// `ip_weight`: the image attention's factor.
    pub weight: f64,
}

#[derive(Clone, Debug)]
pub struct CrossAttention {
    pub to_q: Linear,
    pub to_k: Linear,
    pub to_v: Linear,
    pub to_out: Linear,
    pub heads: usize,
    pub dim_head: usize,
    /// ImageDream's image cross-attention (`None` for MVDream and SD).
    pub ip: Option<ImagePromptProj>,
}

impl CrossAttention {
    /// `query_dim` channels attend to `context_dim`-channel tokens (`context_dim == query_dim` for
    /// self-attention).
    pub fn new(
        vb: &VarBuilder,
        query_dim: usize,
        context_dim: usize,
        heads: usize,
        dim_head: usize,
    ) -> Result<CrossAttention> {
        CrossAttention::with_image_prompt(vb, query_dim, context_dim, heads, dim_head, None)
    }

    /// As [`CrossAttention::new`], with ImageDream's `to_k_ip`/`to_v_ip` when `ip` gives
    /// `(num_tokens, weight)`.
    pub fn with_image_prompt(
        vb: &VarBuilder,
        query_dim: usize,
        context_dim: usize,
        heads: usize,
        dim_head: usize,
        ip: Option<(usize, f64)>,
    ) -> Result<CrossAttention> {
        let inner = heads * dim_head;
        let ip = ip
            .map(|(num_tokens, weight)| -> Result<ImagePromptProj> {
                Ok(ImagePromptProj {
                    to_k_ip: Linear::new(&vb.pp("to_k_ip"), context_dim, inner, false)?,
                    to_v_ip: Linear::new(&vb.pp("to_v_ip"), context_dim, inner, false)?,
                    num_tokens,
                    weight,
                })
            })
            .transpose()?;
        Ok(CrossAttention {
            to_q: Linear::new(&vb.pp("to_q"), query_dim, inner, false)?,
            to_k: Linear::new(&vb.pp("to_k"), context_dim, inner, false)?,
            to_v: Linear::new(&vb.pp("to_v"), context_dim, inner, false)?,
            to_out: Linear::new(&vb.pp("to_out").pp(0), inner, query_dim, true)?,
            heads,
            dim_head,
            ip,
        })
    }

    /// `x [B, Lq, C]` attends to `context [B, Lk, Cctx]` (to itself when `None`). With an image
    /// prompt the context is `[text tokens; num_tokens image tokens]` and must be given.
    pub fn forward(&self, x: &Var, context: Option<&Var>) -> Result<Var> {
        self.forward_rotary(x, context, None)
    }

    /// As [`CrossAttention::forward`], with `rotary` applied to the projected queries and keys
    /// `[B, L, H·D]` before the heads are split (IDArb's camera-pose encoding, [`super::cape`]).
    pub fn forward_rotary(
        &self,
        x: &Var,
        context: Option<&Var>,
        rotary: Option<Rotary<'_>>,
    ) -> Result<Var> {
        let rot = |t: Var| -> Result<Var> {
            match rotary {
                Some(f) => f(&t),
                None => Ok(t),
            }
        };
        let ctx = context.unwrap_or(x);
        let (b, lq) = (x.shape()[0], x.shape()[1]);
        if x.shape().len() != 3 || ctx.shape().len() != 3 || ctx.shape()[0] != b {
            return Err(Error::shape(
                "CrossAttention",
                format!(
                    "x {:?}, context {:?}: expected [B, L, C] each",
                    x.shape(),
                    ctx.shape()
                ),
            ));
        }
        let (h, d) = (self.heads, self.dim_head);
        // [B, L, H·D] → [B, H, L, D] as a strided view; sdpa reads it in place.
        let split = |t: Var| {
            let l = t.shape()[1];
            t.reshape(&[b, l, h, d])?.permute(&[0, 2, 1, 3])
        };
        let q = split(rot(self.to_q.forward(x)?)?)?;
        let attend = |k: &Linear, v: &Linear, c: &Var| -> Result<Var> {
            Var::sdpa(
                &q,
                &split(rot(k.forward(c)?)?)?,
                &split(v.forward(c)?)?,
                (d as f64).powf(-0.5),
                false,
            )
        };
        let o = match &self.ip {
            None => attend(&self.to_k, &self.to_v, ctx)?,
            Some(ip) => {
                let lk = ctx.shape()[1];
                if context.is_none() || lk <= ip.num_tokens {
                    return Err(Error::shape(
                        "CrossAttention",
                        format!(
                            "an image-prompt attention needs a context of text tokens followed by {} image tokens, got {:?}",
                            ip.num_tokens,
                            context.map(|c| c.shape().to_vec())
                        ),
                    ));
                }
                let n_txt = lk - ip.num_tokens;
                let txt = attend(&self.to_k, &self.to_v, &ctx.narrow(1, 0, n_txt)?)?;
                let img = attend(
                    &ip.to_k_ip,
                    &ip.to_v_ip,
                    &ctx.narrow(1, n_txt, ip.num_tokens)?,
                )?;
                txt.add(&img.scale(ip.weight)?)?
            }
        };
        self.to_out
            .forward(&o.permute(&[0, 2, 1, 3])?.reshape(&[b, lq, h * d])?)
    }
}
