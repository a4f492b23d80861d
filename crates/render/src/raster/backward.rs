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
use super::{
    distortion_dm_dd, distortion_m, eval_hit, pixels_in, prefetch, project_backward, tile_pixels,
    Projected, ProjectedGrad, PREFETCH_AHEAD, PROJ_GRAD_LEN,
};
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
pub fn backward_view(
    splats: &Splats,
    cam: &Camera,
    state: &ViewState,
    img: &ViewImages,
    grads: &ViewGrads,
) -> SplatGrads {
    let mut out = SplatGrads::zeros(splats);
    backward_view_into(splats, cam, state, img, grads, &mut Vec::new(), &mut out);
    out
}

/// As [`backward_view`], adding the view's gradients into `out` (views in a fixed order keep the
/// sums deterministic) and reusing `scratch` for the per-entry buffer, so a multi-view reverse pass
/// allocates (and page-faults) that buffer and the gradient arrays once.
#[allow(clippy::too_many_arguments)]
pub fn backward_view_into(
    splats: &Splats,
    cam: &Camera,
    state: &ViewState,
    img: &ViewImages,
    grads: &ViewGrads,
    scratch: &mut Vec<f64>,
    out: &mut SplatGrads,
) {
    let (w, h, c) = (cam.width, cam.height, splats.channels);
    let hw = w * h;
    let stride = PROJ_GRAD_LEN + c;
    let bins = &state.bins;
    let n_bg = splats.background.len();

    // One gradient slot per (tile, splat) entry, indexed by sorted position: each tile's entries are
    // a contiguous range, so the tiles own disjoint parts of one buffer. (15 + C) f64 per entry.
    let total = bins.entries.len();
    let _scratch =
        lgaa_tensor::memory::ScratchGuard::new(total * stride * std::mem::size_of::<f64>());
    scratch.clear();
    scratch.resize(total * stride, 0.0);
    let entry_buf = scratch;
    let mut parts: Vec<(usize, &mut [f64])> = Vec::with_capacity(bins.ranges.len());
    {
        let mut rest: &mut [f64] = entry_buf;
        let mut at_entry = 0;
        for (t, &(s, e)) in bins.ranges.iter().enumerate() {
            if e == s {
                parts.push((t, &mut [])); // an empty tile's range is (0, 0)
                continue;
            }
            // Tiles' ranges are increasing and contiguous in sorted order (see `bin`).
            let (_, tail) = std::mem::take(&mut rest).split_at_mut((s - at_entry) * stride);
            let (mine, tail) = tail.split_at_mut((e - s) * stride);
            parts.push((t, mine));
            rest = tail;
            at_entry = e;
        }
    }
    // Per tile: its entries' gradient slots, and its share of the background gradient.
    let tiles: Vec<Vec<f64>> = parts
        .into_par_iter()
        .map(|(t, buf)| {
            let (s, e) = bins.ranges[t];
            let list = &bins.entries[s..e];
            let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
            let tw = xs.len();
            // Per pixel of the tile (row-major): its output gradients and reverse-pass state.
            let mut pix_g: Vec<PixelGrads> = Vec::with_capacity(xs.len() * ys.len());
            let mut g_feat = Vec::with_capacity(xs.len() * ys.len() * c);
            let mut g_bg = vec![0.0; n_bg];
            for py in ys.clone() {
                for px in xs.clone() {
                    let pix = py * w + px;
                    for ch in 0..c {
                        g_feat.push(at(grads.features, ch * hw + pix));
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
                    let st = state.pixels[pix];
                    let gf = &g_feat[g_feat.len() - c..];
                    for (j, g) in g_bg.iter_mut().enumerate() {
                        *g += st.t_final * gf[j];
                    }
                    let (g_alpha, g_depth) = (at(grads.alpha, pix), at(grads.depth, pix));
                    let a_tot = 1.0 - st.t_final;
                    // Expected depth D = S / A: gradients to S = Σ w·d and to A.
                    let (g_s, g_a) = if a_tot > 0.0 {
                        (g_depth / a_tot, g_alpha - g_depth * img.depth[pix] / a_tot)
                    } else {
                        (0.0, g_alpha)
                    };
                    let r: f64 = gf.iter().zip(&splats.background).map(|(g, b)| g * b).sum();
                    pix_g.push(PixelGrads {
                        g_s,
                        g_a,
                        median: at(grads.median_depth, pix),
                        normal: g_n,
                        dist: at(grads.distortion, pix),
                        st,
                        a_tot,
                        t: st.t_final,
                        r,
                    });
                }
            }
            let last = pix_g.iter().map(|p| p.st.n_contrib).max().unwrap_or(0) as usize;
            let mut slot = vec![0.0; stride];
            for j in (0..last).rev() {
                if let Some(ahead) = j.checked_sub(PREFETCH_AHEAD) {
                    prefetch(&state.projected[list[ahead] as usize]);
                    prefetch(splats.feature(list[ahead] as usize));
                }
                // Invariant: `bin` only creates entries for splats that projected.
                let sp = state.projected[list[j] as usize]
                    .as_ref()
                    .expect("binned splats projected");
                let f = splats.feature(list[j] as usize);
                let (bx, by) = pixels_in(&sp.bounds, &xs, &ys);
                slot.fill(0.0);
                for py in by {
                    for px in bx.clone() {
                        let k = (py - ys.start) * tw + (px - xs.start);
                        let pg = &mut pix_g[k];
                        if j as u32 >= pg.st.n_contrib {
                            continue;
                        }
                        let gf = &g_feat[k * c..(k + 1) * c];
                        backward_hit(sp, f, j, px, py, pg, gf, &mut slot);
                    }
                }
                buf[j * stride..(j + 1) * stride].copy_from_slice(&slot);
            }
            g_bg
        })
        .collect();

    for g_bg in &tiles {
        for (a, b) in out.background.iter_mut().zip(g_bg) {
            *a += b;
        }
    }
    // Per splat, its entries summed in tile order (deterministic), then through `project`.
    let entry_buf = &*entry_buf;
    let work = |i: usize, gf: &mut [f64]| -> Option<super::SplatGrad> {
        let p = state.projected[i].as_ref()?;
        let mut acc = [0.0; PROJ_GRAD_LEN];
        if let Some(&o) = bins.offsets.get(i + 2) {
            // Splat i + 1's slots (random places of the entry buffer), ahead of time.
            for orig in bins.offsets[i + 1]..o {
                prefetch(&entry_buf[bins.sorted_pos[orig] as usize * stride..][..stride]);
            }
        }
        for orig in bins.offsets[i]..bins.offsets[i + 1] {
            let slot = &entry_buf[bins.sorted_pos[orig] as usize * stride..][..stride];
            for (a, b) in acc.iter_mut().zip(slot) {
                *a += b;
            }
            for (a, b) in gf.iter_mut().zip(&slot[PROJ_GRAD_LEN..]) {
                *a += b;
            }
        }
        Some(project_backward(
            splats,
            i,
            cam,
            p,
            &ProjectedGrad::from_slice(&acc),
        ))
    };
    let per_splat: Vec<Option<super::SplatGrad>> = if c > 0 {
        out.features
            .par_chunks_mut(c)
            .enumerate()
            .map(|(i, gf)| work(i, gf))
            .collect()
    } else {
        (0..splats.len())
            .into_par_iter()
            .map(|i| work(i, &mut []))
            .collect()
    };
    for (i, sg) in per_splat.iter().enumerate() {
        if let Some(sg) = sg {
            for (a, b) in out.positions[3 * i..3 * i + 3].iter_mut().zip(&sg.position) {
                *a += b;
            }
            for (a, b) in out.quaternions[4 * i..4 * i + 4]
                .iter_mut()
                .zip(&sg.quaternion)
            {
                *a += b;
            }
            for (a, b) in out.scales[2 * i..2 * i + 2].iter_mut().zip(&sg.scale) {
                *a += b;
            }
            out.opacity[i] += sg.opacity;
        }
    }
}

/// One pixel's output gradients and its reverse-pass state (`T` after the current entry, and the
/// suffix sum `R`).
struct PixelGrads {
    /// Gradients to `S = Σ w·d` and to the alpha `A = 1 − T_final` (the expected depth is `S / A`).
    g_s: f64,
    g_a: f64,
    median: f64,
    /// Camera-space normal gradient (world-space gradient already rotated in).
    normal: DVec3,
    dist: f64,
    st: PixelState,
    a_tot: f64,
    t: f64,
    r: f64,
}

/// Entry `j` (splat features `f`) at pixel `(px, py)`, back to front: `∂L/∂α = T_before (Q − R)`,
/// then `R ← α Q + (1 − α) R` (module doc); adds this pixel's share to the entry's gradient `slot`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn backward_hit(
    sp: &Projected,
    f: &[f64],
    j: usize,
    px: usize,
    py: usize,
    g: &mut PixelGrads,
    g_feat: &[f64],
    slot: &mut [f64],
) {
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let Some(hit) = eval_hit(sp, x, y) else {
        return;
    };
    let st = &g.st;
    let a_tot = g.a_tot;
    let alpha = hit.alpha;
    let t_before = g.t / (1.0 - alpha);
    let w = alpha * t_before;
    let m = distortion_m(hit.depth);
    let e = m * m * a_tot - 2.0 * m * st.m1 + st.m2;
    let q = g_feat.iter().zip(f).map(|(a, b)| a * b).sum::<f64>()
        + g.g_a
        + g.g_s * hit.depth
        + g.normal.dot(sp.normal)
        + g.dist * e;
    let g_alpha = t_before * (q - g.r);
    g.r = alpha * q + (1.0 - alpha) * g.r;
    let mut g_depth =
        w * g.g_s + g.dist * 2.0 * w * (m * a_tot - st.m1) * distortion_dm_dd(hit.depth);
    if j as u32 == st.median {
        g_depth += g.median;
    }

    for (s, gf) in slot[PROJ_GRAD_LEN..].iter_mut().zip(g_feat) {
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
    g.t = t_before;
}
