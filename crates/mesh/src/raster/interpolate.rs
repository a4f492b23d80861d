//! `interpolate`: vertex attributes at the rasterized barycentrics, differentiable in the attributes
//! and, through the barycentrics of each pixel's (fixed) triangle, in the vertex positions.

use super::rasterize::edge_vectors;
use super::{check_faces, check_float, pixel_ray, read_positions, to_camera, to_tensor};
use super::{Rasterization, TILE};
use glam::DVec3;
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_render::Camera;
use lgaa_tensor::{Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

const OP: &str = "interpolate";

/// Interpolates `attr [N, C]` (f32 or f64) over the faces seen in `rast` (from [`super::rasterize`]
/// on the same `positions [N, 3]`, `faces` and `cameras`) into `[V, C, H, W]` of `attr`'s dtype:
/// `Σ b_k·attr[f_k]` on covered pixels, 0 on the background. The barycentrics are recomputed from
/// `positions` for each pixel's triangle, so both inputs get gradients.
pub fn interpolate(
    attr: &Var,
    positions: &Var,
    faces: &[[u32; 3]],
    rast: &Arc<Rasterization>,
    cameras: &[Camera],
) -> Result<Var> {
    let n = positions.shape().first().copied().unwrap_or(0);
    let s = attr.shape();
    if s.len() != 2 || s[0] != n {
        return Err(Error::shape(
            OP,
            format!("attr: expected [N, C] with N = {n} (the positions' count), got {s:?}"),
        ));
    }
    check_float(OP, "attr", attr.value())?;
    check_faces(OP, faces, n)?;
    rast.check(OP, cameras, faces.len())?;
    let op = InterpolateOp {
        faces: faces.to_vec(),
        rast: rast.clone(),
        cameras: cameras.to_vec(),
        #[cfg(feature = "wgpu")]
        gpu: super::gpu_ops::Cache::new(),
    };
    let mut out = apply_custom(Arc::new(op), &[attr, positions])?;
    out.pop()
        .ok_or_else(|| Error::arg(OP, "the op returned no output"))
}

struct InterpolateOp {
    faces: Vec<[u32; 3]>,
    rast: Arc<Rasterization>,
    cameras: Vec<Camera>,
    /// The faces, rasterization and cameras on the device, uploaded by a wgpu forward.
    #[cfg(feature = "wgpu")]
    gpu: super::gpu_ops::Cache<super::gpu_ops::InterpData>,
}

/// One pixel's barycentrics recomputed from the camera-space vertices: `(b, e, Σe, r)`.
struct PixelBary {
    b: [f64; 3],
    s: f64,
    r: DVec3,
    p: [DVec3; 3],
}

impl InterpolateOp {
    #[cfg(feature = "wgpu")]
    fn gpu_call(&self) -> super::gpu_ops::InterpCall<'_> {
        super::gpu_ops::InterpCall {
            op: OP,
            faces: &self.faces,
            rast: &self.rast,
            cameras: &self.cameras,
            cache: &self.gpu,
        }
    }

    /// Work items: (view, band of `TILE` rows).
    fn bands(&self) -> Vec<(usize, usize)> {
        let bands = self.rast.height.div_ceil(TILE);
        (0..self.rast.views)
            .flat_map(|v| (0..bands).map(move |b| (v, b)))
            .collect()
    }

    fn pixel(
        &self,
        pc: &[DVec3],
        cam: &Camera,
        x: usize,
        y: usize,
        tri: usize,
    ) -> Option<PixelBary> {
        let f = self.faces[tri];
        let p = [pc[f[0] as usize], pc[f[1] as usize], pc[f[2] as usize]];
        let c = edge_vectors(p);
        let r = pixel_ray(cam, x as f64 + 0.5, y as f64 + 0.5);
        let e = [r.dot(c[0]), r.dot(c[1]), r.dot(c[2])];
        let s = e[0] + e[1] + e[2];
        if s == 0.0 {
            return None;
        }
        let (b0, b1) = (e[0] / s, e[1] / s);
        Some(PixelBary {
            b: [b0, b1, 1.0 - b0 - b1],
            s,
            r,
            p,
        })
    }
}

impl CustomOp for InterpolateOp {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let [attr, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let pts = read_positions(OP, positions)?;
        let a = attr.to_vec_f64()?;
        let c = attr.shape()[1];
        let (w, h) = (self.rast.width, self.rast.height);
        let cams: Vec<Vec<DVec3>> = self.cameras.iter().map(|cm| to_camera(cm, &pts)).collect();
        let bands = self.bands();
        let parts: Vec<Vec<f64>> = bands
            .par_iter()
            .map(|&(v, band)| {
                let (y0, y1) = (band * TILE, ((band + 1) * TILE).min(h));
                let mut out = vec![0.0; c * (y1 - y0) * w];
                for y in y0..y1 {
                    for x in 0..w {
                        let t = self.rast.tri_id[(v * h + y) * w + x];
                        if t < 0 {
                            continue;
                        }
                        let Some(pb) = self.pixel(&cams[v], &self.cameras[v], x, y, t as usize)
                        else {
                            continue;
                        };
                        let f = self.faces[t as usize];
                        for ch in 0..c {
                            let mut s = 0.0;
                            for k in 0..3 {
                                s += pb.b[k] * a[f[k] as usize * c + ch];
                            }
                            out[(ch * (y1 - y0) + (y - y0)) * w + x] = s;
                        }
                    }
                }
                out
            })
            .collect();
        let mut img = vec![0.0; self.rast.views * c * h * w];
        for (&(v, band), part) in bands.iter().zip(&parts) {
            let (y0, y1) = (band * TILE, ((band + 1) * TILE).min(h));
            let rows = (y1 - y0) * w;
            for ch in 0..c {
                let dst = (v * c + ch) * h * w + y0 * w;
                img[dst..dst + rows].copy_from_slice(&part[ch * rows..(ch + 1) * rows]);
            }
        }
        Ok(vec![to_tensor(
            img,
            &[self.rast.views, c, h, w],
            attr.dtype(),
        )?])
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let [attr, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let Some(Some(g)) = grad_outputs.first() else {
            return Ok(vec![None, None]);
        };
        let g = g.to_vec_f64()?;
        let pts = read_positions(OP, positions)?;
        let a = attr.to_vec_f64()?;
        let (n, c) = (pts.len(), attr.shape()[1]);
        let (w, h) = (self.rast.width, self.rast.height);
        let cams: Vec<Vec<DVec3>> = self.cameras.iter().map(|cm| to_camera(cm, &pts)).collect();
        let stride = c + 3;
        let bands = self.bands();
        // Per band, in pixel order: (vertex, [d attr (C), d position (3)]) for the 3 corners.
        let parts: Vec<(Vec<u32>, Vec<f64>)> = bands
            .par_iter()
            .map(|&(v, band)| {
                let (y0, y1) = (band * TILE, ((band + 1) * TILE).min(h));
                let cam = &self.cameras[v];
                let rt = cam.r_cw.transpose();
                let (mut ids, mut vals) = (Vec::new(), Vec::new());
                for y in y0..y1 {
                    for x in 0..w {
                        let t = self.rast.tri_id[(v * h + y) * w + x];
                        if t < 0 {
                            continue;
                        }
                        let Some(pb) = self.pixel(&cams[v], cam, x, y, t as usize) else {
                            continue;
                        };
                        let f = self.faces[t as usize];
                        let gpix = |ch: usize| g[((v * c + ch) * h + y) * w + x];
                        // d loss / d b_k.
                        let mut gb = [0.0; 3];
                        for (k, gbk) in gb.iter_mut().enumerate() {
                            for ch in 0..c {
                                *gbk += gpix(ch) * a[f[k] as usize * c + ch];
                            }
                        }
                        // b2 = 1 − b0 − b1; b0 = e0/S, b1 = e1/S, S = e0 + e1 + e2.
                        let (g0, g1) = (gb[0] - gb[2], gb[1] - gb[2]);
                        let m = g0 * pb.b[0] + g1 * pb.b[1];
                        let ge = [(g0 - m) / pb.s, (g1 - m) / pb.s, -m / pb.s];
                        // e_j = r·(P_{j+1} × P_{j+2}).
                        let mut gp = [DVec3::ZERO; 3];
                        for j in 0..3 {
                            let (k1, k2) = ((j + 1) % 3, (j + 2) % 3);
                            gp[k1] += ge[j] * pb.p[k2].cross(pb.r);
                            gp[k2] += ge[j] * pb.r.cross(pb.p[k1]);
                        }
                        for k in 0..3 {
                            ids.push(f[k]);
                            for ch in 0..c {
                                vals.push(pb.b[k] * gpix(ch));
                            }
                            let gw = rt * gp[k];
                            vals.extend_from_slice(&[gw.x, gw.y, gw.z]);
                        }
                    }
                }
                (ids, vals)
            })
            .collect();
        let mut ga = vec![0.0; n * c];
        let mut gpos = vec![0.0; n * 3];
        for (ids, vals) in &parts {
            for (i, &vtx) in ids.iter().enumerate() {
                let row = &vals[i * stride..(i + 1) * stride];
                let vtx = vtx as usize;
                for ch in 0..c {
                    ga[vtx * c + ch] += row[ch];
                }
                for d in 0..3 {
                    gpos[vtx * 3 + d] += row[c + d];
                }
            }
        }
        Ok(vec![
            Some(to_tensor(ga, &[n, c], attr.dtype())?),
            Some(to_tensor(gpos, &[n, 3], positions.dtype())?),
        ])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let [attr, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        Ok(vec![self.gpu_call().forward(d, attr, positions)?])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let [attr, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let Some(Some(g)) = grad_outputs.first() else {
            return Ok(vec![None, None]);
        };
        let [ga, gp] = self.gpu_call().backward(d, attr, positions, g)?;
        Ok(vec![Some(ga), Some(gp)])
    }
}
