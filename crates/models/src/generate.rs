//! Generation (docs/architecture.md §7): DDIM sampling of the multi-view geometry prior with
//! classifier-free guidance, one LGAA pass on the sampled latent at the step nearest t = 150, and
//! the VAE decode of the final latent into the multi-view images.
//!
//! Conventions:
//! - one object of `V = num_views` views; latents `[V, z, h, w]`, cameras `[1, V, 16]` (the
//!   priors' camera input, docs/facts.md §1), text contexts `[1, L, context_dim]` from a [`TextEncoder`];
//! - the starting noise `x_T = randn(mix(seed))` ([`initial_noise`]); DDIM with the SD-2.1
//!   settings and η = 0 ([`DdimConfig::sd21`]), so a seed fixes the whole run;
//! - guidance `g`: `ε̂ = ε̂(∅) + g·(ε̂(c) − ε̂(∅))` with `∅` the empty prompt's embedding, the
//!   network run once on the doubled batch (unconditional half first, [`guided`]). At `g = 1`
//!   exactly this is `ε̂(c)`, and the unconditional half is not run (as diffusers skips it);
//! - LGAA: t = 150 is not on the 50-step grid (981, 961, …, 1; docs/facts.md §4): LGAA runs once on the
//!   sample `x_t` *at the grid step nearest to* [`GenerateConfig::lgaa_t`] (141 for 50 steps,
//!   ties to the less noisy step, [`Ddim::nearest_step`]) with that step's timestep and the
//!   conditional context — not on `x̂_0` re-noised to exactly 150. Its splats do not feed back
//!   into sampling, which runs on to `x_0`. An IDArb appearance prior's condition latents are
//!   that step's `x̂_0` (the guided prediction of the clean views);
//! - image conditioning (an ImageDream geometry prior, [`generate_with`] with an [`ImagePrompt`]):
//!   the reference frame (the image's clean latent, zero camera) is appended to every object and
//!   its prediction dropped; the image tokens come from the image's CLIP features through the
//!   prior's Resampler. The unconditional half has zero features and a zero reference latent
//!   (as ImageDream's pipeline does), with the empty prompt's text context in both halves;
//! - the multi-view images are `(decode(x_0) + 1) / 2` clamped to [0, 1], `[V, 3, H, W]`.

use crate::ddim::{guided, Ddim, DdimConfig, Prediction};
use crate::lgaa::{Conditioning, GeometryPrior, LgaaModel, Splats};
use crate::vae::VaeDecoder;
use lgaa_autodiff::{no_grad, Var};
use lgaa_tensor::{rng, Error, Result, Tensor};

/// Text conditioning: a prompt → its cross-attention context `[1, L, context_dim]` (for SD-2.x
/// priors: OpenCLIP's penultimate layer over 77 tokens). The empty prompt gives the
/// unconditional context of classifier-free guidance.
pub trait TextEncoder {
    fn encode(&self, prompt: &str) -> Result<Tensor>;
}

impl<F: Fn(&str) -> Result<Tensor>> TextEncoder for F {
    fn encode(&self, prompt: &str) -> Result<Tensor> {
        self(prompt)
    }
}

/// Sampling settings (the paper's: 50 steps, guidance 7.5 for text and 5.0 for an image, LGAA at
/// t = 150).
#[derive(Clone, Debug, PartialEq)]
pub struct GenerateConfig {
    pub steps: usize,
    pub guidance: f64,
    pub seed: u64,
    /// LGAA runs at the inference step whose timestep is nearest to this one.
    pub lgaa_t: usize,
    /// What the geometry prior predicts (`model.prior_prediction`): ε for MVDream and
    /// ImageDream, v for the tiny trained prior set.
    pub prediction: Prediction,
}

impl GenerateConfig {
    /// The paper's text-to-3D settings.
    pub fn text(seed: u64) -> GenerateConfig {
        GenerateConfig {
            steps: 50,
            guidance: 7.5,
            seed,
            lgaa_t: 150,
            prediction: Prediction::Epsilon,
        }
    }

    /// The paper's image-to-3D settings (guidance 5.0).
    pub fn image(seed: u64) -> GenerateConfig {
        GenerateConfig {
            guidance: 5.0,
            ..GenerateConfig::text(seed)
        }
    }
}

/// What one generation produces.
#[derive(Clone, Debug)]
pub struct Generated {
    /// The final latents `x_0`, `[V, z, h, w]`.
    pub latents: Tensor,
    /// The decoded multi-view images `[V, 3, H, W]` in [0, 1].
    pub images: Tensor,
    /// Index (into the sampler's timesteps) and timestep of the step where LGAA ran.
    pub lgaa_step: usize,
    pub lgaa_t: usize,
    /// The sample `x_t` LGAA ran on, `[V, z, h, w]`.
    pub lgaa_latent: Tensor,
    /// LGAA's splats, `[1, N, ·]`.
    pub splats: Splats,
}

/// `x_T` of a run seeded `seed`: standard normal noise of `shape` (f32, CPU).
pub fn initial_noise(seed: u64, shape: &[usize]) -> Result<Tensor> {
    Tensor::randn(
        rng::mix64(seed ^ 0x6e0e_5a3d_71e5_0001),
        0.0,
        1.0,
        shape,
        lgaa_tensor::DType::F32,
        &lgaa_tensor::Device::Cpu,
    )
}

/// What conditions one generation (the encoders' outputs; see [`generate_with`]).
#[derive(Clone, Debug)]
pub struct Prompt {
    /// The prompt's text context `[1, L, context_dim]`.
    pub context: Tensor,
    /// The unconditional text context `[1, L, context_dim]` (the empty prompt's), needed when the
    /// guidance is not 1.
    pub uncond_context: Option<Tensor>,
    /// The image condition of an ImageDream geometry prior.
    pub image: Option<ImagePrompt>,
    /// IDArb's domain contexts `[T, L, context_dim]` ([`crate::lgaa::Conditioning::domain_context`]).
    pub domain_context: Option<Tensor>,
    /// IDArb's CaPE poses `[1, V, pose_dim]` of the cameras' real centres
    /// ([`crate::lgaa::Conditioning::poses`]; `None` derives them from the unit-length camera input).
    pub poses: Option<Tensor>,
}

/// ImageDream's image condition: the reference image's CLIP features and clean latent. The
/// unconditional half of classifier-free guidance uses zeros for both (as ImageDream's pipeline).
#[derive(Clone, Debug)]
pub struct ImagePrompt {
    /// `[1, L_img, E]`: the penultimate CLIP ViT hidden states of the preprocessed image.
    pub features: Tensor,
    /// `[1, z, h, w]`: the VAE latent (`0.18215 · mean`) of the image resized to the views' size.
    pub latent: Tensor,
}

/// The geometry prior's noise prediction for latents `x [n·V, z, h, w]` at `t`, with one context
/// row and one camera row per latent (`n` objects of `V` views, consecutive).
pub fn prior_epsilon(
    model: &LgaaModel,
    x: &Tensor,
    t: usize,
    context: &Tensor,
    cameras: &Tensor,
) -> Result<Tensor> {
    let n = x.shape().first().copied().unwrap_or(0);
    let ts = Tensor::full(t as f64, &[n], x.dtype(), x.device())?;
    let out = no_grad(|| {
        model.geometry_prior.forward(
            &Var::constant(x.clone()),
            &ts,
            Some(&Var::constant(context.clone())),
            Some(&Var::constant(cameras.clone())),
            model.config.num_views,
        )
    })?;
    Ok(out.out.into_value())
}

/// The geometry prior's noise prediction for the view latents `x [n·V, z, h, w]` of `n` objects
/// conditioned by `cond` (context `[n, L, D]`, cameras `[n, V, 16]`; for ImageDream the
/// reference frames are added by [`LgaaModel::geometry_inputs`] and their prediction dropped, as
/// ImageDream replaces that frame by the reference latent before every step).
pub fn conditioned_epsilon(
    model: &LgaaModel,
    x: &Tensor,
    t: usize,
    cameras: &Tensor,
    cond: &Conditioning,
) -> Result<Tensor> {
    let gi = model.geometry_inputs(x, cameras, cond)?;
    let v = model.config.num_views;
    let n = cameras.shape()[0];
    let out = no_grad(|| {
        model.geometry_prior.forward(
            &Var::constant(gi.x.clone()),
            &Tensor::full(t as f64, &[n * gi.frames], x.dtype(), x.device())?,
            Some(&Var::constant(gi.context.clone())),
            Some(&Var::constant(gi.cameras.clone())),
            gi.frames,
        )
    })?
    .out
    .into_value();
    if gi.frames == v {
        return Ok(out);
    }
    let s = out.shape().to_vec();
    out.reshape(&[n, gi.frames, s[1], s[2], s[3]])?
        .narrow(1, 0, v)?
        .reshape(&[n * v, s[1], s[2], s[3]])
}

/// A (guided or not) noise prediction `(x_t, t) → ε̂` for the sampler.
type NoiseModel<'a> = Box<dyn FnMut(&Tensor, usize) -> Result<Tensor> + 'a>;

/// Runs the whole text-conditioned generation of one object (see the module docs):
/// [`generate_with`] with the encoder's contexts of `prompt` and of the empty prompt.
pub fn generate(
    model: &LgaaModel,
    vae: &VaeDecoder,
    encoder: &dyn TextEncoder,
    prompt: &str,
    cameras: &Tensor,
    cfg: &GenerateConfig,
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<Generated> {
    let p = Prompt {
        context: encoder.encode(prompt)?,
        uncond_context: (cfg.guidance != 1.0)
            .then(|| encoder.encode(""))
            .transpose()?,
        image: None,
        domain_context: None,
        poses: None,
    };
    generate_with(model, vae, &p, cameras, cfg, on_step)
}

/// Runs the whole generation of one object (see the module docs) for the condition `p`;
/// `on_step(done, total)` is called after every DDIM step. ImageDream priors need `p.image`;
/// IDArb's condition latents at the LGAA step are the sampler's `x̂_0` prediction of that step
/// (the best estimate of the clean views there).
pub fn generate_with(
    model: &LgaaModel,
    vae: &VaeDecoder,
    p: &Prompt,
    cameras: &Tensor,
    cfg: &GenerateConfig,
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<Generated> {
    let mc = &model.config;
    let (v, h, z) = (mc.num_views, mc.latent_size(), mc.prior.in_channels);
    if cameras.shape() != [1, v, 16] {
        return Err(Error::shape(
            "generate",
            format!("cameras {:?}: expected [1, {v}, 16]", cameras.shape()),
        ));
    }
    if !cfg.guidance.is_finite() {
        return Err(Error::arg(
            "generate",
            format!("guidance {} is not finite", cfg.guidance),
        ));
    }
    let check = |what: &str, c: &Tensor| -> Result<()> {
        match c.shape() {
            &[1, l, d] if l >= 1 && d == mc.prior.context_dim => Ok(()),
            s => Err(Error::shape(
                "generate",
                format!(
                    "the text encoder gave {s:?} for the {what} prompt: expected [1, L, {}] (the prior's context_dim)",
                    mc.prior.context_dim
                ),
            )),
        }
    };
    check("given", &p.context)?;
    let image = match (mc.geometry_kind, &p.image) {
        (GeometryPrior::ImageDream, Some(i)) => {
            let want = [1, z, h, h];
            if i.latent.shape() != want || i.features.rank() != 3 || i.features.shape()[0] != 1 {
                return Err(Error::shape(
                    "generate",
                    format!(
                        "image condition: latent {:?} (expected {want:?}), features {:?} (expected [1, L, E])",
                        i.latent.shape(),
                        i.features.shape()
                    ),
                ));
            }
            Some(i)
        }
        (GeometryPrior::ImageDream, None) => {
            return Err(Error::arg(
                "generate",
                "the geometry prior is ImageDream: it needs an image condition",
            ))
        }
        (GeometryPrior::MvDream, Some(_)) => {
            return Err(Error::arg(
                "generate",
                "the geometry prior is MVDream (text-conditioned): it takes no image condition",
            ))
        }
        (GeometryPrior::MvDream, None) => None,
    };
    // The condition of `n` objects (1: the condition; 2: unconditional first, then the condition).
    let conditioning = |context: Tensor, image: Option<(Tensor, Tensor)>| Conditioning {
        image_features: image.as_ref().map(|i| i.0.clone()),
        reference_latent: image.map(|i| i.1),
        domain_context: p.domain_context.clone(),
        poses: p.poses.clone(),
        ..Conditioning::text(&context)
    };
    let cond = conditioning(
        p.context.clone(),
        image.map(|i| (i.features.clone(), i.latent.clone())),
    );
    let ddim = Ddim::new(
        model.schedule.clone(),
        DdimConfig {
            prediction: cfg.prediction,
            ..DdimConfig::sd21(cfg.steps)
        },
    )?;
    let mut eps: NoiseModel<'_> = if cfg.guidance == 1.0 {
        let cond = cond.clone();
        Box::new(move |x: &Tensor, t: usize| conditioned_epsilon(model, x, t, cameras, &cond))
    } else {
        let uncond = p.uncond_context.as_ref().ok_or_else(|| {
            Error::arg(
                "generate",
                "guidance ≠ 1 needs the unconditional (empty prompt) context",
            )
        })?;
        check("empty", uncond)?;
        if uncond.shape() != p.context.shape() {
            return Err(Error::shape(
                "generate",
                format!(
                    "the text encoder gave {:?} for the empty prompt and {:?} for the prompt",
                    uncond.shape(),
                    p.context.shape()
                ),
            ));
        }
        let both = |a: &Tensor, b: &Tensor| Tensor::cat(&[a, b], 0);
        let image2 = image
            .map(|i| -> Result<(Tensor, Tensor)> {
                Ok((
                    both(&i.features.zeros_like()?, &i.features)?,
                    both(&i.latent.zeros_like()?, &i.latent)?,
                ))
            })
            .transpose()?;
        let cond2 = conditioning(both(uncond, &p.context)?, image2);
        let cam2 = both(cameras, cameras)?;
        Box::new(guided(cfg.guidance, move |x2: &Tensor, t: usize| {
            conditioned_epsilon(model, x2, t, &cam2, &cond2)
        }))
    };
    let lgaa_step = ddim.nearest_step(cfg.lgaa_t);
    let mut x = initial_noise(cfg.seed, &[v, z, h, h])?;
    let mut lgaa = None;
    let total = ddim.timesteps().len();
    for (i, &t) in ddim.timesteps().iter().enumerate() {
        let out = eps(&x, t)?;
        let step = ddim.step(&out, t, &x, None)?;
        if i == lgaa_step {
            let c = Conditioning {
                clean_latents: Some(step.pred_original.clone()),
                ..cond.clone()
            };
            let splats = no_grad(|| model.forward_from_latent(&x, cameras, t, &c))?;
            lgaa = Some((t, x.clone(), splats));
        }
        x = step.prev_sample;
        on_step(i + 1, total);
    }
    let (lgaa_t, lgaa_latent, splats) = lgaa.ok_or_else(|| {
        Error::arg(
            "generate",
            format!("LGAA step {lgaa_step} is outside the {total} sampling steps"),
        )
    })?;
    let images = no_grad(|| vae.decode_latents(&Var::constant(x.clone())))?
        .into_value()
        .affine(0.5, 0.5)?
        .clamp(0.0, 1.0)?;
    Ok(Generated {
        latents: x,
        images,
        lgaa_step,
        lgaa_t,
        lgaa_latent,
        splats,
    })
}
