//! The MVDream multi-view UNet (ldm `MultiViewUNetModel`, docs/facts.md §1) with ldm module names:
//! `time_embed`, `camera_embed`, `input_blocks.N.M`, `middle_block.{0,1,2}`, `output_blocks.N.M`,
//! `out.{0,2}`. Build it at `vb.pp("model").pp("diffusion_model")` for an MVDream checkpoint
//! ([`LDM_PREFIX`]). Its forward returns, besides the noise prediction, the features LGAA consumes:
//! every encoder skip feature `X_res`, the middle block's output and every output block's output.
//!
//! The ImageDream variant ([`UNetConfig::imagedream`], docs/facts.md §1) adds an image prompt: a
//! [`Resampler`] (`image_embed`) turns CLIP image features into `num_tokens` image tokens, which
//! are appended to the text context (`context = [text; image tokens]`, [`UNet::image_tokens`]) and
//! attended through `to_k_ip`/`to_v_ip` in every cross-attention; and each object gets a 5th view,
//! the clean reference-image latent with a zero camera ([`imagedream_frames`]).

use crate::layers::{
    timestep_embedding, Conv2d, Downsample, GroupNorm, ResBlock, Resampler, ResamplerConfig,
    SpatialTransformer, TimeEmbed, TransformerOptions, Upsample,
};
use crate::params::{load_tensors, ParamStore, Unused, VarBuilder};
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result, Tensor};
use std::path::Path;

/// Where an MVDream (ldm) checkpoint keeps the UNet.
pub const LDM_PREFIX: &str = "model.diffusion_model";

#[derive(Clone, Debug, PartialEq)]
pub struct UNetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub model_channels: usize,
    pub channel_mult: Vec<usize>,
    pub num_res_blocks: usize,
    /// Downsample factors (1, 2, 4, …) whose levels carry a SpatialTransformer.
    pub attention_resolutions: Vec<usize>,
    /// Channels per attention head (heads = channels / this).
    pub num_head_channels: usize,
    pub context_dim: usize,
    /// Width of the camera input (16 = a flattened 4×4); `None` for a UNet without camera.
    pub camera_dim: Option<usize>,
    pub transformer_depth: usize,
    /// GroupNorm groups of every ResBlock, SpatialTransformer and the output norm (ldm: 32). At
    /// 32 groups a 32-channel block normalises each channel on its own, which removes the time
    /// and camera embedding it has just added (a per-channel constant); the tiny configs use 8.
    pub norm_groups: usize,
    /// ImageDream's image prompt (`None` for MVDream and SD).
    pub image_prompt: Option<ImagePromptConfig>,
    /// IDArb's domains and cross-view attention (`None` for MVDream, ImageDream and SD).
    pub domains: Option<DomainConfig>,
}

/// IDArb's intrinsic-decomposition layout (docs/facts.md §2): every input image is denoised in
/// `num_domains` domains (albedo, normal, metallic-roughness; the domain is told by the context,
/// CLIP embeddings of the prompts `albedo`, `normal`, `metallic and roughness`), batch order
/// (object, view, domain). `attn1` attends across the domains of one view; `attn_mv` across the
/// views of one domain, with CaPE camera poses of `pose_dim` components.
#[derive(Clone, Debug, PartialEq)]
pub struct DomainConfig {
    pub num_domains: usize,
    pub pose_dim: usize,
}

/// ImageDream's image prompt: `num_tokens` image tokens at the end of the context, attended with
/// weight `weight` (`ip_weight`) through `to_k_ip`/`to_v_ip`, made by a `Resampler` from CLIP image
/// features (or given directly when `resampler` is `None`).
#[derive(Clone, Debug, PartialEq)]
pub struct ImagePromptConfig {
    pub num_tokens: usize,
    pub weight: f64,
    pub resampler: Option<ResamplerConfig>,
}

impl UNetConfig {
    /// MVDream on SD-2.1 base (`sd-v2-base.yaml`).
    pub fn paper() -> UNetConfig {
        UNetConfig {
            in_channels: 4,
            out_channels: 4,
            model_channels: 320,
            channel_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            attention_resolutions: vec![1, 2, 4],
            num_head_channels: 64,
            context_dim: 1024,
            camera_dim: Some(16),
            transformer_depth: 1,
            norm_groups: 32,
            image_prompt: None,
            domains: None,
        }
    }

    /// IDArb's UNet (SD-2.1 base shape, diffusers names in its checkpoint): 8 input channels
    /// (noisy latent and input-image latent), no camera MLP, 3 domains, 4-DoF CaPE poses.
    pub fn idarb() -> UNetConfig {
        UNetConfig {
            in_channels: 8,
            camera_dim: None,
            domains: Some(DomainConfig {
                num_domains: 3,
                pose_dim: 4,
            }),
            ..UNetConfig::paper()
        }
    }

    /// [`UNetConfig::tiny`] in IDArb's layout (8 input channels, 3 domains, 4-DoF poses, no
    /// camera MLP); `tests/reference/models_reference.py` mirrors it.
    pub fn idarb_tiny() -> UNetConfig {
        UNetConfig {
            in_channels: 8,
            camera_dim: None,
            domains: Some(DomainConfig {
                num_domains: 3,
                pose_dim: 4,
            }),
            ..UNetConfig::tiny()
        }
    }

    /// ImageDream on SD-2.1 base (`sd_v2_base_ipmv.yaml`): MVDream's UNet with 16 image tokens
    /// (`ip_weight` 1) from the ImageDream Resampler over CLIP ViT-H/14 features.
    pub fn imagedream() -> UNetConfig {
        UNetConfig {
            image_prompt: Some(ImagePromptConfig {
                num_tokens: 16,
                weight: 1.0,
                resampler: Some(ResamplerConfig::imagedream()),
            }),
            ..UNetConfig::paper()
        }
    }

    /// A CPU-sized model with every kind of block (levels with and without attention, both
    /// Upsample positions); `tests/reference/models_reference.py` mirrors it.
    pub fn tiny() -> UNetConfig {
        UNetConfig {
            in_channels: 4,
            out_channels: 4,
            model_channels: 32,
            channel_mult: vec![1, 1, 2],
            num_res_blocks: 1,
            attention_resolutions: vec![1, 2],
            num_head_channels: 16,
            context_dim: 24,
            camera_dim: Some(16),
            transformer_depth: 1,
            norm_groups: 8,
            image_prompt: None,
            domains: None,
        }
    }

    /// [`UNetConfig::tiny`] with a tiny ImageDream image prompt (4 tokens, weight 1, a 2-layer
    /// Resampler over 20-wide features); `tests/reference/models_reference.py` mirrors it.
    pub fn imagedream_tiny() -> UNetConfig {
        UNetConfig {
            image_prompt: Some(ImagePromptConfig {
                num_tokens: 4,
                weight: 1.0,
                resampler: Some(ResamplerConfig {
                    dim: 24,
                    depth: 2,
                    dim_head: 8,
                    heads: 3,
                    num_queries: 4,
                    embedding_dim: 20,
                    output_dim: 24,
                    ff_mult: 2,
                }),
            }),
            ..UNetConfig::tiny()
        }
    }

    pub fn time_embed_dim(&self) -> usize {
        4 * self.model_channels
    }

    fn validate(&self) -> Result<()> {
        let bad = |d: String| Err(Error::arg("UNetConfig", d));
        if self.channel_mult.is_empty() || self.num_res_blocks == 0 || self.model_channels == 0 {
            return bad(format!(
                "channel_mult {:?}, num_res_blocks {}, model_channels {}",
                self.channel_mult, self.num_res_blocks, self.model_channels
            ));
        }
        for &m in &self.channel_mult {
            let c = m * self.model_channels;
            let g = self.norm_groups;
            if g == 0
                || c % g != 0
                || self.num_head_channels == 0
                || c % self.num_head_channels != 0
            {
                return bad(format!(
                    "width {c} must divide into {g} groups (norm_groups) and heads of {} channels",
                    self.num_head_channels
                ));
            }
        }
        if let Some(ip) = &self.image_prompt {
            if let Some(r) = &ip.resampler {
                if r.output_dim != self.context_dim || r.num_queries != ip.num_tokens {
                    return bad(format!(
                        "the Resampler gives {} tokens of width {}, the image prompt needs {} of width {}",
                        r.num_queries, r.output_dim, ip.num_tokens, self.context_dim
                    ));
                }
            }
            if ip.num_tokens == 0 {
                return bad("an image prompt needs at least one token".into());
            }
        }
        if let Some(d) = &self.domains {
            for &m in &self.channel_mult {
                let c = m * self.model_channels;
                if d.num_domains == 0 || d.pose_dim == 0 || !c.is_multiple_of(2 * d.pose_dim) {
                    return bad(format!(
                        "{} domains, pose dim {}: every width ({c}) must be a multiple of 2·pose_dim (CaPE)",
                        d.num_domains, d.pose_dim
                    ));
                }
            }
        }
        if self.model_channels % 2 != 0 {
            return bad(format!(
                "model_channels {} must be even (sinusoidal embedding)",
                self.model_channels
            ));
        }
        Ok(())
    }
}

/// The SpatialTransformer of a `ch`-wide level (heads of `num_head_channels`).
fn transformer(cfg: &UNetConfig, vb: &VarBuilder, ch: usize) -> Result<SpatialTransformer> {
    let hc = cfg.num_head_channels;
    let opts = TransformerOptions {
        image_prompt: cfg
            .image_prompt
            .as_ref()
            .map(|ip| (ip.num_tokens, ip.weight)),
        num_domains: cfg.domains.as_ref().map(|d| d.num_domains),
    };
    SpatialTransformer::with_options(
        vb,
        ch,
        ch / hc,
        hc,
        cfg.transformer_depth,
        cfg.context_dim,
        cfg.norm_groups,
        opts,
    )
}

/// The middle block and the output blocks, from the encoder's final width `ch`, downsample factor
/// `ds` and skip widths `chans` (push order); returns them and the final width.
fn build_decoder(
    cfg: &UNetConfig,
    vb: &VarBuilder,
    mut ch: usize,
    mut ds: usize,
    mut chans: Vec<usize>,
) -> Result<(Block, Vec<Block>, usize)> {
    let (mc, ted, g) = (cfg.model_channels, cfg.time_embed_dim(), cfg.norm_groups);
    let st = |vb: &VarBuilder, ch: usize| transformer(cfg, vb, ch);
    let mb = vb.pp("middle_block");
    let middle_block = Block {
        layers: vec![
            Layer::Res(ResBlock::new(&mb.pp(0), ch, ch, ted, g)?),
            Layer::Attn(st(&mb.pp(1), ch)?),
            Layer::Res(ResBlock::new(&mb.pp(2), ch, ch, ted, g)?),
        ],
    };
    let ob = vb.pp("output_blocks");
    let mut output_blocks = vec![];
    for (level, &mult) in cfg.channel_mult.iter().enumerate().rev() {
        for i in 0..=cfg.num_res_blocks {
            let ich = chans
                .pop()
                .ok_or_else(|| Error::arg("UNet", "skip channel bookkeeping"))?;
            let b = ob.pp(output_blocks.len());
            let mut layers = vec![Layer::Res(ResBlock::new(
                &b.pp(0),
                ch + ich,
                mc * mult,
                ted,
                g,
            )?)];
            ch = mc * mult;
            if cfg.attention_resolutions.contains(&ds) {
                layers.push(Layer::Attn(st(&b.pp(1), ch)?));
            }
            if level > 0 && i == cfg.num_res_blocks {
                layers.push(Layer::Up(Upsample::new(&b.pp(layers.len()), ch)?));
                ds /= 2;
            }
            output_blocks.push(Block { layers });
        }
    }
    Ok((middle_block, output_blocks, ch))
}

/// One entry of a `TimestepEmbedSequential`.
// A model holds a few hundred layers, built once: the size of the largest variant does not matter,
// and boxing it would only add an indirection to every forward.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum Layer {
    Conv(Conv2d),
    Res(ResBlock),
    Attn(SpatialTransformer),
    Down(Downsample),
    Up(Upsample),
}

/// ldm `TimestepEmbedSequential`: layers applied in order, each given what it needs.
#[derive(Clone, Debug)]
pub struct Block {
    pub layers: Vec<Layer>,
}

impl Block {
    pub fn forward(
        &self,
        x: &Var,
        emb: &Var,
        context: Option<&Var>,
        num_views: usize,
    ) -> Result<Var> {
        self.forward_with_pose(x, emb, context, num_views, None)
    }

    /// As [`Block::forward`] with IDArb's CaPE poses `[B, M, n]`.
    pub fn forward_with_pose(
        &self,
        x: &Var,
        emb: &Var,
        context: Option<&Var>,
        num_views: usize,
        pose: Option<&Tensor>,
    ) -> Result<Var> {
        let mut h = x.clone();
        for l in &self.layers {
            h = match l {
                Layer::Conv(c) => c.forward(&h)?,
                Layer::Res(r) => r.forward(&h, emb)?,
                Layer::Attn(a) => a.forward_with_pose(&h, context, num_views, pose)?,
                Layer::Down(d) => d.forward(&h)?,
                Layer::Up(u) => u.forward(&h)?,
            };
        }
        Ok(h)
    }
}

/// What one UNet pass produces.
#[derive(Clone, Debug)]
pub struct UNetOutput {
    /// The noise prediction `[N, out_channels, H, W]`.
    pub out: Var,
    /// Outputs of `input_blocks.0 …` in order: the skip features `X_res` the decoder consumes
    /// (last first).
    pub skips: Vec<Var>,
    /// Output of `middle_block`.
    pub middle: Var,
    /// Output of every `output_blocks.i` (the prior's decoder outputs `Y`).
    pub outputs: Vec<Var>,
    /// The time (+ camera) embedding given to every ResBlock.
    pub emb: Var,
}

#[derive(Clone, Debug)]
pub struct UNet {
    pub config: UNetConfig,
    pub time_embed: TimeEmbed,
    pub camera_embed: Option<TimeEmbed>,
    /// ImageDream's `image_embed` Resampler.
    pub image_embed: Option<Resampler>,
    pub input_blocks: Vec<Block>,
    pub middle_block: Block,
    pub output_blocks: Vec<Block>,
    pub out_norm: GroupNorm,
    pub out_conv: Conv2d,
    /// Channels of each skip feature, in push order.
    pub skip_channels: Vec<usize>,
}

impl UNet {
    pub fn new(cfg: &UNetConfig, vb: &VarBuilder) -> Result<UNet> {
        cfg.validate()?;
        let mc = cfg.model_channels;
        let ted = cfg.time_embed_dim();
        let st = |vb: &VarBuilder, ch: usize| transformer(cfg, vb, ch);
        let image_embed = cfg
            .image_prompt
            .as_ref()
            .and_then(|ip| ip.resampler.as_ref())
            .map(|r| Resampler::new(&vb.pp("image_embed"), r))
            .transpose()?;
        let time_embed = TimeEmbed::new(&vb.pp("time_embed"), mc, ted)?;
        let camera_embed = cfg
            .camera_dim
            .map(|d| TimeEmbed::new(&vb.pp("camera_embed"), d, ted))
            .transpose()?;

        let ib = vb.pp("input_blocks");
        let mut input_blocks = vec![Block {
            layers: vec![Layer::Conv(Conv2d::new(
                &ib.pp(0).pp(0),
                cfg.in_channels,
                mc,
                3,
                1,
                1,
            )?)],
        }];
        let mut chans = vec![mc];
        let (mut ch, mut ds) = (mc, 1);
        let levels = cfg.channel_mult.len();
        for (level, &mult) in cfg.channel_mult.iter().enumerate() {
            for _ in 0..cfg.num_res_blocks {
                let b = ib.pp(input_blocks.len());
                let mut layers = vec![Layer::Res(ResBlock::new(
                    &b.pp(0),
                    ch,
                    mult * mc,
                    ted,
                    cfg.norm_groups,
                )?)];
                ch = mult * mc;
                if cfg.attention_resolutions.contains(&ds) {
                    layers.push(Layer::Attn(st(&b.pp(1), ch)?));
                }
                input_blocks.push(Block { layers });
                chans.push(ch);
            }
            if level + 1 != levels {
                let b = ib.pp(input_blocks.len());
                input_blocks.push(Block {
                    layers: vec![Layer::Down(Downsample::new(&b.pp(0), ch)?)],
                });
                chans.push(ch);
                ds *= 2;
            }
        }
        let skip_channels = chans.clone();
        let (middle_block, output_blocks, ch) = build_decoder(cfg, vb, ch, ds, chans)?;
        Ok(UNet {
            config: cfg.clone(),
            time_embed,
            camera_embed,
            image_embed,
            input_blocks,
            middle_block,
            output_blocks,
            out_norm: GroupNorm::new(&vb.pp("out").pp(0), cfg.norm_groups, ch, 1e-5)?,
            out_conv: Conv2d::new(&vb.pp("out").pp(2), mc, cfg.out_channels, 3, 1, 1)?,
            skip_channels,
        })
    }

    /// A frozen UNet from a diffusers `UNet2DConditionModel` state dict (`.safetensors`, `.bin`,
    /// …; keys without prefix, as in `unet/diffusion_pytorch_model.safetensors`), renamed to ldm
    /// names through [`crate::names::unet_from_diffusers`]. Missing, mis-shaped and unexpected keys
    /// are reported together in one error, each with its diffusers name; `unused` names the ldm (or
    /// unmapped) keys that may stay unused.
    pub fn load_diffusers(
        path: impl AsRef<Path>,
        cfg: &UNetConfig,
        unused: &Unused,
    ) -> Result<UNet> {
        let path = path.as_ref();
        let t = crate::names::unet_from_diffusers(load_tensors(path)?, cfg);
        let r = cfg.num_res_blocks;
        let store = ParamStore::from_tensors(t, path.display().to_string())
            .with_source_names(move |n| crate::names::ldm_to_diffusers(n, r).ok())?;
        store.build(unused, |vb| UNet::new(cfg, &vb.frozen()))
    }

    /// `time_embed(timestep_embedding(t)) + camera_embed(camera)`, `[N, 4·model_channels]`.
    pub fn embedding(&self, timesteps: &Tensor, camera: Option<&Var>) -> Result<Var> {
        let w = self.time_embed.linear_1.weight.value();
        let t = timestep_embedding(
            timesteps,
            self.config.model_channels,
            w.dtype().compute_dtype(),
            w.device(),
        )?;
        let emb = self.time_embed.forward(&Var::constant(t))?;
        match (&self.camera_embed, camera) {
            (Some(ce), Some(c)) => emb.add(&ce.forward(c)?),
            (None, Some(_)) => Err(Error::arg(
                "UNet",
                "a camera was given to a UNet without camera_embed",
            )),
            // MVDream without a camera (e.g. ImageDream's reference view uses a zero camera instead).
            _ => Ok(emb),
        }
    }

    /// Only the middle block and the output blocks of a UNet built from `cfg`, at `vb` (whose
    /// `middle_block` / `output_blocks` children they are): the decoder LGAA wraps, e.g. as
    /// trainable clones of a prior's ([`VarBuilder::init_from`]).
    pub fn decoder_blocks(cfg: &UNetConfig, vb: &VarBuilder) -> Result<(Block, Vec<Block>)> {
        cfg.validate()?;
        // The encoder's channel bookkeeping, without its parameters.
        let mc = cfg.model_channels;
        let mut chans = vec![mc];
        let (mut ch, mut ds) = (mc, 1);
        for (level, &mult) in cfg.channel_mult.iter().enumerate() {
            for _ in 0..cfg.num_res_blocks {
                ch = mult * mc;
                chans.push(ch);
            }
            if level + 1 != cfg.channel_mult.len() {
                chans.push(ch);
                ds *= 2;
            }
        }
        let (m, o, _) = build_decoder(cfg, vb, ch, ds, chans)?;
        Ok((m, o))
    }

    /// ImageDream: CLIP image features `[N, L, 1280]` (penultimate ViT-H/14 hidden states, one row
    /// per view) → the image tokens `[N, num_tokens, context_dim]` to append to the text context.
    pub fn image_tokens(&self, features: &Var) -> Result<Var> {
        self.image_embed
            .as_ref()
            .ok_or_else(|| {
                Error::arg(
                    "UNet::image_tokens",
                    "the UNet has no image_embed Resampler",
                )
            })?
            .forward(features)
    }

    /// `x [B·F, C, H, W]`, `timesteps [B·F]`, `context [B·F, L, context_dim]`, `camera [B·F, 16]`,
    /// `num_views = F` (the views of one object are consecutive). With an image prompt the
    /// context ends with the image tokens (`cat([text, image_tokens], 1)`).
    pub fn forward(
        &self,
        x: &Var,
        timesteps: &Tensor,
        context: Option<&Var>,
        camera: Option<&Var>,
        num_views: usize,
    ) -> Result<UNetOutput> {
        self.forward_with_pose(x, timesteps, context, camera, num_views, None)
    }

    /// As [`UNet::forward`]; for IDArb (`config.domains`) the batch is `B·M·T` in the order
    /// (object, view, domain), `num_views = M`, and `pose [B, M, pose_dim]` the views' CaPE poses
    /// (none: no pose encoding, IDArb's single-view mode).
    pub fn forward_with_pose(
        &self,
        x: &Var,
        timesteps: &Tensor,
        context: Option<&Var>,
        camera: Option<&Var>,
        num_views: usize,
        pose: Option<&Tensor>,
    ) -> Result<UNetOutput> {
        let n = x.shape().first().copied().unwrap_or(0);
        if timesteps.shape() != [n]
            || camera.is_some_and(|c| c.shape().first() != Some(&n))
            || context.is_some_and(|c| c.shape().first() != Some(&n))
        {
            return Err(Error::shape(
                "UNet::forward",
                format!(
                    "x {:?}, timesteps {:?}, context {:?}, camera {:?}: every input needs the same leading B·F",
                    x.shape(),
                    timesteps.shape(),
                    context.map(|c| c.shape().to_vec()),
                    camera.map(|c| c.shape().to_vec())
                ),
            ));
        }
        let emb = self.embedding(timesteps, camera)?;
        let mut skips = Vec::with_capacity(self.input_blocks.len());
        let mut h = x.clone();
        for b in &self.input_blocks {
            h = b.forward_with_pose(&h, &emb, context, num_views, pose)?;
            skips.push(h.clone());
        }
        let middle = self
            .middle_block
            .forward_with_pose(&h, &emb, context, num_views, pose)?;
        let mut h = middle.clone();
        let mut outputs = Vec::with_capacity(self.output_blocks.len());
        for (i, b) in self.output_blocks.iter().enumerate() {
            let skip = &skips[skips.len() - 1 - i];
            h = b.forward_with_pose(&Var::cat(&[&h, skip], 1)?, &emb, context, num_views, pose)?;
            outputs.push(h.clone());
        }
        let out = self.out_conv.forward(&self.out_norm.forward(&h)?.silu()?)?;
        Ok(UNetOutput {
            out,
            skips,
            middle,
            outputs,
            emb,
        })
    }
}

/// ImageDream's input layout (docs/facts.md §1): each object's `V` views followed by the clean
/// reference-image latent as view `V + 1`, whose camera is zero. `views [B, V, C, h, w]`,
/// `reference [B, C, h, w]`, `cameras [B, V, 16]` → `x [B·(V+1), C, h, w]` and
/// `cameras [B·(V+1), 16]`; run the UNet with `num_views = V + 1`.
pub fn imagedream_frames(
    views: &Tensor,
    reference: &Tensor,
    cameras: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (b, v) = match views.shape() {
        &[b, v, _, _, _] => (b, v),
        s => {
            return Err(Error::shape(
                "imagedream_frames",
                format!("views {s:?}, expected [B, V, C, h, w]"),
            ))
        }
    };
    let s = &views.shape()[2..];
    let want_ref: Vec<usize> = std::iter::once(b).chain(s.iter().copied()).collect();
    if reference.shape() != want_ref || cameras.shape() != [b, v, 16] {
        return Err(Error::shape(
            "imagedream_frames",
            format!(
                "views {:?}, reference {:?} (expected {want_ref:?}), cameras {:?} (expected [{b}, {v}, 16])",
                views.shape(),
                reference.shape(),
                cameras.shape()
            ),
        ));
    }
    let r = reference.reshape(&[b, 1, s[0], s[1], s[2]])?;
    let x = Tensor::cat(&[views, &r], 1)?.reshape(&[b * (v + 1), s[0], s[1], s[2]])?;
    let zero = Tensor::zeros(&[b, 1, 16], cameras.dtype(), cameras.device())?;
    let cam = Tensor::cat(&[cameras, &zero], 1)?.reshape(&[b * (v + 1), 16])?;
    Ok((x, cam))
}

/// IDArb's 4-DoF CaPE pose of a camera at `origin` (object-centred world, docs/facts.md §2):
/// `[θ, φ, π·(ln r − ln 1.2)/(ln 2.2 − ln 1.2), 0]` with the polar angle `θ` from +z, the azimuth
/// `φ = atan2(y, x)` and the distance `r` clamped to [1.2, 2.2]; every entry lies in [−π, π].
/// Without cameras IDArb uses the pose of a camera at distance 1.5 on the +z axis.
pub fn idarb_pose(origin: [f64; 3]) -> [f64; 4] {
    let [x, y, z] = origin;
    let xy = (x * x + y * y).sqrt();
    let r = (x * x + y * y + z * z).sqrt().clamp(1.2, 2.2);
    let radius = (r.ln() - 1.2f64.ln()) / (2.2f64.ln() - 1.2f64.ln()) * std::f64::consts::PI;
    [xy.atan2(z), y.atan2(x), radius, 0.0]
}
