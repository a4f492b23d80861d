//! SSIM with a fused forward and an analytic backward (no graph of filtered intermediates).
//!
//! 11-tap Gaussian window, σ = 1.5, C1 = 0.01², C2 = 0.03² (data range 1), docs/facts.md §7. Two variants,
//! named for where they come from:
//! - [`SsimVariant::Gs3d`]: the 3DGS training loss — zero padding, loss `1 − mean(ssim)`;
//! - [`SsimVariant::Kornia`]: `kornia.metrics.ssim` — reflect-101 padding, `eps = 1e-12` added to the
//!   denominator — and `kornia.losses.ssim_loss = mean(clamp((1 − ssim)/2, 0, 1))`.
//!
//! Interiors agree; borders differ.
//!
//! Backward. With filtered moments m1 = G∗x, m2 = G∗y, m11 = G∗x², m22 = G∗y², m12 = G∗xy and
//! μ = m, σx² = m11 − m1², σxy = m12 − m1m2, the map is S = A1·A2 / D with A1 = 2μxμy + C1,
//! A2 = 2σxy + C2, D = B1·B2 + eps, B1 = μx² + μy² + C1, B2 = σx² + σy² + C2. Then
//! ∂S/∂μx = (2μy·A2 − 2μx·S·B2)/D, ∂S/∂σxy = 2A1/D, ∂S/∂σx² = −S·B1/D, and by the chain rule through
//! the moments: ∂L/∂x = Gᵀ(w·∂S/∂m1) + 2x·Gᵀ(w·∂S/∂m11) + y·Gᵀ(w·∂S/∂m12), with ∂S/∂m1 =
//! ∂S/∂μx − 2μx·∂S/∂σx² − μy·∂S/∂σxy, ∂S/∂m11 = ∂S/∂σx², ∂S/∂m12 = ∂S/∂σxy (symmetrically for y).
//! Gᵀ is the exact adjoint of the padded filter ([`crate::filter::filter2d_adjoint`]).
//! Kernels run in f64 whatever the storage dtype, so the variance cancellation is harmless.

use crate::filter::{filter2d, filter2d_adjoint, gaussian_window, Border};
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{Conv2dParams, DType, Error, PadMode, Result, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

pub const WINDOW: usize = 11;
pub const SIGMA: f64 = 1.5;
pub const C1: f64 = 0.01 * 0.01;
pub const C2: f64 = 0.03 * 0.03;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SsimVariant {
    /// 3DGS: zero padding, loss `1 − mean(ssim)`.
    Gs3d,
    /// kornia: reflect-101 padding, eps 1e-12, loss `mean(clamp((1 − ssim)/2, 0, 1))`.
    Kornia,
}

impl SsimVariant {
    fn border(self) -> Border {
        match self {
            SsimVariant::Gs3d => Border::Zero,
            SsimVariant::Kornia => Border::Reflect101,
        }
    }
    fn eps(self) -> f64 {
        match self {
            SsimVariant::Gs3d => 0.0,
            SsimVariant::Kornia => 1e-12,
        }
    }
}

/// The map as one op: on the CPU a fused f64 kernel with the analytic backward above; on a device
/// without a kernel of its own (wgpu) the same formula in engine ops there (the data never leaves
/// the device), whose graph the forward keeps for the backward.
struct SsimOp {
    variant: SsimVariant,
    /// The engine-op graph of the last device forward: `(x, y, map)`.
    #[cfg_attr(not(feature = "wgpu"), allow(dead_code))]
    graph: std::sync::Mutex<Option<(Var, Var, Var)>>,
}

fn check(op: &'static str, x: &Tensor, y: &Tensor) -> Result<(usize, usize, usize)> {
    if x.shape() != y.shape() || x.rank() != 4 {
        return Err(Error::shape(
            op,
            format!(
                "expects two [B, C, H, W] images of one shape, got {:?} and {:?}",
                x.shape(),
                y.shape()
            ),
        ));
    }
    if x.dtype() != y.dtype() || !x.dtype().is_float() {
        return Err(Error::DTypeMismatch {
            op,
            lhs: x.dtype(),
            rhs: y.dtype(),
        });
    }
    let s = x.shape();
    if s[2] == 0 || s[3] == 0 {
        return Err(Error::shape(op, format!("empty image {:?}", s)));
    }
    Ok((s[0] * s[1], s[2], s[3]))
}

/// Per-plane state both passes need.
struct Moments {
    m1: Vec<f64>,
    m2: Vec<f64>,
    m11: Vec<f64>,
    m22: Vec<f64>,
    m12: Vec<f64>,
}

fn moments(x: &[f64], y: &[f64], h: usize, w: usize, taps: &[f64], border: Border) -> Moments {
    let n = h * w;
    let mut tmp = vec![0.0; n];
    let mut run = |src: &[f64]| {
        let mut out = vec![0.0; n];
        filter2d(src, h, w, taps, border, &mut out, &mut tmp);
        out
    };
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(y).map(|(a, b)| a * b).collect();
    Moments {
        m1: run(x),
        m2: run(y),
        m11: run(&xx),
        m22: run(&yy),
        m12: run(&xy),
    }
}

impl SsimOp {
    fn planes(t: &Tensor) -> Result<Vec<f64>> {
        t.to_vec::<f64>()
    }
}

impl CustomOp for SsimOp {
    fn name(&self) -> &'static str {
        "ssim"
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        _d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let (x, y) = (Var::param(inputs[0].clone()), Var::param(inputs[1].clone()));
        let map = ssim_map_engine(&x, &y, self.variant)?;
        let out = map.value().clone();
        *self
            .graph
            .lock()
            .map_err(|_| Error::arg("ssim", "poisoned state"))? = Some((x, y, map));
        Ok(vec![out])
    }

    /// The vector-Jacobian product of the kept graph: `∂(Σ map·g)/∂(x, y)`.
    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        _d: &lgaa_tensor::wgpu::WgpuDevice,
        _inputs: &[Tensor],
        _outputs: &[Tensor],
        grads: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let (x, y, map) = self
            .graph
            .lock()
            .map_err(|_| Error::arg("ssim", "poisoned state"))?
            .take()
            .ok_or_else(|| Error::arg("ssim", "backward before forward"))?;
        let Some(g) = &grads[0] else {
            return Ok(vec![None, None]);
        };
        let gr = map.mul(&Var::constant(g.clone()))?.sum_all()?.backward()?;
        Ok(vec![gr.get(&x).cloned(), gr.get(&y).cloned()])
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let (x, y) = (inputs[0], inputs[1]);
        let (planes, h, w) = check("ssim", x, y)?;
        let (xs, ys) = (Self::planes(x)?, Self::planes(y)?);
        let taps = gaussian_window(WINDOW, SIGMA);
        let (border, eps) = (self.variant.border(), self.variant.eps());
        let n = h * w;
        let mut out = vec![0.0f64; planes * n];
        out.par_chunks_mut(n).enumerate().for_each(|(p, o)| {
            let m = moments(
                &xs[p * n..(p + 1) * n],
                &ys[p * n..(p + 1) * n],
                h,
                w,
                &taps,
                border,
            );
            for i in 0..n {
                let (mx, my) = (m.m1[i], m.m2[i]);
                let (vx, vy, cxy) = (m.m11[i] - mx * mx, m.m22[i] - my * my, m.m12[i] - mx * my);
                let num = (2.0 * mx * my + C1) * (2.0 * cxy + C2);
                let den = (mx * mx + my * my + C1) * (vx + vy + C2) + eps;
                o[i] = num / den;
            }
        });
        Ok(vec![Tensor::from_vec(out, x.shape())?.to_dtype(x.dtype())?])
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grads: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let Some(g) = &grads[0] else {
            return Ok(vec![None, None]);
        };
        let (x, y) = (&inputs[0], &inputs[1]);
        let (planes, h, w) = check("ssim", x, y)?;
        let (xs, ys, gs) = (Self::planes(x)?, Self::planes(y)?, Self::planes(g)?);
        let taps = gaussian_window(WINDOW, SIGMA);
        let (border, eps) = (self.variant.border(), self.variant.eps());
        let n = h * w;
        let mut dx = vec![0.0f64; planes * n];
        let mut dy = vec![0.0f64; planes * n];
        dx.par_chunks_mut(n)
            .zip(dy.par_chunks_mut(n))
            .enumerate()
            .for_each(|(p, (dxp, dyp))| {
                let (xp, yp, gp) = (
                    &xs[p * n..(p + 1) * n],
                    &ys[p * n..(p + 1) * n],
                    &gs[p * n..(p + 1) * n],
                );
                let m = moments(xp, yp, h, w, &taps, border);
                let (mut g1, mut g2, mut g11, mut g22, mut g12) = (
                    vec![0.0; n],
                    vec![0.0; n],
                    vec![0.0; n],
                    vec![0.0; n],
                    vec![0.0; n],
                );
                for i in 0..n {
                    let (mx, my) = (m.m1[i], m.m2[i]);
                    let (vx, vy, cxy) =
                        (m.m11[i] - mx * mx, m.m22[i] - my * my, m.m12[i] - mx * my);
                    let (a1, a2) = (2.0 * mx * my + C1, 2.0 * cxy + C2);
                    let (b1, b2) = (mx * mx + my * my + C1, vx + vy + C2);
                    let d = b1 * b2 + eps;
                    let s = a1 * a2 / d;
                    let d_mx = (2.0 * my * a2 - 2.0 * mx * s * b2) / d;
                    let d_my = (2.0 * mx * a2 - 2.0 * my * s * b2) / d;
                    let d_cxy = 2.0 * a1 / d;
                    let d_v = -s * b1 / d;
                    let wv = gp[i];
                    g1[i] = wv * (d_mx - 2.0 * mx * d_v - my * d_cxy);
                    g2[i] = wv * (d_my - 2.0 * my * d_v - mx * d_cxy);
                    g11[i] = wv * d_v;
                    g22[i] = wv * d_v;
                    g12[i] = wv * d_cxy;
                }
                let mut tmp = vec![0.0; n];
                let mut adj = |src: &[f64]| {
                    let mut out = vec![0.0; n];
                    filter2d_adjoint(src, h, w, &taps, border, &mut out, &mut tmp);
                    out
                };
                let (a1, a2, a11, a22, a12) = (adj(&g1), adj(&g2), adj(&g11), adj(&g22), adj(&g12));
                for i in 0..n {
                    dxp[i] = a1[i] + 2.0 * xp[i] * a11[i] + yp[i] * a12[i];
                    dyp[i] = a2[i] + 2.0 * yp[i] * a22[i] + xp[i] * a12[i];
                }
            });
        let back =
            |v: Vec<f64>| -> Result<Tensor> { Tensor::from_vec(v, x.shape())?.to_dtype(x.dtype()) };
        Ok(vec![Some(back(dx)?), Some(back(dy)?)])
    }
}

/// The SSIM map `[B, C, H, W]` of two images in [0, 1], differentiable in both (see [`SsimOp`]
/// for how each device computes it).
pub fn ssim_map(x: &Var, y: &Var, variant: SsimVariant) -> Result<Var> {
    let op = SsimOp {
        variant,
        graph: Default::default(),
    };
    Ok(apply_custom(Arc::new(op), &[x, y])?.remove(0))
}

/// [`ssim_map`] through engine ops: the five moments blurred in one batch of planes (pad, then the
/// horizontal and vertical 11-tap passes as convolutions), then the map's formula elementwise.
fn ssim_map_engine(x: &Var, y: &Var, variant: SsimVariant) -> Result<Var> {
    let (planes, h, w) = check("ssim", x.value(), y.value())?;
    let (dt, dev) = (x.value().dtype(), x.value().device().clone());
    let r = WINDOW / 2;
    let mode = match variant.border() {
        Border::Zero => PadMode::Zero,
        Border::Reflect101 => {
            if h <= r || w <= r {
                return Err(Error::shape(
                    "ssim",
                    format!("reflect padding by {r} needs images larger than {r}×{r}, got {h}×{w}"),
                ));
            }
            PadMode::Reflect
        }
    };
    let taps = gaussian_window(WINDOW, SIGMA);
    let kernel = |shape: &[usize]| -> Result<Var> {
        Ok(Var::constant(
            Tensor::from_vec(taps.clone(), shape)?
                .to_dtype(dt)?
                .to_device(&dev)?,
        ))
    };
    let (kx, ky) = (kernel(&[1, 1, 1, WINDOW])?, kernel(&[1, 1, WINDOW, 1])?);
    let flat = |t: &Var| t.reshape(&[planes, 1, h, w]);
    let (xf, yf) = (flat(x)?, flat(y)?);
    let stacked = Var::cat(&[&xf, &yf, &xf.mul(&xf)?, &yf.mul(&yf)?, &xf.mul(&yf)?], 0)?;
    let p = Conv2dParams::default();
    let blurred = stacked
        .pad2d(r, r, r, r, mode)?
        .conv2d(&kx, None, p)?
        .conv2d(&ky, None, p)?;
    let m = |i: usize| blurred.narrow(0, i * planes, planes);
    let (mx, my, m11, m22, m12) = (m(0)?, m(1)?, m(2)?, m(3)?, m(4)?);
    let (mxx, myy, mxy) = (mx.mul(&mx)?, my.mul(&my)?, mx.mul(&my)?);
    let a1 = mxy.scale(2.0)?.add_scalar(C1)?;
    let a2 = m12.sub(&mxy)?.scale(2.0)?.add_scalar(C2)?;
    let b1 = mxx.add(&myy)?.add_scalar(C1)?;
    let b2 = m11.sub(&mxx)?.add(&m22.sub(&myy)?)?.add_scalar(C2)?;
    let den = b1.mul(&b2)?.add_scalar(variant.eps())?;
    a1.mul(&a2)?.div(&den)?.reshape(x.shape())
}

/// The variant's SSIM loss (see [`SsimVariant`]).
pub fn ssim_loss(x: &Var, y: &Var, variant: SsimVariant) -> Result<Var> {
    let map = ssim_map(x, y, variant)?;
    match variant {
        SsimVariant::Gs3d => map.mean_all()?.scale(-1.0)?.add_scalar(1.0),
        SsimVariant::Kornia => map
            .scale(-0.5)?
            .add_scalar(0.5)?
            .clamp(0.0, 1.0)?
            .mean_all(),
    }
}

/// Mean SSIM per image `[B]` without a graph (metrics).
pub fn ssim_metric(x: &Tensor, y: &Tensor, variant: SsimVariant) -> Result<Tensor> {
    let map = lgaa_autodiff::no_grad(|| {
        ssim_map(
            &Var::constant(x.clone()),
            &Var::constant(y.clone()),
            variant,
        )
    })?;
    map.value().to_dtype(DType::F64)?.mean(&[1, 2, 3], false)
}
