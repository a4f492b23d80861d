//! The 2DGS geometry regularisers on rendered images (docs/facts.md §6, §7), composed from differentiable
//! `Var` ops so they train the splats through [`crate::render_splats`].

use crate::camera::Camera;
use lgaa_autodiff::Var;
use lgaa_tensor::{Error, Result, Tensor};

/// Depth-distortion loss: the mean of the rendered distortion map `[V, 1, H, W]`.
pub fn distortion_loss(distortion: &Var) -> Result<Var> {
    distortion.mean_all()
}

fn check4(name: &str, v: &Var, views: usize, ch: usize) -> Result<(usize, usize)> {
    let s = v.shape();
    if s.len() != 4 || s[0] != views || s[1] != ch {
        return Err(Error::shape(
            "normal_consistency",
            format!("`{name}` has shape {s:?}, expected [{views}, {ch}, H, W]"),
        ));
    }
    Ok((s[2], s[3]))
}

/// The surface normal of a depth map `[V, 1, H, W]` (camera-space z per pixel) in camera space:
/// pixels back-projected with each view's intrinsics (pixel centres at `i + 0.5`), central
/// differences `dP/dv × dP/du` (which faces the camera in OpenCV axes, like the rendered normals),
/// normalised as torch `F.normalize` (`x / max(|x|, 1e-12)`). Returns the interior
/// `[V, 3, H−2, W−2]`; the official implementation pads the one-pixel border with zeros.
pub fn depth_to_normal(depth: &Var, cameras: &[Camera]) -> Result<Var> {
    let v = cameras.len();
    let (h, w) = check4("depth", depth, v, 1)?;
    if h < 3 || w < 3 {
        return Err(Error::shape(
            "depth_to_normal",
            format!("needs at least 3×3 pixels, got {h}×{w}"),
        ));
    }
    let mut normals = Vec::with_capacity(v);
    for (vi, cam) in cameras.iter().enumerate() {
        if cam.width != w || cam.height != h {
            return Err(Error::shape(
                "depth_to_normal",
                format!(
                    "camera {vi} is {}×{}, the depth map {w}×{h}",
                    cam.width, cam.height
                ),
            ));
        }
        let z = depth.narrow(0, vi, 1)?;
        let gx: Vec<f64> = (0..h * w)
            .map(|i| ((i % w) as f64 + 0.5 - cam.cx) / cam.fx)
            .collect();
        let gy: Vec<f64> = (0..h * w)
            .map(|i| ((i / w) as f64 + 0.5 - cam.cy) / cam.fy)
            .collect();
        let dt = depth.value().dtype();
        let gx = Var::constant(
            Tensor::from_vec(gx, &[1, 1, h, w])?
                .to_dtype(dt)?
                .to_device(depth.value().device())?,
        );
        let gy = Var::constant(
            Tensor::from_vec(gy, &[1, 1, h, w])?
                .to_dtype(dt)?
                .to_device(depth.value().device())?,
        );
        let p = [z.mul(&gx)?, z.mul(&gy)?, z.clone()];
        // Central differences on the interior: along x (u) and along y (v).
        let du: Vec<Var> = p
            .iter()
            .map(|c| {
                c.narrow(2, 1, h - 2)?
                    .narrow(3, 2, w - 2)?
                    .sub(&c.narrow(2, 1, h - 2)?.narrow(3, 0, w - 2)?)
            })
            .collect::<Result<_>>()?;
        let dv: Vec<Var> = p
            .iter()
            .map(|c| {
                c.narrow(2, 2, h - 2)?
                    .narrow(3, 1, w - 2)?
                    .sub(&c.narrow(2, 0, h - 2)?.narrow(3, 1, w - 2)?)
            })
            .collect::<Result<_>>()?;
        let n = [
            dv[1].mul(&du[2])?.sub(&dv[2].mul(&du[1])?)?,
            dv[2].mul(&du[0])?.sub(&dv[0].mul(&du[2])?)?,
            dv[0].mul(&du[1])?.sub(&dv[1].mul(&du[0])?)?,
        ];
        // max(|n|, 1e-12) as sqrt(max(|n|², 1e-24)): clamping first keeps sqrt's derivative finite
        // where the depth is flat or zero (background), where |n| = 0.
        let norm = n[0]
            .mul(&n[0])?
            .add(&n[1].mul(&n[1])?)?
            .add(&n[2].mul(&n[2])?)?
            .clamp(1e-24, f64::INFINITY)?
            .sqrt()?;
        let unit: Vec<Var> = n.iter().map(|c| c.div(&norm)).collect::<Result<_>>()?;
        normals.push(Var::cat(&unit.iter().collect::<Vec<_>>(), 1)?);
    }
    Var::cat(&normals.iter().collect::<Vec<_>>(), 0)
}

/// Normal consistency (2DGS): `mean(1 − n_rendered · n_surface)` over all `V·H·W` pixels, with
/// `n_surface` from [`depth_to_normal`] of the expected or median depth (the caller chooses), scaled
/// by the **detached** alpha as the official `surf_normal * render_alpha.detach()`, and zero on the
/// one-pixel border (so border pixels contribute the constant 1, as in the official zero padding).
/// `normal_cam [V,3,H,W]` is the rendered (alpha-weighted, camera-space) normal.
pub fn normal_consistency(
    normal_cam: &Var,
    depth: &Var,
    alpha: &Var,
    cameras: &[Camera],
) -> Result<Var> {
    let v = cameras.len();
    let (h, w) = check4("normal_cam", normal_cam, v, 3)?;
    if check4("depth", depth, v, 1)? != (h, w) || check4("alpha", alpha, v, 1)? != (h, w) {
        return Err(Error::shape(
            "normal_consistency",
            format!(
                "normal {:?}, depth {:?} and alpha {:?} must share H, W",
                normal_cam.shape(),
                depth.shape(),
                alpha.shape()
            ),
        ));
    }
    let total = (v * h * w) as f64;
    if h < 3 || w < 3 {
        // Only border pixels: the loss is the constant 1.
        return Ok(Var::constant(Tensor::full(
            1.0,
            &[],
            depth.value().dtype(),
            depth.value().device(),
        )?));
    }
    let n_s = depth_to_normal(depth, cameras)?;
    let a = alpha.detach().narrow(2, 1, h - 2)?.narrow(3, 1, w - 2)?;
    let n_r = normal_cam.narrow(2, 1, h - 2)?.narrow(3, 1, w - 2)?;
    let dot = n_r.mul(&n_s.broadcast_mul(&a)?)?.sum_all()?;
    // Σ(1 − dot) over all pixels = V·H·W − Σ dot (the border's dot is 0).
    dot.scale(-1.0 / total)?.add_scalar(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;
    use lgaa_autodiff::gradcheck;
    use lgaa_tensor::{DType, Device};

    fn cams(v: usize, w: usize, h: usize) -> Vec<Camera> {
        (0..v)
            .map(|i| Camera::orbit(0.2, 1.3 * i as f64, 2.0, 0.8, w, h).unwrap())
            .collect()
    }

    #[test]
    fn normal_consistency_matches_finite_differences() {
        let c = cams(2, 6, 5);
        let normal = Tensor::randn(1, 0.0, 1.0, &[2, 3, 5, 6], DType::F64, &Device::Cpu).unwrap();
        let depth = Tensor::rand(2, 1.5, 2.5, &[2, 1, 5, 6], DType::F64, &Device::Cpu).unwrap();
        let alpha = Tensor::rand(3, 0.1, 1.0, &[2, 1, 5, 6], DType::F64, &Device::Cpu).unwrap();
        let alpha_v = Var::constant(alpha);
        let r = gradcheck(
            |x| normal_consistency(&x[0], &x[1], &alpha_v, &c),
            &[normal, depth],
            1e-6,
        )
        .unwrap();
        assert!(r.worst_error < 1e-6, "inputs: normal, depth: {r}");
    }

    #[test]
    fn plane_depth_gives_its_normal_and_zero_interior_loss() {
        // Depth of the plane n·X = d0 (camera space) along each pixel's ray; n faces the camera.
        let (w, h) = (9, 7);
        let c = cams(1, w, h);
        let n = DVec3::new(0.3, -0.2, -1.0).normalize();
        let d0 = -2.0;
        let cam = &c[0];
        let depth: Vec<f64> = (0..h * w)
            .map(|i| {
                let dir = DVec3::new(
                    ((i % w) as f64 + 0.5 - cam.cx) / cam.fx,
                    ((i / w) as f64 + 0.5 - cam.cy) / cam.fy,
                    1.0,
                );
                d0 / n.dot(dir)
            })
            .collect();
        let depth = Var::constant(Tensor::from_vec(depth, &[1, 1, h, w]).unwrap());
        let ns = depth_to_normal(&depth, &c)
            .unwrap()
            .value()
            .to_vec_f64()
            .unwrap();
        let m = (h - 2) * (w - 2);
        for i in 0..m {
            let got = DVec3::new(ns[i], ns[m + i], ns[2 * m + i]);
            assert!(
                (got - n).length() < 1e-12,
                "interior pixel {i}: surface normal {got:?} vs plane {n:?}"
            );
        }
        let mut nr = vec![0.0; 3 * h * w];
        for i in 0..h * w {
            for k in 0..3 {
                nr[k * h * w + i] = n[k];
            }
        }
        let nr = Var::constant(Tensor::from_vec(nr, &[1, 3, h, w]).unwrap());
        let alpha = Var::constant(Tensor::ones(&[1, 1, h, w], DType::F64, &Device::Cpu).unwrap());
        let loss = normal_consistency(&nr, &depth, &alpha, &c)
            .unwrap()
            .value()
            .to_scalar_f64()
            .unwrap();
        let border = (h * w - m) as f64 / (h * w) as f64;
        assert!(
            (loss - border).abs() < 1e-12,
            "loss {loss} should be the border fraction {border}"
        );
    }

    #[test]
    fn zero_depth_background_gives_finite_gradients() {
        let c = cams(1, 5, 5);
        let mut z = vec![0.0; 25];
        z[12] = 2.0;
        let depth = Var::param(Tensor::from_vec(z, &[1, 1, 5, 5]).unwrap());
        let normal = Var::param(Tensor::ones(&[1, 3, 5, 5], DType::F64, &Device::Cpu).unwrap());
        let alpha = Var::constant(Tensor::ones(&[1, 1, 5, 5], DType::F64, &Device::Cpu).unwrap());
        let g = normal_consistency(&normal, &depth, &alpha, &c)
            .unwrap()
            .backward()
            .unwrap();
        let gz = g.get(&depth).unwrap().to_vec_f64().unwrap();
        assert!(gz.iter().all(|x| x.is_finite()), "depth gradient {gz:?}");
    }

    #[test]
    fn shape_errors_name_the_input() {
        let c = cams(1, 4, 4);
        let z = Var::constant(Tensor::ones(&[1, 1, 4, 4], DType::F64, &Device::Cpu).unwrap());
        let bad = Var::constant(Tensor::ones(&[1, 2, 4, 4], DType::F64, &Device::Cpu).unwrap());
        let e = normal_consistency(&bad, &z, &z, &c)
            .unwrap_err()
            .to_string();
        assert!(e.contains("normal_cam"), "{e}");
    }
}
