//! The sinusoidal timestep embedding and the two-layer MLPs that embed timesteps and cameras.

use super::Linear;
use crate::params::VarBuilder;
use lgaa_autodiff::Var;
use lgaa_tensor::{DType, Device, Error, Result, Tensor};

/// ldm `timestep_embedding` (docs/facts.md §1): `freqs_i = exp(−ln(10000)·i/half)`, output
/// `[cos(t·f), sin(t·f)]`, `[N] → [N, dim]`. Computed in f64 and rounded once to `dtype`, so it
/// is independent of the compute dtype's precision for large t.
pub fn timestep_embedding(t: &Tensor, dim: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    if t.rank() != 1 || dim % 2 != 0 {
        return Err(Error::shape(
            "timestep_embedding",
            format!(
                "timesteps {:?} (expected [N]), dim {dim} (expected even)",
                t.shape()
            ),
        ));
    }
    let half = dim / 2;
    let ts = t.to_vec_f64()?;
    let mut v = Vec::with_capacity(ts.len() * dim);
    for &tt in &ts {
        let args: Vec<f64> = (0..half)
            .map(|i| tt * (-(10000f64.ln()) * i as f64 / half as f64).exp())
            .collect();
        v.extend(args.iter().map(|a| a.cos()));
        v.extend(args.iter().map(|a| a.sin()));
    }
    Tensor::from_vec(v, &[ts.len(), dim])?
        .to_dtype(dtype)?
        .to_device(device)
}

/// `Sequential(Linear(in, out), SiLU, Linear(out, out))`: ldm `time_embed` and MVDream's
/// `camera_embed` (indices 0 and 2).
#[derive(Clone, Debug)]
pub struct TimeEmbed {
    pub linear_1: Linear,
    pub linear_2: Linear,
}

impl TimeEmbed {
    pub fn new(vb: &VarBuilder, in_dim: usize, out_dim: usize) -> Result<TimeEmbed> {
        Ok(TimeEmbed {
            linear_1: Linear::new(&vb.pp(0), in_dim, out_dim, true)?,
            linear_2: Linear::new(&vb.pp(2), out_dim, out_dim, true)?,
        })
    }

    pub fn forward(&self, x: &Var) -> Result<Var> {
        self.linear_2.forward(&self.linear_1.forward(x)?.silu()?)
    }
}
