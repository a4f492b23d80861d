//! The LGAA model (docs/architecture.md §1–4): frozen priors → Wrapper → Switcher → GaussianDecoder →
//! per-pixel 2DGS splats.
//!
//! # The priors
//!
//! The geometry (RGB) prior is chosen by [`GeometryPrior`]: MVDream (text-conditioned) or
//! ImageDream (image-conditioned, docs/facts.md §1); the appearance (PBR) prior by [`AppearancePrior`]:
//! IDArb (the paper's, docs/facts.md §2) or an MVDream-shaped UNet with its own weights (the earlier,
//! simpler stand-in, kept as an option). The paper pairs MVDream + IDArb for text-to-3D and
//! ImageDream + IDArb for image-to-3D ([`LgaaConfig::paper`], [`LgaaConfig::paper_image`]; tiny
//! versions [`LgaaConfig::tiny`], [`LgaaConfig::tiny_image`]).
//!
//! # One forward pass
//!
//! For `B` objects of `V` input views each (batch layout `B·V`, the views of one object
//! consecutive, as the MV UNets expect):
//!
//! 1. the frozen SD VAE encoder turns the views (in [0, 1], mapped to [−1, 1]) into clean latents
//!    `z_0 = 0.18215 · mean` (under `no_grad`);
//! 2. the latents are noised to timestep `t` with counter-based noise `ε = randn(noise_seed)`
//!    ([`NoiseSchedule::add_noise`], docs/facts.md §4): `x_t [B·V, z, h, w]`;
//! 3. the frozen priors run under `no_grad` on what each really takes ([`Conditioning`]):
//!    - **MVDream**: `x_t`, the cameras (camera MLP) and the text context, `B·V` frames;
//!    - **ImageDream**: the same plus, per object, a 5th frame — the reference image's *clean*
//!      latent with a zero camera ([`crate::unet::imagedream_frames`]) — and 16 image tokens
//!      (the reference image's CLIP ViT-H/14 penultimate features through the prior's own
//!      Resampler `image_embed`) appended to the text context of every frame. Batch layout
//!      `B·(V+1)`, the reference frame last in each object. In training the reference image is
//!      the first input view (its clean latent is `z_0` of view 0);
//!    - **IDArb**: 8 input channels `cat(x_t, z_0)` (the noisy latent, then the view's clean
//!      latent as condition, docs/facts.md §2), every view repeated for the 3 domains (albedo, normal,
//!      metallic-roughness) in the batch order (object, view, domain): `B·V·T` images, each
//!      domain with its prompt's context ([`Conditioning::domain_context`]; zeros without a text
//!      encoder), no camera MLP, and the views' CaPE poses ([`crate::unet::idarb_pose`] of the
//!      camera centres, [`Conditioning::poses`]);
//!    - the **MVDream-shaped** appearance prior: exactly MVDream's inputs, `B·V` frames;
//! 4. each prior's decoder is re-run through its [`Wrapper`] in the prior's own batch layout
//!    (the wrapped blocks are the prior's: the multi-view attention must see the same frames,
//!    poses and context as the prior did, which is what makes the wrapped stream reproduce the
//!    prior exactly at initialisation); with `switcher`, after every aligned block (middle block,
//!    then each output block) the two streams exchange features ([`Switcher`]:
//!    `Y'_g = Y_g + ZC(Y_a)`, `Y'_a = Y_a + ZC(Y_g)`) — see *Batch alignment* below;
//! 5. the final wrapped feature map of each branch, in the per-view layout, is decoded by a
//!    [`GaussianDecoder`] (the frozen SD VAE decoder trunk between trainable input layers and a
//!    trainable head) into splatter images, ×f upsampled (f = 8 for SD): the geometry branch gives
//!    position, rotation, scale, opacity and colour (13 channels), the appearance branch albedo,
//!    metallic and roughness (5 channels). Without an appearance prior the geometry decoder's head
//!    gives all 18.
//!
//! # Batch alignment (Switcher and decoders)
//!
//! Both are per input view: a `[B·V, C, h, w]` map.
//! - **ImageDream's reference frame** is dropped: the geometry stream `[B·(V+1), C, h, w]` is
//!   split into its `B·V` view frames and the `B` reference frames. The Switcher reads and adds to
//!   the view frames only; the reference frames pass through unchanged (they stay in the stream,
//!   because the next wrapped block attends across all `V+1` frames, as the prior does). The
//!   geometry decoder gets the view frames only.
//! - **IDArb's domains** are stacked into channels: because the domain is the innermost batch
//!   index, `[B·V·T, C, h, w]` *is* `[B·V, T·C, h, w]` (a free reshape; channel `d·C + c` is channel
//!   `c` of domain `d`). The Switcher at a block of width `C` is then a pair of 1×1 convs
//!   `T·C → C` (appearance to geometry: every domain of the view contributes) and `C → T·C`
//!   (geometry to appearance: each domain gets its own projection of the view's geometry
//!   features); the appearance decoder's `proj` reads the `T·C` stacked channels of the last block.
//!   An MVDream-shaped appearance prior is the case `T = 1`.
//!
//! Splat `n` of object `b` is pixel `(y, x)` of input view `v` with `n = (v·H + y)·W + x`.
//!
//! Ablations (the paper's table), as config fields: without the Switcher (`switcher = false`),
//! without the appearance prior (`appearance_prior = false`), without the Wrapper
//! ([`WrapperMode::Cloned`]: trainable clones of the prior's decoder blocks, no zero convs) and
//! without the Decoder ([`DecoderMode::PixelShuffle`]: PixelShuffle up-sampling stages in place of
//! the tamed VAE decoder).
//!
//! Parameter names: the geometry prior at `model.diffusion_model.*` (an MVDream or ImageDream ldm
//! checkpoint; ImageDream's Resampler at `model.diffusion_model.image_embed.*`) and the VAE at
//! `first_stage_model.*`, the appearance prior at `appearance_prior.model.diffusion_model.*` (ldm
//! names; convert a diffusers IDArb checkpoint with [`crate::names`]), the trainable adapter
//! under `lgaa.`: `lgaa.wrapper_geometry.*`, `lgaa.wrapper_appearance.*` ([`Wrapper`] names),
//! `lgaa.switcher.{k}.{to_geometry,to_appearance}`, `lgaa.decoder_{geometry,appearance}.{proj,
//! conv_in, head}`; in the ablations `lgaa.wrapper_*.{middle_block, output_blocks.{i}}.*` (the
//! cloned blocks, prior names) and `lgaa.decoder_*.{stages.{i}, head}` (PixelShuffle).

use crate::layers::{pixel_shuffle, Conv2d};
use crate::params::{Init, ParamStore, VarBuilder};
use crate::schedule::NoiseSchedule;
use crate::unet::{idarb_pose, imagedream_frames, UNet, UNetConfig, UNetOutput};
use crate::vae::{VaeConfig, VaeDecoder, VaeEncoder};
use crate::wrapper::Wrapper;
use lgaa_autodiff::{no_grad, Var};
use lgaa_tensor::{Error, Result, Tensor};

pub const GEOMETRY_PRIOR_PREFIX: &str = "model.diffusion_model";
pub const APPEARANCE_PRIOR_PREFIX: &str = "appearance_prior.model.diffusion_model";
pub const VAE_PREFIX: &str = "first_stage_model";
pub const ADAPTER_PREFIX: &str = "lgaa";

/// IDArb's domain prompts (docs/facts.md §2), in its domain order.
pub const IDARB_DOMAIN_PROMPTS: [&str; 3] = ["albedo", "normal", "metallic and roughness"];

/// Splat channels fed by the geometry branch: position 3, quaternion 4, scale 2, opacity 1, colour 3.
pub const GEOMETRY_CHANNELS: usize = 13;
/// Splat channels fed by the appearance branch: albedo 3, metallic 1, roughness 1.
pub const MATERIAL_CHANNELS: usize = 5;
pub const SPLAT_CHANNELS: usize = GEOMETRY_CHANNELS + MATERIAL_CHANNELS;

/// Splat scales lie in `(SCALE_MIN, SCALE_MAX)` (object box [−0.5, 0.5]³; a pixel of a 256² view
/// covers ≈ 0.004).
pub const SCALE_MIN: f64 = 1e-4;
pub const SCALE_MAX: f64 = 0.05;
/// Subtracted from the scale logits so that an untrained head starts with small splats
/// (`SCALE_MIN + (SCALE_MAX − SCALE_MIN)·sigmoid(−2) ≈ 0.006`).
pub const SCALE_LOGIT_OFFSET: f64 = 2.0;

/// How each prior's decoder stream is adapted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WrapperMode {
    /// The LGAA Wrapper: the prior's frozen blocks plus zero-initialised 1×1 convs.
    #[default]
    ZeroConv,
    /// Ablation "w/o Wrapper": trainable clones of the prior's middle and output blocks,
    /// initialised from its weights, no zero convs (same names under `lgaa.wrapper_*`).
    Cloned,
}

/// What turns the final stream features into splatter images.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DecoderMode {
    /// The LGAA Decoder: the tamed SD VAE decoder ([`GaussianDecoder`]).
    #[default]
    Gaussian,
    /// Ablation "w/o Decoder": `log2 f` trainable PixelShuffle(2) stages (three for SD's f = 8)
    /// and a 3×3 head ([`PixelShuffleDecoder`]); the VAE decoder is not used.
    PixelShuffle,
}

/// Model size of the presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scale {
    /// CPU-sized (tests, the CPU demo).
    Tiny,
    /// The published sizes (SD-2.1-shaped priors).
    Paper,
}

impl Scale {
    /// `tiny` or `paper` (`model.config`); another name is an error naming the key.
    pub fn parse(s: &str) -> Result<Scale> {
        match s {
            "tiny" => Ok(Scale::Tiny),
            "paper" => Ok(Scale::Paper),
            other => Err(Error::arg(
                "config",
                format!("model.config = `{other}`: expected `tiny` or `paper`"),
            )),
        }
    }
}

/// The geometry (RGB multi-view) prior.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GeometryPrior {
    /// MVDream: text-conditioned (docs/facts.md §1).
    #[default]
    MvDream,
    /// ImageDream: image-conditioned — a reference frame and image tokens (docs/facts.md §1).
    ImageDream,
}

/// The appearance (PBR multi-view) prior.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AppearancePrior {
    /// IDArb: 8 input channels, 3 domains, CaPE poses (docs/facts.md §2) — the paper's.
    #[default]
    IdArb,
    /// An MVDream-shaped UNet with its own weights, fed the geometry prior's inputs.
    MvDream,
}

impl GeometryPrior {
    /// `mvdream` or `imagedream` (config files and the command line); an unknown name is an
    /// error that lists the known ones.
    pub fn parse(what: &str, s: &str) -> Result<GeometryPrior> {
        match s {
            "mvdream" => Ok(GeometryPrior::MvDream),
            "imagedream" => Ok(GeometryPrior::ImageDream),
            other => Err(Error::arg(
                "config",
                format!("{what} = `{other}`: expected `mvdream` or `imagedream`"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            GeometryPrior::MvDream => "mvdream",
            GeometryPrior::ImageDream => "imagedream",
        }
    }

    /// The prior's UNet at `scale`.
    pub fn unet(self, scale: Scale) -> UNetConfig {
        match (self, scale) {
            (GeometryPrior::MvDream, Scale::Tiny) => UNetConfig::tiny(),
            (GeometryPrior::MvDream, Scale::Paper) => UNetConfig::paper(),
            (GeometryPrior::ImageDream, Scale::Tiny) => UNetConfig::imagedream_tiny(),
            (GeometryPrior::ImageDream, Scale::Paper) => UNetConfig::imagedream(),
        }
    }
}

impl AppearancePrior {
    /// `idarb` or `mvdream`; an unknown name is an error that lists the known ones.
    pub fn parse(what: &str, s: &str) -> Result<AppearancePrior> {
        match s {
            "idarb" => Ok(AppearancePrior::IdArb),
            "mvdream" => Ok(AppearancePrior::MvDream),
            other => Err(Error::arg(
                "config",
                format!("{what} = `{other}`: expected `idarb` or `mvdream`"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            AppearancePrior::IdArb => "idarb",
            AppearancePrior::MvDream => "mvdream",
        }
    }

    /// The prior's UNet at `scale`.
    pub fn unet(self, scale: Scale) -> UNetConfig {
        match (self, scale) {
            (AppearancePrior::IdArb, Scale::Tiny) => UNetConfig::idarb_tiny(),
            (AppearancePrior::IdArb, Scale::Paper) => UNetConfig::idarb(),
            (AppearancePrior::MvDream, Scale::Tiny) => UNetConfig::tiny(),
            (AppearancePrior::MvDream, Scale::Paper) => UNetConfig::paper(),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct LgaaConfig {
    /// Which geometry prior `prior` is (checked against it).
    pub geometry_kind: GeometryPrior,
    /// The geometry prior's UNet.
    pub prior: UNetConfig,
    /// Which appearance prior `appearance` is (checked against it; unused without
    /// `appearance_prior`).
    pub appearance_kind: AppearancePrior,
    /// The appearance prior's UNet.
    pub appearance: UNetConfig,
    pub vae: VaeConfig,
    /// Input views per object (4 orthogonal views).
    pub num_views: usize,
    /// Side of the square input views and of the splatter images.
    pub image_size: usize,
    /// Exchange features between the branches (needs `appearance_prior`).
    pub switcher: bool,
    /// Add the appearance (PBR) prior branch; without it the geometry branch predicts the material.
    pub appearance_prior: bool,
    /// Gradient checkpointing of the wrapped blocks.
    pub recompute: bool,
    /// The Wrapper or its ablation.
    pub wrapper: WrapperMode,
    /// The Gaussian decoder or its ablation.
    pub decoder: DecoderMode,
}

impl LgaaConfig {
    /// A preset: the two priors at `scale` with the SD VAE (paper: 4 views at 256²; tiny: tiny
    /// UNets and VAE with f = 2, 4 views at 32²), Wrapper, Switcher and Gaussian decoder on;
    /// gradient checkpointing on at paper size.
    pub fn new(scale: Scale, geometry: GeometryPrior, appearance: AppearancePrior) -> LgaaConfig {
        let (vae, image_size, recompute) = match scale {
            Scale::Tiny => (VaeConfig::tiny(), 32, false),
            Scale::Paper => (VaeConfig::paper(), 256, true),
        };
        LgaaConfig {
            geometry_kind: geometry,
            prior: geometry.unet(scale),
            appearance_kind: appearance,
            appearance: appearance.unet(scale),
            vae,
            num_views: 4,
            image_size,
            switcher: true,
            appearance_prior: true,
            recompute,
            wrapper: WrapperMode::ZeroConv,
            decoder: DecoderMode::Gaussian,
        }
    }

    /// The published text-to-3D setup: MVDream + IDArb, SD VAE, 4 views at 256².
    pub fn paper() -> LgaaConfig {
        LgaaConfig::new(Scale::Paper, GeometryPrior::MvDream, AppearancePrior::IdArb)
    }

    /// The published image-to-3D setup: ImageDream + IDArb.
    pub fn paper_image() -> LgaaConfig {
        LgaaConfig::new(
            Scale::Paper,
            GeometryPrior::ImageDream,
            AppearancePrior::IdArb,
        )
    }

    /// CPU-sized text-to-3D: tiny MVDream + tiny IDArb, tiny VAE (f = 2), 4 views at 32².
    pub fn tiny() -> LgaaConfig {
        LgaaConfig::new(Scale::Tiny, GeometryPrior::MvDream, AppearancePrior::IdArb)
    }

    /// CPU-sized image-to-3D: tiny ImageDream + tiny IDArb.
    pub fn tiny_image() -> LgaaConfig {
        LgaaConfig::new(
            Scale::Tiny,
            GeometryPrior::ImageDream,
            AppearancePrior::IdArb,
        )
    }

    /// Side of the latents (`image_size / f`).
    pub fn latent_size(&self) -> usize {
        self.image_size >> (self.vae.ch_mult.len().saturating_sub(1))
    }

    /// Splats per object: one per pixel per input view.
    pub fn num_splats(&self) -> usize {
        self.num_views * self.image_size * self.image_size
    }

    /// Frames per object in the geometry prior's batch: the views, plus ImageDream's reference.
    pub fn geometry_frames(&self) -> usize {
        self.num_views + usize::from(self.geometry_kind == GeometryPrior::ImageDream)
    }

    /// Images per view in the appearance prior's batch (IDArb's domains; 1 otherwise).
    pub fn appearance_domains(&self) -> usize {
        self.appearance
            .domains
            .as_ref()
            .map_or(1, |d| d.num_domains)
    }

    fn validate(&self) -> Result<()> {
        let bad = |d: String| Err(Error::arg("LgaaConfig", d));
        if self.switcher && !self.appearance_prior {
            return bad("switcher = true needs appearance_prior = true (it exchanges features between the two branches)".into());
        }
        if self.num_views == 0 || self.vae.ch_mult.is_empty() {
            return bad(format!(
                "num_views {}, vae.ch_mult {:?}",
                self.num_views, self.vae.ch_mult
            ));
        }
        let f = 1usize << (self.vae.ch_mult.len() - 1);
        let g = 1usize << (self.prior.channel_mult.len().saturating_sub(1));
        if self.image_size == 0 || !self.image_size.is_multiple_of(f * g) {
            return bad(format!("image_size {} must be a positive multiple of {} (VAE factor {f} × UNet factor {g})", self.image_size, f * g));
        }
        let z = self.vae.z_channels;
        let p = &self.prior;
        let gname = self.geometry_kind.name();
        if p.domains.is_some() {
            return bad(format!(
                "geometry prior `{gname}`: its UNet config has IDArb's domains (an appearance prior's)"
            ));
        }
        if p.camera_dim != Some(16) {
            return bad(format!(
                "geometry prior `{gname}`: needs the 16-wide camera MLP, the UNet config has camera_dim {:?}",
                p.camera_dim
            ));
        }
        match (self.geometry_kind, &p.image_prompt) {
            (GeometryPrior::MvDream, Some(_)) => {
                return bad("geometry prior `mvdream`: the UNet config has an image prompt (that is ImageDream's; set geometry_kind = ImageDream)".into())
            }
            (GeometryPrior::ImageDream, None) => {
                return bad("geometry prior `imagedream`: the UNet config has no image prompt (use UNetConfig::imagedream or imagedream_tiny)".into())
            }
            (GeometryPrior::ImageDream, Some(ip)) if ip.resampler.is_none() => {
                return bad("geometry prior `imagedream`: the image prompt needs its Resampler (image_embed) to turn CLIP image features into tokens".into())
            }
            _ => {}
        }
        if p.in_channels != z {
            return bad(format!(
                "VAE latents have {z} channels, the geometry prior `{gname}` takes {}",
                p.in_channels
            ));
        }
        if !self.appearance_prior {
            return Ok(());
        }
        let a = &self.appearance;
        let aname = self.appearance_kind.name();
        if a.image_prompt.is_some() {
            return bad(format!(
                "appearance prior `{aname}`: its UNet config has an image prompt (ImageDream's)"
            ));
        }
        match self.appearance_kind {
            AppearancePrior::IdArb => {
                if a.domains.is_none() || a.camera_dim.is_some() || a.in_channels != 2 * z {
                    return bad(format!(
                        "appearance prior `idarb` needs IDArb's UNet (domains, no camera MLP, 2·{z} = {} input channels: noisy and clean latent); the config has domains {:?}, camera_dim {:?}, in_channels {}",
                        2 * z, a.domains, a.camera_dim, a.in_channels
                    ));
                }
            }
            AppearancePrior::MvDream => {
                if a.domains.is_some() || a.camera_dim != Some(16) || a.in_channels != z {
                    return bad(format!(
                        "appearance prior `mvdream` needs an MVDream-shaped UNet (no domains, the 16-wide camera MLP, {z} input channels); the config has domains {:?}, camera_dim {:?}, in_channels {}",
                        a.domains, a.camera_dim, a.in_channels
                    ));
                }
            }
        }
        // The Switcher pairs the decoder blocks one to one (docs/facts.md §2: IDArb's decoder widths match
        // MVDream's block for block).
        if (
            a.model_channels,
            &a.channel_mult,
            a.num_res_blocks,
            &a.attention_resolutions,
        ) != (
            p.model_channels,
            &p.channel_mult,
            p.num_res_blocks,
            &p.attention_resolutions,
        ) {
            return bad(format!(
                "the appearance prior `{aname}` (model_channels {}, channel_mult {:?}, num_res_blocks {}) and the geometry prior `{gname}` (model_channels {}, channel_mult {:?}, num_res_blocks {}) must have the same decoder blocks, for the Switcher and the shared latent size",
                a.model_channels, a.channel_mult, a.num_res_blocks, p.model_channels, p.channel_mult, p.num_res_blocks
            ));
        }
        Ok(())
    }
}

/// What conditions the priors, beyond the views and cameras (see the module docs, step 3).
#[derive(Clone, Debug)]
pub struct Conditioning {
    /// The text context `[B, L, context_dim]` of the geometry prior (and of an MVDream-shaped
    /// appearance prior); zeros allowed. For ImageDream the image tokens are appended to it.
    pub context: Tensor,
    /// ImageDream: the reference image's CLIP image features `[B, L_img, E]` (the penultimate
    /// ViT hidden states, `E` = the Resampler's `embedding_dim`).
    pub image_features: Option<Tensor>,
    /// ImageDream: the reference image's clean latent `[B, z, h, w]`; when `None`, the clean latent
    /// of each object's first input view (from `clean_latents`).
    pub reference_latent: Option<Tensor>,
    /// The input views' clean latents `[B·V, z, h, w]`: IDArb's condition channels. Set by
    /// [`LgaaModel::features`] from the VAE encoding; at inference the caller gives an estimate
    /// (e.g. the sampler's `x̂_0`).
    pub clean_latents: Option<Tensor>,
    /// IDArb: one context per domain `[T, L, context_dim]` (the CLIP embeddings of
    /// [`IDARB_DOMAIN_PROMPTS`]); `None` is zeros (one token), the `text_encoder = none` convention.
    pub domain_context: Option<Tensor>,
    /// IDArb: the views' CaPE poses `[B, V, pose_dim]` ([`idarb_pose`] of the camera centres);
    /// `None` derives them from the cameras' translation (unit length in the priors' camera
    /// input, so the distance component is that of the clamp, 1.2).
    pub poses: Option<Tensor>,
}

impl Conditioning {
    /// Text only (MVDream).
    pub fn text(context: &Tensor) -> Conditioning {
        Conditioning {
            context: context.clone(),
            image_features: None,
            reference_latent: None,
            clean_latents: None,
            domain_context: None,
            poses: None,
        }
    }
}

impl From<&Tensor> for Conditioning {
    fn from(context: &Tensor) -> Conditioning {
        Conditioning::text(context)
    }
}

impl From<&Conditioning> for Conditioning {
    fn from(c: &Conditioning) -> Conditioning {
        c.clone()
    }
}

/// 2DGS primitives, `[B, N, ·]` with `N = V · image_size²` (see the module docs for the order).
#[derive(Clone, Debug)]
pub struct Splats {
    /// `0.5·tanh`: inside the object box [−0.5, 0.5]³ (docs/facts.md §5).
    pub positions: Var,
    /// `(w, x, y, z)`, normalised (`q / √(|q|² + 1e-12)`).
    pub quaternions: Var,
    /// The two tangent scales, `SCALE_MIN + (SCALE_MAX − SCALE_MIN)·sigmoid(s − SCALE_LOGIT_OFFSET)`:
    /// a smooth clamp, so no splat loses its gradient at a bound.
    pub scales: Var,
    /// sigmoid, in (0, 1).
    pub opacity: Var,
    /// View colour, sigmoid.
    pub color: Var,
    /// sigmoid.
    pub albedo: Var,
    /// `[B, N, 1]`, sigmoid.
    pub metallic: Var,
    /// `[B, N, 1]`, sigmoid.
    pub roughness: Var,
}

impl Splats {
    /// Applies the activations (docs/facts.md §8 analog) to raw head outputs `[B, N, 13]` (geometry) and
    /// `[B, N, 5]` (material), channels in the order of [`Splats`]' fields.
    pub fn from_raw(geometry: &Var, material: &Var) -> Result<Splats> {
        let (gs, ms) = (geometry.shape().to_vec(), material.shape().to_vec());
        if gs.len() != 3
            || ms.len() != 3
            || gs[2] != GEOMETRY_CHANNELS
            || ms[2] != MATERIAL_CHANNELS
            || gs[..2] != ms[..2]
        {
            return Err(Error::shape(
                "Splats::from_raw",
                format!("geometry {gs:?}, material {ms:?}: expected [B, N, 13] and [B, N, 5]"),
            ));
        }
        let g = |s: usize, l: usize| geometry.narrow(2, s, l);
        let m = |s: usize, l: usize| material.narrow(2, s, l);
        let q = g(3, 4)?;
        let norm = q.mul(&q)?.sum(&[2], true)?.add_scalar(1e-12)?.sqrt()?;
        Ok(Splats {
            positions: g(0, 3)?.tanh()?.scale(0.5)?,
            quaternions: q.broadcast_div(&norm)?,
            scales: g(7, 2)?
                .add_scalar(-SCALE_LOGIT_OFFSET)?
                .sigmoid()?
                .scale(SCALE_MAX - SCALE_MIN)?
                .add_scalar(SCALE_MIN)?,
            opacity: g(9, 1)?.sigmoid()?,
            color: g(10, 3)?.sigmoid()?,
            albedo: m(0, 3)?.sigmoid()?,
            metallic: m(3, 1)?.sigmoid()?,
            roughness: m(4, 1)?.sigmoid()?,
        })
    }

    pub fn num_splats(&self) -> usize {
        self.positions.shape()[1]
    }

    /// Every field in order (position, quaternion, scale, opacity, colour, albedo, metallic,
    /// roughness) with its name.
    pub fn fields(&self) -> [(&'static str, &Var); 8] {
        [
            ("positions", &self.positions),
            ("quaternions", &self.quaternions),
            ("scales", &self.scales),
            ("opacity", &self.opacity),
            ("color", &self.color),
            ("albedo", &self.albedo),
            ("metallic", &self.metallic),
            ("roughness", &self.roughness),
        ]
    }
}

/// The LGAA Switcher (docs/architecture.md §3) at one aligned block: `Y'_g = Y_g + ZC(Y_a)`,
/// `Y'_a = Y_a + ZC(Y_g)`, with zero-initialised 1×1 convs (the identity at initialisation).
#[derive(Clone, Debug)]
pub struct Switcher {
    /// `ZC` applied to the appearance features, added to the geometry stream.
    pub to_geometry: Conv2d,
    /// `ZC` applied to the geometry features, added to the appearance stream.
    pub to_appearance: Conv2d,
}

impl Switcher {
    /// Trainable, zero-initialised when the source does not hold them.
    pub fn new(vb: &VarBuilder, geometry_ch: usize, appearance_ch: usize) -> Result<Switcher> {
        let vb = vb.trainable().init_missing();
        Ok(Switcher {
            to_geometry: Conv2d::with_init(
                &vb.pp("to_geometry"),
                appearance_ch,
                geometry_ch,
                1,
                1,
                0,
                Init::ZEROS,
            )?,
            to_appearance: Conv2d::with_init(
                &vb.pp("to_appearance"),
                geometry_ch,
                appearance_ch,
                1,
                1,
                0,
                Init::ZEROS,
            )?,
        })
    }

    /// `(Y_g, Y_a) → (Y'_g, Y'_a)`; both from the same inputs (the exchange is simultaneous).
    pub fn forward(&self, geometry: &Var, appearance: &Var) -> Result<(Var, Var)> {
        let g = geometry.add(&self.to_geometry.forward(appearance)?)?;
        let a = appearance.add(&self.to_appearance.forward(geometry)?)?;
        Ok((g, a))
    }
}

/// The LGAA Decoder (docs/architecture.md §4): the SD VAE decoder "tamed" — a trainable 1×1 `proj` from
/// the UNet features to the decoder's latent width, a trainable `conv_in`, the frozen trunk
/// (mid block, up levels, `norm_out`; shared with the VAE decoder) and a trainable 3×3 `head`
/// in place of `conv_out`. `post_quant_conv` is skipped: `proj` already is a learnt 1×1 map.
/// The new layers start from PyTorch's default init (not from the pretrained `conv_in` /
/// repeated `conv_out` weights).
#[derive(Clone, Debug)]
pub struct GaussianDecoder {
    pub proj: Conv2d,
    pub conv_in: Conv2d,
    /// Frozen; only [`VaeDecoder::trunk`] is run.
    pub trunk: VaeDecoder,
    pub head: Conv2d,
    /// Run the trunk under gradient checkpointing ([`VaeDecoder::trunk`]; the
    /// model's `recompute`): the full-resolution activations are recomputed during backward.
    pub recompute: bool,
}

impl GaussianDecoder {
    /// `vb`: where the trainable layers live (`lgaa.decoder_geometry`); `trunk`: the frozen VAE decoder.
    pub fn new(
        vb: &VarBuilder,
        trunk: &VaeDecoder,
        in_channels: usize,
        out_channels: usize,
    ) -> Result<GaussianDecoder> {
        let vb = vb.trainable().init_missing();
        let z = trunk.config.z_channels;
        let (cin, cout) = trunk.trunk_channels();
        Ok(GaussianDecoder {
            proj: Conv2d::new(&vb.pp("proj"), in_channels, z, 1, 1, 0)?,
            conv_in: Conv2d::new(&vb.pp("conv_in"), z, cin, 3, 1, 1)?,
            trunk: trunk.clone(),
            head: Conv2d::new(&vb.pp("head"), cout, out_channels, 3, 1, 1)?,
            recompute: false,
        })
    }

    /// `[N, in_channels, h, w] → [N, out_channels, h·f, w·f]` (raw, before the activations).
    pub fn forward(&self, x: &Var) -> Result<Var> {
        let h = self.conv_in.forward(&self.proj.forward(x)?)?;
        self.head.forward(&self.trunk.trunk(&h, self.recompute)?)
    }
}

/// The "w/o Decoder" ablation: `stages` 3×3 convs `C_i → 4·C_{i+1}` each followed by
/// PixelShuffle(2) and SiLU (widths halve, at least 16), then a 3×3 `head` to the splat channels:
/// `[N, in, h, w] → [N, out, h·2^stages, w·2^stages]`. Trainable, PyTorch default init; names
/// `stages.{i}`, `head`.
#[derive(Clone, Debug)]
pub struct PixelShuffleDecoder {
    pub stages: Vec<Conv2d>,
    pub head: Conv2d,
}

impl PixelShuffleDecoder {
    /// `factor`: the spatial up-sampling, a power of two (the VAE's f).
    pub fn new(
        vb: &VarBuilder,
        in_channels: usize,
        out_channels: usize,
        factor: usize,
    ) -> Result<PixelShuffleDecoder> {
        if !factor.is_power_of_two() {
            return Err(Error::arg(
                "PixelShuffleDecoder",
                format!("up-sampling factor {factor} is not a power of two"),
            ));
        }
        let vb = vb.trainable().init_missing();
        let mut c = in_channels;
        let mut stages = vec![];
        for i in 0..factor.trailing_zeros() as usize {
            let next = (c / 2).max(16);
            stages.push(Conv2d::new(&vb.pp("stages").pp(i), c, 4 * next, 3, 1, 1)?);
            c = next;
        }
        Ok(PixelShuffleDecoder {
            stages,
            head: Conv2d::new(&vb.pp("head"), c, out_channels, 3, 1, 1)?,
        })
    }

    /// `[N, in_channels, h, w] → [N, out_channels, h·f, w·f]` (raw, before the activations).
    pub fn forward(&self, x: &Var) -> Result<Var> {
        let mut h = x.clone();
        for s in &self.stages {
            h = pixel_shuffle(&s.forward(&h)?, 2)?.silu()?;
        }
        self.head.forward(&h)
    }
}

/// The decoder of one branch: the LGAA Gaussian decoder or the PixelShuffle ablation.
#[derive(Clone, Debug)]
pub enum SplatDecoder {
    Gaussian(Box<GaussianDecoder>),
    PixelShuffle(PixelShuffleDecoder),
}

impl SplatDecoder {
    /// `[N, in_channels, h, w] → [N, out_channels, h·f, w·f]` (raw).
    pub fn forward(&self, x: &Var) -> Result<Var> {
        match self {
            SplatDecoder::Gaussian(d) => d.forward(x),
            SplatDecoder::PixelShuffle(d) => d.forward(x),
        }
    }

    /// The last conv (its output channels are the splat channels of the branch).
    pub fn head(&self) -> &Conv2d {
        match self {
            SplatDecoder::Gaussian(d) => &d.head,
            SplatDecoder::PixelShuffle(d) => &d.head,
        }
    }
}

/// The intermediate features of one pass (for tests and inspection), each in its prior's batch
/// layout (module docs, step 3): the geometry side `B·F` frames (F = V, or V + 1 with
/// ImageDream's reference frame last), the appearance side `B·V·T` images (IDArb's domains
/// innermost; T = 1 for an MVDream-shaped prior).
#[derive(Clone, Debug)]
pub struct LgaaFeatures {
    pub geometry_prior: UNetOutput,
    pub appearance_prior: Option<UNetOutput>,
    /// The wrapped (and switched) geometry stream: middle block, then every output block.
    pub geometry: Vec<Var>,
    pub appearance: Option<Vec<Var>>,
    /// Objects in the batch.
    pub batch: usize,
}

/// The geometry prior's inputs for one pass ([`LgaaModel::geometry_inputs`]).
#[derive(Clone, Debug)]
pub struct GeometryInputs {
    /// `[B·F, z, h, w]` (ImageDream: the reference latent as each object's last frame).
    pub x: Tensor,
    /// `[B·F, 16]` (ImageDream: zero for the reference frame).
    pub cameras: Tensor,
    /// `[B·F, L (+ image tokens), context_dim]`: the object's text context for every frame,
    /// ImageDream's image tokens appended.
    pub context: Tensor,
    /// Frames per object, `F`.
    pub frames: usize,
}

#[derive(Clone, Debug)]
pub struct LgaaModel {
    pub config: LgaaConfig,
    pub schedule: NoiseSchedule,
    pub encoder: VaeEncoder,
    pub geometry_prior: UNet,
    pub appearance_prior: Option<UNet>,
    pub geometry_wrapper: Wrapper,
    pub appearance_wrapper: Option<Wrapper>,
    /// One per aligned block (empty without the switcher).
    pub switchers: Vec<Switcher>,
    pub geometry_decoder: SplatDecoder,
    pub appearance_decoder: Option<SplatDecoder>,
    trainable: Vec<(String, Var)>,
}

fn at(vb: &VarBuilder, dotted: &str) -> VarBuilder {
    dotted.split('.').fold(vb.clone(), |v, p| v.pp(p))
}

/// `[B, …] → [B·k, …]`: every row repeated `k` times, consecutively.
pub fn repeat_rows(t: &Tensor, k: usize) -> Result<Tensor> {
    let s = t.shape().to_vec();
    let mut one = vec![s[0], 1];
    one.extend_from_slice(&s[1..]);
    let mut wide = one.clone();
    wide[1] = k;
    let mut out = s.clone();
    out[0] *= k;
    t.reshape(&one)?
        .broadcast_to(&wide)?
        .contiguous()?
        .reshape(&out)
}

/// `[R, …] → [n·R, …]`: the whole block of rows repeated `n` times (rows innermost).
pub fn tile_rows(t: &Tensor, n: usize) -> Result<Tensor> {
    let s = t.shape().to_vec();
    let mut one = vec![1];
    one.extend_from_slice(&s);
    let mut wide = one.clone();
    wide[0] = n;
    let mut out = s.clone();
    out[0] *= n;
    t.reshape(&one)?
        .broadcast_to(&wide)?
        .contiguous()?
        .reshape(&out)
}

impl LgaaModel {
    /// Builds the priors (frozen), the VAE encoder (frozen) and the trainable adapter from
    /// `store` ([`ParamStore::random`] for tiny, [`ParamStore::meta`] to count parameters).
    pub fn new(cfg: &LgaaConfig, store: &ParamStore) -> Result<LgaaModel> {
        cfg.validate()?;
        let root = store.root();
        let frozen = root.frozen();
        let adapter = root.pp(ADAPTER_PREFIX).trainable().init_missing();
        let vae_vb = at(&frozen, VAE_PREFIX);
        let encoder = VaeEncoder::new(&cfg.vae, &vae_vb)?;
        // The "w/o Decoder" ablation does not use (nor need) the VAE decoder.
        let vae_decoder = match cfg.decoder {
            DecoderMode::Gaussian => Some(VaeDecoder::new(&cfg.vae, &vae_vb)?),
            DecoderMode::PixelShuffle => None,
        };
        let geometry_prior = UNet::new(&cfg.prior, &at(&frozen, GEOMETRY_PRIOR_PREFIX))?;
        let appearance_prior = cfg
            .appearance_prior
            .then(|| UNet::new(&cfg.appearance, &at(&frozen, APPEARANCE_PRIOR_PREFIX)))
            .transpose()?;

        let wrap = |prior: &UNet, name: &str, prior_prefix: &str| -> Result<Wrapper> {
            let vb = adapter.pp(name);
            let mut w = match cfg.wrapper {
                WrapperMode::ZeroConv => Wrapper::new(prior, &vb)?,
                WrapperMode::Cloned => Wrapper::cloned(prior, &vb, prior_prefix)?,
            };
            w.recompute = cfg.recompute;
            Ok(w)
        };
        let geometry_wrapper = wrap(&geometry_prior, "wrapper_geometry", GEOMETRY_PRIOR_PREFIX)?;
        let appearance_wrapper = appearance_prior
            .as_ref()
            .map(|p| wrap(p, "wrapper_appearance", APPEARANCE_PRIOR_PREFIX))
            .transpose()?;
        // Stream widths of the aligned blocks: the middle block, then every output block.
        let widths: Vec<usize> = std::iter::once(&geometry_wrapper.middle_block)
            .chain(&geometry_wrapper.output_blocks)
            .map(|b| b.out_channels)
            .collect();
        // IDArb's domains are stacked into channels per view (module docs, batch alignment).
        let domains = cfg.appearance_domains();
        let switchers = if cfg.switcher {
            widths
                .iter()
                .enumerate()
                .map(|(k, &c)| Switcher::new(&adapter.pp("switcher").pp(k), c, domains * c))
                .collect::<Result<Vec<_>>>()?
        } else {
            vec![]
        };
        let last = *widths
            .last()
            .ok_or_else(|| Error::arg("LgaaModel", "the prior has no output blocks"))?;
        let geometry_channels = if cfg.appearance_prior {
            GEOMETRY_CHANNELS
        } else {
            SPLAT_CHANNELS
        };
        let factor = 1usize << (cfg.vae.ch_mult.len() - 1);
        let decoder = |name: &str, input: usize, out: usize| -> Result<SplatDecoder> {
            let vb = adapter.pp(name);
            Ok(match &vae_decoder {
                Some(trunk) => {
                    let mut d = GaussianDecoder::new(&vb, trunk, input, out)?;
                    d.recompute = cfg.recompute;
                    SplatDecoder::Gaussian(Box::new(d))
                }
                None => {
                    SplatDecoder::PixelShuffle(PixelShuffleDecoder::new(&vb, input, out, factor)?)
                }
            })
        };
        let geometry_decoder = decoder("decoder_geometry", last, geometry_channels)?;
        let appearance_decoder = cfg
            .appearance_prior
            .then(|| decoder("decoder_appearance", domains * last, MATERIAL_CHANNELS))
            .transpose()?;
        let prefix = format!("{ADAPTER_PREFIX}.");
        let trainable = store
            .trainable()?
            .into_iter()
            .filter(|(n, _)| n.starts_with(&prefix))
            .collect();
        Ok(LgaaModel {
            config: cfg.clone(),
            schedule: NoiseSchedule::default(),
            encoder,
            geometry_prior,
            appearance_prior,
            geometry_wrapper,
            appearance_wrapper,
            switchers,
            geometry_decoder,
            appearance_decoder,
            trainable,
        })
    }

    /// The trainable parameters with their names (zero convs of the Wrappers and the Switcher,
    /// the decoders' `proj`/`conv_in`/`head`), in declaration order.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.trainable.clone()
    }

    /// Step 1 of the module docs: the input views `[B, V, 3, H, W]` in [0, 1] encoded by the
    /// frozen VAE: the clean latents `z_0 [B·V, z, h, w]`.
    pub fn clean_latents(&self, images: &Tensor) -> Result<Tensor> {
        let (v, s) = (self.config.num_views, self.config.image_size);
        let b = match images.shape() {
            &[b, vv, 3, h, w] if vv == v && h == s && w == s => b,
            sh => {
                return Err(Error::shape(
                    "LgaaModel::forward",
                    format!("images {sh:?}: expected [B, {v}, 3, {s}, {s}]"),
                ))
            }
        };
        self.encode_images(&images.reshape(&[b * v, 3, s, s])?)
    }

    /// Any images `[N, 3, H, W]` in [0, 1] → their clean latents `[N, z, h, w]` (ImageDream's
    /// reference image at inference).
    pub fn encode_images(&self, images: &Tensor) -> Result<Tensor> {
        let x = images.affine(2.0, -1.0)?;
        Ok(no_grad(|| self.encoder.encode_latents(&Var::constant(x)))?.into_value())
    }

    /// Steps 1–2 of the module docs: the input views `[B, V, 3, H, W]` in [0, 1] encoded by the
    /// frozen VAE and noised to `t` with `ε = randn(noise_seed)`: `x_t [B·V, z, h, w]`, the
    /// latent [`LgaaModel::features_from_latent`] takes.
    pub fn noisy_latents(&self, images: &Tensor, t: usize, noise_seed: u64) -> Result<Tensor> {
        let latents = self.clean_latents(images)?;
        self.noised(&latents, t, noise_seed)
    }

    fn noised(&self, latents: &Tensor, t: usize, noise_seed: u64) -> Result<Tensor> {
        let eps = NoiseSchedule::noise(
            noise_seed,
            latents.shape(),
            latents.dtype(),
            latents.device(),
        )?;
        self.schedule.add_noise(latents, &eps, t)
    }

    /// Clean latents `[B·V, z, h, w]` noised per object: object `j` to `timesteps[j]` with
    /// `ε_j = randn(noise_seeds[j])` of shape `[V, z, h, w]` (so a batch's objects are noised as
    /// they would be alone).
    fn noised_per_object(
        &self,
        latents: &Tensor,
        timesteps: &[usize],
        noise_seeds: &[u64],
    ) -> Result<Tensor> {
        let b = timesteps.len();
        let n = latents.shape().first().copied().unwrap_or(0);
        if b == 0 || noise_seeds.len() != b || n % b != 0 {
            return Err(Error::shape(
                "LgaaModel::forward_batch",
                format!(
                    "{} timesteps and {} noise seeds for latents {:?}: expected one of each per object",
                    b,
                    noise_seeds.len(),
                    latents.shape()
                ),
            ));
        }
        let per = n / b;
        let objects = (0..b)
            .map(|j| {
                self.noised(
                    &latents.narrow(0, j * per, per)?,
                    timesteps[j],
                    noise_seeds[j],
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&objects.iter().collect::<Vec<_>>(), 0)
    }

    /// Steps 1–4 of the module docs: encode, noise, frozen priors, wrapped and switched streams.
    /// `cond`: a text context `&Tensor` or a [`Conditioning`]; its `clean_latents` are set from
    /// the encoding (and ImageDream's reference latent, when not given, is the first view's).
    pub fn features(
        &self,
        images: &Tensor,
        cameras: &Tensor,
        t: usize,
        noise_seed: u64,
        cond: impl Into<Conditioning>,
    ) -> Result<LgaaFeatures> {
        let mut cond = cond.into();
        let z0 = self.clean_latents(images)?;
        let xt = self.noised(&z0, t, noise_seed)?;
        cond.clean_latents = Some(z0);
        self.features_from_latent(&xt, cameras, t, &cond)
    }

    /// [`LgaaModel::features`] with a timestep and a noise seed per object (`timesteps.len()` and
    /// `noise_seeds.len()` equal `B`): object `j` is noised to `timesteps[j]` with
    /// `ε_j = randn(noise_seeds[j])` of its own `[V, z, h, w]`, and its frames get `timesteps[j]`
    /// in the priors. Each object's features are those of a batch of one with its own `t` and seed.
    pub fn features_batch(
        &self,
        images: &Tensor,
        cameras: &Tensor,
        timesteps: &[usize],
        noise_seeds: &[u64],
        cond: impl Into<Conditioning>,
    ) -> Result<LgaaFeatures> {
        let mut cond = cond.into();
        let z0 = self.clean_latents(images)?;
        let xt = self.noised_per_object(&z0, timesteps, noise_seeds)?;
        cond.clean_latents = Some(z0);
        self.features_at(&xt, cameras, timesteps, &cond)
    }

    /// The geometry prior's inputs for noisy view latents `x_t [B·V, z, h, w]`, cameras
    /// `[B, V, 16]` and `cond` (module docs, step 3): for MVDream the views themselves; for
    /// ImageDream each object's reference frame appended (clean latent, zero camera) and the
    /// image tokens of `cond.image_features` appended to the context.
    pub fn geometry_inputs(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        cond: &Conditioning,
    ) -> Result<GeometryInputs> {
        let cfg = &self.config;
        let (v, h) = (cfg.num_views, cfg.latent_size());
        let z = cfg.prior.in_channels;
        let context = &cond.context;
        let b = context.shape().first().copied().unwrap_or(0);
        if x_t.shape() != [b * v, z, h, h]
            || cameras.shape() != [b, v, 16]
            || context.rank() != 3
            || context.shape()[2] != cfg.prior.context_dim
        {
            return Err(Error::shape(
                "LgaaModel::forward",
                format!(
                    "latents {:?} (expected [B·{v}, {z}, {h}, {h}]), cameras {:?} (expected [B, {v}, 16]), context {:?} (expected [B, L, {}])",
                    x_t.shape(),
                    cameras.shape(),
                    context.shape(),
                    cfg.prior.context_dim
                ),
            ));
        }
        match cfg.geometry_kind {
            GeometryPrior::MvDream => Ok(GeometryInputs {
                x: x_t.clone(),
                cameras: cameras.reshape(&[b * v, 16])?,
                context: repeat_rows(context, v)?,
                frames: v,
            }),
            GeometryPrior::ImageDream => {
                let features = cond.image_features.as_ref().ok_or_else(|| {
                    Error::arg(
                        "LgaaModel",
                        "an ImageDream geometry prior needs the reference image's CLIP features (Conditioning::image_features)",
                    )
                })?;
                if features.rank() != 3 || features.shape()[0] != b {
                    return Err(Error::shape(
                        "LgaaModel",
                        format!(
                            "image features {:?}: expected [{b}, L, E], one row per object",
                            features.shape()
                        ),
                    ));
                }
                let reference = match (&cond.reference_latent, &cond.clean_latents) {
                    (Some(r), _) => r.clone(),
                    // In training the reference image is the first input view.
                    (None, Some(c)) if c.shape() == x_t.shape() => c
                        .reshape(&[b, v, z, h, h])?
                        .narrow(1, 0, 1)?
                        .reshape(&[b, z, h, h])?,
                    _ => return Err(Error::arg(
                        "LgaaModel",
                        "an ImageDream geometry prior needs the reference image's latent (Conditioning::reference_latent, or clean_latents whose first view is the reference)",
                    )),
                };
                let (x, cams) =
                    imagedream_frames(&x_t.reshape(&[b, v, z, h, h])?, &reference, cameras)?;
                let tokens = no_grad(|| {
                    self.geometry_prior
                        .image_tokens(&Var::constant(features.clone()))
                })?
                .into_value();
                let ctx = Tensor::cat(&[context, &tokens.to_dtype(context.dtype())?], 1)?;
                Ok(GeometryInputs {
                    x,
                    cameras: cams,
                    context: repeat_rows(&ctx, v + 1)?,
                    frames: v + 1,
                })
            }
        }
    }

    /// IDArb's inputs for `x_t [B·V, z, h, w]` (module docs, step 3): `x [B·V·T, 2z, h, w]`,
    /// context `[B·V·T, L, context_dim]` and poses `[B, V, pose_dim]`.
    fn idarb_inputs(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        cond: &Conditioning,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let a = &self.config.appearance;
        let (v, b) = (self.config.num_views, cameras.shape()[0]);
        let d = a
            .domains
            .as_ref()
            .ok_or_else(|| Error::arg("LgaaModel", "the IDArb appearance prior has no domains"))?;
        let (nt, n) = (d.num_domains, x_t.shape()[0]);
        let clean = cond.clean_latents.as_ref().ok_or_else(|| {
            Error::arg(
                "LgaaModel",
                "an IDArb appearance prior needs the input views' clean latents as its condition channels (Conditioning::clean_latents)",
            )
        })?;
        if clean.shape() != x_t.shape() {
            return Err(Error::shape(
                "LgaaModel",
                format!(
                    "clean latents {:?}: expected the noisy latents' shape {:?}",
                    clean.shape(),
                    x_t.shape()
                ),
            ));
        }
        let x = repeat_rows(&Tensor::cat(&[x_t, clean], 1)?, nt)?;
        let dctx = match &cond.domain_context {
            Some(c) => {
                if c.rank() != 3 || c.shape()[0] != nt || c.shape()[2] != a.context_dim {
                    return Err(Error::shape(
                        "LgaaModel",
                        format!(
                            "domain context {:?}: expected [{nt}, L, {}] (one per IDArb domain)",
                            c.shape(),
                            a.context_dim
                        ),
                    ));
                }
                c.to_dtype(x_t.dtype())?
            }
            None => Tensor::zeros(&[nt, 1, a.context_dim], x_t.dtype(), x_t.device())?,
        };
        let ctx = tile_rows(&dctx, n)?;
        let poses = match &cond.poses {
            Some(p) => {
                if p.shape() != [b, v, d.pose_dim] {
                    return Err(Error::shape(
                        "LgaaModel",
                        format!("poses {:?}: expected [{b}, {v}, {}]", p.shape(), d.pose_dim),
                    ));
                }
                p.to_dtype(x_t.dtype())?
            }
            None => {
                if d.pose_dim != 4 {
                    return Err(Error::arg(
                        "LgaaModel",
                        format!(
                            "IDArb poses of {} components cannot be derived from the cameras (4-DoF CaPE): give Conditioning::poses",
                            d.pose_dim
                        ),
                    ));
                }
                let m = cameras.to_vec_f64()?;
                let p: Vec<f64> = m
                    .chunks_exact(16)
                    .flat_map(|c| idarb_pose([c[3], c[7], c[11]]))
                    .collect();
                Tensor::from_vec(p, &[b, v, 4])?
                    .to_dtype(x_t.dtype())?
                    .to_device(x_t.device())?
            }
        };
        Ok((x, ctx, poses))
    }

    /// Steps 3–4 of the module docs on a given noisy latent: `x_t [B·V, z, h, w]` (the views of
    /// one object consecutive; e.g. a DDIM sample at timestep `t`, as LGAA is applied at
    /// inference), cameras `[B, V, 16]`, `cond` with context `[B, L, context_dim]` and what the
    /// priors need besides (IDArb: `clean_latents`; ImageDream: `image_features`).
    pub fn features_from_latent(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        t: usize,
        cond: impl Into<Conditioning>,
    ) -> Result<LgaaFeatures> {
        self.features_at(x_t, cameras, &[t], &cond.into())
    }

    /// [`LgaaModel::features_from_latent`] with one timestep for all objects (`[t]`) or one per
    /// object (`B` of them, each object's frames consecutive in every prior's batch).
    fn features_at(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        timesteps: &[usize],
        cond: &Conditioning,
    ) -> Result<LgaaFeatures> {
        let cfg = &self.config;
        let v = cfg.num_views;
        let gi = self.geometry_inputs(x_t, cameras, cond)?;
        let b = cameras.shape()[0];
        if timesteps.len() != 1 && timesteps.len() != b {
            return Err(Error::shape(
                "LgaaModel::forward",
                format!(
                    "{} timesteps for {b} objects: expected one, or one per object",
                    timesteps.len()
                ),
            ));
        }
        // Host-side: the sinusoidal embedding is computed on the host from these and uploaded.
        // `n` frames of `b` objects, each object's consecutive.
        let full = |n: usize| {
            let per = n / b.max(1);
            let t: Vec<f64> = (0..n)
                .map(|i| timesteps[(i / per.max(1)).min(timesteps.len() - 1)] as f64)
                .collect();
            Tensor::from_vec(t, &[n])?.to_dtype(x_t.dtype())
        };
        let gctx = Var::constant(gi.context.clone());
        let geometry_prior = no_grad(|| {
            self.geometry_prior.forward(
                &Var::constant(gi.x.clone()),
                &full(b * gi.frames)?,
                Some(&gctx),
                Some(&Var::constant(gi.cameras.clone())),
                gi.frames,
            )
        })?;
        lgaa_tensor::memory::trace("after the geometry prior");
        // The appearance prior's context and poses, as its wrapped blocks need them too.
        let (appearance_prior, actx, pose) = match &self.appearance_prior {
            None => (None, None, None),
            Some(ap) => match cfg.appearance_kind {
                AppearancePrior::MvDream => {
                    let ctx = Var::constant(repeat_rows(&cond.context, v)?);
                    let out = no_grad(|| {
                        ap.forward(
                            &Var::constant(x_t.clone()),
                            &full(b * v)?,
                            Some(&ctx),
                            Some(&Var::constant(cameras.reshape(&[b * v, 16])?)),
                            v,
                        )
                    })?;
                    (Some(out), Some(ctx), None)
                }
                AppearancePrior::IdArb => {
                    let (x, ctx, pose) = self.idarb_inputs(x_t, cameras, cond)?;
                    let ctx = Var::constant(ctx);
                    let out = no_grad(|| {
                        ap.forward_with_pose(
                            &Var::constant(x.clone()),
                            &full(x.shape()[0])?,
                            Some(&ctx),
                            None,
                            v,
                            Some(&pose),
                        )
                    })?;
                    (Some(out), Some(ctx), Some(pose))
                }
            },
        };

        lgaa_tensor::memory::trace("after the appearance prior");
        let wg = &self.geometry_wrapper;
        let mut hg = Wrapper::stream_input(&geometry_prior)?.clone();
        let mut ha = appearance_prior
            .as_ref()
            .map(|p| Wrapper::stream_input(p).cloned())
            .transpose()?;
        let (mut geometry, mut appearance) = (vec![], appearance_prior.as_ref().map(|_| vec![]));
        for k in 0..wg.num_blocks() {
            hg = wg.step(k, &hg, &geometry_prior, Some(&gctx), gi.frames)?;
            if let (Some(wa), Some(pa), Some(h)) =
                (&self.appearance_wrapper, &appearance_prior, ha.as_mut())
            {
                *h = wa.step_with_pose(k, h, pa, actx.as_ref(), v, pose.as_ref())?;
                if let Some(sw) = self.switchers.get(k) {
                    let (g2, a2) =
                        sw.forward(&self.view_frames(&hg, b)?, &self.stack_domains(h)?)?;
                    hg = self.replace_view_frames(&hg, &g2, b)?;
                    *h = a2.reshape(h.shape())?;
                }
            }
            geometry.push(hg.clone());
            if let (Some(list), Some(h)) = (appearance.as_mut(), ha.as_ref()) {
                list.push(h.clone());
            }
        }
        lgaa_tensor::memory::trace("after the wrapped blocks");
        Ok(LgaaFeatures {
            geometry_prior,
            appearance_prior,
            geometry,
            appearance,
            batch: b,
        })
    }

    /// A geometry-stream map `[B·F, C, h, w]` → its input-view frames `[B·V, C, h, w]` (ImageDream's
    /// reference frames dropped; the identity for MVDream).
    pub fn view_frames(&self, x: &Var, b: usize) -> Result<Var> {
        let (v, f) = (self.config.num_views, self.config.geometry_frames());
        if f == v {
            return Ok(x.clone());
        }
        let s = x.shape().to_vec();
        if s.len() != 4 || s[0] != b * f {
            return Err(Error::shape(
                "LgaaModel::view_frames",
                format!("{s:?}: expected [{b}·{f}, C, h, w]"),
            ));
        }
        x.reshape(&[b, f, s[1], s[2], s[3]])?
            .narrow(1, 0, v)?
            .reshape(&[b * v, s[1], s[2], s[3]])
    }

    /// The geometry stream `x [B·F, C, h, w]` with its input-view frames replaced by `views
    /// [B·V, C, h, w]` (ImageDream's reference frames kept).
    fn replace_view_frames(&self, x: &Var, views: &Var, b: usize) -> Result<Var> {
        let (v, f) = (self.config.num_views, self.config.geometry_frames());
        if f == v {
            return Ok(views.clone());
        }
        let s = x.shape().to_vec();
        let x5 = x.reshape(&[b, f, s[1], s[2], s[3]])?;
        let reference = x5.narrow(1, v, f - v)?;
        Var::cat(&[&views.reshape(&[b, v, s[1], s[2], s[3]])?, &reference], 1)?.reshape(&s)
    }

    /// An appearance-stream map `[B·V·T, C, h, w]` → `[B·V, T·C, h, w]` (IDArb's domains stacked
    /// into channels, domain-major; a free reshape).
    pub fn stack_domains(&self, x: &Var) -> Result<Var> {
        let t = self.config.appearance_domains();
        let s = x.shape().to_vec();
        if s.len() != 4 || !s[0].is_multiple_of(t) {
            return Err(Error::shape(
                "LgaaModel::stack_domains",
                format!("{s:?}: expected [B·V·{t}, C, h, w]"),
            ));
        }
        x.reshape(&[s[0] / t, t * s[1], s[2], s[3]])
    }

    /// images `[B, V, 3, H, W]` in [0, 1] (the `V = num_views` input views); cameras `[B, V, 16]`
    /// camera-to-world (row-major 4×4, OpenGL camera, z-up world, translation normalised —
    /// docs/facts.md §1); `t` in 0..1000; `noise_seed` names the noise added at `t`; `cond` a text context
    /// `[B, L, context_dim]` (zeros allowed) or a [`Conditioning`]. Returns
    /// `N = V · image_size²` splats per object.
    pub fn forward(
        &self,
        images: &Tensor,
        cameras: &Tensor,
        t: usize,
        noise_seed: u64,
        cond: impl Into<Conditioning>,
    ) -> Result<Splats> {
        let f = self.features(images, cameras, t, noise_seed, cond)?;
        self.decode_splats(&f, f.batch)
    }

    /// [`LgaaModel::forward`] with a timestep and a noise seed per object
    /// ([`LgaaModel::features_batch`]): a training batch whose objects are noised independently.
    pub fn forward_batch(
        &self,
        images: &Tensor,
        cameras: &Tensor,
        timesteps: &[usize],
        noise_seeds: &[u64],
        cond: impl Into<Conditioning>,
    ) -> Result<Splats> {
        let f = self.features_batch(images, cameras, timesteps, noise_seeds, cond)?;
        self.decode_splats(&f, f.batch)
    }

    /// The splats of a given noisy latent `x_t [B·V, z, h, w]` at timestep `t` (inference: the
    /// DDIM sample at the step nearest t = 150, docs/architecture.md §7); cameras and `cond` as
    /// [`LgaaModel::features_from_latent`].
    pub fn forward_from_latent(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        t: usize,
        cond: impl Into<Conditioning>,
    ) -> Result<Splats> {
        let f = self.features_from_latent(x_t, cameras, t, cond)?;
        self.decode_splats(&f, f.batch)
    }

    /// Step 5 of the module docs: the final wrapped streams of `f` (for `b` objects), aligned per
    /// input view (module docs, batch alignment), through the Gaussian decoders and the splat
    /// activations.
    pub fn decode_splats(&self, f: &LgaaFeatures, b: usize) -> Result<Splats> {
        let last = |s: &[Var]| {
            s.last()
                .cloned()
                .ok_or_else(|| Error::arg("LgaaModel", "empty stream"))
        };
        let g = self.view_frames(&last(&f.geometry)?, b)?;
        let raw_g = self.to_splat_layout(&self.geometry_decoder.forward(&g)?, b)?;
        lgaa_tensor::memory::trace("after the geometry decoder");
        match (&self.appearance_decoder, &f.appearance) {
            (Some(dec), Some(a)) => {
                let a = self.stack_domains(&last(a)?)?;
                let raw_a = self.to_splat_layout(&dec.forward(&a)?, b)?;
                Splats::from_raw(&raw_g, &raw_a)
            }
            _ => Splats::from_raw(
                &raw_g.narrow(2, 0, GEOMETRY_CHANNELS)?,
                &raw_g.narrow(2, GEOMETRY_CHANNELS, MATERIAL_CHANNELS)?,
            ),
        }
    }

    /// `[B·V, C, H, W] → [B, V·H·W, C]`.
    fn to_splat_layout(&self, x: &Var, b: usize) -> Result<Var> {
        let (n, c, h, w) = match x.shape() {
            &[n, c, h, w] => (n, c, h, w),
            s => return Err(Error::shape("LgaaModel", format!("decoder output {s:?}"))),
        };
        let v = n / b.max(1);
        x.reshape(&[b, v, c, h * w])?
            .permute(&[0, 1, 3, 2])?
            .contiguous()?
            .reshape(&[b, v * h * w, c])
    }
}
