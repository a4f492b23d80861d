//! Group norm, layer norm and scaled-dot-product attention on `Var`: one node each, with the
//! tensor crate's fused backward kernels (statistics / log-sum-exps saved, nothing else).

use crate::Var;
use lgaa_tensor::ops::attention::{sdpa_backward, sdpa_fwd};
use lgaa_tensor::Result;

impl Var {
    /// torch `F.group_norm` on `[N, C, *]`.
    pub fn group_norm(
        &self,
        groups: usize,
        weight: Option<&Var>,
        bias: Option<&Var>,
        eps: f64,
    ) -> Result<Var> {
        let (y, mean, rstd) = self.value().group_norm_fwd(
            groups,
            weight.map(|w| w.value()),
            bias.map(|b| b.value()),
            eps,
        )?;
        let x = self.value().clone();
        let w = weight.map(|w| w.value().clone());
        let (has_w, has_b) = (weight.is_some(), bias.is_some());
        let mut inputs = vec![self];
        inputs.extend(weight);
        inputs.extend(bias);
        Ok(Var::from_op("group_norm", y, &inputs, move |g| {
            let gr = x.group_norm_backward(w.as_ref(), &mean, &rstd, g, groups)?;
            let mut out = vec![Some(gr.grad_input)];
            if has_w {
                out.push(Some(gr.grad_weight));
            }
            if has_b {
                out.push(Some(gr.grad_bias));
            }
            Ok(out)
        }))
    }

    /// torch `F.layer_norm` over the trailing dims holding `normalized_len` elements.
    pub fn layer_norm(
        &self,
        normalized_len: usize,
        weight: Option<&Var>,
        bias: Option<&Var>,
        eps: f64,
    ) -> Result<Var> {
        let (y, mean, rstd) = self.value().layer_norm_fwd(
            normalized_len,
            weight.map(|w| w.value()),
            bias.map(|b| b.value()),
            eps,
        )?;
        let x = self.value().clone();
        let w = weight.map(|w| w.value().clone());
        let (ws, bs) = (
            weight.map(|w| w.shape().to_vec()),
            bias.map(|b| b.shape().to_vec()),
        );
        let mut inputs = vec![self];
        inputs.extend(weight);
        inputs.extend(bias);
        Ok(Var::from_op("layer_norm", y, &inputs, move |g| {
            let gr = x.layer_norm_backward(w.as_ref(), &mean, &rstd, g, normalized_len)?;
            let mut out = vec![Some(gr.grad_input)];
            if let Some(s) = &ws {
                out.push(Some(gr.grad_weight.reshape(s)?));
            }
            if let Some(s) = &bs {
                out.push(Some(gr.grad_bias.reshape(s)?));
            }
            Ok(out)
        }))
    }

    /// Scaled-dot-product attention `softmax(q·kᵀ·scale [+ causal mask])·v` on `[B, H, L, D]`,
    /// memory-efficient forward and backward (no L×L matrix is kept).
    pub fn sdpa(q: &Var, k: &Var, v: &Var, scale: f64, causal: bool) -> Result<Var> {
        let (out, lse) = sdpa_fwd(q.value(), k.value(), v.value(), scale, causal)?;
        let (qt, kt, vt, ot) = (
            q.value().clone(),
            k.value().clone(),
            v.value().clone(),
            out.clone(),
        );
        Ok(Var::from_op("sdpa", out, &[q, k, v], move |g| {
            let (dq, dk, dv) = sdpa_backward(&qt, &kt, &vt, &ot, &lse, g, scale, causal)?;
            Ok(vec![Some(dq), Some(dk), Some(dv)])
        }))
    }
}
