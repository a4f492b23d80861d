//! Fused optimizer updates as engine ops (as ATen's `_fused_adamw_`): one update of a parameter
//! and its moments, written in place where the backend can. The default (any backend) is the
//! update in engine ops; the CPU overrides it with a single in-place loop. Both follow PyTorch's
//! single-tensor AdamW (`torch.optim.AdamW`, `foreach=False`) in the order of operations:
//! `p ← p·(1 − lr·wd)`, `m ← lerp(m, g, 1 − β1)`, `v ← β2·v + (1 − β2)·g²`,
//! `p ← p − (lr / (1 − β1ᵗ)) · m / (sqrt(v) / sqrt(1 − β2ᵗ) + eps)`.

use crate::{DType, Element, Error, FloatElem, Result, Tensor};

/// The hyper-parameters of one AdamW step `step` (1-based).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWStep {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub step: u64,
}

impl AdamWStep {
    fn bias_corrections(&self) -> (f64, f64) {
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2_sqrt = (1.0 - self.beta2.powi(self.step as i32)).sqrt();
        (bc1, bc2_sqrt)
    }
}

impl Tensor {
    /// One AdamW update of `param` and its moments `m`, `v` from `grad`, on their device. All four
    /// have one shape and one float dtype (f32 or f64) and live on one device.
    pub fn adamw_(
        param: &mut Tensor,
        m: &mut Tensor,
        v: &mut Tensor,
        grad: &Tensor,
        s: AdamWStep,
    ) -> Result<()> {
        let op = "adamw";
        for (what, t) in [("exp_avg", &*m), ("exp_avg_sq", &*v), ("grad", grad)] {
            if t.shape() != param.shape() || t.dtype() != param.dtype() {
                return Err(Error::shape(
                    op,
                    format!(
                        "{what} {:?} {} for a parameter {:?} {}",
                        t.shape(),
                        t.dtype(),
                        param.shape(),
                        param.dtype()
                    ),
                ));
            }
        }
        if !matches!(param.dtype(), DType::F32 | DType::F64) {
            return Err(Error::dtype(op, param.dtype()));
        }
        if s.step == 0 {
            return Err(Error::arg(op, "steps count from 1"));
        }
        crate::backend::dispatch(op, &[&*param, &*m, &*v, grad])?;
        let device = param.device().clone();
        device.backend().adamw(param, m, v, grad, s)
    }
}

/// The update in engine ops (the default on every backend): the same operations in the same order
/// as [`adamw_cpu`], the constants rounded to the tensors' dtype by the kernels.
pub(crate) fn adamw_composite(
    p: &mut Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    g: &Tensor,
    s: AdamWStep,
) -> Result<()> {
    let (bc1, bc2_sqrt) = s.bias_corrections();
    let decayed = p.scale(1.0 - s.lr * s.weight_decay)?;
    *m = m.add(&g.sub(m)?.scale(1.0 - s.beta1)?)?;
    *v = v.scale(s.beta2)?.add(&g.scale(1.0 - s.beta2)?.mul(g)?)?;
    let denom = v.sqrt()?.scale(1.0 / bc2_sqrt)?.add_scalar(s.eps)?;
    *p = decayed.sub(&m.div(&denom)?.scale(s.lr / bc1)?)?;
    Ok(())
}

/// The elements of `t` for writing in place, copying first when the storage is shared.
fn writable<T: Element>(t: &mut Tensor) -> Result<&mut [T]> {
    if t.cpu_data_mut::<T>().is_none() {
        *t = Tensor::from_vec(t.to_vec::<T>()?, t.shape())?;
    }
    t.cpu_data_mut::<T>()
        .ok_or_else(|| Error::arg("adamw", "parameter storage is not writable"))
}

/// The CPU kernel: one pass writing parameter and moments in place when their storage is
/// uniquely owned (copied first otherwise).
pub(crate) fn adamw_cpu(
    p: &mut Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    g: &Tensor,
    s: AdamWStep,
) -> Result<()> {
    fn run<T: FloatElem>(
        p: &mut Tensor,
        m: &mut Tensor,
        v: &mut Tensor,
        g: &Tensor,
        s: AdamWStep,
    ) -> Result<()> {
        let gs = g.cpu_data::<T>("adamw")?;
        let (p, m, v) = (writable::<T>(p)?, writable::<T>(m)?, writable::<T>(v)?);
        let t = |x: f64| T::cast_f64(x);
        let (bc1, bc2_sqrt) = s.bias_corrections();
        let decay = t(1.0 - s.lr * s.weight_decay);
        let b2 = t(s.beta2);
        let (w1, w2) = (t(1.0 - s.beta1), t(1.0 - s.beta2));
        let (bc2_sqrt, step_size, eps) = (t(bc2_sqrt), t(s.lr / bc1), t(s.eps));
        for i in 0..p.len() {
            let gi = gs[i];
            p[i] = p[i] * decay;
            // torch's lerp: start + weight·(end − start) for weight < 0.5.
            m[i] = m[i] + w1 * (gi - m[i]);
            v[i] = v[i] * b2 + w2 * gi * gi;
            let denom = v[i].sqrt() / bc2_sqrt + eps;
            p[i] = p[i] - step_size * (m[i] / denom);
        }
        Ok(())
    }
    match p.dtype() {
        DType::F32 => run::<f32>(p, m, v, g, s),
        _ => run::<f64>(p, m, v, g, s),
    }
}
