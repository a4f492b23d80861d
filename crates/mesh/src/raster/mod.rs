//! A differentiable triangle rasterizer on the CPU with nvdiffrast's semantics (`rasterize`,
//! `interpolate`, `texture`, `antialias`), for pinhole cameras ([`Camera`]: OpenCV axes,
//! `p_c = r_cw·p + t_cw`, pixel `(i, j)` centred at `(i + 0.5, j + 0.5)`) instead of clip space.
//! Everything is f64 inside; the differentiable ops take and return f32 or f64 [`Var`]s, images
//! are `[V, C, H, W]` (V views of one size), and every op is bit-identical on any thread count
//! (fixed work items over rayon, gradients summed in a fixed order).
//!
//! The rules:
//! - [`rasterize`] (no gradient): per pixel centre, the nearest triangle along the pixel's ray
//!   (z-buffer on camera depth, equal depths to the lower triangle id), its perspective-correct
//!   barycentrics `b0, b1` (`b2 = 1 − b0 − b1`, for the face's vertices 0, 1, 2), its camera depth
//!   and its id (`−1` = background). A triangle with any vertex at camera `z < 0.2` (the near plane
//!   of the 2DGS renderer) is skipped whole, not clipped: the rigs here look at an object from
//!   outside it, so no visible triangle crosses the near plane. Both windings are drawn (no
//!   back-face culling), as nvdiffrast draws them. With `P_k` the camera-space vertices and
//!   `r = ((x − cx)/fx, (y − cy)/fy, 1)` the ray of pixel centre `(x, y)`, the edge values
//!   `e_k = r·(P_{k+1} × P_{k+2})` are proportional to the barycentrics of the ray's hit; a pixel is
//!   covered when the three have one sign (zeros included), and then `b_k = e_k / Σe` and the depth
//!   is `P_0·(P_1 × P_2) / Σe`. A shared edge gives its two triangles exactly opposite values, so a
//!   closed mesh leaves no pixel uncovered on its edges. Triangles are binned into 16×16 pixel tiles.
//! - [`interpolate`]: `Σ_k b_k·attr[f_k]` per covered pixel, 0 on the background. For the
//!   rasterized triangle of each pixel (held fixed), the barycentrics are recomputed from the
//!   positions, so the gradient reaches the attributes and, through the barycentrics, the
//!   vertex positions.
//! - [`texture`]: bilinear lookup with clamp-to-edge; texel `k` of `N` is centred at `(k + 0.5)/N`,
//!   `u` runs along the width and `v` along the height (`v = 0` at the top row). Gradients go to the
//!   texels and to `uv`.
//! - [`antialias`]: nvdiffrast's analytic antialiasing (Laine et al. 2020, §4.3), see
//!   [`antialias`]'s doc for the rule.
//! - [`vertex_normals`]: area-weighted vertex normals from engine ops (differentiable).
//! - [`render_normals_alpha`]: the normal-and-alpha image continuous remeshing fits: rasterize,
//!   interpolate `(n + 1)/2` of the vertex normals (not renormalised per pixel), alpha 1 on covered
//!   pixels, 0 on the background, then antialias — the remeshing reference's normals renderer.
//!
//! Devices: every op also runs on wgpu for inputs on a wgpu device, in f32 — [`rasterize`] (see
//! the `gpu` module), and [`interpolate`], [`texture`] and [`antialias`] forward and backward on the
//! device through their custom ops' wgpu kernels (`shaders/mesh_{interp,texture,antialias}.wgsl`;
//! the [`Rasterization`], faces and cameras are uploaded once per call). Their gradients are
//! gathered in a fixed order and bit-identical from run to run, except `texture`'s texel gradients,
//! scattered with float atomics (or a compare-and-swap loop) whose order is the adapter's. Non-finite
//! uv or positions found by a kernel are reported at the next synchronisation. The tolerances
//! against the CPU are measured in `tests/raster_wgpu.rs`. [`vertex_normals`] and
//! [`render_normals_alpha`] keep their tensors on the positions' device.

mod antialias;
#[cfg(feature = "wgpu")]
pub mod gpu;
#[cfg(feature = "wgpu")]
mod gpu_ops;
mod interpolate;
mod rasterize;
mod texture;

pub use antialias::antialias;
pub use interpolate::interpolate;
pub use rasterize::rasterize;
pub use texture::texture;

use glam::DVec3;
use lgaa_autodiff::Var;
use lgaa_render::Camera;
use lgaa_tensor::{DType, Error, Result, Tensor};
use std::sync::Arc;

/// Triangles with a vertex nearer than this camera depth are not drawn (the 2DGS renderer's near
/// plane).
pub const NEAR: f64 = 0.2;

/// Side of the square pixel tiles the triangles are binned into.
pub const TILE: usize = 16;

/// The result of [`rasterize`]: per view and pixel (`[V, H, W]`, row-major), the visible triangle.
#[derive(Clone, Debug, PartialEq)]
pub struct Rasterization {
    pub width: usize,
    pub height: usize,
    pub views: usize,
    /// Face index, `−1` where no triangle covers the pixel centre.
    pub tri_id: Vec<i32>,
    /// Perspective-correct barycentrics `(b0, b1)` of the face's vertices 0 and 1 (0 on background).
    pub bary: Vec<[f64; 2]>,
    /// Camera depth `z` of the hit (0 on background).
    pub depth: Vec<f64>,
}

impl Rasterization {
    /// Number of pixels over all views.
    pub fn len(&self) -> usize {
        self.views * self.height * self.width
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks that the rasterization matches `cameras` (count and size) and its own arrays.
    fn check(&self, op: &'static str, cameras: &[Camera], faces: usize) -> Result<()> {
        let cam = check_cameras(op, cameras)?;
        if self.views != cameras.len() || self.width != cam.width || self.height != cam.height {
            return Err(Error::arg(
                op,
                format!(
                    "rasterization is {} views of {}×{}, cameras are {} of {}×{}",
                    self.views,
                    self.width,
                    self.height,
                    cameras.len(),
                    cam.width,
                    cam.height
                ),
            ));
        }
        let n = self.len();
        if self.tri_id.len() != n || self.bary.len() != n || self.depth.len() != n {
            return Err(Error::arg(
                op,
                format!(
                    "rasterization arrays have {}/{}/{} entries (tri_id/bary/depth), expected {n}",
                    self.tri_id.len(),
                    self.bary.len(),
                    self.depth.len()
                ),
            ));
        }
        if let Some(p) = self
            .tri_id
            .iter()
            .position(|&t| t < -1 || (t >= 0 && t as usize >= faces))
        {
            return Err(Error::arg(
                op,
                format!(
                    "rasterization pixel {p} has tri_id {}, but there are {faces} faces",
                    self.tri_id[p]
                ),
            ));
        }
        Ok(())
    }
}

/// The first camera, after checking that there is one and that all have its size.
pub(crate) fn check_cameras<'a>(op: &'static str, cameras: &'a [Camera]) -> Result<&'a Camera> {
    let first = cameras
        .first()
        .ok_or_else(|| Error::arg(op, "cameras: none given"))?;
    for (v, c) in cameras.iter().enumerate() {
        if !c.same_size(first) {
            return Err(Error::arg(
                op,
                format!(
                    "cameras: camera {v} is {}×{}, camera 0 is {}×{}: views are stacked, sizes \
                     must match",
                    c.width, c.height, first.width, first.height
                ),
            ));
        }
    }
    Ok(first)
}

/// The `[N, 3]` positions as f64 points, rejecting other shapes and non-finite values.
pub(crate) fn read_positions(op: &'static str, positions: &Tensor) -> Result<Vec<DVec3>> {
    let s = positions.shape();
    if s.len() != 2 || s[1] != 3 {
        return Err(Error::shape(
            op,
            format!("positions: expected [N, 3], got {s:?}"),
        ));
    }
    check_float(op, "positions", positions)?;
    let v = positions.to_vec_f64()?;
    let pts: Vec<DVec3> = v
        .chunks_exact(3)
        .map(|c| DVec3::new(c[0], c[1], c[2]))
        .collect();
    if let Some(i) = pts.iter().position(|p| !p.is_finite()) {
        return Err(Error::arg(
            op,
            format!("positions: vertex {i} is {:?}, expected finite", pts[i]),
        ));
    }
    Ok(pts)
}

/// Every face index below the vertex count.
pub(crate) fn check_faces(op: &'static str, faces: &[[u32; 3]], vertices: usize) -> Result<()> {
    for (f, tri) in faces.iter().enumerate() {
        if let Some(&i) = tri.iter().find(|&&i| i as usize >= vertices) {
            return Err(Error::arg(
                op,
                format!("faces: face {f} {tri:?} has index {i}, but there are {vertices} vertices"),
            ));
        }
    }
    if faces.len() > i32::MAX as usize {
        return Err(Error::arg(
            op,
            format!(
                "faces: {} faces, at most {} supported",
                faces.len(),
                i32::MAX
            ),
        ));
    }
    Ok(())
}

pub(crate) fn check_float(op: &'static str, what: &str, t: &Tensor) -> Result<()> {
    match t.dtype() {
        DType::F32 | DType::F64 => Ok(()),
        d => Err(Error::DType {
            op,
            dtype: d,
            details: format!(" ({what}: f32 or f64 expected)"),
        }),
    }
}

/// f64 data to a tensor of `dtype` (f32 stays f32, anything else becomes f64).
pub(crate) fn to_tensor(data: Vec<f64>, shape: &[usize], dtype: DType) -> Result<Tensor> {
    let dt = if dtype == DType::F32 {
        DType::F32
    } else {
        DType::F64
    };
    Tensor::from_vec(data, shape)?.to_dtype(dt)
}

/// The ray of continuous pixel position `(x, y)` in camera space, scaled to camera depth 1.
#[inline]
pub(crate) fn pixel_ray(cam: &Camera, x: f64, y: f64) -> DVec3 {
    DVec3::new((x - cam.cx) / cam.fx, (y - cam.cy) / cam.fy, 1.0)
}

/// All vertices in the camera's frame.
pub(crate) fn to_camera(cam: &Camera, pts: &[DVec3]) -> Vec<DVec3> {
    pts.iter().map(|&p| cam.to_camera(p)).collect()
}

/// Per-vertex normals as the remeshing reference computes them: at each vertex the sum of the
/// unnormalised normals `(v1 − v0) × (v2 − v0)` of its faces (so weighted by twice the area), then
/// divided by `max(‖·‖, 1e-6)` (a vertex in no face gets 0). Built from engine ops, so the
/// gradient to `positions [N, 3]` comes from autodiff.
pub fn vertex_normals(positions: &Var, faces: &[[u32; 3]]) -> Result<Var> {
    const OP: &str = "vertex_normals";
    let s = positions.shape();
    if s.len() != 2 || s[1] != 3 {
        return Err(Error::shape(
            OP,
            format!("positions: expected [N, 3], got {s:?}"),
        ));
    }
    let n = s[0];
    check_faces(OP, faces, n)?;
    check_float(OP, "positions", positions.value())?;
    let dt = positions.value().dtype();
    // The index tensors live where the positions do (engine ops take operands on one device).
    let dev = positions.value().device();
    let corner = |k: usize| -> Result<Tensor> {
        let idx: Vec<u32> = faces.iter().map(|f| f[k]).collect();
        Tensor::from_vec(idx, &[faces.len()])?.to_device(dev)
    };
    let idx = [corner(0)?, corner(1)?, corner(2)?];
    let v: Vec<Var> = idx
        .iter()
        .map(|i| positions.index_select(i, 0))
        .collect::<Result<_>>()?;
    let e1 = v[1].sub(&v[0])?;
    let e2 = v[2].sub(&v[0])?;
    let comp = |e: &Var, k: usize| e.narrow(1, k, 1);
    let (ax, ay, az) = (comp(&e1, 0)?, comp(&e1, 1)?, comp(&e1, 2)?);
    let (bx, by, bz) = (comp(&e2, 0)?, comp(&e2, 1)?, comp(&e2, 2)?);
    let cx = ay.mul(&bz)?.sub(&az.mul(&by)?)?;
    let cy = az.mul(&bx)?.sub(&ax.mul(&bz)?)?;
    let cz = ax.mul(&by)?.sub(&ay.mul(&bx)?)?;
    let fnorm = Var::cat(&[&cx, &cy, &cz], 1)?; // [F, 3]
    let mut acc = Var::constant(Tensor::zeros(&[n, 3], dt, dev)?);
    for k in 0..3 {
        let full: Vec<u32> = faces.iter().flat_map(|f| [f[k]; 3]).collect();
        let full = Tensor::from_vec(full, &[faces.len(), 3])?.to_device(dev)?;
        acc = acc.scatter_add(&full, &fnorm, 0)?;
    }
    // max(‖n‖, 1e-6) as sqrt(max(‖n‖², 1e-12)): the clamp before the root keeps the gradient of an
    // unreferenced vertex (n = 0) at 0 instead of 0/0.
    let len = acc
        .mul(&acc)?
        .sum(&[1], true)?
        .clamp(1e-12, f64::INFINITY)?
        .sqrt()?;
    acc.broadcast_div(&len)
}

/// The image continuous remeshing fits (`[V, 4, H, W]`, the positions' dtype): on covered pixels
/// `[0.5·(n + 1), 1]` with `n` the barycentric interpolation of [`vertex_normals`] (not
/// renormalised), 0 on the background, then [`antialias`]. Gradients reach `positions` through
/// the normals, the barycentrics and the antialiasing.
pub fn render_normals_alpha(
    positions: &Var,
    faces: &[[u32; 3]],
    cameras: &[Camera],
) -> Result<Var> {
    let rast = Arc::new(rasterize(positions.value(), faces, cameras)?);
    let dt = positions.value().dtype();
    let normals = vertex_normals(positions, faces)?;
    let col = normals.add_scalar(1.0)?.scale(0.5)?;
    let rgb = interpolate(&col, positions, faces, &rast, cameras)?;
    let mask: Vec<f64> = rast
        .tri_id
        .iter()
        .map(|&t| if t >= 0 { 1.0 } else { 0.0 })
        .collect();
    let alpha = Var::constant(
        to_tensor(mask, &[rast.views, 1, rast.height, rast.width], dt)?
            .to_device(positions.value().device())?,
    );
    let img = Var::cat(&[&rgb, &alpha], 1)?;
    antialias(&img, positions, faces, &rast, cameras)
}
