//! ldm `ResBlock` with time-embedding injection, and the conv resamplers (docs/facts.md §1).

use super::{Conv2d, GroupNorm, Linear};
use crate::params::VarBuilder;
use lgaa_autodiff::Var;
use lgaa_tensor::Result;

/// `in_layers = [GN, SiLU, conv3×3]`, `emb_layers = [SiLU, Linear(emb, C_out)]` added after the
/// first conv, `out_layers = [GN, SiLU, Dropout, conv3×3]` (GN: `groups` groups, ldm 32), 1×1 `skip_connection` when the widths
/// differ (identity otherwise). GroupNorm eps 1e-5; no scale-shift norm; dropout 0.
#[derive(Clone, Debug)]
pub struct ResBlock {
    pub in_norm: GroupNorm,
    pub in_conv: Conv2d,
    pub emb_proj: Linear,
    pub out_norm: GroupNorm,
    pub out_conv: Conv2d,
    pub skip: Option<Conv2d>,
}

impl ResBlock {
    pub fn new(
        vb: &VarBuilder,
        in_ch: usize,
        out_ch: usize,
        emb_dim: usize,
        groups: usize,
    ) -> Result<ResBlock> {
        Ok(ResBlock {
            in_norm: GroupNorm::new(&vb.pp("in_layers").pp(0), groups, in_ch, 1e-5)?,
            in_conv: Conv2d::new(&vb.pp("in_layers").pp(2), in_ch, out_ch, 3, 1, 1)?,
            emb_proj: Linear::new(&vb.pp("emb_layers").pp(1), emb_dim, out_ch, true)?,
            out_norm: GroupNorm::new(&vb.pp("out_layers").pp(0), groups, out_ch, 1e-5)?,
            // ldm zero-initialises this conv; a random stand-in prior keeps it random so that a
            // tiny untrained model still has non-trivial features.
            out_conv: Conv2d::new(&vb.pp("out_layers").pp(3), out_ch, out_ch, 3, 1, 1)?,
            skip: if in_ch != out_ch {
                Some(Conv2d::new(
                    &vb.pp("skip_connection"),
                    in_ch,
                    out_ch,
                    1,
                    1,
                    0,
                )?)
            } else {
                None
            },
        })
    }

    /// `x [N, C_in, H, W]`, `emb [N, emb_dim]` → `[N, C_out, H, W]`.
    pub fn forward(&self, x: &Var, emb: &Var) -> Result<Var> {
        let h = self.in_conv.forward(&self.in_norm.forward(x)?.silu()?)?;
        let e = self.emb_proj.forward(&emb.silu()?)?;
        let (n, c) = (e.shape()[0], e.shape()[1]);
        let h = h.broadcast_add(&e.reshape(&[n, c, 1, 1])?)?;
        let h = self.out_conv.forward(&self.out_norm.forward(&h)?.silu()?)?;
        match &self.skip {
            Some(s) => s.forward(x)?.add(&h),
            None => x.add(&h),
        }
    }
}

/// ldm `Downsample` with `use_conv`: conv3×3 stride 2 pad 1, named `op`.
#[derive(Clone, Debug)]
pub struct Downsample {
    pub op: Conv2d,
}

impl Downsample {
    pub fn new(vb: &VarBuilder, channels: usize) -> Result<Downsample> {
        Ok(Downsample {
            op: Conv2d::new(&vb.pp("op"), channels, channels, 3, 2, 1)?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        self.op.forward(x)
    }
}

/// ldm `Upsample` with `use_conv`: nearest ×2, then conv3×3 pad 1, named `conv`.
#[derive(Clone, Debug)]
pub struct Upsample {
    pub conv: Conv2d,
}

impl Upsample {
    pub fn new(vb: &VarBuilder, channels: usize) -> Result<Upsample> {
        Ok(Upsample {
            conv: Conv2d::new(&vb.pp("conv"), channels, channels, 3, 1, 1)?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        self.conv.forward(&x.upsample_nearest2x()?)
    }
}
