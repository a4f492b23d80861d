//! `antialias`: nvdiffrast's analytic antialiasing (Laine et al. 2020, "Modular Primitives for
//! High-Performance Differentiable Rendering", §4.3), the op that gives silhouettes a gradient with
//! respect to the vertex positions.

use super::{check_faces, check_float, read_positions, to_camera, to_tensor};
use super::{Rasterization, TILE};
use glam::{DVec2, DVec3};
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_render::Camera;
use lgaa_tensor::{Error, Result, Tensor};
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::Arc;

const OP: &str = "antialias";

/// How far (in pixels) outside the segment between the two pixel centres a crossing may fall and
/// still count (then clamped onto it): nvdiffrast's 1/16 pixel.
const CROSSING_SLACK: f64 = 1.0 / 16.0;

/// Antialiases `color [V, C, H, W]` (f32 or f64, any channels) rendered with `rast` (from
/// [`super::rasterize`] on the same `positions [N, 3]`, `faces`, `cameras`); returns the same
/// shape and dtype. The rule, per horizontally (right) and vertically (down) adjacent pixel pair
/// `(p0, p1)` whose triangle ids differ:
/// 1. The pair's triangle is the covered one, or where both are covered the nearer (`depth` of
///    `p0` strictly less, else `p1`'s). Coordinates below are screen positions
///    (`u = fx·x/z + cx`, `v = fy·y/z + cy`) relative to the centre of the pixel showing that
///    triangle, with `u` and `v` swapped for a vertical pair.
/// 2. Silhouette edges: an edge is one when its other side has no triangle, or when the triangle
///    across it (found by the unordered vertex pair; the first two faces met in face order count,
///    a third is treated as absent) has its opposite vertex on the same screen side of the edge as
///    this triangle's own third vertex (the surface folds over the edge).
/// 3. Among the triangle's edges that cross the line through the two pixel centres (end points
///    with different sign bits of the perpendicular coordinate), take the one whose crossing lies
///    farthest towards the other pixel; it must be a silhouette edge and more perpendicular than
///    parallel to the pair (`|Δ across| ≥ |Δ along|`), else the pair does nothing.
/// 4. With `dc` the distance from the triangle's pixel centre to the crossing, along the pair,
///    in pixels: a crossing with `−1/16 < dc < 1 + 1/16` is clamped to `[0, 1]`, and
///    `a = s·(1/2 − dc)` with `s = +1` when the triangle is `p0`'s and `−1` when `p1`'s. The pixel
///    `p0` (if `a > 0`) or `p1` (otherwise) gets `a·(color[p1] − color[p0])` added — the colour of
///    the neighbour in proportion to the part of the pixel the edge leaves to it. Contributions of
///    all pairs add up; each reads the input colours.
///
/// Gradients go to the colours and, through `a`, to the screen positions of the chosen edge's two
/// vertices, and on to the world positions through the pinhole projection. They are the exact
/// derivatives of this rule: zero where `dc` was clamped, and `1/Δ across` unregularised
/// (nvdiffrast adds a 1e-3 pixel epsilon there, a difference far below any pixel's scale).
/// Errors: shapes, dtypes or a rasterization that do not match.
pub fn antialias(
    color: &Var,
    positions: &Var,
    faces: &[[u32; 3]],
    rast: &Arc<Rasterization>,
    cameras: &[Camera],
) -> Result<Var> {
    let n = positions.shape().first().copied().unwrap_or(0);
    check_faces(OP, faces, n)?;
    rast.check(OP, cameras, faces.len())?;
    let s = color.shape();
    if s.len() != 4 || s[0] != rast.views || s[2] != rast.height || s[3] != rast.width {
        return Err(Error::shape(
            OP,
            format!(
                "color: expected [{}, C, {}, {}] (the rasterization's views and size), got {s:?}",
                rast.views, rast.height, rast.width
            ),
        ));
    }
    check_float(OP, "color", color.value())?;
    let pts = read_positions(OP, positions.value())?;
    let analysis = Analysis {
        faces,
        opposite: opposite_vertices(faces),
        rast: rast.as_ref(),
        cameras,
    };
    // The blending pairs depend only on the positions' value, so forward and backward share them.
    let op = AntialiasOp {
        items: analysis.items(&pts),
        cameras: cameras.to_vec(),
        hw: rast.width * rast.height,
        pts,
        #[cfg(feature = "wgpu")]
        gpu: super::gpu_ops::Cache::new(),
    };
    let mut out = apply_custom(Arc::new(op), &[color, positions])?;
    out.pop()
        .ok_or_else(|| Error::arg(OP, "the op returned no output"))
}

/// Per undirected edge `(min, max)`: the third vertices of the first two faces on it (distinct
/// vertices, in face order; −1 where fewer). Faces with a repeated vertex are left out.
fn opposite_vertices(faces: &[[u32; 3]]) -> EdgeMap {
    let mut map = EdgeMap::with_capacity_and_hasher(faces.len() * 2, Default::default());
    for f in faces {
        if f[0] == f[1] || f[1] == f[2] || f[2] == f[0] {
            continue;
        }
        for k in 0..3 {
            let (a, b, o) = (f[(k + 1) % 3], f[(k + 2) % 3], f[k] as i64);
            let e = map.entry(edge_key(a, b)).or_insert([-1, -1]);
            if e[0] < 0 {
                e[0] = o;
            } else if e[0] != o && e[1] < 0 {
                e[1] = o;
            }
        }
    }
    map
}

/// Sign bits equal (so +0 and −0 differ, as in the reference kernel).
#[inline]
fn same_sign(a: f64, b: f64) -> bool {
    (a.to_bits() ^ b.to_bits()) >> 63 == 0
}

#[inline]
fn screen(cam: &Camera, p: DVec3) -> DVec2 {
    DVec2::new(cam.fx * p.x / p.z + cam.cx, cam.fy * p.y / p.z + cam.cy)
}

/// One pixel pair that blends.
struct Item {
    view: usize,
    /// In-view pixel indices of the pair.
    q0: usize,
    q1: usize,
    alpha: f64,
    /// The silhouette edge's vertices (in the triangle's order).
    edge: [u32; 2],
    /// Centre of the pixel whose triangle was used.
    centre: DVec2,
    down: bool,
}

/// The undirected edge `(min, max)` as one integer.
#[inline]
fn edge_key(a: u32, b: u32) -> u64 {
    ((a.min(b) as u64) << 32) | a.max(b) as u64
}

/// A multiplicative hash for the edge keys (the default SipHash is several times slower here, and
/// the keys are not adversarial).
#[derive(Default)]
struct EdgeHasher(u64);

impl std::hash::Hasher for EdgeHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u64(&mut self, k: u64) {
        self.0 = (k ^ (k >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.0 ^= self.0 >> 32;
    }
}

type EdgeMap = HashMap<u64, [i64; 2], std::hash::BuildHasherDefault<EdgeHasher>>;

/// What finding the blending pairs needs.
struct Analysis<'a> {
    faces: &'a [[u32; 3]],
    opposite: EdgeMap,
    rast: &'a Rasterization,
    cameras: &'a [Camera],
}

struct AntialiasOp {
    items: Vec<Item>,
    cameras: Vec<Camera>,
    /// Pixels per view.
    hw: usize,
    /// The positions the blending pairs were found for.
    pts: Vec<DVec3>,
    /// The blending pairs and their lists on the device, uploaded by a wgpu forward.
    #[cfg(feature = "wgpu")]
    gpu: super::gpu_ops::Cache<super::gpu_ops::AaData>,
}

impl Item {
    /// The derivatives of `alpha` with respect to the world positions of the edge's two vertices
    /// (`pts`), `None` where the crossing was clamped (no position gradient).
    fn alpha_jacobian(&self, cam: &Camera, pts: &[DVec3]) -> Option<[DVec3; 2]> {
        if self.alpha.abs() >= 0.5 {
            return None;
        }
        let pc = self.edge.map(|i| cam.to_camera(pts[i as usize]));
        let swap = |a: DVec2| if self.down { DVec2::new(a.y, a.x) } else { a };
        let (a, b) = (
            swap(screen(cam, pc[0]) - self.centre),
            swap(screen(cam, pc[1]) - self.centre),
        );
        let (dx, dy) = (b.x - a.x, b.y - a.y);
        // a = s/2 − (x1·Δy − y1·Δx)/Δy, differentiated in (x1, y1, x2, y2).
        let gs = [
            swap(DVec2::new(-b.y / dy, dx * b.y / (dy * dy))),
            swap(DVec2::new(a.y / dy, -dx * a.y / (dy * dy))),
        ];
        Some(std::array::from_fn(|k| {
            let (p, g) = (pc[k], gs[k]);
            // u = fx·x/z + cx, v = fy·y/z + cy.
            let gcam = DVec3::new(
                g.x * cam.fx / p.z,
                g.y * cam.fy / p.z,
                -(g.x * cam.fx * p.x + g.y * cam.fy * p.y) / (p.z * p.z),
            );
            cam.r_cw.transpose() * gcam
        }))
    }
}

impl Analysis<'_> {
    /// The vertex across edge `(a, b)` from `own`, if any.
    fn across(&self, a: u32, b: u32, own: u32) -> Option<u32> {
        if a == b {
            return None;
        }
        let e = self.opposite.get(&edge_key(a, b))?;
        let own = own as i64;
        let other = if e[0] == own {
            e[1]
        } else if e[1] == own {
            e[0]
        } else {
            -1
        };
        (other >= 0).then_some(other as u32)
    }

    /// The blending pairs of every view, in (view, band of rows, pixel, right-then-down) order.
    fn items(&self, pts: &[DVec3]) -> Vec<Item> {
        let (w, h) = (self.rast.width, self.rast.height);
        let bands = h.div_ceil(TILE);
        let work: Vec<(usize, usize)> = (0..self.rast.views)
            .flat_map(|v| (0..bands).map(move |b| (v, b)))
            .collect();
        let cams: Vec<Vec<DVec3>> = self.cameras.iter().map(|c| to_camera(c, pts)).collect();
        let parts: Vec<Vec<Item>> = work
            .par_iter()
            .map(|&(v, band)| {
                let mut out = Vec::new();
                for y in band * TILE..((band + 1) * TILE).min(h) {
                    for x in 0..w {
                        if x + 1 < w {
                            out.extend(self.pair(&cams[v], v, x, y, false));
                        }
                        if y + 1 < h {
                            out.extend(self.pair(&cams[v], v, x, y, true));
                        }
                    }
                }
                out
            })
            .collect();
        parts.into_iter().flatten().collect()
    }

    /// The analysis of the pair `(x, y)`–`(x + 1, y)` (or `(x, y + 1)` when `down`).
    fn pair(&self, pc: &[DVec3], v: usize, x: usize, y: usize, down: bool) -> Option<Item> {
        let (w, h) = (self.rast.width, self.rast.height);
        let q0 = y * w + x;
        let q1 = if down { q0 + w } else { q0 + 1 };
        let base = v * h * w;
        let (t0, t1) = (self.rast.tri_id[base + q0], self.rast.tri_id[base + q1]);
        if t0 == t1 {
            return None;
        }
        let mut tri = if t0 >= 0 { t0 } else { t1 };
        if t0 >= 0 && t1 >= 0 {
            tri = if self.rast.depth[base + q0] < self.rast.depth[base + q1] {
                t0
            } else {
                t1
            };
        }
        let use1 = tri == t1;
        let (px, py) = match (use1, down) {
            (false, _) => (x, y),
            (true, false) => (x + 1, y),
            (true, true) => (x, y + 1),
        };
        let cam = &self.cameras[v];
        let centre = DVec2::new(px as f64 + 0.5, py as f64 + 0.5);
        let f = self.faces[tri as usize];
        let s = |i: u32| screen(cam, pc[i as usize]) - centre;
        let p = [s(f[0]), s(f[1]), s(f[2])];
        let opp = [
            self.across(f[2], f[1], f[0]),
            self.across(f[0], f[2], f[1]),
            self.across(f[1], f[0], f[2]),
        ];
        let o: [DVec2; 3] = std::array::from_fn(|k| opp[k].map_or(p[k], s));
        let cross =
            |a: DVec2, b: DVec2, c: DVec2| (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
        let bb = cross(p[0], p[1], p[2]);
        // The wing (opposite vertex, then the edge in this triangle's order) against the triangle.
        let sil: [bool; 3] =
            std::array::from_fn(|k| same_sign(cross(o[k], p[(k + 1) % 3], p[(k + 2) % 3]), bb));
        if !sil.iter().any(|&b| b) {
            return None;
        }
        let q = if down {
            p.map(|a| DVec2::new(a.y, a.x))
        } else {
            p
        };
        let ds = if use1 { -1.0 } else { 1.0 };
        let mut ratio = [f64::NEG_INFINITY; 3];
        let mut steep = [false; 3];
        for k in 0..3 {
            let (a, b) = (q[(k + 1) % 3], q[(k + 2) % 3]);
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            if !same_sign(a.y, b.y) && dy != 0.0 {
                ratio[k] = ds * (a.x * dy - a.y * dx) / dy;
            }
            steep[k] = dy.abs() >= dx.abs();
        }
        let di = if ratio[2] > ratio[0] && ratio[2] > ratio[1] {
            2
        } else if ratio[1] > ratio[0] {
            1
        } else {
            0
        };
        let dc = ratio[di];
        if !(sil[di] && steep[di] && dc > -CROSSING_SLACK && dc < 1.0 + CROSSING_SLACK) {
            return None;
        }
        let dc = dc.clamp(0.0, 1.0);
        Some(Item {
            view: v,
            q0,
            q1,
            alpha: ds * (0.5 - dc),
            edge: [f[(di + 1) % 3], f[(di + 2) % 3]],
            centre,
            down,
        })
    }
}

impl CustomOp for AntialiasOp {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let [color, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let _ = positions;
        let mut out = color.to_vec_f64()?;
        let c = color.shape()[1];
        let hw = self.hw;
        // Each pair reads the input colours, so the order of the additions is the only coupling.
        let input = color.to_vec_f64()?;
        for it in &self.items {
            let target = if it.alpha > 0.0 { it.q0 } else { it.q1 };
            for ch in 0..c {
                let plane = (it.view * c + ch) * hw;
                out[plane + target] += it.alpha * (input[plane + it.q1] - input[plane + it.q0]);
            }
        }
        Ok(vec![to_tensor(out, color.shape(), color.dtype())?])
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let [color, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let Some(Some(g)) = grad_outputs.first() else {
            return Ok(vec![None, None]);
        };
        let g = g.to_vec_f64()?;
        let pts = read_positions(OP, positions)?;
        let col = color.to_vec_f64()?;
        let c = color.shape()[1];
        let hw = self.hw;
        let mut gc = g.clone();
        let mut gp = vec![DVec3::ZERO; pts.len()];
        for it in &self.items {
            let target = if it.alpha > 0.0 { it.q0 } else { it.q1 };
            let mut dd = 0.0;
            for ch in 0..c {
                let plane = (it.view * c + ch) * hw;
                let gy = g[plane + target];
                dd += gy * (col[plane + it.q1] - col[plane + it.q0]);
                gc[plane + it.q0] -= it.alpha * gy;
                gc[plane + it.q1] += it.alpha * gy;
            }
            // A clamped crossing has no position gradient.
            if dd == 0.0 {
                continue;
            }
            if let Some(j) = it.alpha_jacobian(&self.cameras[it.view], &pts) {
                for (k, jk) in j.into_iter().enumerate() {
                    gp[it.edge[k] as usize] += jk * dd;
                }
            }
        }
        let gp: Vec<f64> = gp.iter().flat_map(|v| [v.x, v.y, v.z]).collect();
        Ok(vec![
            Some(to_tensor(gc, color.shape(), color.dtype())?),
            Some(to_tensor(gp, &[pts.len(), 3], positions.dtype())?),
        ])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let [color, _positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let pairs = || self.gpu_pairs();
        Ok(vec![self.gpu_call(color, &pairs).forward(d, color)?])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let [color, positions] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let Some(Some(g)) = grad_outputs.first() else {
            return Ok(vec![None, None]);
        };
        let pairs = || self.gpu_pairs();
        let [gc, gp] = self
            .gpu_call(color, &pairs)
            .backward(d, color, g, positions.dtype())?;
        Ok(vec![Some(gc), Some(gp)])
    }
}

#[cfg(feature = "wgpu")]
impl AntialiasOp {
    /// The blending pairs for the device, with their position derivatives in f64.
    fn gpu_pairs(&self) -> Vec<super::gpu_ops::AaPair> {
        self.items
            .iter()
            .map(|it| super::gpu_ops::AaPair {
                view: it.view,
                q0: it.q0,
                q1: it.q1,
                alpha: it.alpha,
                edge: it.edge,
                jac: it.alpha_jacobian(&self.cameras[it.view], &self.pts),
            })
            .collect()
    }

    fn gpu_call<'a>(
        &'a self,
        color: &Tensor,
        pairs: &'a dyn Fn() -> Vec<super::gpu_ops::AaPair>,
    ) -> super::gpu_ops::AaCall<'a> {
        super::gpu_ops::AaCall {
            op: OP,
            hw: self.hw,
            views: color.shape()[0],
            vertices: self.pts.len(),
            pairs,
            cache: &self.gpu,
        }
    }
}
