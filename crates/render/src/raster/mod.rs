//! The tile-based 2DGS rasterizer on the CPU: the official CUDA rasterizer's semantics (FACTS §6),
//! in **f64** internally (inputs and outputs may be f32; f64 keeps the reverse pass's reconstruction
//! of `T` by division accurate and lets finite differences check the gradients tightly).
//!
//! Pipeline per view, as the official one, for a batch of (object, camera) jobs at once
//! ([`forward::render_views`]: every (view, tile) of a wave of views is one parallel work item):
//! 1. [`project`]: per splat, the ray–splat transform `M = K·[R_cw t_u | R_cw t_v | R_cw μ + t_cw]`
//!    (rows `Tu, Tv, Tw`), the camera-facing normal, the 3σ bounding box, its screen centre `c` and
//!    radius, and the rectangle of 16×16 tiles it touches ([`Projections`]: all splats of a view).
//! 2. [`bin`]: one entry per (tile, splat), sorted by (tile, centre depth, splat index) — a total
//!    order (a counting sort by tile, then a sort of each tile's list), so the result does not
//!    depend on the sort's parallelism.
//! 3. [`forward`]: per tile, front to back over the tile's entries; each entry visits only the
//!    tile's pixels inside its conservative hit box ([`hit_bounds`]), so every pixel still sees its
//!    entries in list order and the per-pixel arithmetic is exactly the dense rule's.
//! 4. [`backward`]: per tile, back to front from the last blended entry, reconstructing `T` from the
//!    final `T`; each (tile, splat) entry's gradient goes through the camera to world space
//!    ([`project_backward_camera`]) into its own slot (no atomics), the slots are summed per splat
//!    in (view, tile) order, and each splat's sum goes through its rotation once
//!    ([`world_backward`]) — bit-identical for any thread count and any [`Budget`].
//!
//! Cost: the work is proportional to Σ (hit-box pixels) rather than Σ (tile pixels) per entry (for
//! the 262k-splat benchmark sphere, ~5.6 M instead of ~115 M evaluations per 256² view); the loops
//! prefetch the next entries' data, whose random placement otherwise dominates ([`PREFETCH_AHEAD`]).
//!
//! Rules (FACTS §6, the official rasterizer's choices):
//! - quaternions are normalised (a zero quaternion reads as the identity rotation, with no gradient);
//!   negative scales are allowed (they mirror a tangent); a zero scale makes `p.z = 0` everywhere;
//! - a splat whose centre is at camera depth ≤ 0.2 is culled (the official `in_frustum`), as is one
//!   seen exactly edge-on (`cos = 0`), one with `d = t·(Tw∘Tw) = 0`, one whose quantities overflow,
//!   one whose tile rectangle is empty, and one with opacity < 1/255 (then `α < 1/255` everywhere);
//! - a splat contributes only to pixels of the tiles its `c ± radius` rectangle touches (the official
//!   `getRect`), so the tile size is part of the semantics and the dense oracle applies it too;
//! - per pixel `k = x·Tw − Tu`, `l = y·Tw − Tv`, `p = k × l` (skip `p.z = 0`), `(u, v) = p.xy/p.z`,
//!   `ρ = min(u² + v², 2|c − pix|²)`; the hit depth is `u·Tw.x + v·Tw.y + Tw.z` where the splat term
//!   wins and the centre depth `Tw.z` where the screen-space low-pass wins (as the official forward,
//!   `c_d = rho3d <= rho2d ? … : Tw.z`); skip depth < 0.2; `α = min(0.99, o·exp(−ρ/2))`, skip
//!   `α < 1/255`; stop before a splat with `T·(1 − α) < 1e-4`.
//!
//! The gradients are the **exact** derivatives of this piecewise-smooth forward, where the official
//! backward approximates in two places:
//! - the low-pass branch: here `ρ = 2|c − pix|²` differentiates through the centre `c` (a function of
//!   `Tu, Tv, Tw` by the bounding-box formula) and its depth `Tw.z` through `Tw.z`;
//! - the 0.99 clamp: where `o·G > 0.99` the clamped `α` is constant, so its gradient with respect to
//!   opacity and geometry is zero (the official backward passes it through as if unclamped).
//!
//! Discrete choices (culling, tile rectangles, skips, the early stop, which splat is the median) have
//! no gradient. Expected depth is normalised, `Σ w·d / α` (0 where `α = 0`; where `α > 0` it is
//! ≥ 1/255, so the division is safe), and differentiated through both sums.

pub mod backward;
pub mod bins;
pub mod forward;

pub use bins::{bin, Bins};
pub use forward::ViewJob;

use crate::camera::Camera;
use crate::splats::Splats;
use glam::{DMat3, DVec2, DVec3};
use rayon::prelude::*;

/// Tile size in pixels (FACTS §6: 16×16 tiles).
pub const TILE: usize = 16;
/// Near plane for splat centres and hit depths (official `near_n = 0.2`).
pub const NEAR: f64 = 0.2;
/// Far plane used only by the distortion's depth mapping (official `far_n = 100`).
pub const FAR: f64 = 100.0;
/// `α` clamp (official `min(0.99f, …)`).
pub const ALPHA_MAX: f64 = 0.99;
/// Splats with `α` below this are skipped (official `1/255`).
pub const ALPHA_MIN: f64 = 1.0 / 255.0;
/// Blending stops before a splat that would bring `T` below this (official `0.0001f`).
pub const T_MIN: f64 = 1e-4;
/// Median depth: the last splat blended while `T` (before it) is above this.
pub const T_MEDIAN: f64 = 0.5;
/// Screen-space low-pass: `ρ2d = 2·|c − pix|²`, i.e. `1 / 0.7071²` (official `FilterInvSquare`).
pub const FILTER_INV_SQUARE: f64 = 2.0;
/// Minimum radius: `3 · 0.7071` px before the ceiling (official `cutoff · FilterSize`).
// The official literal `FilterSize = 0.707106`, not 1/√2: the same bits as the reference.
#[allow(clippy::approx_constant)]
pub const MIN_RADIUS: f64 = 3.0 * 0.707106;
/// The 3σ contour as a quadric: `t = (9, 9, −1)`.
pub const BBOX_T: [f64; 3] = [9.0, 9.0, -1.0];

/// The distortion's depth mapping `m(d) = far/(far − near) · (1 − near/d)` (FACTS §6).
#[inline]
pub fn distortion_m(d: f64) -> f64 {
    FAR / (FAR - NEAR) * (1.0 - NEAR / d)
}

#[inline]
pub fn distortion_dm_dd(d: f64) -> f64 {
    FAR * NEAR / ((FAR - NEAR) * d * d)
}

/// Rotation matrix of a unit quaternion `(w, x, y, z)`.
#[inline]
pub(crate) fn quat_to_mat(q: [f64; 4]) -> DMat3 {
    let [w, x, y, z] = q;
    DMat3::from_cols(
        DVec3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ),
        DVec3::new(
            2.0 * (x * y - w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + w * x),
        ),
        DVec3::new(
            2.0 * (x * z + w * y),
            2.0 * (y * z - w * x),
            1.0 - 2.0 * (x * x + y * y),
        ),
    )
}

/// Gradient of `quat_to_mat` with respect to `(w, x, y, z)` from the gradient of the matrix
/// (`g.col(j)[i]` = ∂L/∂R_ij).
#[inline]
pub(crate) fn quat_to_mat_backward(q: [f64; 4], g: &DMat3) -> [f64; 4] {
    let [w, x, y, z] = q;
    let r = |i: usize, j: usize| g.col(j)[i];
    let gw =
        2.0 * (-z * r(0, 1) + y * r(0, 2) + z * r(1, 0) - x * r(1, 2) - y * r(2, 0) + x * r(2, 1));
    let gx = 2.0
        * (y * r(0, 1) + z * r(0, 2) + y * r(1, 0) - 2.0 * x * r(1, 1) - w * r(1, 2)
            + z * r(2, 0)
            + w * r(2, 1)
            - 2.0 * x * r(2, 2));
    let gy = 2.0
        * (-2.0 * y * r(0, 0) + x * r(0, 1) + w * r(0, 2) + x * r(1, 0) + z * r(1, 2)
            - w * r(2, 0)
            + z * r(2, 1)
            - 2.0 * y * r(2, 2));
    let gz = 2.0
        * (-2.0 * z * r(0, 0) - w * r(0, 1) + x * r(0, 2) + w * r(1, 0) - 2.0 * z * r(1, 1)
            + y * r(1, 2)
            + x * r(2, 0)
            + y * r(2, 1));
    [gw, gx, gy, gz]
}

/// `q / |q|`, with the norm computed after scaling by the largest component so that huge and tiny
/// quaternions normalise without overflow. A zero quaternion is read as the identity rotation (and
/// gets no gradient): it has no direction to normalise.
#[inline]
pub(crate) fn normalise_quat(q: [f64; 4]) -> Option<([f64; 4], f64)> {
    let m = q.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if m == 0.0 {
        return None;
    }
    let s = [q[0] / m, q[1] / m, q[2] / m, q[3] / m];
    let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3]).sqrt();
    Some(([s[0] / n, s[1] / n, s[2] / n, s[3] / n], n * m))
}

/// A splat seen from one camera: what the per-pixel loop needs plus what the reverse pass needs.
#[derive(Clone, Copy, Debug)]
pub struct Projected {
    pub tu: DVec3,
    pub tv: DVec3,
    pub tw: DVec3,
    /// Screen centre of the 3σ bounding box (`point_image`).
    pub centre: DVec2,
    pub radius: f64,
    pub opacity: f64,
    /// Camera-space normal, flipped to face the camera.
    pub normal: DVec3,
    /// `+1` or `−1`: the flip applied to `R[:,2]`.
    pub flip: f64,
    /// `d = t·(Tw∘Tw)` of the bounding box.
    pub bbox_d: f64,
    /// `ρ` beyond which `o·exp(−ρ/2) < 1/255` for certain (`2·ln(255·o)` plus a margin far above
    /// rounding): lets the pixel loop skip the exponential; the exact test still decides.
    pub rho_cut: f64,
    /// Tile rectangle `[x0, x1) × [y0, y1)` in tile units.
    pub tiles: [u32; 4],
    /// `[x0, x1, y0, y1]`: pixel centres outside this box certainly have `ρ > rho_cut`, so
    /// [`eval_hit`] skips them (see [`hit_bounds`]); the loops visit only the pixels inside. It
    /// changes no result, only how many pixels are evaluated.
    pub bounds: [f64; 4],
}

/// A conservative screen box of the pixels a splat can hit: `ρ = min(ρ3d, ρ2d) ≤ rho_cut` needs
/// `ρ2d ≤ rho_cut` (a disc of radius `√(rho_cut/2)` around `c`) or `ρ3d ≤ rho_cut`: the image of the
/// splat's disc `u² + v² ≤ R²`, `R² = rho_cut`. That image is the conic whose dual is
/// `Σ_k t_k M_k M_kᵀ` with `t = (R², R², −1)` — the bounding-box formula of FACTS §6 with `R = 3`
/// replaced by `R` — and its exact AABB is `c_R ± √(c_R² − f·(Tu∘Tu), …)`; it is a bounded ellipse
/// exactly when the whole disc lies in front of the camera, `d_R = t·(Tw∘Tw) < 0` (then every `(u, v)`
/// with `u² + v² ≤ R²` projects inside the box). Otherwise (a splat reaching behind the camera) the
/// box is unbounded. Both parts are padded (relative 1e-6 on `R²`, 1e-3 px and 1e-12 relative on the
/// squared half extent) far beyond rounding, so the box only ever removes pixels the exact per-pixel
/// test would skip; `tests/bounds.rs` checks that on random and degenerate splats.
pub fn hit_bounds(tu: DVec3, tv: DVec3, tw: DVec3, centre: DVec2, rho_cut: f64) -> [f64; 4] {
    const UNBOUNDED: [f64; 4] = [
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
    ];
    let r2 = rho_cut * (1.0 + 1e-6) + 1e-6;
    let lp = (0.5 * r2).sqrt() + 1e-3;
    let t = DVec3::new(r2, r2, -1.0);
    let d = t.dot(tw * tw);
    if !(d < -1e-9 * tw.z * tw.z) {
        return UNBOUNDED;
    }
    let f = t / d;
    let c = DVec2::new(f.dot(tu * tw), f.dot(tv * tw));
    let e = DVec2::new(f.dot(tu * tu), f.dot(tv * tv));
    let h2 = c * c - e;
    let h = (h2 + 1e-12 * (c * c + e.abs())).max(DVec2::ZERO).sqrt() + DVec2::splat(1e-3);
    let b = [
        (c.x - h.x).min(centre.x - lp),
        (c.x + h.x).max(centre.x + lp),
        (c.y - h.y).min(centre.y - lp),
        (c.y + h.y).max(centre.y + lp),
    ];
    if b.iter().any(|v| v.is_nan()) {
        return UNBOUNDED;
    }
    b
}

/// Splat `i` from `cam`, or `None` when it is culled (see the module doc).
pub fn project(splats: &Splats, i: usize, cam: &Camera) -> Option<Projected> {
    let (q, _) = normalise_quat(splats.quaternions[i]).unwrap_or(([1.0, 0.0, 0.0, 0.0], 1.0));
    let r = quat_to_mat(q);
    let [su, sv] = splats.scales[i];
    let mu = DVec3::from_array(splats.positions[i]);
    let a = cam.r_cw * (su * r.x_axis);
    let b = cam.r_cw * (sv * r.y_axis);
    let pc = cam.r_cw * mu + cam.t_cw;
    if !(pc.z > NEAR) {
        return None; // official in_frustum: p_view.z <= 0.2 is culled (also catches NaN)
    }
    let n = cam.r_cw * r.z_axis;
    let cos = -pc.dot(n);
    if cos == 0.0 {
        return None; // official: an exactly edge-on splat is culled
    }
    let flip = if cos > 0.0 { 1.0 } else { -1.0 };
    let (fx, fy, cx, cy) = (cam.fx, cam.fy, cam.cx, cam.cy);
    let tu = DVec3::new(
        fx * a.x + cx * a.z,
        fx * b.x + cx * b.z,
        fx * pc.x + cx * pc.z,
    );
    let tv = DVec3::new(
        fy * a.y + cy * a.z,
        fy * b.y + cy * b.z,
        fy * pc.y + cy * pc.z,
    );
    let tw = DVec3::new(a.z, b.z, pc.z);
    let t = DVec3::from_array(BBOX_T);
    let d = t.dot(tw * tw);
    if d == 0.0 {
        return None;
    }
    let f = t / d;
    let centre = DVec2::new(f.dot(tu * tw), f.dot(tv * tw));
    let temp = DVec2::new(f.dot(tu * tu), f.dot(tv * tv));
    let half = (centre * centre - temp).max(DVec2::splat(1e-4)).sqrt();
    let radius = half.x.max(half.y).max(MIN_RADIUS).ceil();
    let all_finite = tu.is_finite()
        && tv.is_finite()
        && tw.is_finite()
        && centre.is_finite()
        && n.is_finite()
        && d.is_finite();
    if !all_finite || radius.is_nan() {
        return None;
    }
    let opacity = splats.opacity[i];
    if !(opacity >= ALPHA_MIN) {
        return None; // α ≤ o < 1/255 at every pixel: the splat is skipped everywhere
    }
    let rho_cut = 2.0 * (opacity / ALPHA_MIN).ln() * (1.0 + 1e-9) + 1e-9;
    let (gx, gy) = (
        cam.width.div_ceil(TILE) as f64,
        cam.height.div_ceil(TILE) as f64,
    );
    // Official getRect: (int)((p − r)/16) and (int)((p + r + 15)/16), clamped to the grid; `as`
    // saturates and truncates toward zero like the C cast for the values that survive the clamp.
    let lo = |p: f64, g: f64| ((p - radius) / TILE as f64).trunc().clamp(0.0, g) as u32;
    let hi = |p: f64, g: f64| {
        ((p + radius + (TILE - 1) as f64) / TILE as f64)
            .trunc()
            .clamp(0.0, g) as u32
    };
    let tiles = [
        lo(centre.x, gx),
        hi(centre.x, gx),
        lo(centre.y, gy),
        hi(centre.y, gy),
    ];
    if tiles[1] <= tiles[0] || tiles[3] <= tiles[2] {
        return None;
    }
    let bounds = hit_bounds(tu, tv, tw, centre, rho_cut);
    Some(Projected {
        tu,
        tv,
        tw,
        centre,
        radius,
        opacity,
        normal: flip * n,
        flip,
        bbox_d: d,
        rho_cut,
        tiles,
        bounds,
    })
}

/// How a batch is cut into pieces for memory; the results are bit-identical for any values (the
/// tests check), only the peak memory and the parallel slack change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Budget {
    /// Splats per wave of views: a wave's projections (~200 bytes per splat) are alive at once, and
    /// its (view, tile) items form one parallel loop (at least one view per wave).
    pub wave_splats: usize,
    /// Entries per chunk of the reverse pass: its slot buffer holds `(13 + C)` f64 per entry of one
    /// chunk (whole tiles, at least one).
    pub chunk_entries: usize,
}

impl Default for Budget {
    /// 2¹⁸ splats per wave (~50 MB of projections), 2¹⁷ entries per chunk (~22 MB at C = 8).
    fn default() -> Budget {
        Budget {
            wave_splats: 1 << 18,
            chunk_entries: 1 << 17,
        }
    }
}

/// Splats per chunk of [`Projections`] (a power of two).
const PROJECTION_CHUNK: usize = 4096;

/// Every splat of one object projected from one camera (`None` where culled), indexed by splat.
/// Stored in chunks of [`PROJECTION_CHUNK`] splats, filled in parallel: small allocations that the
/// allocator recycles from call to call, where one array of ~200 bytes per splat would be fresh
/// pages (page faults) every time.
#[derive(Clone, Debug, Default)]
pub struct Projections {
    chunks: Vec<Vec<Option<Projected>>>,
}

impl Projections {
    /// Projects every splat of `splats` from `cam` (parallel over chunks of splats).
    pub fn new(splats: &Splats, cam: &Camera) -> Projections {
        let n = splats.len();
        Projections {
            chunks: (0..n.div_ceil(PROJECTION_CHUNK))
                .into_par_iter()
                .map(|c| {
                    (c * PROJECTION_CHUNK..((c + 1) * PROJECTION_CHUNK).min(n))
                        .map(|i| project(splats, i, cam))
                        .collect()
                })
                .collect(),
        }
    }

    /// Splat `i`'s projection (`None` where culled or out of range).
    #[inline]
    pub fn get(&self, i: usize) -> Option<&Projected> {
        self.chunks
            .get(i / PROJECTION_CHUNK)?
            .get(i % PROJECTION_CHUNK)?
            .as_ref()
    }

    /// Hints the CPU to load splat `i`'s projection without reading it (a read of the `Option`
    /// would wait for the very cache miss the hint is meant to hide).
    #[inline(always)]
    pub(crate) fn prefetch(&self, i: usize) {
        if let Some(slot) = self
            .chunks
            .get(i / PROJECTION_CHUNK)
            .and_then(|c| c.get(i % PROJECTION_CHUNK))
        {
            prefetch(slot);
        }
    }

    /// The projected (not culled) splats with their indices, in index order.
    pub fn iter(&self) -> impl Iterator<Item = (usize, &Projected)> + '_ {
        self.chunks.iter().enumerate().flat_map(|(c, chunk)| {
            chunk
                .iter()
                .enumerate()
                .filter_map(move |(k, p)| p.as_ref().map(|p| (c * PROJECTION_CHUNK + k, p)))
        })
    }

    /// Bytes of its buffers.
    pub fn heap_bytes(&self) -> usize {
        self.chunks.iter().map(|c| c.len()).sum::<usize>()
            * std::mem::size_of::<Option<Projected>>()
    }
}

/// Gradients with respect to the quantities of one [`Projected`] splat (per view).
#[derive(Clone, Copy, Debug, Default)]
pub struct ProjectedGrad {
    pub tu: DVec3,
    pub tv: DVec3,
    pub tw: DVec3,
    pub centre: DVec2,
    pub opacity: f64,
    pub normal: DVec3,
}

/// Number of f64 values of a [`ProjectedGrad`] in a per-entry buffer (features follow).
pub const PROJ_GRAD_LEN: usize = 15;

impl ProjectedGrad {
    pub fn from_slice(s: &[f64]) -> ProjectedGrad {
        let v = |o: usize| DVec3::new(s[o], s[o + 1], s[o + 2]);
        ProjectedGrad {
            tu: v(0),
            tv: v(3),
            tw: v(6),
            centre: DVec2::new(s[9], s[10]),
            opacity: s[11],
            normal: v(12),
        }
    }
}

/// Per-splat parameter gradients of one splat.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SplatGrad {
    pub position: [f64; 3],
    pub quaternion: [f64; 4],
    pub scale: [f64; 2],
    pub opacity: f64,
}

/// The gradient of one splat's parameters in world space, after the camera and before the
/// rotation: with respect to the centre `μ`, the world tangents `s_u·R[:,0]` and `s_v·R[:,1]`, the
/// normal axis `R[:,2]` (the view's facing flip folded in), and the opacity. Linear in the view's
/// [`ProjectedGrad`] and free of the camera, so the views' (and tiles') gradients of a splat add up
/// here and the rotation's reverse ([`world_backward`]) runs once per splat.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WorldGrad {
    pub mu: DVec3,
    pub tu: DVec3,
    pub tv: DVec3,
    pub normal: DVec3,
    pub opacity: f64,
}

/// Number of f64 values of a [`WorldGrad`] (`mu, tu, tv, normal, opacity`) in a flat buffer.
pub const WORLD_GRAD_LEN: usize = 13;

impl WorldGrad {
    pub fn from_slice(s: &[f64]) -> WorldGrad {
        let v = |o: usize| DVec3::new(s[o], s[o + 1], s[o + 2]);
        WorldGrad {
            mu: v(0),
            tu: v(3),
            tv: v(6),
            normal: v(9),
            opacity: s[12],
        }
    }

    pub fn write(&self, s: &mut [f64]) {
        s[0..3].copy_from_slice(&self.mu.to_array());
        s[3..6].copy_from_slice(&self.tu.to_array());
        s[6..9].copy_from_slice(&self.tv.to_array());
        s[9..12].copy_from_slice(&self.normal.to_array());
        s[12] = self.opacity;
    }
}

/// The camera part of the reverse of [`project`]: from the gradient of a projected splat `p` to
/// its world-space [`WorldGrad`].
pub fn project_backward_camera(cam: &Camera, p: &Projected, g: &ProjectedGrad) -> WorldGrad {
    let t = DVec3::from_array(BBOX_T);
    // Centre c = (f·(Tu∘Tw), f·(Tv∘Tw)), f = t/d, d = t·(Tw∘Tw).
    let d = p.bbox_d;
    let (mut gtu, mut gtv, mut gtw) = (g.tu, g.tv, g.tw);
    gtu += g.centre.x * t * p.tw / d;
    gtv += g.centre.y * t * p.tw / d;
    gtw += (g.centre.x * t * p.tu + g.centre.y * t * p.tv) / d
        - (g.centre.x * p.centre.x + g.centre.y * p.centre.y) * 2.0 * t * p.tw / d;
    // Columns of M = K·[a | b | pc]: gradient K^T · (gTu_j, gTv_j, gTw_j).
    let col = |j: usize| {
        DVec3::new(
            cam.fx * gtu[j],
            cam.fy * gtv[j],
            cam.cx * gtu[j] + cam.cy * gtv[j] + gtw[j],
        )
    };
    let rt = cam.r_cw.transpose();
    WorldGrad {
        mu: rt * col(2),
        tu: rt * col(0),
        tv: rt * col(1),
        normal: p.flip * (rt * g.normal),
        opacity: g.opacity,
    }
}

/// The splat part of the reverse of [`project`]: from splat `i`'s world-space gradient to its
/// parameters (through the tangents `s·R` and the quaternion's rotation and normalisation).
pub fn world_backward(splats: &Splats, i: usize, g: &WorldGrad) -> SplatGrad {
    let (q, qnorm, q_ok) = match normalise_quat(splats.quaternions[i]) {
        Some((q, n)) => (q, n, true),
        None => ([1.0, 0.0, 0.0, 0.0], 1.0, false),
    };
    let r = quat_to_mat(q);
    let [su, sv] = splats.scales[i];
    let g_r = DMat3::from_cols(su * g.tu, sv * g.tv, g.normal);
    let mut quaternion = [0.0; 4];
    if q_ok {
        let gq = quat_to_mat_backward(q, &g_r);
        // Through q̂ = q/|q|: (g − q̂ (q̂·g)) / |q|.
        let dot = gq[0] * q[0] + gq[1] * q[1] + gq[2] * q[2] + gq[3] * q[3];
        for k in 0..4 {
            quaternion[k] = (gq[k] - q[k] * dot) / qnorm;
        }
    }
    SplatGrad {
        position: g.mu.to_array(),
        quaternion,
        scale: [g.tu.dot(r.x_axis), g.tv.dot(r.y_axis)],
        opacity: g.opacity,
    }
}

/// The reverse of [`project`] for splat `i` (which must not have been culled): the camera part and
/// the splat part in one.
pub fn project_backward(
    splats: &Splats,
    i: usize,
    cam: &Camera,
    p: &Projected,
    g: &ProjectedGrad,
) -> SplatGrad {
    world_backward(splats, i, &project_backward_camera(cam, p, g))
}

/// One splat evaluated at one pixel (everything the reverse pass needs to differentiate it).
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub alpha: f64,
    /// `exp(−ρ/2)`.
    pub gauss: f64,
    /// `o·G > 0.99`: α is the constant 0.99.
    pub clamped: bool,
    /// The screen-space low-pass term won (`ρ3d > ρ2d`).
    pub low_pass: bool,
    pub u: f64,
    pub v: f64,
    pub k: DVec3,
    pub l: DVec3,
    pub p: DVec3,
    pub depth: f64,
}

/// Splat `sp` at pixel centre `(x, y)`, or `None` when skipped (FACTS §6 per-pixel rules). The
/// forward and the reverse pass both call this, so they take identical decisions.
#[inline]
pub fn eval_hit(sp: &Projected, x: f64, y: f64) -> Option<Hit> {
    let k = x * sp.tw - sp.tu;
    let l = y * sp.tw - sp.tv;
    let p = k.cross(l);
    if p.z == 0.0 {
        return None;
    }
    let u = p.x / p.z;
    let v = p.y / p.z;
    let rho3d = u * u + v * v;
    let dx = sp.centre.x - x;
    let dy = sp.centre.y - y;
    let rho2d = FILTER_INV_SQUARE * (dx * dx + dy * dy);
    let low_pass = !(rho3d <= rho2d);
    let (rho, depth) = if low_pass {
        (rho2d, sp.tw.z)
    } else {
        (rho3d, u * sp.tw.x + v * sp.tw.y + sp.tw.z)
    };
    // Non-finite intermediate values (a degenerate splat seen at a grazing angle) are skipped, so
    // finite inputs always give finite images.
    if !(depth >= NEAR) || !(rho <= sp.rho_cut) {
        return None;
    }
    let gauss = (-0.5 * rho).exp();
    let raw = sp.opacity * gauss;
    let clamped = raw > ALPHA_MAX;
    let alpha = if clamped { ALPHA_MAX } else { raw };
    if !(alpha >= ALPHA_MIN) {
        return None;
    }
    Some(Hit {
        alpha,
        gauss,
        clamped,
        low_pass,
        u,
        v,
        k,
        l,
        p,
        depth,
    })
}

/// How many entries ahead the tile loops prefetch: an entry's `Projected` and features are read in
/// depth order, i.e. at random places of arrays far larger than the caches, and those misses (not
/// the arithmetic) dominated the loops before prefetching.
pub(crate) const PREFETCH_AHEAD: usize = 6;

/// Hints the CPU to load the cache lines of `v` (no effect on results; no-op off x86-64).
#[inline(always)]
pub(crate) fn prefetch<T: ?Sized>(v: &T) {
    #[cfg(target_arch = "x86_64")]
    {
        let p = v as *const T as *const u8;
        let n = std::mem::size_of_val(v);
        let mut off = 0;
        while off < n {
            // SAFETY: prefetch is only a hint and never faults; the address is inside `v`.
            unsafe {
                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                    p.add(off) as *const i8
                )
            };
            off += 64;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = v;
}

/// The pixels of `xs × ys` whose centres `(p + 0.5)` lie in `bounds` (a superset, rounded outwards).
#[inline]
pub(crate) fn pixels_in(
    bounds: &[f64; 4],
    xs: &std::ops::Range<usize>,
    ys: &std::ops::Range<usize>,
) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    let lo = |b: f64, r: &std::ops::Range<usize>| {
        ((b - 0.5).floor().max(r.start as f64).min(r.end as f64)) as usize
    };
    let hi = |b: f64, r: &std::ops::Range<usize>| {
        ((b - 0.5).floor() + 1.0)
            .max(r.start as f64)
            .min(r.end as f64) as usize
    };
    (
        lo(bounds[0], xs)..hi(bounds[1], xs),
        lo(bounds[2], ys)..hi(bounds[3], ys),
    )
}

/// Pixels `(px, py)` of tile `t`, clipped to the image.
#[inline]
pub(crate) fn tile_pixels(
    t: usize,
    tiles_x: usize,
    width: usize,
    height: usize,
) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    let (tx, ty) = (t % tiles_x, t / tiles_x);
    (
        tx * TILE..((tx + 1) * TILE).min(width),
        ty * TILE..((ty + 1) * TILE).min(height),
    )
}
