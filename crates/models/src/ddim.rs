//! The DDIM sampler (Song et al. 2021, eq. 12 and 16) with classifier-free guidance, following the
//! conventions of diffusers' `DDIMScheduler` with the SD-2.1 settings (docs/facts.md §4): scaled-linear
//! betas 0.00085–0.012 over 1000 training steps, "leading" timestep spacing with
//! `steps_offset = 1` (50 steps → 981, 961, …, 1), `set_alpha_to_one = false` (the step after the
//! last one uses `ᾱ_0`, not 1), no clipping of `x̂_0`.
//!
//! One step from `t` to `t_prev = t − 1000 / n` (integer division, whatever the spacing — as
//! diffusers does):
//!
//! - `x̂_0 = (x_t − √(1−ᾱ_t)·ε̂) / √ᾱ_t` and `ε̂` the model output (epsilon prediction), or
//!   `x̂_0 = √ᾱ_t·x_t − √(1−ᾱ_t)·v̂`, `ε̂ = √ᾱ_t·v̂ + √(1−ᾱ_t)·x_t` (v-prediction), or
//!   `x̂_0` the model output (sample prediction);
//! - `σ_t = η·√((1−ᾱ_prev)/(1−ᾱ_t)·(1 − ᾱ_t/ᾱ_prev))`;
//! - `x_prev = √ᾱ_prev·x̂_0 + √(1 − ᾱ_prev − σ_t²)·ε̂ + σ_t·z`, `z ~ N(0, I)` (only when η > 0).
//!
//! Every coefficient is computed in f64 from the [`NoiseSchedule`] and applied in the tensors'
//! dtype. The noise `z` of step `i` of [`Ddim::sample`] is counter-based, named by (seed, i), so a
//! sampling run is reproducible independent of the thread count.
//!
//! Classifier-free guidance: `ε̂ = ε̂_uncond + g·(ε̂_cond − ε̂_uncond)` ([`cfg_combine`]); [`guided`]
//! turns a model run on a doubled batch (unconditional half first, as diffusers' pipelines lay it
//! out) into the guided model output the sampler consumes.

use crate::schedule::NoiseSchedule;
use lgaa_tensor::{rng, Error, Result, Tensor};

/// What the denoising network predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prediction {
    /// The added noise ε (SD-2.1 base, MVDream, ImageDream).
    Epsilon,
    /// `v = √ᾱ·ε − √(1−ᾱ)·x_0` (SD-2.1 768-v).
    VPrediction,
    /// The clean sample `x_0`.
    Sample,
}

/// How the inference timesteps are placed on the training grid (diffusers' `timestep_spacing`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimestepSpacing {
    /// `k·(T / n) + steps_offset` for k = n−1 … 0 (integer ratio).
    Leading,
    /// `round(T − k·T/n) − 1` for k = 0 … n−1 (real ratio; ignores `steps_offset`).
    Trailing,
    /// `round(linspace(0, T−1, n))`, reversed (ignores `steps_offset`).
    Linspace,
}

/// Sampler settings; [`DdimConfig::sd21`] gives the SD-2.1 / MVDream ones.
#[derive(Clone, Debug, PartialEq)]
pub struct DdimConfig {
    pub num_inference_steps: usize,
    /// 0 is deterministic DDIM; 1 has the DDPM posterior variance.
    pub eta: f64,
    pub prediction: Prediction,
    pub spacing: TimestepSpacing,
    pub steps_offset: usize,
    /// `ᾱ` after the last step: 1 when set, else `ᾱ_0`.
    pub set_alpha_to_one: bool,
}

impl DdimConfig {
    /// SD-2.1's scheduler config (epsilon prediction, leading spacing, offset 1, `ᾱ_0` at the end),
    /// deterministic (η = 0).
    pub fn sd21(num_inference_steps: usize) -> DdimConfig {
        DdimConfig {
            num_inference_steps,
            eta: 0.0,
            prediction: Prediction::Epsilon,
            spacing: TimestepSpacing::Leading,
            steps_offset: 1,
            set_alpha_to_one: false,
        }
    }
}

/// One DDIM update.
#[derive(Clone, Debug)]
pub struct DdimStep {
    /// `x_{t_prev}`.
    pub prev_sample: Tensor,
    /// The model's estimate of the clean sample, `x̂_0`.
    pub pred_original: Tensor,
}

/// A DDIM sampler over a noise schedule.
#[derive(Clone, Debug)]
pub struct Ddim {
    pub schedule: NoiseSchedule,
    pub config: DdimConfig,
    timesteps: Vec<usize>,
    final_alpha_cumprod: f64,
}

impl Ddim {
    /// The inference timesteps of `config` on `schedule`'s grid (checked to lie on it).
    pub fn new(schedule: NoiseSchedule, config: DdimConfig) -> Result<Ddim> {
        let big_t = schedule.num_steps();
        let n = config.num_inference_steps;
        if n == 0 || n > big_t {
            return Err(Error::arg(
                "Ddim",
                format!("num_inference_steps {n} must be in 1..={big_t}"),
            ));
        }
        if !(config.eta >= 0.0 && config.eta.is_finite()) {
            return Err(Error::arg(
                "Ddim",
                format!("eta {} must be finite and ≥ 0", config.eta),
            ));
        }
        let timesteps: Vec<i64> = match config.spacing {
            TimestepSpacing::Leading => {
                let r = big_t / n;
                (0..n)
                    .rev()
                    .map(|k| (k * r + config.steps_offset) as i64)
                    .collect()
            }
            TimestepSpacing::Trailing => {
                let r = big_t as f64 / n as f64;
                // numpy's arange(T, 0, −r): ⌈(0 − T)/(−r)⌉ values T − k·r, rounded half to even as
                // np.round does.
                let len = ((0.0 - big_t as f64) / -r).ceil() as usize;
                (0..len)
                    .map(|k| (big_t as f64 - k as f64 * r).round_ties_even() as i64 - 1)
                    .collect()
            }
            TimestepSpacing::Linspace => (0..n)
                .rev()
                .map(|k| {
                    let v = if n > 1 {
                        k as f64 * (big_t - 1) as f64 / (n - 1) as f64
                    } else {
                        0.0
                    };
                    v.round_ties_even() as i64
                })
                .collect(),
        };
        if let Some(bad) = timesteps.iter().find(|&&t| t < 0 || t as usize >= big_t) {
            return Err(Error::arg(
                "Ddim",
                format!(
                    "timestep {bad} of {n} {:?}-spaced steps (offset {}) is outside the schedule's 0..{big_t}",
                    config.spacing, config.steps_offset
                ),
            ));
        }
        let final_alpha_cumprod = if config.set_alpha_to_one {
            1.0
        } else {
            schedule.alpha_bar(0)?
        };
        Ok(Ddim {
            timesteps: timesteps.into_iter().map(|t| t as usize).collect(),
            schedule,
            config,
            final_alpha_cumprod,
        })
    }

    /// The inference timesteps, from the noisiest down.
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// `t − T / n` (negative after the last step, where `ᾱ_prev` is the final value).
    pub fn prev_timestep(&self, t: usize) -> i64 {
        t as i64 - (self.schedule.num_steps() / self.config.num_inference_steps) as i64
    }

    /// `(ᾱ_t, ᾱ_prev)` of the step from `t`.
    fn alphas(&self, t: usize) -> Result<(f64, f64)> {
        let prev = self.prev_timestep(t);
        let a_prev = if prev >= 0 {
            self.schedule.alpha_bar(prev as usize)?
        } else {
            self.final_alpha_cumprod
        };
        Ok((self.schedule.alpha_bar(t)?, a_prev))
    }

    /// `σ_t` of the step from `t` (eq. 16 times η).
    pub fn std_dev(&self, t: usize) -> Result<f64> {
        let (a, a_prev) = self.alphas(t)?;
        let variance = (1.0 - a_prev) / (1.0 - a) * (1.0 - a / a_prev);
        Ok(self.config.eta * variance.sqrt())
    }

    /// One update from `sample = x_t` given the model output at `t`; `noise` is `z` (needed when
    /// η > 0, ignored otherwise).
    pub fn step(
        &self,
        model_output: &Tensor,
        t: usize,
        sample: &Tensor,
        noise: Option<&Tensor>,
    ) -> Result<DdimStep> {
        if model_output.shape() != sample.shape() {
            return Err(Error::shape(
                "Ddim::step",
                format!(
                    "model output {:?} for sample {:?}",
                    model_output.shape(),
                    sample.shape()
                ),
            ));
        }
        let (a, a_prev) = self.alphas(t)?;
        let (sa, sb) = (a.sqrt(), (1.0 - a).sqrt());
        let (x0, eps) = match self.config.prediction {
            Prediction::Epsilon => (
                sample.sub(&model_output.scale(sb)?)?.scale(1.0 / sa)?,
                model_output.clone(),
            ),
            Prediction::VPrediction => (
                sample.scale(sa)?.sub(&model_output.scale(sb)?)?,
                model_output.scale(sa)?.add(&sample.scale(sb)?)?,
            ),
            Prediction::Sample => (
                model_output.clone(),
                sample.sub(&model_output.scale(sa)?)?.scale(1.0 / sb)?,
            ),
        };
        let sigma = self.std_dev(t)?;
        // max(0, ·) guards the square root against rounding when η = 1 makes it vanish.
        let dir = (1.0 - a_prev - sigma * sigma).max(0.0).sqrt();
        let mut prev = x0.scale(a_prev.sqrt())?.add(&eps.scale(dir)?)?;
        if self.config.eta > 0.0 {
            let z = noise
                .ok_or_else(|| Error::arg("Ddim::step", "eta > 0 needs the variance noise z"))?;
            if z.shape() != sample.shape() {
                return Err(Error::shape(
                    "Ddim::step",
                    format!("noise {:?} for sample {:?}", z.shape(), sample.shape()),
                ));
            }
            prev = prev.add(&z.scale(sigma)?)?;
        }
        Ok(DdimStep {
            prev_sample: prev,
            pred_original: x0,
        })
    }

    /// The seed of the variance noise of step `i` of a run seeded `seed`.
    pub fn step_seed(seed: u64, i: usize) -> u64 {
        rng::mix64(seed ^ rng::mix64(i as u64 ^ 0xdd1a_5eed))
    }

    /// Runs every step from `x_T` (pure noise at `timesteps()[0]`): `model(x_t, t)` returns the
    /// model output (guided or not, see [`guided`]). The variance noise of step `i` (η > 0) is
    /// `randn(step_seed(noise_seed, i))`. Returns `x_0`.
    pub fn sample(
        &self,
        x_t: &Tensor,
        noise_seed: u64,
        model: impl FnMut(&Tensor, usize) -> Result<Tensor>,
    ) -> Result<Tensor> {
        self.sample_with_noise(x_t, 0, model, |i, like| {
            Tensor::randn(
                Ddim::step_seed(noise_seed, i),
                0.0,
                1.0,
                like.shape(),
                like.dtype(),
                like.device(),
            )
        })
    }

    /// As [`Ddim::sample`], starting at step `start` (`x_t` at `timesteps()[start]`, e.g. a clean
    /// latent noised to that timestep) and with the variance noise of step `i` given by
    /// `noise(i, sample)` (called only when η > 0).
    pub fn sample_with_noise(
        &self,
        x_t: &Tensor,
        start: usize,
        mut model: impl FnMut(&Tensor, usize) -> Result<Tensor>,
        mut noise: impl FnMut(usize, &Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        if start > self.timesteps.len() {
            return Err(Error::arg(
                "Ddim::sample",
                format!("start step {start} of {}", self.timesteps.len()),
            ));
        }
        let mut x = x_t.clone();
        for (i, &t) in self.timesteps.iter().enumerate().skip(start) {
            let out = model(&x, t)?;
            let z = if self.config.eta > 0.0 {
                Some(noise(i, &x)?)
            } else {
                None
            };
            x = self.step(&out, t, &x, z.as_ref())?.prev_sample;
        }
        Ok(x)
    }

    /// The index of the inference step whose timestep is nearest to `t` (ties to the later,
    /// less noisy step): where to start [`Ddim::sample_with_noise`] from a latent noised to `t`.
    pub fn nearest_step(&self, t: usize) -> usize {
        let mut best = 0;
        for (i, &s) in self.timesteps.iter().enumerate() {
            if s.abs_diff(t) <= self.timesteps[best].abs_diff(t) {
                best = i;
            }
        }
        best
    }
}

/// Classifier-free guidance: `uncond + scale·(cond − uncond)`.
pub fn cfg_combine(uncond: &Tensor, cond: &Tensor, scale: f64) -> Result<Tensor> {
    if uncond.shape() != cond.shape() {
        return Err(Error::shape(
            "cfg_combine",
            format!("uncond {:?}, cond {:?}", uncond.shape(), cond.shape()),
        ));
    }
    uncond.add(&cond.sub(uncond)?.scale(scale)?)
}

/// A guided model for [`Ddim::sample`]: `model(x2, t)` runs the network once on the doubled batch
/// `x2 = cat([x, x])` — the first half with the unconditional context (empty prompt / zero image
/// tokens), the second with the condition — and returns `[2N, …]`; the result is
/// [`cfg_combine`] of the two halves.
pub fn guided(
    scale: f64,
    mut model: impl FnMut(&Tensor, usize) -> Result<Tensor>,
) -> impl FnMut(&Tensor, usize) -> Result<Tensor> {
    move |x: &Tensor, t: usize| {
        let n = x.shape().first().copied().unwrap_or(0);
        let out = model(&Tensor::cat(&[x, x], 0)?, t)?;
        if out.shape().first() != Some(&(2 * n)) || out.shape()[1..] != x.shape()[1..] {
            return Err(Error::shape(
                "guided",
                format!(
                    "the model returned {:?} for a doubled batch of {:?}",
                    out.shape(),
                    x.shape()
                ),
            ));
        }
        cfg_combine(&out.narrow(0, 0, n)?, &out.narrow(0, n, n)?, scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sd21_fifty_steps_are_the_facts_grid() {
        let d = Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(50)).unwrap();
        let want: Vec<usize> = (0..50).rev().map(|k| 20 * k + 1).collect();
        assert_eq!(d.timesteps(), &want[..]);
        assert_eq!(d.timesteps()[0], 981);
        // t = 150 lies between 141 and 161: ties go to the less noisy step.
        assert_eq!(d.timesteps()[d.nearest_step(150)], 141);
        assert_eq!(d.timesteps()[d.nearest_step(151)], 141);
        assert_eq!(d.timesteps()[d.nearest_step(152)], 161);
        assert!(Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(1000))
            .unwrap_err()
            .to_string()
            .contains("timestep 1000"));
    }
}
