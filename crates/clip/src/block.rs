//! open_clip's `ResidualAttentionBlock` (pre-LN): `x + attn(ln_1(x))`, then
//! `x + mlp(ln_2(x))` with `mlp = c_fc → GELU (exact erf) → c_proj` of ratio 4, LayerNorm eps
//! 1e-5; the attention holds `nn.MultiheadAttention`'s parameters (`in_proj_weight [3W, W]`,
//! `in_proj_bias [3W]` in q, k, v order, `out_proj`), scale `head_dim^-0.5`.

use lgaa_autodiff::Var;
use lgaa_models::layers::{LayerNorm, Linear};
use lgaa_models::{Init, VarBuilder};
use lgaa_tensor::{Error, Result};

/// Multi-head self-attention with a fused q/k/v projection.
#[derive(Clone, Debug)]
pub struct SelfAttention {
    pub in_proj_weight: Var,
    pub in_proj_bias: Var,
    pub out_proj: Linear,
    pub heads: usize,
}

fn normal(std: f64) -> Init {
    Init::Normal { mean: 0.0, std }
}

impl SelfAttention {
    /// `layers` is the depth of the tower (open_clip scales the output projection's init by it).
    pub fn new(
        vb: &VarBuilder,
        width: usize,
        heads: usize,
        layers: usize,
    ) -> Result<SelfAttention> {
        if heads == 0 || !width.is_multiple_of(heads) {
            return Err(Error::arg(
                "SelfAttention",
                format!(
                    "`{}`: width {width} is not a multiple of {heads} heads",
                    vb.path()
                ),
            ));
        }
        let w = width as f64;
        let proj_std = w.powf(-0.5) * ((2 * layers) as f64).powf(-0.5);
        Ok(SelfAttention {
            in_proj_weight: vb.get_weight(
                &[3 * width, width],
                "in_proj_weight",
                normal(w.powf(-0.5)),
            )?,
            in_proj_bias: vb.get(&[3 * width], "in_proj_bias", Init::ZEROS)?,
            out_proj: Linear {
                weight: vb.pp("out_proj").get_weight(
                    &[width, width],
                    "weight",
                    normal(proj_std),
                )?,
                bias: Some(vb.pp("out_proj").get(&[width], "bias", Init::ZEROS)?),
            },
            heads,
        })
    }

    /// `x [B, L, W]` → `[B, L, W]`; `causal`: position i attends to positions ≤ i (the text
    /// tower's `-inf` upper-triangular mask).
    pub fn forward(&self, x: &Var, causal: bool) -> Result<Var> {
        let (b, l, w) = match x.shape() {
            &[b, l, w] => (b, l, w),
            s => {
                return Err(Error::shape(
                    "SelfAttention",
                    format!("input {s:?}, expected [B, L, W]"),
                ))
            }
        };
        let (h, d) = (self.heads, w / self.heads);
        if w != self.out_proj.in_dim() {
            return Err(Error::shape(
                "SelfAttention",
                format!("input width {w}, the layer has {}", self.out_proj.in_dim()),
            ));
        }
        let qkv = x
            .reshape(&[b * l, w])?
            .matmul(&self.in_proj_weight.t()?)?
            .broadcast_add(&self.in_proj_bias)?;
        let parts = qkv.chunk(3, 1)?;
        let split = |t: &Var| t.reshape(&[b, l, h, d])?.permute(&[0, 2, 1, 3]);
        let (q, k, v) = (split(&parts[0])?, split(&parts[1])?, split(&parts[2])?);
        let o = Var::sdpa(&q, &k, &v, (d as f64).powf(-0.5), causal)?;
        self.out_proj
            .forward(&o.permute(&[0, 2, 1, 3])?.reshape(&[b, l, w])?)
    }
}

/// One pre-LN transformer block.
#[derive(Clone, Debug)]
pub struct ResidualAttentionBlock {
    pub ln_1: LayerNorm,
    pub attn: SelfAttention,
    pub ln_2: LayerNorm,
    pub c_fc: Linear,
    pub c_proj: Linear,
}

impl ResidualAttentionBlock {
    pub fn new(
        vb: &VarBuilder,
        width: usize,
        heads: usize,
        layers: usize,
    ) -> Result<ResidualAttentionBlock> {
        let w = width as f64;
        let proj_std = w.powf(-0.5) * ((2 * layers) as f64).powf(-0.5);
        let mlp = vb.pp("mlp");
        let linear = |name: &str, i: usize, o: usize, std: f64| -> Result<Linear> {
            let v = mlp.pp(name);
            Ok(Linear {
                weight: v.get_weight(&[o, i], "weight", normal(std))?,
                bias: Some(v.get(&[o], "bias", Init::ZEROS)?),
            })
        };
        Ok(ResidualAttentionBlock {
            ln_1: LayerNorm::new(&vb.pp("ln_1"), width, 1e-5)?,
            attn: SelfAttention::new(&vb.pp("attn"), width, heads, layers)?,
            ln_2: LayerNorm::new(&vb.pp("ln_2"), width, 1e-5)?,
            c_fc: linear("c_fc", width, 4 * width, (2.0 * w).powf(-0.5))?,
            c_proj: linear("c_proj", 4 * width, width, proj_std)?,
        })
    }

    /// `x [B, L, W]` → `[B, L, W]`.
    pub fn forward(&self, x: &Var, causal: bool) -> Result<Var> {
        let x = x.add(&self.attn.forward(&self.ln_1.forward(x)?, causal)?)?;
        let h = self
            .c_proj
            .forward(&self.c_fc.forward(&self.ln_2.forward(&x)?)?.gelu()?)?;
        x.add(&h)
    }
}

/// `transformer.resblocks.N`.
#[derive(Clone, Debug)]
pub struct Transformer {
    pub resblocks: Vec<ResidualAttentionBlock>,
}

impl Transformer {
    pub fn new(vb: &VarBuilder, width: usize, heads: usize, layers: usize) -> Result<Transformer> {
        let rb = vb.pp("resblocks");
        Ok(Transformer {
            resblocks: (0..layers)
                .map(|i| ResidualAttentionBlock::new(&rb.pp(i), width, heads, layers))
                .collect::<Result<_>>()?,
        })
    }

    /// Runs the first `n` blocks; `keep` is called with each block's output (block index, value).
    pub fn forward_blocks(
        &self,
        x: &Var,
        n: usize,
        causal: bool,
        mut keep: impl FnMut(usize, &Var),
    ) -> Result<Var> {
        if n > self.resblocks.len() {
            return Err(Error::arg(
                "Transformer",
                format!("{n} blocks asked of {}", self.resblocks.len()),
            ));
        }
        let mut x = x.clone();
        for (i, b) in self.resblocks[..n].iter().enumerate() {
            x = b.forward(&x, causal)?;
            keep(i, &x);
        }
        Ok(x)
    }
}
