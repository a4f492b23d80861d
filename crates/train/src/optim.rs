//! AdamW with PyTorch's single-tensor update order (`torch.optim.AdamW`, `foreach=False`, the CPU
//! default), so a run here and a run in PyTorch see the same parameters step for step:
//! `p ← p·(1 − lr·wd)`, `m ← lerp(m, g, 1 − β1)`, `v ← β2·v + (1 − β2)·g²`,
//! `p ← p − (lr / (1 − β1ᵗ)) · m / (sqrt(v) / sqrt(1 − β2ᵗ) + eps)`.
//! Updates write in place when the parameter's storage is uniquely owned, and copy otherwise.

use lgaa_autodiff::{Gradients, Var};
use lgaa_tensor::{DType, Device, Element, Error, FloatElem, Result, Tensor};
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

/// The elements of `t` for writing in place, copying first when the storage is shared.
fn writable<T: Element>(t: &mut Tensor) -> Result<&mut [T]> {
    if t.cpu_data_mut::<T>().is_none() {
        *t = Tensor::from_vec(t.to_vec::<T>()?, t.shape())?;
    }
    t.cpu_data_mut::<T>()
        .ok_or_else(|| Error::arg("optimizer", "parameter storage is not writable"))
}

fn adamw_kernel<T: FloatElem>(
    p: &mut [T],
    m: &mut [T],
    v: &mut [T],
    g: &[T],
    lr: f64,
    c: AdamWConfig,
    step: u64,
) {
    let t = |x: f64| T::cast_f64(x);
    let decay = t(1.0 - lr * c.weight_decay);
    let b2 = t(c.beta2);
    let (w1, w2) = (t(1.0 - c.beta1), t(1.0 - c.beta2));
    let bc1 = 1.0 - c.beta1.powi(step as i32);
    let bc2_sqrt = t((1.0 - c.beta2.powi(step as i32)).sqrt());
    let step_size = t(lr / bc1);
    let eps = t(c.eps);
    for i in 0..p.len() {
        let gi = g[i];
        p[i] = p[i] * decay;
        // torch's lerp: start + weight·(end − start) for weight < 0.5.
        m[i] = m[i] + w1 * (gi - m[i]);
        v[i] = v[i] * b2 + w2 * gi * gi;
        let denom = v[i].sqrt() / bc2_sqrt + eps;
        p[i] = p[i] - step_size * (m[i] / denom);
    }
}

/// [`adamw_kernel`]'s update as engine ops, for tensors on a device: the same order of operations
/// and the same constants (rounded to the tensors' dtype by the kernels), so results agree with the
/// CPU loop to rounding. Returns the new parameter and moments.
fn adamw_engine(
    p: &Tensor,
    m: &Tensor,
    v: &Tensor,
    g: &Tensor,
    lr: f64,
    c: AdamWConfig,
    step: u64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let bc1 = 1.0 - c.beta1.powi(step as i32);
    let bc2_sqrt = (1.0 - c.beta2.powi(step as i32)).sqrt();
    let p = p.scale(1.0 - lr * c.weight_decay)?;
    let m = m.add(&g.sub(m)?.scale(1.0 - c.beta1)?)?;
    let v = v.scale(c.beta2)?.add(&g.scale(1.0 - c.beta2)?.mul(g)?)?;
    let denom = v.sqrt()?.scale(1.0 / bc2_sqrt)?.add_scalar(c.eps)?;
    let p = p.sub(&m.div(&denom)?.scale(lr / bc1)?)?;
    Ok((p, m, v))
}

/// One parameter's AdamW update, writing the parameter and both moments in place.
#[allow(clippy::too_many_arguments)]
fn update_param<T: FloatElem>(
    value: &mut Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    g: &Tensor,
    lr: f64,
    c: AdamWConfig,
    step: u64,
) -> Result<()> {
    let gs = g.cpu_data::<T>("AdamW")?;
    let (ps, ms, vs) = (writable::<T>(value)?, writable::<T>(m)?, writable::<T>(v)?);
    adamw_kernel(ps, ms, vs, &gs, lr, c, step);
    Ok(())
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
            let (c, step) = (self.config, self.step);
            let device = p.value().device().clone();
            if !device.is_cpu() {
                // On the parameter's device, with engine ops (the moments follow it there once,
                // e.g. after resuming from a checkpoint).
                let on = |t: Option<Tensor>| -> Result<Tensor> {
                    match t {
                        Some(t) => t.to_dtype(dt)?.to_device(&device),
                        None => Tensor::zeros(p.shape(), dt, &device),
                    }
                };
                let (m, v) = (on(self.m.remove(name))?, on(self.v.remove(name))?);
                let g = g.to_dtype(dt)?;
                let (value, m, v) = adamw_engine(p.value(), &m, &v, &g, lr, c, step)?;
                *p.value_mut() = value;
                self.m.insert(name.clone(), m);
                self.v.insert(name.clone(), v);
                continue;
            }
            let g = g.to_dtype(dt)?.contiguous()?;
            let shape = p.shape().to_vec();
            let zeros = || Tensor::zeros(&shape, dt, &Device::Cpu);
            let mut m = match self.m.remove(name) {
                Some(m) => m,
                None => zeros()?,
            };
            let mut v = match self.v.remove(name) {
                Some(v) => v,
                None => zeros()?,
            };
            // Move the tensor out of the Var (a scalar stands in briefly) so that, unless a graph
            // still holds it, its storage is uniquely owned and the update runs in place; m and v
            // are owned by the optimizer and always update in place.
            let mut value = std::mem::replace(p.value_mut(), Tensor::zeros(&[], dt, &Device::Cpu)?);
            if dt == DType::F32 {
                update_param::<f32>(&mut value, &mut m, &mut v, &g, lr, c, step)?;
            } else {
                update_param::<f64>(&mut value, &mut m, &mut v, &g, lr, c, step)?;
            }
            *p.value_mut() = value;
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
    let device = params
        .iter()
        .find_map(|(_, p)| grads.get(p))
        .map(|g| g.device().clone());
    if let Some(device) = device.filter(|d| !d.is_cpu()) {
        return clip_grad_norm_engine(params, grads, max_norm, &device);
    }
    Tensor::from_vec(vec![clip_grad_norm_host(params, grads, max_norm)?], &[1])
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

fn clip_grad_norm_host(
    params: &[(String, Var)],
    grads: &mut Gradients,
    max_norm: f64,
) -> Result<f64> {
    let mut total = 0.0f64;
    for (name, p) in params {
        if let Some(g) = grads.get(p) {
            same_device("clip_grad_norm", name, p.value(), g)?;
            total += g.to_vec_f64()?.iter().map(|x| x * x).sum::<f64>();
        }
    }
    let total = total.sqrt();
    if !total.is_finite() {
        return Err(Error::arg(
            "clip_grad_norm",
            format!("gradient norm is {total}"),
        ));
    }
    let coef = max_norm / (total + 1e-6);
    if coef < 1.0 {
        for (_, p) in params {
            if let Some(g) = grads.remove(p) {
                grads.insert(p, g.scale(coef)?)?;
            }
        }
    }
    Ok(total)
}

/// [`clip_grad_norm_deferred`] for gradients on a device: the norm (f32 sums of squares) and the
/// clip factor `min(max_norm / (total + 1e-6), 1)` stay there and scale every gradient; nothing is
/// read back.
fn clip_grad_norm_engine(
    params: &[(String, Var)],
    grads: &mut Gradients,
    max_norm: f64,
    device: &Device,
) -> Result<Tensor> {
    let mut sum: Option<Tensor> = None;
    for (name, p) in params {
        if let Some(g) = grads.get(p) {
            same_device("clip_grad_norm", name, p.value(), g)?;
            let s = g.mul(g)?.sum_all()?;
            sum = Some(match sum {
                Some(t) => t.add(&s)?,
                None => s,
            });
        }
    }
    let Some(sum) = sum else {
        return Tensor::from_vec(vec![0f32], &[1])?.to_device(device);
    };
    let total = sum.sqrt()?;
    if max_norm.is_finite() {
        let coef = Tensor::full(max_norm, &[], total.dtype(), device)?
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
