//! Per-pixel losses with torch's semantics, and PSNR.

use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result, Tensor};

fn same_shape(op: &'static str, a: &Var, b: &Var) -> Result<()> {
    if a.shape() != b.shape() {
        return Err(Error::shape(
            op,
            format!("prediction {:?} vs target {:?}", a.shape(), b.shape()),
        ));
    }
    Ok(())
}

/// Mean of `e` weighted by `weight` (broadcast to `e`): `Σ w·e / Σ w`; the plain mean without weights.
/// A mask is a 0/1 weight. An all-zero weight is an error (the mean is undefined).
fn weighted_mean(op: &'static str, e: &Var, weight: Option<&Tensor>) -> Result<Var> {
    let Some(w) = weight else { return e.mean_all() };
    let wb = w.broadcast_to(e.shape()).map_err(|_| {
        Error::shape(
            op,
            format!(
                "weight {:?} does not broadcast to {:?}",
                w.shape(),
                e.shape()
            ),
        )
    })?;
    let total = wb
        .to_dtype(lgaa_tensor::DType::F64)?
        .sum_all()?
        .to_scalar_f64()?;
    if total == 0.0 || !total.is_finite() {
        return Err(Error::arg(op, format!("weights sum to {total}")));
    }
    e.broadcast_mul(&Var::constant(w.to_dtype(e.value().dtype())?))?
        .sum_all()?
        .scale(1.0 / total)
}

/// torch `mse_loss` (mean), optionally weighted/masked (see `weighted_mean`).
pub fn mse(pred: &Var, target: &Var, weight: Option<&Tensor>) -> Result<Var> {
    same_shape("mse", pred, target)?;
    let d = pred.sub(target)?;
    weighted_mean("mse", &d.mul(&d)?, weight)
}

/// torch `l1_loss` (mean; gradient sign(x − y), 0 at ties), optionally weighted/masked.
pub fn l1(pred: &Var, target: &Var, weight: Option<&Tensor>) -> Result<Var> {
    same_shape("l1", pred, target)?;
    weighted_mean("l1", &pred.sub(target)?.abs()?, weight)
}

/// torch `binary_cross_entropy` (mean): each log clamped at −100; the backward is torch's
/// `(p − y) / max(p(1 − p), 1e-12)` (docs/facts.md §7), which is what training with it in PyTorch sees.
pub fn bce(p: &Var, y: &Var, weight: Option<&Tensor>) -> Result<Var> {
    same_shape("bce", p, y)?;
    let pv = p.value();
    // Probabilities in [0, 1] (NaN fails too), checked on every device: at once on the CPU, at
    // the step's read on wgpu.
    pv.check_range("bce: probabilities", 0.0, 1.0)?;
    let (pt, yt) = (pv.clone(), y.value().clone());
    let logp = pt.log()?.clamp(-100.0, f64::INFINITY)?;
    let log1mp = pt
        .scale(-1.0)?
        .add_scalar(1.0)?
        .log()?
        .clamp(-100.0, f64::INFINITY)?;
    let one_m_y = yt.scale(-1.0)?.add_scalar(1.0)?;
    let value = yt.mul(&logp)?.add(&one_m_y.mul(&log1mp)?)?.neg()?;
    let track_y = y.is_tracked();
    let elem = Var::from_op("binary_cross_entropy", value, &[p, y], move |g| {
        // torch's EPSILON is the f32 constant 1e-12 (≈ 9.99999996e-13), also for f64 inputs.
        let denom = pt
            .mul(&pt.scale(-1.0)?.add_scalar(1.0)?)?
            .clamp(1e-12f32 as f64, f64::INFINITY)?;
        let gp = g.mul(&pt.sub(&yt)?.div(&denom)?)?;
        // ∂/∂y = log(1 − p) − log p with the clamped logs (torch's target gradient).
        let gy = if track_y {
            Some(g.mul(&log1mp.sub(&logp)?)?)
        } else {
            None
        };
        Ok(vec![Some(gp), gy])
    });
    weighted_mean("bce", &elem, weight)
}

/// torch `binary_cross_entropy_with_logits` (mean), stable form
/// `max(x, 0) − x·y + log(1 + exp(−|x|))`; gradient `σ(x) − y`.
pub fn bce_with_logits(x: &Var, y: &Var, weight: Option<&Tensor>) -> Result<Var> {
    same_shape("bce_with_logits", x, y)?;
    let elem = x
        .relu()?
        .sub(&x.mul(y)?)?
        .add(&x.abs()?.neg()?.exp()?.add_scalar(1.0)?.log()?)?;
    weighted_mean("bce_with_logits", &elem, weight)
}

/// PSNR in dB per image of `[B, …]` tensors with data range `max_val` (no graph).
pub fn psnr(a: &Tensor, b: &Tensor, max_val: f64) -> Result<Tensor> {
    if a.shape() != b.shape() || a.rank() == 0 {
        return Err(Error::shape(
            "psnr",
            format!("{:?} vs {:?}", a.shape(), b.shape()),
        ));
    }
    let d = a
        .to_dtype(lgaa_tensor::DType::F64)?
        .sub(&b.to_dtype(lgaa_tensor::DType::F64)?)?;
    let axes: Vec<usize> = (1..a.rank()).collect();
    let mse = d.mul(&d)?.mean(&axes, false)?;
    // 10·log10(L² / mse); identical images give +inf, as torch/kornia.
    mse.log()?
        .scale(-10.0 / std::f64::consts::LN_10)?
        .add_scalar(20.0 * max_val.log10())
}
