//! The LGAA model (ARCHITECTURE §1–4): frozen priors → Wrapper → Switcher → GaussianDecoder →
//! per-pixel 2DGS splats.
//!
//! One forward pass, for `B` objects of `V` input views each (batch layout `B·V`, the views of one
//! object consecutive, as the MV UNet expects):
//!
//! 1. the frozen SD VAE encoder turns the views (in [0, 1], mapped to [−1, 1]) into latents
//!    `0.18215 · mean` (under `no_grad`);
//! 2. the latents are noised to timestep `t` with counter-based noise `ε = randn(noise_seed)`
//!    ([`NoiseSchedule::add_noise`], FACTS §4);
//! 3. the frozen priors run under `no_grad`: the geometry prior (MVDream) and, with
//!    `appearance_prior`, an appearance prior of the same shape (IDArb-like) with its own weights.
//!    Both see the same noisy latents, timesteps, cameras and text context: IDArb's 8-channel
//!    input (noisy + clean latent), its domain batching and its rotary camera encoding are not
//!    modelled — the appearance prior here is an SD-2.1-shaped MV UNet with ldm names (convert
//!    a diffusers IDArb checkpoint with [`crate::names`]);
//! 4. each prior's decoder is re-run through its [`Wrapper`]; with `switcher`, after every aligned
//!    block (middle block, then each output block) the two streams exchange features
//!    ([`Switcher`]: `Y'_g = Y_g + ZC(Y_a)`, `Y'_a = Y_a + ZC(Y_g)`);
//! 5. the final wrapped feature map of each branch is decoded by a [`GaussianDecoder`] (the frozen
//!    SD VAE decoder trunk between trainable input layers and a trainable head) into splatter
//!    images, ×f upsampled (f = 8 for SD): the geometry branch gives position, rotation, scale,
//!    opacity and colour (13 channels), the appearance branch albedo, metallic and roughness
//!    (5 channels). Without an appearance prior the geometry decoder's head gives all 18.
//!
//! Splat `n` of object `b` is pixel `(y, x)` of input view `v` with `n = (v·H + y)·W + x`.
//!
//! Ablations (the paper's table), as config fields: without the Switcher (`switcher = false`),
//! without the appearance prior (`appearance_prior = false`), without the Wrapper
//! ([`WrapperMode::Cloned`]: trainable clones of the prior's decoder blocks, no zero convs) and
//! without the Decoder ([`DecoderMode::PixelShuffle`]: PixelShuffle up-sampling stages in place of
//! the tamed VAE decoder).
//!
//! Parameter names: the geometry prior at `model.diffusion_model.*` and the VAE at
//! `first_stage_model.*` (an MVDream ldm checkpoint), the appearance prior at
//! `appearance_prior.model.diffusion_model.*`, the trainable adapter under `lgaa.`:
//! `lgaa.wrapper_geometry.*`, `lgaa.wrapper_appearance.*` ([`Wrapper`] names),
//! `lgaa.switcher.{k}.{to_geometry,to_appearance}`, `lgaa.decoder_{geometry,appearance}.{proj,
//! conv_in, head}`; in the ablations `lgaa.wrapper_*.{middle_block, output_blocks.{i}}.*` (the
//! cloned blocks, prior names) and `lgaa.decoder_*.{stages.{i}, head}` (PixelShuffle).

use crate::layers::{pixel_shuffle, Conv2d};
use crate::params::{Init, ParamStore, VarBuilder};
use crate::schedule::NoiseSchedule;
use crate::unet::{UNet, UNetConfig, UNetOutput};
use crate::vae::{VaeConfig, VaeDecoder, VaeEncoder};
use crate::wrapper::Wrapper;
use lgaa_autodiff::{no_grad, Var};
use lgaa_tensor::{Error, Result, Tensor};

pub const GEOMETRY_PRIOR_PREFIX: &str = "model.diffusion_model";
pub const APPEARANCE_PRIOR_PREFIX: &str = "appearance_prior.model.diffusion_model";
pub const VAE_PREFIX: &str = "first_stage_model";
pub const ADAPTER_PREFIX: &str = "lgaa";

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

#[derive(Clone, Debug, PartialEq)]
pub struct LgaaConfig {
    /// The geometry prior; the appearance prior has the same shape.
    pub prior: UNetConfig,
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
    /// The published setup: MVDream + IDArb-shaped priors, SD VAE, 4 views at 256².
    pub fn paper() -> LgaaConfig {
        LgaaConfig {
            prior: UNetConfig::paper(),
            vae: VaeConfig::paper(),
            num_views: 4,
            image_size: 256,
            switcher: true,
            appearance_prior: true,
            recompute: true,
            wrapper: WrapperMode::ZeroConv,
            decoder: DecoderMode::Gaussian,
        }
    }

    /// CPU-sized: tiny UNets and VAE (f = 2), 4 views at 32².
    pub fn tiny() -> LgaaConfig {
        LgaaConfig {
            prior: UNetConfig::tiny(),
            vae: VaeConfig::tiny(),
            num_views: 4,
            image_size: 32,
            switcher: true,
            appearance_prior: true,
            recompute: false,
            wrapper: WrapperMode::ZeroConv,
            decoder: DecoderMode::Gaussian,
        }
    }

    /// Side of the latents (`image_size / f`).
    pub fn latent_size(&self) -> usize {
        self.image_size >> (self.vae.ch_mult.len().saturating_sub(1))
    }

    /// Splats per object: one per pixel per input view.
    pub fn num_splats(&self) -> usize {
        self.num_views * self.image_size * self.image_size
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
        if self.image_size == 0 || self.image_size % (f * g) != 0 {
            return bad(format!("image_size {} must be a positive multiple of {} (VAE factor {f} × UNet factor {g})", self.image_size, f * g));
        }
        if self.vae.z_channels != self.prior.in_channels {
            return bad(format!(
                "VAE latents have {} channels, the prior takes {}",
                self.vae.z_channels, self.prior.in_channels
            ));
        }
        Ok(())
    }
}

/// 2DGS primitives, `[B, N, ·]` with `N = V · image_size²` (see the module docs for the order).
#[derive(Clone, Debug)]
pub struct Splats {
    /// `0.5·tanh`: inside the object box [−0.5, 0.5]³ (FACTS §5).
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
    /// Applies the activations (FACTS §8 analog) to raw head outputs `[B, N, 13]` (geometry) and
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

/// The LGAA Switcher (ARCHITECTURE §3) at one aligned block: `Y'_g = Y_g + ZC(Y_a)`,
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

/// The LGAA Decoder (ARCHITECTURE §4): the SD VAE decoder "tamed" — a trainable 1×1 `proj` from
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
        })
    }

    /// `[N, in_channels, h, w] → [N, out_channels, h·f, w·f]` (raw, before the activations).
    pub fn forward(&self, x: &Var) -> Result<Var> {
        let h = self.conv_in.forward(&self.proj.forward(x)?)?;
        self.head.forward(&self.trunk.trunk(&h)?)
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

/// The intermediate features of one pass (for tests and inspection).
#[derive(Clone, Debug)]
pub struct LgaaFeatures {
    pub geometry_prior: UNetOutput,
    pub appearance_prior: Option<UNetOutput>,
    /// The wrapped (and switched) geometry stream: middle block, then every output block.
    pub geometry: Vec<Var>,
    pub appearance: Option<Vec<Var>>,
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
            .then(|| UNet::new(&cfg.prior, &at(&frozen, APPEARANCE_PRIOR_PREFIX)))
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
        let switchers = if cfg.switcher {
            widths
                .iter()
                .enumerate()
                .map(|(k, &c)| Switcher::new(&adapter.pp("switcher").pp(k), c, c))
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
        let decoder = |name: &str, out: usize| -> Result<SplatDecoder> {
            let vb = adapter.pp(name);
            Ok(match &vae_decoder {
                Some(trunk) => {
                    SplatDecoder::Gaussian(Box::new(GaussianDecoder::new(&vb, trunk, last, out)?))
                }
                None => {
                    SplatDecoder::PixelShuffle(PixelShuffleDecoder::new(&vb, last, out, factor)?)
                }
            })
        };
        let geometry_decoder = decoder("decoder_geometry", geometry_channels)?;
        let appearance_decoder = cfg
            .appearance_prior
            .then(|| decoder("decoder_appearance", MATERIAL_CHANNELS))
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

    /// Steps 1–2 of the module docs: the input views `[B, V, 3, H, W]` in [0, 1] encoded by the
    /// frozen VAE and noised to `t` with `ε = randn(noise_seed)`: `x_t [B·V, z, h, w]`, the
    /// latent [`LgaaModel::features_from_latent`] takes.
    pub fn noisy_latents(&self, images: &Tensor, t: usize, noise_seed: u64) -> Result<Tensor> {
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
        let x = images.reshape(&[b * v, 3, s, s])?.affine(2.0, -1.0)?;
        let latents = no_grad(|| self.encoder.encode_latents(&Var::constant(x)))?.into_value();
        let eps =
            NoiseSchedule::noise(noise_seed, latents.shape(), images.dtype(), images.device())?;
        self.schedule.add_noise(&latents, &eps, t)
    }

    /// Steps 1–4 of the module docs: encode, noise, frozen priors, wrapped and switched streams
    /// ([`LgaaModel::noisy_latents`] then [`LgaaModel::features_from_latent`]).
    pub fn features(
        &self,
        images: &Tensor,
        cameras: &Tensor,
        t: usize,
        noise_seed: u64,
        context: &Tensor,
    ) -> Result<LgaaFeatures> {
        let xt = self.noisy_latents(images, t, noise_seed)?;
        self.features_from_latent(&xt, cameras, t, context)
    }

    /// Steps 3–4 of the module docs on a given noisy latent: `x_t [B·V, z, h, w]` (the views of
    /// one object consecutive; e.g. a DDIM sample at timestep `t`, as LGAA is applied at
    /// inference), cameras `[B, V, 16]`, context `[B, L, context_dim]`.
    pub fn features_from_latent(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        t: usize,
        context: &Tensor,
    ) -> Result<LgaaFeatures> {
        let cfg = &self.config;
        let (v, h) = (cfg.num_views, cfg.latent_size());
        let z = cfg.prior.in_channels;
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
        let n = b * v;
        let xt = Var::constant(x_t.clone());
        // Host-side: the sinusoidal embedding is computed on the host from these and uploaded.
        let ts = Tensor::full(t as f64, &[n], x_t.dtype(), &lgaa_tensor::Device::Cpu)?;
        let cam = Var::constant(cameras.reshape(&[n, 16])?);
        let (l, cd) = (context.shape()[1], context.shape()[2]);
        // One text embedding per object, repeated for each of its views.
        let ctx = Var::constant(
            context
                .reshape(&[b, 1, l, cd])?
                .broadcast_to(&[b, v, l, cd])?
                .contiguous()?
                .reshape(&[n, l, cd])?,
        );

        let run = |u: &UNet| no_grad(|| u.forward(&xt, &ts, Some(&ctx), Some(&cam), v));
        let geometry_prior = run(&self.geometry_prior)?;
        let appearance_prior = self.appearance_prior.as_ref().map(run).transpose()?;

        let wg = &self.geometry_wrapper;
        let mut hg = Wrapper::stream_input(&geometry_prior)?.clone();
        let mut ha = appearance_prior
            .as_ref()
            .map(|p| Wrapper::stream_input(p).cloned())
            .transpose()?;
        let (mut geometry, mut appearance) = (vec![], appearance_prior.as_ref().map(|_| vec![]));
        for k in 0..wg.num_blocks() {
            hg = wg.step(k, &hg, &geometry_prior, Some(&ctx), v)?;
            if let (Some(wa), Some(pa), Some(h)) =
                (&self.appearance_wrapper, &appearance_prior, ha.as_mut())
            {
                *h = wa.step(k, h, pa, Some(&ctx), v)?;
                if let Some(sw) = self.switchers.get(k) {
                    let (g2, a2) = sw.forward(&hg, h)?;
                    hg = g2;
                    *h = a2;
                }
            }
            geometry.push(hg.clone());
            if let (Some(list), Some(h)) = (appearance.as_mut(), ha.as_ref()) {
                list.push(h.clone());
            }
        }
        Ok(LgaaFeatures {
            geometry_prior,
            appearance_prior,
            geometry,
            appearance,
        })
    }

    /// images `[B, V, 3, H, W]` in [0, 1] (the `V = num_views` input views); cameras `[B, V, 16]`
    /// camera-to-world (row-major 4×4, OpenGL camera, z-up world, translation normalised —
    /// FACTS §1); `t` in 0..1000; `noise_seed` names the noise added at `t`; context
    /// `[B, L, context_dim]` (zeros allowed). Returns `N = V · image_size²` splats per object.
    pub fn forward(
        &self,
        images: &Tensor,
        cameras: &Tensor,
        t: usize,
        noise_seed: u64,
        context: &Tensor,
    ) -> Result<Splats> {
        let xt = self.noisy_latents(images, t, noise_seed)?;
        self.forward_from_latent(&xt, cameras, t, context)
    }

    /// The splats of a given noisy latent `x_t [B·V, z, h, w]` at timestep `t` (inference: the
    /// DDIM sample at the step nearest t = 150, ARCHITECTURE §7); cameras and context as
    /// [`LgaaModel::forward`].
    pub fn forward_from_latent(
        &self,
        x_t: &Tensor,
        cameras: &Tensor,
        t: usize,
        context: &Tensor,
    ) -> Result<Splats> {
        let f = self.features_from_latent(x_t, cameras, t, context)?;
        self.decode_splats(&f, context.shape()[0])
    }

    /// Step 5 of the module docs: the final wrapped streams of `f` (for `b` objects) through the
    /// Gaussian decoders and the splat activations.
    pub fn decode_splats(&self, f: &LgaaFeatures, b: usize) -> Result<Splats> {
        let last = |s: &[Var]| {
            s.last()
                .cloned()
                .ok_or_else(|| Error::arg("LgaaModel", "empty stream"))
        };
        let raw_g =
            self.to_splat_layout(&self.geometry_decoder.forward(&last(&f.geometry)?)?, b)?;
        match (&self.appearance_decoder, &f.appearance) {
            (Some(dec), Some(a)) => {
                let raw_a = self.to_splat_layout(&dec.forward(&last(a)?)?, b)?;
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
