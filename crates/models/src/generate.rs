//! Generation (ARCHITECTURE §7): DDIM sampling of the multi-view geometry prior with
//! classifier-free guidance, one LGAA pass on the sampled latent at the step nearest t = 150, and
//! the VAE decode of the final latent into the multi-view images.
//!
//! Conventions:
//! - one object of `V = num_views` views; latents `[V, z, h, w]`, cameras `[1, V, 16]` (the
//!   priors' camera input, FACTS §1), text contexts `[1, L, context_dim]` from a [`TextEncoder`];
//! - the starting noise `x_T = randn(mix(seed))` ([`initial_noise`]); DDIM with the SD-2.1
//!   settings and η = 0 ([`DdimConfig::sd21`]), so a seed fixes the whole run;
//! - guidance `g`: `ε̂ = ε̂(∅) + g·(ε̂(c) − ε̂(∅))` with `∅` the empty prompt's embedding, the
//!   network run once on the doubled batch (unconditional half first, [`guided`]). At `g = 1`
//!   exactly this is `ε̂(c)`, and the unconditional half is not run (as diffusers skips it);
//! - LGAA: t = 150 is not on the 50-step grid (981, 961, …, 1; FACTS §4): LGAA runs once on the
//!   sample `x_t` *at the grid step nearest to* [`GenerateConfig::lgaa_t`] (141 for 50 steps,
//!   ties to the less noisy step, [`Ddim::nearest_step`]) with that step's timestep and the
//!   conditional context — not on `x̂_0` re-noised to exactly 150. Its splats do not feed back
//!   into sampling, which runs on to `x_0`;
//! - the multi-view images are `(decode(x_0) + 1) / 2` clamped to [0, 1], `[V, 3, H, W]`.

use crate::ddim::{guided, Ddim, DdimConfig};
use crate::lgaa::{LgaaModel, Splats};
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

/// Sampling settings (the paper's: 50 steps, guidance 7.5 for text, LGAA at t = 150).
#[derive(Clone, Debug, PartialEq)]
pub struct GenerateConfig {
    pub steps: usize,
    pub guidance: f64,
    pub seed: u64,
    /// LGAA runs at the inference step whose timestep is nearest to this one.
    pub lgaa_t: usize,
}

impl GenerateConfig {
    /// The paper's text-to-3D settings.
    pub fn text(seed: u64) -> GenerateConfig {
        GenerateConfig {
            steps: 50,
            guidance: 7.5,
            seed,
            lgaa_t: 150,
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

/// `[1, L, C]` → `[n·V, L, C]`: one context row per view of each of `n` copies.
fn per_view(context: &Tensor, v: usize) -> Result<Tensor> {
    let (l, c) = (context.shape()[1], context.shape()[2]);
    context.broadcast_to(&[v, l, c])?.contiguous()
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

/// A (guided or not) noise prediction `(x_t, t) → ε̂` for the sampler.
type NoiseModel<'a> = Box<dyn FnMut(&Tensor, usize) -> Result<Tensor> + 'a>;

/// Runs the whole generation of one object (see the module docs); `on_step(done, total)` is
/// called after every DDIM step.
pub fn generate(
    model: &LgaaModel,
    vae: &VaeDecoder,
    encoder: &dyn TextEncoder,
    prompt: &str,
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
    let cond = encoder.encode(prompt)?;
    check("given", &cond)?;
    let ddim = Ddim::new(model.schedule.clone(), DdimConfig::sd21(cfg.steps))?;
    let cam = cameras.reshape(&[v, 16])?;
    let cond_v = per_view(&cond, v)?;
    let mut eps: NoiseModel<'_> = if cfg.guidance == 1.0 {
        Box::new(|x: &Tensor, t: usize| prior_epsilon(model, x, t, &cond_v, &cam))
    } else {
        let uncond = encoder.encode("")?;
        check("empty", &uncond)?;
        if uncond.shape() != cond.shape() {
            return Err(Error::shape(
                "generate",
                format!(
                    "the text encoder gave {:?} for the empty prompt and {:?} for the prompt",
                    uncond.shape(),
                    cond.shape()
                ),
            ));
        }
        let ctx2 = Tensor::cat(&[&per_view(&uncond, v)?, &cond_v], 0)?;
        let cam2 = Tensor::cat(&[&cam, &cam], 0)?;
        Box::new(guided(cfg.guidance, move |x2: &Tensor, t: usize| {
            prior_epsilon(model, x2, t, &ctx2, &cam2)
        }))
    };
    let lgaa_step = ddim.nearest_step(cfg.lgaa_t);
    let mut x = initial_noise(cfg.seed, &[v, z, h, h])?;
    let mut lgaa = None;
    let total = ddim.timesteps().len();
    for (i, &t) in ddim.timesteps().iter().enumerate() {
        if i == lgaa_step {
            let splats = no_grad(|| model.forward_from_latent(&x, cameras, t, &cond))?;
            lgaa = Some((t, x.clone(), splats));
        }
        let out = eps(&x, t)?;
        x = ddim.step(&out, t, &x, None)?.prev_sample;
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
