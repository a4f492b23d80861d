//! The training objectives of the priors themselves (`lgaa-train` with a `[prior]` section):
//! the denoising objective of a latent diffusion model and the variational autoencoder's.
//!
//! Diffusion (DDPM training, as ldm trains SD and MVDream): a clean latent `x₀`, noise `ε` and a
//! timestep `t` give the network input `x_t = √ᾱ_t·x₀ + √(1 − ᾱ_t)·ε` and the regression target
//! — `ε` for epsilon prediction, `v = √ᾱ_t·ε − √(1 − ᾱ_t)·x₀` for v prediction, `x₀` for sample
//! prediction — and the loss is the mean squared error over every element (ldm's `l_simple`
//! with weight 1 and no ELBO term). Each row has its own timestep; the views of one object share
//! theirs (a multi-view prior denoises the views of an object together).
//!
//! Autoencoder (ldm's `AutoencoderKL` without its perceptual and adversarial terms): the encoder's
//! moments are the mean and log-variance of a diagonal Gaussian (log-variance clamped to
//! `[−30, 20]` as ldm does), a latent is `z = μ + σ·ε`, and the loss is ldm's
//! `Σ|x − x̂| + w·Σ KL(N(μ, σ²) ‖ N(0, 1))` divided by the number of image elements (so `w` has
//! ldm's meaning, `kl_weight` 1e-6 for SD, while the loss reads as a per-pixel L1).

use crate::{NoiseSchedule, Prediction};
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result, Tensor};

/// The network input `x_t` and the regression target of clean latents `x0 [N, …]` with noise `eps`
/// (same shape) at the per-row timesteps `t` (`N` of them), for `prediction`.
pub fn noised_and_target(
    schedule: &NoiseSchedule,
    x0: &Tensor,
    eps: &Tensor,
    t: &[usize],
    prediction: Prediction,
) -> Result<(Tensor, Tensor)> {
    let n = x0.shape().first().copied().unwrap_or(0);
    if x0.shape() != eps.shape() || t.len() != n || x0.rank() < 2 {
        return Err(Error::shape(
            "noised_and_target",
            format!(
                "x0 {:?}, eps {:?}, {} timesteps: expected equal shapes [N, …] and N timesteps",
                x0.shape(),
                eps.shape(),
                t.len()
            ),
        ));
    }
    let mut a = Vec::with_capacity(n);
    let mut s = Vec::with_capacity(n);
    for &ti in t {
        let ab = schedule.alpha_bar(ti)?;
        a.push(ab.sqrt());
        s.push((1.0 - ab).sqrt());
    }
    let mut col = vec![1usize; x0.rank()];
    col[0] = n;
    let column = |v: Vec<f64>| -> Result<Tensor> {
        Tensor::from_vec(v, &col)?
            .to_dtype(x0.dtype())?
            .to_device(x0.device())
    };
    let (a, s) = (column(a)?, column(s)?);
    let xt = x0.broadcast_mul(&a)?.add(&eps.broadcast_mul(&s)?)?;
    let target = match prediction {
        Prediction::Epsilon => eps.clone(),
        Prediction::VPrediction => eps.broadcast_mul(&a)?.sub(&x0.broadcast_mul(&s)?)?,
        Prediction::Sample => x0.clone(),
    };
    Ok((xt, target))
}

/// The mean squared error between a network output and its target (every element equally).
pub fn diffusion_loss(output: &Var, target: &Tensor) -> Result<Var> {
    if output.shape() != target.shape() {
        return Err(Error::shape(
            "diffusion_loss",
            format!("output {:?}, target {:?}", output.shape(), target.shape()),
        ));
    }
    let d = output.sub(&Var::constant(target.clone()))?;
    d.mul(&d)?.mean_all()
}

/// ldm's clamp of the posterior's log-variance.
pub const LOGVAR_RANGE: (f64, f64) = (-30.0, 20.0);

/// The diagonal Gaussian posterior of the VAE encoder's moments `[N, 2z, h, w]` (mean first).
#[derive(Clone, Debug)]
pub struct Posterior {
    pub mean: Var,
    /// Clamped to [`LOGVAR_RANGE`].
    pub logvar: Var,
}

impl Posterior {
    pub fn new(moments: &Var) -> Result<Posterior> {
        let c = match moments.shape() {
            &[_, c, _, _] if c % 2 == 0 && c > 0 => c / 2,
            s => {
                return Err(Error::shape(
                    "Posterior",
                    format!("moments {s:?}: expected [N, 2z, h, w]"),
                ))
            }
        };
        Ok(Posterior {
            mean: moments.narrow(1, 0, c)?,
            logvar: moments
                .narrow(1, c, c)?
                .clamp(LOGVAR_RANGE.0, LOGVAR_RANGE.1)?,
        })
    }

    /// The reparameterised sample `μ + exp(½·logvar)·ε`.
    pub fn sample(&self, eps: &Tensor) -> Result<Var> {
        let std = self.logvar.scale(0.5)?.exp()?;
        self.mean.add(&std.mul(&Var::constant(eps.clone()))?)
    }

    /// `Σ ½(μ² + σ² − 1 − log σ²)` over every element.
    pub fn kl_sum(&self) -> Result<Var> {
        let var = self.logvar.exp()?;
        self.mean
            .mul(&self.mean)?
            .add(&var)?
            .sub(&self.logvar)?
            .add_scalar(-1.0)?
            .sum_all()?
            .scale(0.5)
    }
}

/// The autoencoder loss (see the module docs) of images `x` and their reconstructions `recon`
/// (`[N, C, H, W]`) with the posterior the latents were drawn from; returns (loss, mean |x − x̂|,
/// KL per image).
pub fn vae_loss(
    x: &Tensor,
    recon: &Var,
    posterior: &Posterior,
    kl_weight: f64,
) -> Result<(Var, Var, Var)> {
    if recon.shape() != x.shape() || x.rank() != 4 {
        return Err(Error::shape(
            "vae_loss",
            format!("image {:?}, reconstruction {:?}", x.shape(), recon.shape()),
        ));
    }
    let elements = x.numel() as f64;
    let l1 = recon.sub(&Var::constant(x.clone()))?.abs()?.mean_all()?;
    let kl = posterior.kl_sum()?;
    let loss = l1.add(&kl.scale(kl_weight / elements)?)?;
    let per_image = kl.scale(1.0 / x.shape()[0] as f64)?;
    Ok((loss, l1, per_image))
}
