//! The forward pass: per tile (in parallel), per pixel, front-to-back alpha blending (FACTS §6).

use super::{
    bin, distortion_m, eval_hit, pixels_in, prefetch, project, tile_pixels, Bins, Projected,
    PREFETCH_AHEAD, T_MEDIAN, T_MIN,
};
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

impl ViewState {
    /// Bytes of its buffers (for memory accounting: the reverse pass keeps this per view).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.projected.len() * size_of::<Option<Projected>>()
            + self.bins.entries.len() * (2 * size_of::<u32>())
            + self.bins.offsets.len() * size_of::<usize>()
            + self.bins.ranges.len() * size_of::<(usize, usize)>()
            + self.pixels.len() * size_of::<PixelState>()
    }
}

impl ViewImages {
    /// Bytes of its images.
    pub fn heap_bytes(&self) -> usize {
        let n = self.features.len() + self.alpha.len() + self.depth.len() + self.median_depth.len();
        (n + self.normal_cam.len() + self.normal_world.len() + self.distortion.len())
            * std::mem::size_of::<f64>()
    }
}

/// Number of scalar outputs per pixel besides the features: alpha, depth, median, normal(3),
/// distortion.
const EXTRA: usize = 7;

/// Renders one object from one camera.
pub fn render_view(splats: &Splats, cam: &Camera) -> (ViewImages, ViewState) {
    let (w, h, c) = (cam.width, cam.height, splats.channels);
    let projected: Vec<Option<Projected>> = (0..splats.len())
        .into_par_iter()
        .map(|i| project(splats, i, cam))
        .collect();
    let bins = bin(&projected, w, h);
    let stride = c + EXTRA;
    let tiles: Vec<(Vec<f64>, Vec<PixelState>)> = (0..bins.ranges.len())
        .into_par_iter()
        .map(|t| {
            let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
            let (s, e) = bins.ranges[t];
            shade_tile(splats, &projected, &bins.entries[s..e], xs, ys)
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
    (
        img,
        ViewState {
            projected,
            bins,
            pixels,
        },
    )
}

/// Per-pixel running state of the front-to-back blend.
#[derive(Clone, Copy)]
struct Blend {
    t: f64,
    depth_sum: f64,
    m1: f64,
    m2: f64,
    dist: f64,
    normal: DVec3,
    median: f64,
    median_pos: u32,
    n_contrib: u32,
    done: bool,
}

/// Front-to-back blending of one tile's pixels over its sorted list (FACTS §6), entry by entry: each
/// entry visits only the pixels of its [`super::hit_bounds`] box, so each pixel still sees the
/// entries in list order and the sums are the per-pixel loop's, operation for operation. Returns
/// `C + 7` outputs per pixel (row-major in the tile) and the pixels' states.
fn shade_tile(
    splats: &Splats,
    projected: &[Option<Projected>],
    list: &[u32],
    xs: std::ops::Range<usize>,
    ys: std::ops::Range<usize>,
) -> (Vec<f64>, Vec<PixelState>) {
    let c = splats.channels;
    let stride = c + EXTRA;
    let (tw, n) = (xs.len(), xs.len() * ys.len());
    let mut out = vec![0.0; n * stride];
    let start = Blend {
        t: 1.0,
        depth_sum: 0.0,
        m1: 0.0,
        m2: 0.0,
        dist: 0.0,
        normal: DVec3::ZERO,
        median: 0.0,
        median_pos: u32::MAX,
        n_contrib: 0,
        done: false,
    };
    let mut px_state = vec![start; n];
    let mut remaining = n;
    for (j, &si) in list.iter().enumerate() {
        if remaining == 0 {
            break; // every pixel of the tile has stopped
        }
        if let Some(&ahead) = list.get(j + PREFETCH_AHEAD) {
            prefetch(&projected[ahead as usize]);
            prefetch(splats.feature(ahead as usize));
        }
        // Each entry is visited once per tile, so it is read in place (no gather).
        // Invariant: `bin` only creates entries for splats that projected.
        let sp = projected[si as usize]
            .as_ref()
            .expect("binned splats projected");
        let (bx, by) = pixels_in(&sp.bounds, &xs, &ys);
        let feat = splats.feature(si as usize);
        for py in by {
            for px in bx.clone() {
                let k = (py - ys.start) * tw + (px - xs.start);
                let b = &mut px_state[k];
                if b.done {
                    continue;
                }
                let Some(hit) = eval_hit(sp, px as f64 + 0.5, py as f64 + 0.5) else {
                    continue;
                };
                let test_t = b.t * (1.0 - hit.alpha);
                if test_t < T_MIN {
                    // official: the splat that would saturate the pixel is not blended
                    b.done = true;
                    remaining -= 1;
                    continue;
                }
                let w = hit.alpha * b.t;
                // Distortion, L2 form (FACTS §6): A = 1 − T before this splat, M1/M2 over the earlier ones.
                let m = distortion_m(hit.depth);
                b.dist += (m * m * (1.0 - b.t) + b.m2 - 2.0 * m * b.m1) * w;
                b.m1 += m * w;
                b.m2 += m * m * w;
                if b.t > T_MEDIAN {
                    b.median = hit.depth;
                    b.median_pos = j as u32;
                }
                for (acc, f) in out[k * stride..k * stride + c].iter_mut().zip(feat) {
                    *acc += w * f;
                }
                b.depth_sum += w * hit.depth;
                b.normal += w * sp.normal;
                b.t = test_t;
                b.n_contrib = j as u32 + 1;
            }
        }
    }
    let mut states = Vec::with_capacity(n);
    for (k, b) in px_state.iter().enumerate() {
        let o = &mut out[k * stride..(k + 1) * stride];
        for (acc, bg) in o[..c].iter_mut().zip(&splats.background) {
            *acc += b.t * bg;
        }
        let alpha = 1.0 - b.t;
        o[c] = alpha;
        o[c + 1] = if alpha > 0.0 {
            b.depth_sum / alpha
        } else {
            0.0
        };
        o[c + 2] = b.median;
        o[c + 3] = b.normal.x;
        o[c + 4] = b.normal.y;
        o[c + 5] = b.normal.z;
        o[c + 6] = b.dist;
        states.push(PixelState {
            t_final: b.t,
            m1: b.m1,
            m2: b.m2,
            n_contrib: b.n_contrib,
            median: b.median_pos,
        });
    }
    (out, states)
}
