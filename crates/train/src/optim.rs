//! AdamW with PyTorch's single-tensor update order (`torch.optim.AdamW`, `foreach=False`, the CPU
//! default), so a run here and a run in PyTorch see the same parameters step for step:
//! `p ← p·(1 − lr·wd)`, `m ← lerp(m, g, 1 − β1)`, `v ← β2·v + (1 − β2)·g²`,
//! `p ← p − (lr / (1 − β1ᵗ)) · m / (sqrt(v) / sqrt(1 − β2ᵗ) + eps)`.
//! Updates write in place when the parameter's storage is uniquely owned, and copy otherwise.

use lgaa_autodiff::{Gradients, Var};
use lgaa_tensor::ops::optim::AdamWStep;
use lgaa_tensor::{DType, Device, Error, Result, Tensor};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// torch's defaults.
    fn default() -> Self {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// Optimizer state, keyed by parameter name.
pub struct AdamW {
    pub config: AdamWConfig,
    pub step: u64,
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
}

impl AdamW {
    pub fn new(config: AdamWConfig) -> Self {
        AdamW {
            config,
            step: 0,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
        }
    }

    /// One update of every named parameter that has a gradient, at learning rate `lr`.
    pub fn step(&mut self, params: &mut [(String, Var)], grads: &Gradients, lr: f64) -> Result<()> {
        self.step += 1;
        for (name, p) in params.iter_mut() {
            let Some(g) = grads.get(p) else { continue };
            let dt = p.value().dtype();
            same_device("AdamW", name, p.value(), g)?;
            if !matches!(dt, DType::F32 | DType::F64) {
                return Err(Error::DType {
                    op: "AdamW",
                    dtype: dt,
                    details: format!(" (parameter `{name}`: trainable parameters are f32 or f64)"),
                });
            }
            if g.shape() != p.shape() {
                return Err(Error::shape(
                    "AdamW",
                    format!(
                        "`{name}`: gradient {:?} for parameter {:?}",
                        g.shape(),
                        p.shape()
                    ),
                ));
            }
            let c = self.config;
            let hyper = AdamWStep {
                lr,
                beta1: c.beta1,
                beta2: c.beta2,
                eps: c.eps,
                weight_decay: c.weight_decay,
                step: self.step,
            };
            // The moments follow the parameter to its device once (e.g. after resuming from a
            // checkpoint read on the host), explicitly.
            let device = p.value().device().clone();
            let moment = |t: Option<Tensor>| -> Result<Tensor> {
                match t {
                    Some(t) => t.to_dtype(dt)?.to_device(&device),
                    None => Tensor::zeros(p.shape(), dt, &device),
                }
            };
            let (mut m, mut v) = (moment(self.m.remove(name))?, moment(self.v.remove(name))?);
            let g = g.to_dtype(dt)?;
            // Move the tensor out of the Var (a host scalar stands in briefly) so that, unless a
            // graph still holds it, its storage is uniquely owned and a backend that can update
            // in place does; m and v are owned by the optimizer.
            let mut value = std::mem::replace(p.value_mut(), Tensor::zeros(&[], dt, &Device::Cpu)?);
            let done = Tensor::adamw_(&mut value, &mut m, &mut v, &g, hyper);
            *p.value_mut() = value;
            done?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }
}

/// torch `clip_grad_norm_`: scales every gradient by `max_norm / (total + 1e-6)` when that is below
/// 1; returns the total 2-norm before clipping (f64 accumulation on the CPU).
pub fn clip_grad_norm(
    params: &[(String, Var)],
    grads: &mut Gradients,
    max_norm: f64,
) -> Result<f64> {
    let total = clip_grad_norm_deferred(params, grads, max_norm)?.to_scalar_f64()?;
    if !total.is_finite() {
        return Err(Error::arg(
            "clip_grad_norm",
            format!("gradient norm is {total}"),
        ));
    }
    Ok(total)
}

/// [`clip_grad_norm`] without reading the norm back: the total 2-norm as a one-element tensor on
/// the gradients' device (on the CPU an f64 host value, already checked to be finite), for a
/// training loop that reads all its logged scalars at once. The caller checks it is finite.
pub fn clip_grad_norm_deferred(
    params: &[(String, Var)],
    grads: &mut Gradients,
    max_norm: f64,
) -> Result<Tensor> {
    let mut sum: Option<Tensor> = None;
    for (name, p) in params {
        if let Some(g) = grads.get(p) {
            same_device("clip_grad_norm", name, p.value(), g)?;
            // Squares summed in the widest float the device stores (f64 on the CPU).
            let wide = g.to_dtype(g.device().backend().widest_float())?;
            let s = wide.mul(&wide)?.sum_all()?;
            sum = Some(match sum {
                Some(t) => t.add(&s)?,
                None => s,
            });
        }
    }
    let Some(sum) = sum else {
        return Tensor::from_vec(vec![0f64], &[1]);
    };
    let total = sum.sqrt()?;
    if max_norm.is_finite() {
        // min(max_norm / (total + 1e-6), 1) stays on the device and scales every gradient.
        let coef = Tensor::full(max_norm, &[], total.dtype(), total.device())?
            .div(&total.add_scalar(1e-6)?)?
            .clamp(f64::NEG_INFINITY, 1.0)?;
        for (_, p) in params {
            if let Some(g) = grads.remove(p) {
                let c = coef.to_dtype(g.dtype())?;
                grads.insert(p, g.broadcast_mul(&c)?)?;
            }
        }
    }
    total.reshape(&[1])
}

/// A gradient lives where its parameter does: the optimizer never moves one between devices.
fn same_device(op: &'static str, name: &str, p: &Tensor, g: &Tensor) -> Result<()> {
    if p.device().same(g.device()) {
        return Ok(());
    }
    Err(Error::DeviceMismatch {
        op,
        lhs: format!("parameter `{name}` on {}", p.device()),
        rhs: format!("its gradient on {}", g.device()),
    })
}
