//! The SD VAE with ldm names (docs/facts.md §3).
//!
//! - Decoder: `post_quant_conv` (1×1) then `decoder.{conv_in, mid.block_1, mid.attn_1, mid.block_2,
//!   up.{3..0}.block.*, up.{3,2,1}.upsample.conv, norm_out, conv_out}`. Up levels run from the
//!   deepest (`up.3`) to `up.0`.
//! - Encoder (the decoder mirrored): `encoder.{conv_in, down.{i}.block.{j}, down.{i}.downsample.conv,
//!   mid.block_1, mid.attn_1, mid.block_2, norm_out, conv_out}` then `quant_conv` (1×1, 2z → 2z).
//!   `conv_out` gives the mean and log-variance of a diagonal Gaussian (`double_z`); LGAA uses
//!   the mean (deterministic latents) times [`SCALE_FACTOR`].
//!
//! Build both at `vb.pp("first_stage_model")` for an MVDream checkpoint ([`LDM_PREFIX`]).
//! GroupNorm eps 1e-6 everywhere.

use crate::layers::{Conv2d, GroupNorm, Upsample};
use crate::params::{load_tensors, ParamStore, Unused, VarBuilder};
use lgaa_autodiff::{checkpoint_one, Var};
use lgaa_tensor::PadMode;
use lgaa_tensor::{Error, Result};
use std::path::Path;

pub const LDM_PREFIX: &str = "first_stage_model";

/// SD's latent scale factor: latents are `z = 0.18215 · posterior sample`.
pub const SCALE_FACTOR: f64 = 0.18215;

#[derive(Clone, Debug, PartialEq)]
pub struct VaeConfig {
    pub ch: usize,
    pub ch_mult: Vec<usize>,
    pub num_res_blocks: usize,
    pub z_channels: usize,
    pub out_ch: usize,
    /// GroupNorm groups of every norm (ldm: 32). At 32 groups a 32-channel level normalises each
    /// channel on its own: the decoder's last norm then fixes every output channel's contrast,
    /// and the reconstructions lose their colour. The tiny config uses 8.
    pub norm_groups: usize,
}

impl VaeConfig {
    /// SD-2.1's `AutoencoderKL` (f = 8).
    pub fn paper() -> VaeConfig {
        VaeConfig {
            ch: 128,
            ch_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            z_channels: 4,
            out_ch: 3,
            norm_groups: 32,
        }
    }

    pub fn tiny() -> VaeConfig {
        VaeConfig {
            ch: 32,
            ch_mult: vec![1, 2],
            num_res_blocks: 1,
            z_channels: 4,
            out_ch: 3,
            norm_groups: 8,
        }
    }
}

/// ldm `ResnetBlock` without time embedding: `norm1, swish, conv1, norm2, swish, conv2`, plus a
/// 1×1 `nin_shortcut` when the widths differ.
#[derive(Clone, Debug)]
pub struct VaeResBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv2d,
    pub norm2: GroupNorm,
    pub conv2: Conv2d,
    pub nin_shortcut: Option<Conv2d>,
}

impl VaeResBlock {
    pub fn new(vb: &VarBuilder, cin: usize, cout: usize, groups: usize) -> Result<VaeResBlock> {
        Ok(VaeResBlock {
            norm1: GroupNorm::new(&vb.pp("norm1"), groups, cin, 1e-6)?,
            conv1: Conv2d::new(&vb.pp("conv1"), cin, cout, 3, 1, 1)?,
            norm2: GroupNorm::new(&vb.pp("norm2"), groups, cout, 1e-6)?,
            conv2: Conv2d::new(&vb.pp("conv2"), cout, cout, 3, 1, 1)?,
            nin_shortcut: if cin != cout {
                Some(Conv2d::new(&vb.pp("nin_shortcut"), cin, cout, 1, 1, 0)?)
            } else {
                None
            },
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        let h = self.conv1.forward(&self.norm1.forward(x)?.silu()?)?;
        let h = self.conv2.forward(&self.norm2.forward(&h)?.silu()?)?;
        match &self.nin_shortcut {
            Some(s) => s.forward(x)?.add(&h),
            None => x.add(&h),
        }
    }
}

/// ldm `AttnBlock`: single-head self-attention over the pixels with 1×1 conv q/k/v/proj_out.
#[derive(Clone, Debug)]
pub struct VaeAttnBlock {
    pub norm: GroupNorm,
    pub q: Conv2d,
    pub k: Conv2d,
    pub v: Conv2d,
    pub proj_out: Conv2d,
}

impl VaeAttnBlock {
    pub fn new(vb: &VarBuilder, c: usize, groups: usize) -> Result<VaeAttnBlock> {
        let conv = |n: &str| Conv2d::new(&vb.pp(n), c, c, 1, 1, 0);
        Ok(VaeAttnBlock {
            norm: GroupNorm::new(&vb.pp("norm"), groups, c, 1e-6)?,
            q: conv("q")?,
            k: conv("k")?,
            v: conv("v")?,
            proj_out: conv("proj_out")?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        let (b, c, h, w) = match x.shape() {
            &[b, c, h, w] => (b, c, h, w),
            s => {
                return Err(Error::shape(
                    "VaeAttnBlock",
                    format!("input {s:?}, expected [N, C, H, W]"),
                ))
            }
        };
        let hn = self.norm.forward(x)?;
        // [B, C, H, W] → [B, 1, HW, C]: one head of width C.
        let tok = |t: Var| {
            t.reshape(&[b, c, h * w])?
                .permute(&[0, 2, 1])?
                .reshape(&[b, 1, h * w, c])
        };
        let (q, k, v) = (
            tok(self.q.forward(&hn)?)?,
            tok(self.k.forward(&hn)?)?,
            tok(self.v.forward(&hn)?)?,
        );
        let o = Var::sdpa(&q, &k, &v, (c as f64).powf(-0.5), false)?;
        let o = o
            .reshape(&[b, h * w, c])?
            .permute(&[0, 2, 1])?
            .reshape(&[b, c, h, w])?;
        x.add(&self.proj_out.forward(&o)?)
    }
}

#[derive(Clone, Debug)]
pub struct VaeUpLevel {
    pub block: Vec<VaeResBlock>,
    pub upsample: Option<Upsample>,
}

#[derive(Clone, Debug)]
pub struct VaeDecoder {
    pub config: VaeConfig,
    pub post_quant_conv: Conv2d,
    pub conv_in: Conv2d,
    pub mid_block_1: VaeResBlock,
    pub mid_attn_1: VaeAttnBlock,
    pub mid_block_2: VaeResBlock,
    /// `up[i]` is ldm `decoder.up.i` (run from the last to the first).
    pub up: Vec<VaeUpLevel>,
    pub norm_out: GroupNorm,
    pub conv_out: Conv2d,
}

impl VaeDecoder {
    /// `vb` at the autoencoder's root (`first_stage_model` of an ldm checkpoint).
    pub fn new(cfg: &VaeConfig, vb: &VarBuilder) -> Result<VaeDecoder> {
        if cfg.ch_mult.is_empty() || cfg.ch == 0 {
            return Err(Error::arg(
                "VaeConfig",
                format!("ch {}, ch_mult {:?}", cfg.ch, cfg.ch_mult),
            ));
        }
        let z = cfg.z_channels;
        let d = vb.pp("decoder");
        let mut block_in = cfg.ch * cfg.ch_mult[cfg.ch_mult.len() - 1];
        let post_quant_conv = Conv2d::new(&vb.pp("post_quant_conv"), z, z, 1, 1, 0)?;
        let conv_in = Conv2d::new(&d.pp("conv_in"), z, block_in, 3, 1, 1)?;
        let mid = d.pp("mid");
        let mid_block_1 =
            VaeResBlock::new(&mid.pp("block_1"), block_in, block_in, cfg.norm_groups)?;
        let mid_attn_1 = VaeAttnBlock::new(&mid.pp("attn_1"), block_in, cfg.norm_groups)?;
        let mid_block_2 =
            VaeResBlock::new(&mid.pp("block_2"), block_in, block_in, cfg.norm_groups)?;
        let mut up: Vec<Option<VaeUpLevel>> = vec![None; cfg.ch_mult.len()];
        for level in (0..cfg.ch_mult.len()).rev() {
            let u = d.pp("up").pp(level);
            let block_out = cfg.ch * cfg.ch_mult[level];
            let mut block = vec![];
            for i in 0..=cfg.num_res_blocks {
                block.push(VaeResBlock::new(
                    &u.pp("block").pp(i),
                    block_in,
                    block_out,
                    cfg.norm_groups,
                )?);
                block_in = block_out;
            }
            let upsample = if level != 0 {
                Some(Upsample::new(&u.pp("upsample"), block_in)?)
            } else {
                None
            };
            up[level] = Some(VaeUpLevel { block, upsample });
        }
        Ok(VaeDecoder {
            config: cfg.clone(),
            post_quant_conv,
            conv_in,
            mid_block_1,
            mid_attn_1,
            mid_block_2,
            up: up.into_iter().flatten().collect(),
            norm_out: GroupNorm::new(&d.pp("norm_out"), cfg.norm_groups, block_in, 1e-6)?,
            conv_out: Conv2d::new(&d.pp("conv_out"), block_in, cfg.out_ch, 3, 1, 1)?,
        })
    }

    /// Decoder trunk on `post_quant_conv`'s output: `[N, z, h, w] → [N, out_ch, h·2^(L−1), …]`.
    pub fn decode(&self, z: &Var) -> Result<Var> {
        self.conv_out
            .forward(&self.trunk(&self.conv_in.forward(z)?, false)?)
    }

    /// Everything between `conv_in` and `conv_out`: mid, up levels, `norm_out`, swish;
    /// `[N, ch·ch_mult[-1], h, w] → [N, ch·ch_mult[0], h·f, w·f]`. The LGAA GaussianDecoder runs
    /// this frozen trunk between its own trainable input layers and head. With `recompute`, the
    /// middle block, each up-level ResBlock, each upsample and the final norm + swish are
    /// gradient-checkpointing segments: only their boundaries stay alive (at 256² and 128 channels
    /// a ResBlock keeps ~6 full-resolution tensors otherwise); bit-identical values and gradients.
    pub fn trunk(&self, x: &Var, recompute: bool) -> Result<Var> {
        let (b1, attn, b2) = (
            self.mid_block_1.clone(),
            self.mid_attn_1.clone(),
            self.mid_block_2.clone(),
        );
        let mut h = checkpoint_one(x, recompute, move |x| {
            b2.forward(&attn.forward(&b1.forward(x)?)?)
        })?;
        for lvl in self.up.iter().rev() {
            for b in &lvl.block {
                let b = b.clone();
                h = checkpoint_one(&h, recompute, move |x| b.forward(x))?;
            }
            if let Some(u) = &lvl.upsample {
                let u = u.clone();
                h = checkpoint_one(&h, recompute, move |x| u.forward(x))?;
            }
        }
        let norm = self.norm_out.clone();
        checkpoint_one(&h, recompute, move |x| norm.forward(x)?.silu())
    }

    /// Channels entering the trunk (`conv_in`'s output) and leaving it (`conv_out`'s input).
    pub fn trunk_channels(&self) -> (usize, usize) {
        (
            self.config.ch * self.config.ch_mult[self.config.ch_mult.len() - 1],
            self.config.ch * self.config.ch_mult[0],
        )
    }

    /// The spatial up-sampling factor `2^(levels − 1)` (8 for SD).
    pub fn factor(&self) -> usize {
        1 << (self.up.len() - 1)
    }

    /// Diffusion latents to images in [−1, 1] (roughly): `decode(post_quant_conv(z / 0.18215))`.
    pub fn decode_latents(&self, z: &Var) -> Result<Var> {
        self.decode(
            &self
                .post_quant_conv
                .forward(&z.scale(1.0 / SCALE_FACTOR)?)?,
        )
    }
}

/// ldm `Downsample` of the VAE encoder: zero padding (left 0, right 1, top 0, bottom 1) then a
/// 3×3 stride-2 conv without padding, named `conv` (asymmetric, unlike the UNet's `Downsample`).
#[derive(Clone, Debug)]
pub struct VaeDownsample {
    pub conv: Conv2d,
}

impl VaeDownsample {
    pub fn new(vb: &VarBuilder, c: usize) -> Result<VaeDownsample> {
        Ok(VaeDownsample {
            conv: Conv2d::new(&vb.pp("conv"), c, c, 3, 2, 0)?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        self.conv.forward(&x.pad2d(0, 1, 0, 1, PadMode::Zero)?)
    }
}

#[derive(Clone, Debug)]
pub struct VaeDownLevel {
    pub block: Vec<VaeResBlock>,
    pub downsample: Option<VaeDownsample>,
}

/// The SD VAE encoder and `quant_conv`: images in [−1, 1] to the diagonal Gaussian's moments.
#[derive(Clone, Debug)]
pub struct VaeEncoder {
    pub config: VaeConfig,
    pub conv_in: Conv2d,
    /// `down[i]` is ldm `encoder.down.i` (run from the first to the last).
    pub down: Vec<VaeDownLevel>,
    pub mid_block_1: VaeResBlock,
    pub mid_attn_1: VaeAttnBlock,
    pub mid_block_2: VaeResBlock,
    pub norm_out: GroupNorm,
    pub conv_out: Conv2d,
    pub quant_conv: Conv2d,
}

impl VaeEncoder {
    /// `vb` at the autoencoder's root (`first_stage_model` of an ldm checkpoint). The image has
    /// `config.out_ch` channels (the decoder's output is the encoder's input).
    pub fn new(cfg: &VaeConfig, vb: &VarBuilder) -> Result<VaeEncoder> {
        if cfg.ch_mult.is_empty() || cfg.ch == 0 {
            return Err(Error::arg(
                "VaeConfig",
                format!("ch {}, ch_mult {:?}", cfg.ch, cfg.ch_mult),
            ));
        }
        let z2 = 2 * cfg.z_channels;
        let e = vb.pp("encoder");
        let conv_in = Conv2d::new(&e.pp("conv_in"), cfg.out_ch, cfg.ch, 3, 1, 1)?;
        let mut block_in = cfg.ch;
        let mut down = Vec::with_capacity(cfg.ch_mult.len());
        for (level, &mult) in cfg.ch_mult.iter().enumerate() {
            let d = e.pp("down").pp(level);
            let block_out = cfg.ch * mult;
            let mut block = vec![];
            for i in 0..cfg.num_res_blocks {
                block.push(VaeResBlock::new(
                    &d.pp("block").pp(i),
                    block_in,
                    block_out,
                    cfg.norm_groups,
                )?);
                block_in = block_out;
            }
            let downsample = if level + 1 != cfg.ch_mult.len() {
                Some(VaeDownsample::new(&d.pp("downsample"), block_in)?)
            } else {
                None
            };
            down.push(VaeDownLevel { block, downsample });
        }
        let mid = e.pp("mid");
        Ok(VaeEncoder {
            config: cfg.clone(),
            conv_in,
            down,
            mid_block_1: VaeResBlock::new(&mid.pp("block_1"), block_in, block_in, cfg.norm_groups)?,
            mid_attn_1: VaeAttnBlock::new(&mid.pp("attn_1"), block_in, cfg.norm_groups)?,
            mid_block_2: VaeResBlock::new(&mid.pp("block_2"), block_in, block_in, cfg.norm_groups)?,
            norm_out: GroupNorm::new(&e.pp("norm_out"), cfg.norm_groups, block_in, 1e-6)?,
            conv_out: Conv2d::new(&e.pp("conv_out"), block_in, z2, 3, 1, 1)?,
            quant_conv: Conv2d::new(&vb.pp("quant_conv"), z2, z2, 1, 1, 0)?,
        })
    }

    /// `x [N, out_ch, H, W]` in [−1, 1] → moments `[N, 2z, H/f, W/f]` (mean, then log-variance),
    /// `f = 2^(levels − 1)`.
    pub fn encode(&self, x: &Var) -> Result<Var> {
        let f = 1usize << (self.down.len() - 1);
        match x.shape() {
            &[_, c, h, w] if c == self.config.out_ch && h % f == 0 && w % f == 0 => {}
            s => {
                return Err(Error::shape(
                    "VaeEncoder",
                    format!(
                        "input {s:?}, expected [N, {}, H, W] with H, W multiples of {f}",
                        self.config.out_ch
                    ),
                ))
            }
        }
        let mut h = self.conv_in.forward(x)?;
        for lvl in &self.down {
            for b in &lvl.block {
                h = b.forward(&h)?;
            }
            if let Some(d) = &lvl.downsample {
                h = d.forward(&h)?;
            }
        }
        h = self
            .mid_block_2
            .forward(&self.mid_attn_1.forward(&self.mid_block_1.forward(&h)?)?)?;
        h = self.conv_out.forward(&self.norm_out.forward(&h)?.silu()?)?;
        self.quant_conv.forward(&h)
    }

    /// Diffusion latents `0.18215 · mean` (the posterior's mode, so encoding is deterministic)
    /// of images in [−1, 1].
    pub fn encode_latents(&self, x: &Var) -> Result<Var> {
        self.encode(x)?
            .narrow(1, 0, self.config.z_channels)?
            .scale(SCALE_FACTOR)
    }

    /// The spatial down-sampling factor `2^(levels − 1)` (8 for SD).
    pub fn factor(&self) -> usize {
        1 << (self.down.len() - 1)
    }
}

/// The frozen encoder and decoder from a diffusers `AutoencoderKL` state dict (keys without
/// prefix, as in `vae/diffusion_pytorch_model.safetensors`), renamed to ldm names through
/// [`crate::names::vae_from_diffusers`]. Every problem is reported in one error, each key with
/// its diffusers name; `unused` names the ldm (or unmapped) keys that may stay unused.
pub fn load_diffusers(
    path: impl AsRef<Path>,
    cfg: &VaeConfig,
    unused: &Unused,
) -> Result<(VaeEncoder, VaeDecoder)> {
    let path = path.as_ref();
    let levels = cfg.ch_mult.len();
    let t = crate::names::vae_from_diffusers(load_tensors(path)?, levels)?;
    let store = ParamStore::from_tensors(t, path.display().to_string())
        .with_source_names(move |n| crate::names::ldm_vae_to_diffusers(n, levels).ok())?;
    store.build(unused, |vb| {
        let vb = vb.frozen();
        Ok((VaeEncoder::new(cfg, &vb)?, VaeDecoder::new(cfg, &vb)?))
    })
}
