//! ldm `CrossAttention` / diffusers `Attention`: `to_q/to_k/to_v` without bias, `to_out.0` with
//! bias, scale `dim_head^-0.5`, computed by the engine's memory-efficient [`Var::sdpa`].

use super::Linear;
use crate::params::VarBuilder;
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result};

#[derive(Clone, Debug)]
pub struct CrossAttention {
    pub to_q: Linear,
    pub to_k: Linear,
    pub to_v: Linear,
    pub to_out: Linear,
    pub heads: usize,
    pub dim_head: usize,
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
        let inner = heads * dim_head;
        Ok(CrossAttention {
            to_q: Linear::new(&vb.pp("to_q"), query_dim, inner, false)?,
            to_k: Linear::new(&vb.pp("to_k"), context_dim, inner, false)?,
            to_v: Linear::new(&vb.pp("to_v"), context_dim, inner, false)?,
            to_out: Linear::new(&vb.pp("to_out").pp(0), inner, query_dim, true)?,
            heads,
            dim_head,
        })
    }

    /// `x [B, Lq, C]` attends to `context [B, Lk, Cctx]` (to itself when `None`).
    pub fn forward(&self, x: &Var, context: Option<&Var>) -> Result<Var> {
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
        let lk = ctx.shape()[1];
        let (h, d) = (self.heads, self.dim_head);
        // [B, L, H·D] → [B, H, L, D] as a strided view; sdpa reads it in place.
        let split = |t: Var, l: usize| t.reshape(&[b, l, h, d])?.permute(&[0, 2, 1, 3]);
        let q = split(self.to_q.forward(x)?, lq)?;
        let k = split(self.to_k.forward(ctx)?, lk)?;
        let v = split(self.to_v.forward(ctx)?, lk)?;
        let o = Var::sdpa(&q, &k, &v, (d as f64).powf(-0.5), false)?;
        self.to_out
            .forward(&o.permute(&[0, 2, 1, 3])?.reshape(&[b, lq, h * d])?)
    }
}
