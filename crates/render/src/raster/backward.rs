//! The reverse pass: per tile (in parallel), per pixel, back to front from the last blended splat,
//! reconstructing `T` by division from the final `T` (α ≤ 0.99, so `1 − α ≥ 0.01`).
//!
//! Per pixel, every output is `Y = Σ_i w_i y_i + T_final·b` for some per-splat value `y_i` (feature,
//! 1 for alpha, depth for `Σ w·d`, normal, and for the distortion `e_i = ∂dist/∂w_i =
//! m_i² A + M2 − 2 m_i M1` with the final sums), so with `Q_i = Σ_outputs g_Y·y_i` and
//! `B = Σ g_Y·b`, `∂L/∂α_i = T_i (Q_i − R_i)` where `R_n = B` and `R_{i−1} = α_i Q_i + (1 − α_i) R_i`.
//! Gradients are written to one slot per (tile, splat) entry and summed per splat in tile order, so
//! no two threads ever add into the same value and the result does not depend on the thread count.

use super::forward::{PixelState, ViewImages, ViewState};
use super::{distortion_dm_dd, distortion_m, eval_hit, project_backward, tile_pixels, Projected, ProjectedGrad, PROJ_GRAD_LEN};
use crate::camera::Camera;
use crate::splats::Splats;
use glam::{DVec2, DVec3};
use rayon::prelude::*;

/// Gradients of the loss with respect to one view's images (same layouts as [`ViewImages`]);
/// `None` for an output that does not reach the loss.
#[derive(Clone, Copy, Debug, Default)]
pub struct ViewGrads<'a> {
    pub features: Option<&'a [f64]>,
    pub alpha: Option<&'a [f64]>,
    pub depth: Option<&'a [f64]>,
    pub median_depth: Option<&'a [f64]>,
    pub normal_cam: Option<&'a [f64]>,
    pub normal_world: Option<&'a [f64]>,
    pub distortion: Option<&'a [f64]>,
}

/// Gradients with respect to the splat parameters (layouts as [`Splats`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SplatGrads {
    pub positions: Vec<f64>,
    pub quaternions: Vec<f64>,
    pub scales: Vec<f64>,
    pub opacity: Vec<f64>,
    pub features: Vec<f64>,
    pub background: Vec<f64>,
}

impl SplatGrads {
    pub fn zeros(splats: &Splats) -> SplatGrads {
        let n = splats.len();
        SplatGrads {
            positions: vec![0.0; 3 * n],
            quaternions: vec![0.0; 4 * n],
            scales: vec![0.0; 2 * n],
            opacity: vec![0.0; n],
            features: vec![0.0; n * splats.channels],
            background: vec![0.0; splats.background.len()],
        }
    }

    /// `self += other`, element by element (views are added in view order).
    pub fn add_assign(&mut self, other: &SplatGrads) {
        for (a, b) in [
            (&mut self.positions, &other.positions),
            (&mut self.quaternions, &other.quaternions),
            (&mut self.scales, &other.scales),
            (&mut self.opacity, &other.opacity),
            (&mut self.features, &other.features),
            (&mut self.background, &other.background),
        ] {
            for (x, y) in a.iter_mut().zip(b.iter()) {
                *x += y;
            }
        }
    }
}

#[inline]
fn at(g: Option<&[f64]>, i: usize) -> f64 {
    g.map_or(0.0, |g| g[i])
}

/// The reverse pass of one view: gradients of the splat parameters from the images' gradients.
pub fn backward_view(splats: &Splats, cam: &Camera, state: &ViewState, img: &ViewImages, grads: &ViewGrads) -> SplatGrads {
    let (w, h, c) = (cam.width, cam.height, splats.channels);
    let hw = w * h;
    let stride = PROJ_GRAD_LEN + c;
    let bins = &state.bins;
    let n_bg = splats.background.len();

    // Per tile: a gradient slot per entry of its list, plus its share of the background gradient.
    let tiles: Vec<(Vec<f64>, Vec<f64>)> = (0..bins.ranges.len())
        .into_par_iter()
        .map(|t| {
            let (s, e) = bins.ranges[t];
            let list = &bins.entries[s..e];
            // Invariant: `bin` only creates entries for splats that projected.
            let local: Vec<Projected> = list.iter().map(|&i| state.projected[i as usize].expect("binned splats projected")).collect();
            let mut buf = vec![0.0; list.len() * stride];
            let mut g_bg = vec![0.0; n_bg];
            let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
            let mut g_feat = vec![0.0; c];
            for py in ys {
                for px in xs.clone() {
                    let pix = py * w + px;
                    for (ch, g) in g_feat.iter_mut().enumerate() {
                        *g = at(grads.features, ch * hw + pix);
                    }
                    let mut g_n = DVec3::new(
                        at(grads.normal_cam, pix),
                        at(grads.normal_cam, hw + pix),
                        at(grads.normal_cam, 2 * hw + pix),
                    );
                    if let Some(gw) = grads.normal_world {
                        // normal_world = R_cwᵀ · normal_cam.
                        g_n += cam.r_cw * DVec3::new(gw[pix], gw[hw + pix], gw[2 * hw + pix]);
                    }
                    let pg = PixelGrads {
                        feat: &g_feat,
                        alpha: at(grads.alpha, pix),
                        depth: at(grads.depth, pix),
                        median: at(grads.median_depth, pix),
                        normal: g_n,
                        dist: at(grads.distortion, pix),
                    };
                    let px_state = &state.pixels[pix];
                    for (j, g) in g_bg.iter_mut().enumerate() {
                        *g += px_state.t_final * pg.feat[j];
                    }
                    backward_pixel(splats, &local, list, px, py, px_state, img.depth[pix], &pg, &mut buf);
                }
            }
            (buf, g_bg)
        })
        .collect();

    let mut out = SplatGrads::zeros(splats);
    for (_, g_bg) in &tiles {
        for (a, b) in out.background.iter_mut().zip(g_bg) {
            *a += b;
        }
    }
    // The tiles' buffers, concatenated in tile order, are indexed by sorted entry position.
    let entry_buf: Vec<&[f64]> = tiles.iter().flat_map(|(b, _)| b.chunks_exact(stride.max(1))).collect();
    let per_splat: Vec<Option<(super::SplatGrad, Vec<f64>)>> = (0..splats.len())
        .into_par_iter()
        .map(|i| {
            let p = state.projected[i].as_ref()?;
            let mut acc = vec![0.0; stride];
            for orig in bins.offsets[i]..bins.offsets[i + 1] {
                let slot = entry_buf[bins.sorted_pos[orig] as usize];
                for (a, b) in acc.iter_mut().zip(slot) {
                    *a += b;
                }
            }
            let g = ProjectedGrad::from_slice(&acc);
            let sg = project_backward(splats, i, cam, p, &g);
            Some((sg, acc[PROJ_GRAD_LEN..].to_vec()))
        })
        .collect();
    for (i, r) in per_splat.into_iter().enumerate() {
        if let Some((sg, gf)) = r {
            out.positions[3 * i..3 * i + 3].copy_from_slice(&sg.position);
            out.quaternions[4 * i..4 * i + 4].copy_from_slice(&sg.quaternion);
            out.scales[2 * i..2 * i + 2].copy_from_slice(&sg.scale);
            out.opacity[i] = sg.opacity;
            out.features[c * i..c * (i + 1)].copy_from_slice(&gf);
        }
    }
    out
}

struct PixelGrads<'a> {
    feat: &'a [f64],
    alpha: f64,
    depth: f64,
    median: f64,
    /// Camera-space normal gradient (world-space gradient already rotated in).
    normal: DVec3,
    dist: f64,
}

#[allow(clippy::too_many_arguments)]
fn backward_pixel(
    splats: &Splats,
    local: &[Projected],
    list: &[u32],
    px: usize,
    py: usize,
    st: &PixelState,
    depth_out: f64,
    g: &PixelGrads,
    buf: &mut [f64],
) {
    let c = splats.channels;
    let stride = PROJ_GRAD_LEN + c;
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let a_tot = 1.0 - st.t_final;
    // Expected depth D = S / A: gradients to S = Σ w·d and to A.
    let (g_s, g_a) = if a_tot > 0.0 { (g.depth / a_tot, g.alpha - g.depth * depth_out / a_tot) } else { (0.0, g.alpha) };
    let mut r: f64 = g.feat.iter().zip(&splats.background).map(|(gf, b)| gf * b).sum();
    let mut t = st.t_final;
    for j in (0..st.n_contrib as usize).rev() {
        let si = list[j] as usize;
        let sp = &local[j];
        let Some(hit) = eval_hit(sp, x, y) else { continue };
        let alpha = hit.alpha;
        let t_before = t / (1.0 - alpha);
        let w = alpha * t_before;
        let f = splats.feature(si);
        let m = distortion_m(hit.depth);
        let e = m * m * a_tot - 2.0 * m * st.m1 + st.m2;
        let q = g.feat.iter().zip(f).map(|(a, b)| a * b).sum::<f64>()
            + g_a
            + g_s * hit.depth
            + g.normal.dot(sp.normal)
            + g.dist * e;
        let g_alpha = t_before * (q - r);
        r = alpha * q + (1.0 - alpha) * r;
        let mut g_depth = w * g_s + g.dist * 2.0 * w * (m * a_tot - st.m1) * distortion_dm_dd(hit.depth);
        if j as u32 == st.median {
            g_depth += g.median;
        }

        let slot = &mut buf[j * stride..(j + 1) * stride];
        for (s, gf) in slot[PROJ_GRAD_LEN..].iter_mut().zip(g.feat) {
            *s += w * gf;
        }
        let gn = w * g.normal;
        slot[12] += gn.x;
        slot[13] += gn.y;
        slot[14] += gn.z;

        // α = o·G unless clamped at 0.99 (then constant: exact zero gradient, see the module doc).
        let g_rho = if hit.clamped {
            0.0
        } else {
            slot[11] += hit.gauss * g_alpha;
            -0.5 * sp.opacity * hit.gauss * g_alpha
        };
        let mut g_tu = DVec3::ZERO;
        let mut g_tv = DVec3::ZERO;
        let mut g_tw = DVec3::ZERO;
        let mut g_c = DVec2::ZERO;
        if hit.low_pass {
            // ρ = 2|c − pix|², depth = Tw.z.
            g_c = g_rho * 2.0 * super::FILTER_INV_SQUARE * DVec2::new(sp.centre.x - x, sp.centre.y - y);
            g_tw.z += g_depth;
        } else {
            // ρ = u² + v², depth = u·Tw.x + v·Tw.y + Tw.z, (u, v) = p.xy / p.z, p = k × l.
            let gu = 2.0 * hit.u * g_rho + g_depth * sp.tw.x;
            let gv = 2.0 * hit.v * g_rho + g_depth * sp.tw.y;
            g_tw += g_depth * DVec3::new(hit.u, hit.v, 1.0);
            let pz = hit.p.z;
            let gp = DVec3::new(gu / pz, gv / pz, -(gu * hit.u + gv * hit.v) / pz);
            let gk = hit.l.cross(gp);
            let gl = gp.cross(hit.k);
            g_tu -= gk;
            g_tv -= gl;
            g_tw += x * gk + y * gl;
        }
        for k in 0..3 {
            slot[k] += g_tu[k];
            slot[3 + k] += g_tv[k];
            slot[6 + k] += g_tw[k];
        }
        slot[9] += g_c.x;
        slot[10] += g_c.y;
        t = t_before;
    }
}
