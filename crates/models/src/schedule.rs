//! The SD noise schedule (docs/facts.md §4): 1000 steps, scaled-linear betas
//! `β = linspace(√0.00085, √0.012, 1000)²`, `ᾱ_t = Π_{s ≤ t} (1 − β_s)`, epsilon prediction.
//! `x_t = √ᾱ_t · x_0 + √(1 − ᾱ_t) · ε`. At t = 150: ᾱ = 0.8278.
//!
//! Computed in f64 (as the ldm buffers are registered from a float64 NumPy array) and applied in
//! the tensors' dtype. Noise is counter-based ([`Tensor::randn`]): a seed names the noise exactly,
//! independent of thread count, so a training step can be replayed on resume.

use lgaa_tensor::{DType, Device, Error, Result, Tensor};

pub const NUM_TRAIN_TIMESTEPS: usize = 1000;
pub const BETA_START: f64 = 0.00085;
pub const BETA_END: f64 = 0.012;

#[derive(Clone, Debug, PartialEq)]
pub struct NoiseSchedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
}

impl Default for NoiseSchedule {
    fn default() -> Self {
        NoiseSchedule::scaled_linear(NUM_TRAIN_TIMESTEPS, BETA_START, BETA_END)
    }
}

impl NoiseSchedule {
    /// ldm's `make_beta_schedule("linear", …)` (which is the scaled-linear one of diffusers).
    pub fn scaled_linear(steps: usize, beta_start: f64, beta_end: f64) -> NoiseSchedule {
        let (a, b) = (beta_start.sqrt(), beta_end.sqrt());
        let betas: Vec<f64> = (0..steps)
            .map(|i| {
                let f = if steps > 1 {
                    i as f64 / (steps - 1) as f64
                } else {
                    0.0
                };
                let s = a + (b - a) * f;
                s * s
            })
            .collect();
        let mut acc = 1.0;
        let alphas_cumprod = betas.iter().map(|bt| {
            acc *= 1.0 - bt;
            acc
        });
        let alphas_cumprod = alphas_cumprod.collect();
        NoiseSchedule {
            betas,
            alphas_cumprod,
        }
    }

    pub fn num_steps(&self) -> usize {
        self.betas.len()
    }

    /// `ᾱ_t`.
    pub fn alpha_bar(&self, t: usize) -> Result<f64> {
        self.alphas_cumprod.get(t).copied().ok_or_else(|| {
            Error::arg(
                "NoiseSchedule",
                format!("timestep {t} outside 0..{}", self.num_steps()),
            )
        })
    }

    /// `√ᾱ_t · x0 + √(1 − ᾱ_t) · eps`.
    pub fn add_noise(&self, x0: &Tensor, eps: &Tensor, t: usize) -> Result<Tensor> {
        if x0.shape() != eps.shape() {
            return Err(Error::shape(
                "add_noise",
                format!("x0 {:?}, eps {:?}", x0.shape(), eps.shape()),
            ));
        }
        let ab = self.alpha_bar(t)?;
        x0.affine(ab.sqrt(), 0.0)?
            .add(&eps.affine((1.0 - ab).sqrt(), 0.0)?)
    }

    /// Standard normal noise named by `seed` (counter-based).
    pub fn noise(seed: u64, shape: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        Tensor::randn(seed, 0.0, 1.0, shape, dtype, device)
    }
}
