//! The forward rasterizer: triangles binned into 16×16 tiles per view, then per (view, tile) a
//! z-buffer over the tile's triangles in id order (module doc of `raster` for the rules).

use super::{
    check_cameras, check_faces, pixel_ray, read_positions, to_camera, Rasterization, NEAR, TILE,
};
use glam::DVec3;
use lgaa_render::Camera;
use lgaa_tensor::{Result, Tensor};
use rayon::prelude::*;

/// One drawable triangle of one view: the edge-value vectors `c_k = P_{k+1} × P_{k+2}` (so that
/// `e_k = r·c_k`), `P_0·(P_1 × P_2)`, and its pixel range (inclusive).
#[derive(Clone, Copy)]
pub(crate) struct Setup {
    pub c: [DVec3; 3],
    pub det: f64,
    pub x0: usize,
    pub x1: usize,
    pub y0: usize,
    pub y1: usize,
}

/// One view's triangle setups and its per-tile lists of triangle ids (ascending).
pub(crate) type Binned = (Vec<Option<Setup>>, Vec<Vec<u32>>);

/// The hit of ray `r` with a set-up triangle: `(b0, b1, depth)` when the pixel is covered.
#[inline]
pub(crate) fn hit(c: &[DVec3; 3], det: f64, r: DVec3) -> Option<(f64, f64, f64)> {
    let e0 = r.dot(c[0]);
    let e1 = r.dot(c[1]);
    let e2 = r.dot(c[2]);
    let inside = (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0);
    let s = e0 + e1 + e2;
    if !inside || s == 0.0 {
        return None;
    }
    Some((e0 / s, e1 / s, det / s))
}

/// The edge vectors of a triangle from its camera-space vertices.
#[inline]
pub(crate) fn edge_vectors(p: [DVec3; 3]) -> [DVec3; 3] {
    [p[1].cross(p[2]), p[2].cross(p[0]), p[0].cross(p[1])]
}

/// The triangle's setup for a view, `None` when it is skipped (a vertex nearer than the near plane)
/// or covers no pixel centre's bounding box.
fn setup(cam: &Camera, p: [DVec3; 3]) -> Option<Setup> {
    if p.iter().any(|q| !(q.z >= NEAR)) {
        return None;
    }
    let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for q in &p {
        let u = cam.fx * q.x / q.z + cam.cx;
        let v = cam.fy * q.y / q.z + cam.cy;
        umin = umin.min(u);
        umax = umax.max(u);
        vmin = vmin.min(v);
        vmax = vmax.max(v);
    }
    // Pixel centres i + 0.5 inside [min, max], widened by far more than the rounding of the
    // projection (the coverage test itself decides).
    let range = |lo: f64, hi: f64, n: usize| -> Option<(usize, usize)> {
        let slack = 1e-6 * (1.0 + lo.abs().max(hi.abs()));
        let a = (lo - 0.5 - slack).ceil().max(0.0);
        let b = (hi - 0.5 + slack).floor().min(n as f64 - 1.0);
        (a <= b).then_some((a as usize, b as usize))
    };
    let (x0, x1) = range(umin, umax, cam.width)?;
    let (y0, y1) = range(vmin, vmax, cam.height)?;
    let c = edge_vectors(p);
    Some(Setup {
        c,
        det: p[0].dot(c[0]),
        x0,
        x1,
        y0,
        y1,
    })
}

/// One view's triangle setups and per-tile lists (`tw × th` tiles, ids ascending in each).
fn bin_view(cam: &Camera, pts: &[DVec3], faces: &[[u32; 3]], tw: usize, th: usize) -> Binned {
    let pc = to_camera(cam, pts);
    let setups: Vec<Option<Setup>> = faces
        .iter()
        .map(|f| {
            setup(
                cam,
                [pc[f[0] as usize], pc[f[1] as usize], pc[f[2] as usize]],
            )
        })
        .collect();
    let mut tiles = vec![Vec::new(); tw * th];
    for (t, s) in setups.iter().enumerate() {
        if let Some(s) = s {
            for ty in s.y0 / TILE..=s.y1 / TILE {
                for tx in s.x0 / TILE..=s.x1 / TILE {
                    tiles[ty * tw + tx].push(t as u32);
                }
            }
        }
    }
    (setups, tiles)
}

/// Rasterizes `faces` over `positions [N, 3]` (f32 or f64) into every camera's view (all cameras
/// of one size). Errors name the argument: positions of the wrong shape or not finite, face
/// indices out of range, no cameras or cameras of different sizes.
///
/// Positions on a wgpu device are rasterized there (`shaders/mesh_raster.wgsl`, see `gpu.rs`):
/// the same setup and binning on the host in f64, the per-pixel coverage, z-test and barycentrics
/// in f32, read back into the same [`Rasterization`].
pub fn rasterize(
    positions: &Tensor,
    faces: &[[u32; 3]],
    cameras: &[Camera],
) -> Result<Rasterization> {
    const OP: &str = "rasterize";
    let pts = read_positions(OP, positions)?;
    check_faces(OP, faces, pts.len())?;
    let cam0 = check_cameras(OP, cameras)?;
    let (w, h) = (cam0.width, cam0.height);
    let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
    // Per view: setups and tile lists (triangle ids ascending within each tile).
    let binned: Vec<Binned> = cameras
        .par_iter()
        .map(|cam| bin_view(cam, &pts, faces, tw, th))
        .collect();
    #[cfg(feature = "wgpu")]
    if let lgaa_tensor::Device::Wgpu(d) = positions.device() {
        return super::gpu::rasterize(d, cameras, &binned);
    }
    let items: Vec<(usize, usize)> = (0..cameras.len())
        .flat_map(|v| (0..tw * th).map(move |t| (v, t)))
        .collect();
    let blocks: Vec<Vec<(i32, [f64; 2], f64)>> = items
        .par_iter()
        .map(|&(v, t)| {
            let cam = &cameras[v];
            let (setups, tiles) = &binned[v];
            let (bx, by) = ((t % tw) * TILE, (t / tw) * TILE);
            let (bw, bh) = ((w - bx).min(TILE), (h - by).min(TILE));
            let mut out = vec![(-1i32, [0.0; 2], f64::INFINITY); bw * bh];
            for &id in &tiles[t] {
                let s = setups[id as usize].as_ref().unwrap(); // invariant: binned ⇒ set up
                let (xa, xb) = (s.x0.max(bx), s.x1.min(bx + bw - 1));
                let (ya, yb) = (s.y0.max(by), s.y1.min(by + bh - 1));
                for y in ya..=yb {
                    for x in xa..=xb {
                        let r = pixel_ray(cam, x as f64 + 0.5, y as f64 + 0.5);
                        if let Some((b0, b1, z)) = hit(&s.c, s.det, r) {
                            let o = &mut out[(y - by) * bw + (x - bx)];
                            // Strictly nearer: ties keep the lower id (ids ascend in the list).
                            if z < o.2 {
                                *o = (id as i32, [b0, b1], z);
                            }
                        }
                    }
                }
            }
            out
        })
        .collect();
    let n = cameras.len() * w * h;
    let mut rast = Rasterization {
        width: w,
        height: h,
        views: cameras.len(),
        tri_id: vec![-1; n],
        bary: vec![[0.0; 2]; n],
        depth: vec![0.0; n],
    };
    for (&(v, t), block) in items.iter().zip(&blocks) {
        let (bx, by) = ((t % tw) * TILE, (t / tw) * TILE);
        let bw = (w - bx).min(TILE);
        for (k, &(id, b, z)) in block.iter().enumerate() {
            if id < 0 {
                continue;
            }
            let (x, y) = (bx + k % bw, by + k / bw);
            let p = (v * h + y) * w + x;
            rast.tri_id[p] = id;
            rast.bary[p] = b;
            rast.depth[p] = z;
        }
    }
    Ok(rast)
}
