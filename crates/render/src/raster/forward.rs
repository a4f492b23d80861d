//! The forward pass: per tile (in parallel), per pixel, front-to-back alpha blending (FACTS §6).

use super::{bin, distortion_m, eval_hit, project, tile_pixels, Bins, Projected, T_MEDIAN, T_MIN};
use crate::camera::Camera;
use crate::splats::Splats;
use glam::DVec3;
use rayon::prelude::*;

/// The images of one view, f64, channel-major (`[C, H, W]` flattened).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ViewImages {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// `[C, H, W]`: `Σ w·f` plus `T_final·bg` on the first `C_bg` channels.
    pub features: Vec<f64>,
    /// `[H, W]`: `1 − T_final`.
    pub alpha: Vec<f64>,
    /// `[H, W]`: expected depth `Σ w·d / alpha` (0 where alpha is 0).
    pub depth: Vec<f64>,
    /// `[H, W]`: hit depth of the last blended splat with `T > 0.5` before it (0 if none).
    pub median_depth: Vec<f64>,
    /// `[3, H, W]`: `Σ w·n` of the camera-facing normals in camera space (not normalised).
    pub normal_cam: Vec<f64>,
    /// `[3, H, W]`: the same in world space (`R_cwᵀ · normal_cam`).
    pub normal_world: Vec<f64>,
    /// `[H, W]`: the depth distortion `Σ_i Σ_{j<i} w_i w_j (m_i − m_j)²`.
    pub distortion: Vec<f64>,
}

/// What the reverse pass needs of one pixel.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PixelState {
    pub t_final: f64,
    /// `Σ m·w` and `Σ m²·w` over the blended splats (the distortion's backward uses the final sums).
    pub m1: f64,
    pub m2: f64,
    /// One past the tile-list position of the last blended splat.
    pub n_contrib: u32,
    /// Tile-list position of the median splat, `u32::MAX` if none.
    pub median: u32,
}

/// Everything the reverse pass needs of one view.
#[derive(Clone, Debug, Default)]
pub struct ViewState {
    pub projected: Vec<Option<Projected>>,
    pub bins: Bins,
    /// `[H·W]`, row-major.
    pub pixels: Vec<PixelState>,
}

/// Number of scalar outputs per pixel besides the features: alpha, depth, median, normal(3),
/// distortion.
const EXTRA: usize = 7;

/// Renders one object from one camera.
pub fn render_view(splats: &Splats, cam: &Camera) -> (ViewImages, ViewState) {
    let (w, h, c) = (cam.width, cam.height, splats.channels);
    let projected: Vec<Option<Projected>> = (0..splats.len()).into_par_iter().map(|i| project(splats, i, cam)).collect();
    let bins = bin(&projected, w, h);
    let stride = c + EXTRA;
    let tiles: Vec<(Vec<f64>, Vec<PixelState>)> = (0..bins.ranges.len())
        .into_par_iter()
        .map(|t| {
            let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
            let (s, e) = bins.ranges[t];
            // The tile's splats gathered contiguously (the CUDA version's shared-memory batch).
            // Invariant: `bin` only creates entries for splats that projected.
            let local: Vec<Projected> = bins.entries[s..e].iter().map(|&i| projected[i as usize].expect("binned splats projected")).collect();
            let list = &bins.entries[s..e];
            let mut out = Vec::with_capacity(xs.len() * ys.len() * stride);
            let mut states = Vec::with_capacity(xs.len() * ys.len());
            for py in ys {
                for px in xs.clone() {
                    let st = shade_pixel(splats, &local, list, px, py, &mut out);
                    states.push(st);
                }
            }
            (out, states)
        })
        .collect();

    let hw = w * h;
    let mut img = ViewImages {
        width: w,
        height: h,
        channels: c,
        features: vec![0.0; c * hw],
        alpha: vec![0.0; hw],
        depth: vec![0.0; hw],
        median_depth: vec![0.0; hw],
        normal_cam: vec![0.0; 3 * hw],
        normal_world: vec![0.0; 3 * hw],
        distortion: vec![0.0; hw],
    };
    let mut pixels = vec![PixelState::default(); hw];
    let rt = cam.r_cw.transpose();
    for (t, (out, states)) in tiles.iter().enumerate() {
        let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
        let mut k = 0;
        for py in ys {
            for px in xs.clone() {
                let pix = py * w + px;
                let o = &out[k * stride..(k + 1) * stride];
                for ch in 0..c {
                    img.features[ch * hw + pix] = o[ch];
                }
                img.alpha[pix] = o[c];
                img.depth[pix] = o[c + 1];
                img.median_depth[pix] = o[c + 2];
                let n = DVec3::new(o[c + 3], o[c + 4], o[c + 5]);
                let nw = rt * n;
                for j in 0..3 {
                    img.normal_cam[j * hw + pix] = n[j];
                    img.normal_world[j * hw + pix] = nw[j];
                }
                img.distortion[pix] = o[c + 6];
                pixels[pix] = states[k];
                k += 1;
            }
        }
    }
    (img, ViewState { projected, bins, pixels })
}

/// Front-to-back blending of one pixel over its tile's sorted list; appends `C + 7` outputs.
fn shade_pixel(splats: &Splats, local: &[Projected], list: &[u32], px: usize, py: usize, out: &mut Vec<f64>) -> PixelState {
    let c = splats.channels;
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let base = out.len();
    out.resize(base + c + EXTRA, 0.0);
    let o = &mut out[base..];
    let mut t = 1.0f64;
    let (mut depth_sum, mut m1, mut m2, mut dist) = (0.0, 0.0, 0.0, 0.0);
    let mut normal = DVec3::ZERO;
    let (mut median, mut median_pos) = (0.0, u32::MAX);
    let mut n_contrib = 0u32;
    for (j, (sp, &si)) in local.iter().zip(list).enumerate() {
        let Some(hit) = eval_hit(sp, x, y) else { continue };
        let test_t = t * (1.0 - hit.alpha);
        if test_t < T_MIN {
            break; // official: the splat that would saturate the pixel is not blended
        }
        let w = hit.alpha * t;
        // Distortion, L2 form (FACTS §6): A = 1 − T before this splat, M1/M2 over the earlier ones.
        let m = distortion_m(hit.depth);
        dist += (m * m * (1.0 - t) + m2 - 2.0 * m * m1) * w;
        m1 += m * w;
        m2 += m * m * w;
        if t > T_MEDIAN {
            median = hit.depth;
            median_pos = j as u32;
        }
        for (acc, f) in o[..c].iter_mut().zip(splats.feature(si as usize)) {
            *acc += w * f;
        }
        depth_sum += w * hit.depth;
        normal += w * sp.normal;
        t = test_t;
        n_contrib = j as u32 + 1;
    }
    for (acc, bg) in o[..c].iter_mut().zip(&splats.background) {
        *acc += t * bg;
    }
    let alpha = 1.0 - t;
    o[c] = alpha;
    o[c + 1] = if alpha > 0.0 { depth_sum / alpha } else { 0.0 };
    o[c + 2] = median;
    o[c + 3] = normal.x;
    o[c + 4] = normal.y;
    o[c + 5] = normal.z;
    o[c + 6] = dist;
    PixelState { t_final: t, m1, m2, n_contrib, median: median_pos }
}
