//! The tile-based 2DGS rasterizer on the CPU: the official CUDA rasterizer's semantics (docs/facts.md §6),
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
//! Cost: each entry visits, row by row, only the exact interval of its row that can hit
//! ([`Row::span`], inside the rows of [`hit_bounds`]), so the work is proportional to the hits
//! rather than to Σ (tile pixels) per entry (for the 262k-splat benchmark sphere, ~4.7 M pixel
//! evaluations for ~4.4 M hits per 256² view, instead of ~115 M). The loops read the entries' data
//! in depth order, i.e. at random places: it is packed into two cache lines per splat
//! ([`HotSplat`]) plus one of features, and prefetched a few entries ahead (`PREFETCH_AHEAD`). The
//! pixel kernels are compiled for AVX2 as well as the baseline and pick at run time (the same bits
//! either way).
//!
//! Rules (docs/facts.md §6, the official rasterizer's choices):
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

/// Defines `$name` with its body compiled twice — for AVX2 + FMA (which brings SSE4.1's
/// one-instruction `floor`/`trunc`/`ceil`, calls on baseline x86-64) and for the baseline target —
/// and runs the first the CPU supports. Rust never fuses a multiply and an add on its own and the
/// vectoriser never reorders float sums, so both versions compute the same bits.
macro_rules! multiversion {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $(<$($T:ident : $B:path),+>)? ( $($arg:ident : $ty:ty),* $(,)? )
            $(-> $ret:ty)? $body:block
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name $(<$($T: $B),+>)? ( $($arg: $ty),* ) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp $(<$($T: $B),+>)? ( $($arg: $ty),* ) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn v3 $(<$($T: $B),+>)? ( $($arg: $ty),* ) $(-> $ret)? {
                    imp $(::<$($T),+>)? ( $($arg),* )
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU supports the features v3 was compiled for (checked above).
                    return unsafe { v3 $(::<$($T),+>)? ( $($arg),* ) };
                }
            }
            imp $(::<$($T),+>)? ( $($arg),* )
        }
    };
}

/// The feature-channel loops of the pixel kernels, for any channel count ([`AnyChannels`]) or
/// unrolled for a fixed one ([`Channels`]`<N>`, the common 3 and 8); both add in the same order,
/// so the results are the same bits.
pub(crate) trait ChannelLoops: Copy + Send + Sync + 'static {
    /// `Σ a_i·b_i`, summed from the first channel.
    fn dot(a: &[f64], b: &[f64]) -> f64;
    /// `acc_i += w·x_i`.
    fn axpy(acc: &mut [f64], w: f64, x: &[f64]);
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct AnyChannels;

#[derive(Clone, Copy, Debug)]
pub(crate) struct Channels<const N: usize>;

impl ChannelLoops for AnyChannels {
    #[inline(always)]
    fn dot(a: &[f64], b: &[f64]) -> f64 {
        let mut s = 0.0;
        for (x, y) in a.iter().zip(b) {
            s += x * y;
        }
        s
    }

    #[inline(always)]
    fn axpy(acc: &mut [f64], w: f64, x: &[f64]) {
        for (a, x) in acc.iter_mut().zip(x) {
            *a += w * x;
        }
    }
}

impl<const N: usize> ChannelLoops for Channels<N> {
    #[inline(always)]
    fn dot(a: &[f64], b: &[f64]) -> f64 {
        let (a, b) = (&a[..N], &b[..N]);
        let mut s = 0.0;
        for i in 0..N {
            s += a[i] * b[i];
        }
        s
    }

    #[inline(always)]
    fn axpy(acc: &mut [f64], w: f64, x: &[f64]) {
        let (acc, x) = (&mut acc[..N], &x[..N]);
        for i in 0..N {
            acc[i] += w * x[i];
        }
    }
}

/// Evaluates `$body` with the type `$L` bound to the [`ChannelLoops`] for `$c` channels.
macro_rules! with_channels {
    ($c:expr, $L:ident => $body:expr) => {
        match $c {
            3 => {
                type $L = $crate::raster::Channels<3>;
                $body
            }
            8 => {
                type $L = $crate::raster::Channels<8>;
                $body
            }
            _ => {
                type $L = $crate::raster::AnyChannels;
                $body
            }
        }
    };
}

pub mod backward;
pub mod bins;
pub mod forward;

pub use bins::{bin, Bins};
pub use forward::ViewJob;

use crate::camera::Camera;
use crate::splats::Splats;
use glam::{DMat3, DVec2, DVec3};
use rayon::prelude::*;

/// Tile size in pixels (docs/facts.md §6: 16×16 tiles).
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

/// The distortion's depth mapping `m(d) = far/(far − near) · (1 − near/d)` (docs/facts.md §6), from
/// `1/d` (the loops divide once for `m` and its derivative).
#[inline(always)]
pub fn distortion_m(inv_d: f64) -> f64 {
    FAR / (FAR - NEAR) * (1.0 - NEAR * inv_d)
}

/// `dm/dd = far·near / ((far − near)·d²)`, from `1/d`.
#[inline(always)]
pub fn distortion_dm_dd(inv_d: f64) -> f64 {
    FAR * NEAR / (FAR - NEAR) * (inv_d * inv_d)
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

/// What the per-pixel loops read of a projected splat, packed into 128 bytes (two cache lines, and
/// aligned to them): the loops read the splats of a tile in depth order, i.e. at random places, and
/// those reads — not the arithmetic — bound them, so each byte left out of here counts.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(64))]
pub struct HotSplat {
    pub tu: DVec3,
    pub tv: DVec3,
    pub tw: DVec3,
    pub centre: DVec2,
    pub opacity: f64,
    pub normal: DVec3,
    /// [`Projected::rho_cut`] rounded up to `f32`: it only spares the exponential of pixels that
    /// are certainly skipped (the exact `α ≥ 1/255` test still decides), so a larger value changes
    /// no result.
    pub rho_cut: f32,
    /// Pixel rows `[rows[0], rows[1])` of [`Projected::bounds`], clipped to the image.
    pub rows: [u16; 2],
}

const _: () = assert!(std::mem::size_of::<HotSplat>() == 128);

/// What the reverse pass and the binning read of a projected splat, besides its [`HotSplat`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ColdSplat {
    pub flip: f64,
    pub bbox_d: f64,
    /// [`Projected::tiles`]; an empty rectangle marks a culled splat.
    pub tiles: [u32; 4],
}

/// Images may be at most this tall ([`HotSplat::rows`] are `u16`).
pub const MAX_HEIGHT: usize = u16::MAX as usize;

impl Projected {
    /// The loops' part, for an image `height` rows tall (at most [`MAX_HEIGHT`]).
    pub fn hot(&self, height: usize) -> HotSplat {
        self.hot_with_rows(height, [self.bounds[2], self.bounds[3]])
    }

    /// [`Projected::hot`] with the rows `[y0, y1]` of the box given.
    #[inline(always)]
    fn hot_with_rows(&self, height: usize, y: [f64; 2]) -> HotSplat {
        let r = self.rho_cut as f32;
        let rho_cut = if (r as f64) < self.rho_cut || r.is_nan() {
            r.next_up()
        } else {
            r
        };
        let (_, rows) = pixels_in(
            &[0.0, 0.0, y[0], y[1]],
            &(0..1),
            &(0..height.min(MAX_HEIGHT)),
        );
        HotSplat {
            tu: self.tu,
            tv: self.tv,
            tw: self.tw,
            centre: self.centre,
            opacity: self.opacity,
            normal: self.normal,
            rho_cut,
            rows: [rows.start as u16, rows.end as u16],
        }
    }

    pub fn cold(&self) -> ColdSplat {
        ColdSplat {
            flip: self.flip,
            bbox_d: self.bbox_d,
            tiles: self.tiles,
        }
    }
}

/// A conservative screen box of the pixels a splat can hit: `ρ = min(ρ3d, ρ2d) ≤ rho_cut` needs
/// `ρ2d ≤ rho_cut` (a disc of radius `√(rho_cut/2)` around `c`) or `ρ3d ≤ rho_cut`: the image of the
/// splat's disc `u² + v² ≤ R²`, `R² = rho_cut`. That image is the conic whose dual is
/// `Σ_k t_k M_k M_kᵀ` with `t = (R², R², −1)` — the bounding-box formula of docs/facts.md §6 with `R = 3`
/// replaced by `R` — and its exact AABB is `c_R ± √(c_R² − f·(Tu∘Tu), …)`; it is a bounded ellipse
/// exactly when the whole disc lies in front of the camera, `d_R = t·(Tw∘Tw) < 0` (then every `(u, v)`
/// with `u² + v² ≤ R²` projects inside the box). Otherwise (a splat reaching behind the camera) the
/// box is unbounded. Both parts are padded (relative 1e-6 on `R²`, 1e-3 px and 1e-12 relative on the
/// squared half extent) far beyond rounding, so the box only ever removes pixels the exact per-pixel
/// test would skip; `tests/bounds.rs` checks that on random and degenerate splats.
#[inline(always)]
pub fn hit_bounds(tu: DVec3, tv: DVec3, tw: DVec3, centre: DVec2, rho_cut: f64) -> [f64; 4] {
    let Some((f, lp)) = hit_conic(tw, rho_cut) else {
        return [
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
        ];
    };
    let [x0, x1] = hit_axis(tu, tw, centre.x, f, lp);
    let [y0, y1] = hit_axis(tv, tw, centre.y, f, lp);
    [x0, x1, y0, y1]
}

/// The rows part of [`hit_bounds`] (the same values, bit for bit): `[y0, y1]`.
#[inline(always)]
pub fn hit_rows(tv: DVec3, tw: DVec3, centre_y: f64, rho_cut: f64) -> [f64; 2] {
    match hit_conic(tw, rho_cut) {
        Some((f, lp)) => hit_axis(tv, tw, centre_y, f, lp),
        None => [f64::NEG_INFINITY, f64::INFINITY],
    }
}

/// [`hit_bounds`]' `f = t/d` and low-pass half width, or `None` where the box is unbounded.
#[inline(always)]
fn hit_conic(tw: DVec3, rho_cut: f64) -> Option<(DVec3, f64)> {
    let r2 = rho_cut * (1.0 + 1e-6) + 1e-6;
    let lp = (0.5 * r2).sqrt() + 1e-3;
    let t = DVec3::new(r2, r2, -1.0);
    let d = t.dot(tw * tw);
    if !(d < -1e-9 * tw.z * tw.z) {
        return None;
    }
    Some((t / d, lp))
}

/// One axis of [`hit_bounds`] (`m` is `Tu` for x, `Tv` for y), unbounded where not finite.
#[inline(always)]
fn hit_axis(m: DVec3, tw: DVec3, centre: f64, f: DVec3, lp: f64) -> [f64; 2] {
    let c = f.dot(m * tw);
    let e = f.dot(m * m);
    let h2 = c * c - e;
    let h = (h2 + 1e-12 * (c * c + e.abs())).max(0.0).sqrt() + 1e-3;
    let b = [(c - h).min(centre - lp), (c + h).max(centre + lp)];
    if b[0].is_nan() || b[1].is_nan() {
        return [f64::NEG_INFINITY, f64::INFINITY];
    }
    b
}

/// The view-independent part of a splat's projection: its world tangents `s_u·R[:,0]`,
/// `s_v·R[:,1]` and normal axis `R[:,2]` (`R` from the normalised quaternion). Computed once per
/// splat for all the views of a call.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Frame {
    pub tu: DVec3,
    pub tv: DVec3,
    pub normal: DVec3,
    /// [`Projected::rho_cut`] (from the opacity alone); `NaN` where `o < 1/255`.
    pub rho_cut: f64,
}

impl Frame {
    /// Splat `i`'s frame.
    pub fn of(splats: &Splats, i: usize) -> Frame {
        let (q, _) = normalise_quat(splats.quaternions[i]).unwrap_or(([1.0, 0.0, 0.0, 0.0], 1.0));
        let r = quat_to_mat(q);
        let [su, sv] = splats.scales[i];
        let o = splats.opacity[i];
        Frame {
            tu: su * r.x_axis,
            tv: sv * r.y_axis,
            normal: r.z_axis,
            rho_cut: if o >= ALPHA_MIN {
                2.0 * (o / ALPHA_MIN).ln() * (1.0 + 1e-9) + 1e-9
            } else {
                f64::NAN
            },
        }
    }

    /// Every splat's frame (parallel).
    pub fn all(splats: &Splats) -> Vec<Frame> {
        (0..splats.len())
            .into_par_iter()
            .with_min_len(1024)
            .map(|i| Frame::of(splats, i))
            .collect()
    }
}

/// Splat `i` from `cam`, or `None` when it is culled (see the module doc).
pub fn project(splats: &Splats, i: usize, cam: &Camera) -> Option<Projected> {
    project_frame(splats, i, &Frame::of(splats, i), cam)
}

/// [`project`] with the splat's [`Frame`] computed beforehand (the same result, bit for bit).
#[inline(always)]
pub fn project_frame(splats: &Splats, i: usize, frame: &Frame, cam: &Camera) -> Option<Projected> {
    let p = project_core(splats, i, frame, cam)?;
    Some(Projected {
        bounds: hit_bounds(p.tu, p.tv, p.tw, p.centre, p.rho_cut),
        ..p
    })
}

/// [`project_frame`] but for `bounds`, left unbounded (the per-view loops need only its rows,
/// [`hit_rows`]).
#[inline(always)]
fn project_core(splats: &Splats, i: usize, frame: &Frame, cam: &Camera) -> Option<Projected> {
    let mu = DVec3::from_array(splats.positions[i]);
    let a = cam.r_cw * frame.tu;
    let b = cam.r_cw * frame.tv;
    let pc = cam.r_cw * mu + cam.t_cw;
    if !(pc.z > NEAR) {
        return None; // official in_frustum: p_view.z <= 0.2 is culled (also catches NaN)
    }
    let n = cam.r_cw * frame.normal;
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
    let rho_cut = frame.rho_cut;
    let (gx, gy) = (
        cam.width.div_ceil(TILE) as f64,
        cam.height.div_ceil(TILE) as f64,
    );
    // Official getRect: (int)((p − r)/16) and (int)((p + r + 15)/16), clamped to the grid; `as`
    // saturates and truncates toward zero like the C cast for the values that survive the clamp.
    // (Plain expressions rather than closures: closures are not inlined into the AVX2 build.)
    let t = TILE as f64;
    let tiles = [
        ((centre.x - radius) / t).trunc().clamp(0.0, gx) as u32,
        ((centre.x + radius + (t - 1.0)) / t).trunc().clamp(0.0, gx) as u32,
        ((centre.y - radius) / t).trunc().clamp(0.0, gy) as u32,
        ((centre.y + radius + (t - 1.0)) / t).trunc().clamp(0.0, gy) as u32,
    ];
    if tiles[1] <= tiles[0] || tiles[3] <= tiles[2] {
        return None;
    }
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
        bounds: [
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
        ],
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
pub(crate) const PROJECTION_CHUNK: usize = 4096;

/// Every splat of one object projected from one camera, indexed by splat, as the loops' part
/// ([`HotSplat`]) and the rest ([`ColdSplat`]; an empty tile rectangle where culled). Stored in
/// chunks of `PROJECTION_CHUNK` (4096) splats, filled in parallel: small allocations that the allocator
/// recycles from call to call, where one array of ~160 bytes per splat would be fresh pages (page
/// faults) every time.
#[derive(Clone, Debug, Default)]
pub struct Projections {
    chunks: Vec<ProjectedChunk>,
}

/// One chunk of [`Projections`].
#[derive(Clone, Debug, Default)]
pub(crate) struct ProjectedChunk {
    pub(crate) hot: Vec<HotSplat>,
    pub(crate) cold: Vec<ColdSplat>,
}

impl ColdSplat {
    /// Not culled.
    #[inline]
    pub fn visible(&self) -> bool {
        self.tiles[0] < self.tiles[1] && self.tiles[2] < self.tiles[3]
    }
}

impl Projections {
    /// Projects every splat of `splats` (with their `frames`, [`Frame::all`]) from `cam`, parallel
    /// over chunks of splats.
    pub fn new(splats: &Splats, frames: &[Frame], cam: &Camera) -> Projections {
        Projections::with_chunks(splats, frames, cam, |_, _| ()).0
    }

    /// As [`Projections::new`], also binning the view into tiles (the binning's per-chunk pass runs
    /// on each chunk right after its projection, while it is in cache).
    pub fn new_binned(
        splats: &Splats,
        frames: &[Frame],
        cam: &Camera,
    ) -> (Projections, bins::Bins) {
        let (tiles_x, tiles_y) = (cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
        let (p, parts) = Projections::with_chunks(splats, frames, cam, |c, chunk| {
            bins::ChunkBins::new(chunk, c * PROJECTION_CHUNK, tiles_x, tiles_y)
        });
        (p, bins::Bins::from_chunks(&parts, tiles_x, tiles_y))
    }

    /// Projects chunk by chunk in parallel, running `then(c, chunk)` on each chunk as it is done.
    fn with_chunks<T: Send>(
        splats: &Splats,
        frames: &[Frame],
        cam: &Camera,
        then: impl Fn(usize, &ProjectedChunk) -> T + Sync,
    ) -> (Projections, Vec<T>) {
        let n = splats.len();
        let (chunks, extra): (Vec<ProjectedChunk>, Vec<T>) = (0..n.div_ceil(PROJECTION_CHUNK))
            .into_par_iter()
            .map(|c| {
                let chunk = project_chunk(
                    splats,
                    frames,
                    cam,
                    c * PROJECTION_CHUNK..((c + 1) * PROJECTION_CHUNK).min(n),
                );
                let t = then(c, &chunk);
                (chunk, t)
            })
            .unzip();
        (Projections { chunks }, extra)
    }

    /// Splat `i`'s loop data (a default value where `i` is out of range).
    #[inline]
    pub fn hot(&self, i: usize) -> &HotSplat {
        static NONE: HotSplat = HotSplat {
            tu: DVec3::ZERO,
            tv: DVec3::ZERO,
            tw: DVec3::ZERO,
            centre: DVec2::ZERO,
            opacity: 0.0,
            normal: DVec3::ZERO,
            rho_cut: 0.0,
            rows: [0, 0],
        };
        self.chunks
            .get(i / PROJECTION_CHUNK)
            .and_then(|c| c.hot.get(i % PROJECTION_CHUNK))
            .unwrap_or(&NONE)
    }

    /// Splat `i`'s other data (culled where `i` is out of range).
    #[inline]
    pub fn cold(&self, i: usize) -> ColdSplat {
        self.chunks
            .get(i / PROJECTION_CHUNK)
            .and_then(|c| c.cold.get(i % PROJECTION_CHUNK))
            .copied()
            .unwrap_or_default()
    }

    /// Hints the CPU to load splat `i`'s loop data (both of its cache lines).
    #[inline(always)]
    pub(crate) fn prefetch(&self, i: usize) {
        if let Some(h) = self
            .chunks
            .get(i / PROJECTION_CHUNK)
            .and_then(|c| c.hot.get(i % PROJECTION_CHUNK))
        {
            prefetch(h);
        }
    }

    /// Hints the CPU to load splat `i`'s [`ColdSplat`] (the reverse pass reads it once per entry).
    #[inline(always)]
    pub(crate) fn prefetch_cold(&self, i: usize) {
        if let Some(c) = self
            .chunks
            .get(i / PROJECTION_CHUNK)
            .and_then(|c| c.cold.get(i % PROJECTION_CHUNK))
        {
            prefetch(c);
        }
    }

    /// Bytes of its buffers.
    pub fn heap_bytes(&self) -> usize {
        self.chunks.iter().map(|c| c.hot.len()).sum::<usize>()
            * (std::mem::size_of::<HotSplat>() + std::mem::size_of::<ColdSplat>())
    }
}

multiversion! {
    /// Splats `range` projected from `cam`.
    fn project_chunk(
        splats: &Splats,
        frames: &[Frame],
        cam: &Camera,
        range: std::ops::Range<usize>,
    ) -> ProjectedChunk {
        let mut chunk = ProjectedChunk {
            hot: Vec::with_capacity(range.len()),
            cold: Vec::with_capacity(range.len()),
        };
        for i in range {
            match project_core(splats, i, &frames[i], cam) {
                Some(p) => {
                    let rows = hit_rows(p.tv, p.tw, p.centre.y, p.rho_cut);
                    chunk.hot.push(p.hot_with_rows(cam.height, rows));
                    chunk.cold.push(p.cold());
                }
                None => {
                    chunk.hot.push(HotSplat::default());
                    chunk.cold.push(ColdSplat::default());
                }
            }
        }
        chunk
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
#[inline(always)]
pub fn project_backward_camera(
    cam: &Camera,
    p: &HotSplat,
    c: &ColdSplat,
    g: &ProjectedGrad,
) -> WorldGrad {
    let t = DVec3::from_array(BBOX_T);
    // Centre c = (f·(Tu∘Tw), f·(Tv∘Tw)), f = t/d, d = t·(Tw∘Tw).
    let d = c.bbox_d;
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
        normal: c.flip * (rt * g.normal),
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
    world_backward(
        splats,
        i,
        &project_backward_camera(cam, &p.hot(cam.height), &p.cold(), g),
    )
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
    /// `p = k × l` with `k = x·Tw − Tu`, `l = y·Tw − Tv` ([`Plane`]), and `1/p.z`
    /// (`(u, v) = p.xy/p.z`).
    pub p: DVec3,
    pub inv_pz: f64,
    pub depth: f64,
}

/// What the pixels of one splat share, worked out once per (tile, splat) entry: with
/// `k = x·Tw − Tu` and `l = y·Tw − Tv`, the intersection `p = k × l` is
/// `x·(Tv × Tw) + y·(Tw × Tu) + Tu × Tv`, affine in the pixel, so a pixel costs a few multiplies
/// for `p`. Also the leading coefficient of [`Row::span`]'s quadratic, which depends on the splat
/// only.
#[derive(Clone, Copy, Debug)]
pub struct Plane {
    /// `Tv × Tw`, `Tw × Tu`, `Tu × Tv`: `p = x·a + y·d + e`.
    pub a: DVec3,
    pub d: DVec3,
    pub e: DVec3,
    /// The padded cut-off `R²` and the span quadratic's `x²` coefficient
    /// `|a.xy|² − R²·a.z²` (`NaN` or too small: no span restriction), and its inverse.
    r2: f64,
    qa: f64,
    inv_qa: f64,
    bounded: bool,
}

impl Plane {
    #[inline(always)]
    pub fn new(sp: &HotSplat) -> Plane {
        let (a, d, e) = (sp.tv.cross(sp.tw), sp.tw.cross(sp.tu), sp.tu.cross(sp.tv));
        let r2 = sp.rho_cut as f64 * (1.0 + 1e-6) + 1e-6;
        let qa = a.x * a.x + a.y * a.y - r2 * a.z * a.z;
        let size = a.x * a.x + a.y * a.y + r2 * a.z * a.z;
        Plane {
            a,
            d,
            e,
            r2,
            qa,
            inv_qa: 1.0 / qa,
            // Otherwise the conic opens (a splat reaching behind the camera), is nearly
            // parabolic, or is not finite: rows are not restricted.
            bounded: qa > 1e-9 * size,
        }
    }
}

/// What one pixel row `y` shares for one splat: `q = y·d + e`, so the pixel `(x, y)` has
/// `p = x·a + q`, and the row's pixels that can hit are an interval ([`Row::span`]).
#[derive(Clone, Copy, Debug)]
pub struct Row {
    pub y: f64,
    pub q: DVec3,
    /// `(c.y − y)²` of the low-pass term.
    pub dy2: f64,
}

impl Row {
    #[inline(always)]
    pub fn new(sp: &HotSplat, plane: &Plane, y: f64) -> Row {
        let dy = sp.centre.y - y;
        Row {
            y,
            q: y * plane.d + plane.e,
            dy2: dy * dy,
        }
    }

    /// The columns of `cols` whose pixel centres can pass [`eval_row`]'s `ρ ≤ rho_cut` test (a
    /// superset). `ρ = min(ρ3d, ρ2d)`, so a hit needs `ρ3d ≤ R²` or `ρ2d ≤ R²` (`R²` = the cut-off
    /// padded as in [`hit_bounds`]). On the row, `ρ3d ≤ R²` is the quadratic
    /// `|x·a.xy + q.xy|² − R²·(x·a.z + q.z)² ≤ 0` (`ρ3d = |p.xy|²/p.z²`): between its roots when
    /// its leading coefficient is positive (the conic is an ellipse), and `ρ2d ≤ R²` is a disc's
    /// chord. The union's hull, widened by 1e-3 px plus a relative 1e-7, is returned; where the
    /// quadratic opens downwards, is nearly flat or not finite, all of `cols`. `tests/bounds.rs`
    /// checks that no accepted pixel is left out, on random and degenerate splats.
    #[inline(always)]
    pub fn span(
        &self,
        sp: &HotSplat,
        plane: &Plane,
        cols: &std::ops::Range<usize>,
    ) -> std::ops::Range<usize> {
        if !plane.bounded {
            return cols.clone();
        }
        let (a, q, r2) = (plane.a, self.q, plane.r2);
        let h = a.x * q.x + a.y * q.y - r2 * a.z * q.z;
        let qc = q.x * q.x + q.y * q.y - r2 * q.z * q.z;
        let disc = h * h - plane.qa * qc;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        if disc >= -1e-8 * (h * h + (plane.qa * qc).abs()) {
            let s = disc.max(0.0).sqrt();
            lo = (-h - s) * plane.inv_qa;
            hi = (-h + s) * plane.inv_qa;
            if !(lo.is_finite() && hi.is_finite()) {
                return cols.clone(); // overflow (absurd scales): no restriction
            }
        } else if disc.is_nan() {
            return cols.clone();
        }
        let chord = 0.5 * r2 - self.dy2;
        if chord >= 0.0 {
            let s = chord.sqrt();
            lo = lo.min(sp.centre.x - s);
            hi = hi.max(sp.centre.x + s);
        }
        if !(lo <= hi) {
            return cols.start..cols.start; // the row misses both
        }
        let pad = 1e-3 + 1e-7 * (lo.abs() + hi.abs());
        // Pixel `px` has its centre at `px + 0.5`.
        let first = (lo - pad - 0.5).ceil();
        let end = (hi + pad - 0.5).floor() + 1.0;
        // Clamped to `cols` first (plain comparisons: `first`, `end` are not NaN here), so the
        // conversions are exact.
        let (a, b) = (cols.start as f64, cols.end as f64);
        let first = if first > a { first } else { a };
        let first = (if first < b { first } else { b }) as i32 as usize;
        let end = if end < b { end } else { b };
        let end = (if end > first as f64 {
            end
        } else {
            first as f64
        }) as i32 as usize;
        first..end
    }
}

/// `exp(x)` for `x ≤ 0`, within 2 ulp of the correctly rounded value (checked against `f64::exp`
/// by a unit test), written out so that it inlines: a call to the C library's `exp` in the pixel
/// loops makes the compiler save and restore every live vector register around it. `x = k·ln 2 + r`
/// with `|r| ≤ ln2/2`, `e^r` by its Taylor series to `r¹³` (Estrin's scheme), times `2^k`; below
/// −700 (subnormal results) it defers to `f64::exp`.
#[inline(always)]
pub fn exp_nonpositive(x: f64) -> f64 {
    if !(x > -700.0) {
        return x.exp();
    }
    // ln 2 split so that `k·LN2_HI` is exact for the k that occur (the high part has its low 32
    // mantissa bits zero): 0x3fe62e42fee00000 and 0x3dea39ef35793c76.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    const INV_LN2: f64 = std::f64::consts::LOG2_E;
    // Adding 1.5·2⁵² rounds to an integer (round half to even) for |z| < 2⁵¹.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    let k = (x * INV_LN2 + SHIFT) - SHIFT;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    const C: [f64; 14] = [
        1.0,
        1.0,
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5_040.0,
        1.0 / 40_320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
        1.0 / 6_227_020_800.0,
    ];
    let (r2, r4) = (r * r, r * r * (r * r));
    let r8 = r4 * r4;
    let p03 = (C[0] + C[1] * r) + (C[2] + C[3] * r) * r2;
    let p47 = (C[4] + C[5] * r) + (C[6] + C[7] * r) * r2;
    let p811 = (C[8] + C[9] * r) + (C[10] + C[11] * r) * r2;
    let p1213 = C[12] + C[13] * r;
    let p = (p03 + p47 * r4) + (p811 + p1213 * r4) * r8;
    // 2^k for −1011 ≤ k ≤ 0 (x > −700), built from its exponent bits.
    p * f64::from_bits(((k as i64 + 1023) as u64) << 52)
}

/// Splat `sp` at pixel centre `(x, y)`, or `None` when skipped (docs/facts.md §6 per-pixel rules). The
/// forward and the reverse pass both evaluate through [`eval_row`], so they take identical
/// decisions.
#[inline]
pub fn eval_hit(sp: &Projected, x: f64, y: f64) -> Option<Hit> {
    let h = sp.hot(MAX_HEIGHT);
    let plane = Plane::new(&h);
    eval_row(&h, &plane, &Row::new(&h, &plane, y), x)
}

/// [`eval_hit`] at column `x` of a [`Row`] (the same result, bit for bit).
#[inline(always)]
pub fn eval_row(sp: &HotSplat, plane: &Plane, row: &Row, x: f64) -> Option<Hit> {
    let p = x * plane.a + row.q;
    if p.z == 0.0 {
        return None;
    }
    let inv_pz = 1.0 / p.z;
    let u = p.x * inv_pz;
    let v = p.y * inv_pz;
    let rho3d = u * u + v * v;
    let dx = sp.centre.x - x;
    let rho2d = FILTER_INV_SQUARE * (dx * dx + row.dy2);
    let low_pass = !(rho3d <= rho2d);
    let (rho, depth) = if low_pass {
        (rho2d, sp.tw.z)
    } else {
        (rho3d, u * sp.tw.x + v * sp.tw.y + sp.tw.z)
    };
    // Non-finite intermediate values (a degenerate splat seen at a grazing angle) are skipped, so
    // finite inputs always give finite images.
    if !(depth >= NEAR) || !(rho <= sp.rho_cut as f64) {
        return None;
    }
    let gauss = exp_nonpositive(-0.5 * rho);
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
        p,
        inv_pz,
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
    // Pixel `p` has its centre at `p + 0.5`: the first with `p + 0.5 ≥ b` is `⌈b − 0.5⌉`.
    let lo = |b: f64, r: &std::ops::Range<usize>| {
        ((b - 0.5).ceil().max(r.start as f64).min(r.end as f64)) as usize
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

#[cfg(test)]
mod tests {
    use super::exp_nonpositive;

    /// Units in the last place between `a` and `b` (both positive or zero).
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn exp_nonpositive_is_within_two_ulp_of_the_library_exp() {
        let mut worst = (0u64, 0.0f64);
        let mut check = |x: f64| {
            let d = ulps(exp_nonpositive(x), x.exp());
            if d > worst.0 {
                worst = (d, x);
            }
        };
        // A dense sweep of the range the pixel loops use (ρ/2 up to ~20), a coarse one down to
        // the subnormal cut-over, and the edges.
        for i in 0..=2_000_000 {
            check(-(i as f64) * 1e-5);
        }
        for i in 0..=700_000 {
            check(-(i as f64) * 1e-3 - 0.123_456_789);
        }
        for x in [
            0.0,
            -0.0,
            -1e-300,
            -f64::MIN_POSITIVE,
            -699.999,
            -700.0,
            -700.001,
            -745.0,
        ] {
            check(x);
        }
        assert!(worst.0 <= 2, "{} ulp at x = {:e}", worst.0, worst.1);
    }
}
