//! The reverse pass: per (view, tile) work item (in parallel), per pixel, back to front from the last
//! blended splat, reconstructing `T` by division from the final `T` (α ≤ 0.99, so `1 − α ≥ 0.01`).
//!
//! Per pixel, every output is `Y = Σ_i w_i y_i + T_final·b` for some per-splat value `y_i` (feature,
//! 1 for alpha, depth for `Σ w·d`, normal, and for the distortion `e_i = ∂dist/∂w_i =
//! m_i² A + M2 − 2 m_i M1` with the final sums), so with `Q_i = Σ_outputs g_Y·y_i` and
//! `B = Σ g_Y·b`, `∂L/∂α_i = T_i (Q_i − R_i)` where `R_n = B` and `R_{i−1} = α_i Q_i + (1 − α_i) R_i`.
//!
//! Determinism without atomics: each (tile, splat) entry's gradient is summed over the tile's pixels
//! by the one task that owns the tile, chained through the camera ([`project_backward_camera`]) to
//! world space there, and written to its own slot; the slots are then added into the per-splat sums
//! in the fixed (view, tile, list position) order — by tasks that each own a range of splats, so no
//! two threads ever add into the same value and the result does not depend on the thread count.
//! Last, each splat's world-space sum goes through its rotation and scales ([`world_backward`])
//! once, for all its views.
//!
//! Memory: the views are processed in the forward's waves (at most [`Budget::wave_splats`] splats),
//! each wave re-projecting its views (bit-identical to the forward's projection) rather than the
//! forward keeping every view's projections, and a wave's (view, tile) items in chunks of at most
//! [`Budget::chunk_entries`] entries (whole tiles, in order), so the slot buffer is bounded whatever
//! the batch.

use super::forward::{wave_end, FrameCache, ObjectCache, PixelState, ViewJob, ViewState};
use super::{
    distortion_dm_dd, distortion_m, eval_row, prefetch, project_backward_camera, tile_pixels,
    world_backward, Budget, ChannelLoops, HotSplat, Plane, ProjectedGrad, Projections, Row,
    WorldGrad, PREFETCH_AHEAD, WORLD_GRAD_LEN,
};
use crate::camera::Camera;
use crate::splats::Splats;
use glam::{DVec2, DVec3};
use rayon::prelude::*;

/// An image gradient element: `f64`, or `f32` read as is from an `f32` graph (no `f64` copy of
/// the images' gradients).
pub trait GradValue: Copy + Send + Sync + 'static {
    fn to_f64(self) -> f64;
}

impl GradValue for f64 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

impl GradValue for f32 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
}

/// Gradients of the loss with respect to the images (same layouts as
/// [`super::forward::ViewImages`], views stacked in job order); `None` for an output that does not
/// reach the loss.
#[derive(Debug)]
pub struct ViewGrads<'a, T = f64> {
    pub features: Option<&'a [T]>,
    pub alpha: Option<&'a [T]>,
    pub depth: Option<&'a [T]>,
    pub median_depth: Option<&'a [T]>,
    pub normal_cam: Option<&'a [T]>,
    pub normal_world: Option<&'a [T]>,
    pub distortion: Option<&'a [T]>,
}

impl<T> Clone for ViewGrads<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for ViewGrads<'_, T> {}

impl<T> Default for ViewGrads<'_, T> {
    fn default() -> Self {
        ViewGrads {
            features: None,
            alpha: None,
            depth: None,
            median_depth: None,
            normal_cam: None,
            normal_world: None,
            distortion: None,
        }
    }
}

impl<'a, T> ViewGrads<'a, T> {
    /// View `v`'s part (`c` feature channels, `hw` pixels per channel).
    fn view(&self, v: usize, c: usize, hw: usize) -> ViewGrads<'a, T> {
        let part = |g: Option<&'a [T]>, ch: usize| g.map(|g| &g[v * ch * hw..(v + 1) * ch * hw]);
        ViewGrads {
            features: part(self.features, c),
            alpha: part(self.alpha, 1),
            depth: part(self.depth, 1),
            median_depth: part(self.median_depth, 1),
            normal_cam: part(self.normal_cam, 3),
            normal_world: part(self.normal_world, 3),
            distortion: part(self.distortion, 1),
        }
    }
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
}

#[inline(always)]
fn at<T: GradValue>(g: Option<&[T]>, i: usize) -> f64 {
    g.map_or(0.0, |g| g[i].to_f64())
}

/// Values per entry slot before the features: the splat's [`WorldGrad`].
const PARAMS: usize = WORLD_GRAD_LEN;

/// Marks an entry slot that received nothing (no pixel blended it).
const SKIP: u32 = u32::MAX;

/// The reverse pass of one view: gradients of the splat parameters from the images' gradients.
pub fn backward_view(
    splats: &Splats,
    cam: &Camera,
    state: &ViewState,
    grads: &ViewGrads,
) -> SplatGrads {
    let job = ViewJob {
        object: 0,
        camera: cam,
    };
    let mut out = backward_views(&[splats], &[job], std::slice::from_ref(state), grads);
    // Invariant: one object gives one set of gradients.
    out.pop().expect("one object")
}

/// The reverse pass of a batch rendered by [`super::forward::render_views`] (`states[j]` of
/// `jobs[j]`, `grads` stacked in job order): the gradients of each object's parameters, summed over
/// its views. Bit-identical for any thread count and any grouping of the jobs into calls.
pub fn backward_views<T: GradValue>(
    objects: &[&Splats],
    jobs: &[ViewJob],
    states: &[ViewState],
    grads: &ViewGrads<T>,
) -> Vec<SplatGrads> {
    backward_views_with(objects, jobs, states, grads, &Budget::default())
}

/// [`backward_views`] with an explicit [`Budget`] (the gradients do not depend on it).
pub fn backward_views_with<T: GradValue>(
    objects: &[&Splats],
    jobs: &[ViewJob],
    states: &[ViewState],
    grads: &ViewGrads<T>,
    budget: &Budget,
) -> Vec<SplatGrads> {
    let Some(first) = jobs.first() else {
        return objects.iter().map(|s| SplatGrads::zeros(s)).collect();
    };
    // The features' gradients are summed in place from the start; the other parameters' are
    // allocated at the end, once the pass's buffers are gone (a lower peak).
    let mut out: Vec<SplatGrads> = objects
        .iter()
        .map(|s| SplatGrads {
            features: vec![0.0; s.features.len()],
            background: vec![0.0; s.background.len()],
            ..SplatGrads::default()
        })
        .collect();
    let f64s = |n: usize| n * std::mem::size_of::<f64>();
    let _features_memory = lgaa_tensor::memory::ScratchGuard::new(
        objects
            .iter()
            .map(|s| f64s(s.features.len() + s.background.len()))
            .sum(),
    );
    let (w, h) = (first.camera.width, first.camera.height);
    let hw = w * h;
    let c = objects[first.object].channels;
    let stride = PARAMS + c;
    // Splat `i` of object `b` has the global index `base[b] + i` in one accumulator.
    let mut base = Vec::with_capacity(objects.len() + 1);
    base.push(0usize);
    for s in objects {
        base.push(base.last().copied().unwrap_or(0) + s.len());
    }
    let n_all = *base.last().unwrap_or(&0);
    let _acc_memory =
        lgaa_tensor::memory::ScratchGuard::new(n_all * PARAMS * std::mem::size_of::<f64>());
    let mut acc = vec![0.0f64; n_all * PARAMS];

    let n_tiles = states[0].bins.ranges.len();
    let item_entries = |item: usize| {
        let (s, e) = states[item / n_tiles].bins.ranges[item % n_tiles];
        e - s
    };
    let mut slots: Vec<f64> = Vec::new();
    let mut keys: Vec<u32> = Vec::new();
    let mut frames = FrameCache::new(objects.len());
    let mut wave_start = 0;
    while wave_start < jobs.len() {
        let wave = wave_start..wave_end(objects, jobs, wave_start, budget.wave_splats);
        frames.prepare(objects, &jobs[wave.clone()]);
        let projections: Vec<Projections> = jobs[wave.clone()]
            .par_iter()
            .map(|job| {
                Projections::new(
                    objects[job.object],
                    &frames.get(job.object).frames,
                    job.camera,
                )
            })
            .collect();
        let _projection_memory = lgaa_tensor::memory::ScratchGuard::new(
            projections.iter().map(|p| p.heap_bytes()).sum::<usize>() + frames.heap_bytes(),
        );
        let items = wave.end * n_tiles;
        let mut start = wave.start * n_tiles;
        while start < items {
            // Whole tiles, in item order, up to `chunk_entries` entries (at least one tile).
            let mut end = start + 1;
            let mut n_entries = item_entries(start);
            while end < items && n_entries + item_entries(end) <= budget.chunk_entries {
                n_entries += item_entries(end);
                end += 1;
            }
            // The slots need no clearing: an entry's slot is read only when its key is set, and
            // setting the key writes the whole slot.
            if slots.len() < n_entries * stride {
                slots.resize(n_entries * stride, 0.0);
            }
            keys.clear();
            keys.resize(n_entries, SKIP);
            let _chunk_memory = lgaa_tensor::memory::ScratchGuard::new(
                slots.len() * std::mem::size_of::<f64>() + keys.len() * std::mem::size_of::<u32>(),
            );
            // Each item's part of the chunk's buffers.
            let mut parts = Vec::with_capacity(end - start);
            {
                let (mut rest_s, mut rest_k) =
                    (&mut slots[..n_entries * stride], keys.as_mut_slice());
                for item in start..end {
                    let n = item_entries(item);
                    let (s, ts) = std::mem::take(&mut rest_s).split_at_mut(n * stride);
                    let (k, tk) = std::mem::take(&mut rest_k).split_at_mut(n);
                    parts.push((item, s, k));
                    rest_s = ts;
                    rest_k = tk;
                }
            }
            let backgrounds: Vec<Vec<f64>> = parts
                .into_par_iter()
                .map(|(item, slots, keys)| {
                    let (j, t) = (item / n_tiles, item % n_tiles);
                    let job = &jobs[j];
                    with_channels!(
                        c,
                        L => backward_tile::<T, L>(
                            objects[job.object],
                            frames.get(job.object),
                            &projections[j - wave.start],
                            job.camera,
                            &states[j],
                            t,
                            &grads.view(j, c, hw),
                            base[job.object] as u32,
                            slots,
                            keys,
                        )
                    )
                })
                .collect();
            for (item, g_bg) in (start..end).zip(&backgrounds) {
                let b = jobs[item / n_tiles].object;
                for (a, g) in out[b].background.iter_mut().zip(g_bg) {
                    *a += g;
                }
            }
            add_slots(
                &mut acc,
                &mut out,
                &base,
                c,
                &slots[..n_entries * stride],
                &keys,
            );
            start = end;
        }
        wave_start = wave.end;
    }

    drop((slots, keys, frames));
    let _params_memory = lgaa_tensor::memory::ScratchGuard::new(f64s(10 * n_all));
    // Per splat, once for all its views: the world-space sums through the rotation and scales.
    for (b, g) in out.iter_mut().enumerate() {
        let n = objects[b].len();
        g.positions = vec![0.0; 3 * n];
        g.quaternions = vec![0.0; 4 * n];
        g.scales = vec![0.0; 2 * n];
        g.opacity = vec![0.0; n];
        let rows = &acc[base[b] * PARAMS..base[b + 1] * PARAMS];
        let per: Vec<super::SplatGrad> = rows
            .par_chunks(PARAMS)
            .enumerate()
            .map(|(i, row)| world_backward(objects[b], i, &WorldGrad::from_slice(row)))
            .collect();
        for (i, sg) in per.iter().enumerate() {
            g.positions[3 * i..3 * i + 3].copy_from_slice(&sg.position);
            g.quaternions[4 * i..4 * i + 4].copy_from_slice(&sg.quaternion);
            g.scales[2 * i..2 * i + 2].copy_from_slice(&sg.scale);
            g.opacity[i] = sg.opacity;
        }
    }
    out
}

/// `acc[key] += slot` for every entry slot, in entry order per splat: the world-space part into
/// `acc` (`[Σ N, 13]`), the features straight into each object's feature gradients. Parallel over
/// ranges of splats, each range's task scanning all the keys, so each sum's order is the entry
/// order whatever the number of tasks.
fn add_slots(
    acc: &mut [f64],
    out: &mut [SplatGrads],
    base: &[usize],
    c: usize,
    slots: &[f64],
    keys: &[u32],
) {
    let stride = PARAMS + c;
    let n_all = acc.len() / PARAMS;
    let per = n_all.div_ceil(rayon::current_num_threads().max(1)).max(1);
    // (first global splat, its world rows, its feature rows): ranges of at most `per` splats that
    // do not cross objects.
    let mut parts: Vec<(u32, &mut [f64], &mut [f64])> = Vec::new();
    let mut rest = acc;
    for (b, g) in out.iter_mut().enumerate() {
        let n = base[b + 1] - base[b];
        let (mine, tail) = std::mem::take(&mut rest).split_at_mut(n * PARAMS);
        rest = tail;
        let mut feats = g.features.chunks_mut((per * c).max(1));
        let mut lo = base[b];
        for rows in mine.chunks_mut(per * PARAMS) {
            let f = if c > 0 {
                feats.next().unwrap_or_default()
            } else {
                Default::default()
            };
            let len = rows.len() / PARAMS;
            parts.push((lo as u32, rows, f));
            lo += len;
        }
    }
    parts.into_par_iter().for_each(|(lo, rows, feats)| {
        let len = (rows.len() / PARAMS) as u32;
        for (e, &key) in keys.iter().enumerate() {
            let r = key.wrapping_sub(lo);
            if key == SKIP || r >= len {
                continue;
            }
            let slot = &slots[e * stride..][..stride];
            let r = r as usize;
            for (a, b) in rows[r * PARAMS..][..PARAMS].iter_mut().zip(&slot[..PARAMS]) {
                *a += b;
            }
            for (a, b) in feats[r * c..][..c].iter_mut().zip(&slot[PARAMS..]) {
                *a += b;
            }
        }
    });
}

multiversion! {
/// The reverse pass over tile `t` of one view: writes each entry's world-space and feature gradients
/// (13 + C values) into `slots` and its global splat index (`base` + splat) into `keys` (left [`SKIP`] for
/// entries no pixel blended); returns the tile's share of the background gradient.
fn backward_tile<T: GradValue, L: ChannelLoops>(
    splats: &Splats,
    cache: &ObjectCache,
    projected: &Projections,
    cam: &Camera,
    state: &ViewState,
    t: usize,
    grads: &ViewGrads<T>,
    base: u32,
    slots: &mut [f64],
    keys: &mut [u32],
) -> Vec<f64> {
    let (w, h, c) = (cam.width, cam.height, splats.channels);
    let hw = w * h;
    let stride = PARAMS + c;
    let bins = &state.bins;
    let (s, e) = bins.ranges[t];
    let list = &bins.entries[s..e];
    let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
    let tw = xs.len();
    // Per pixel of the tile (row-major): its output gradients and reverse-pass state.
    let mut pix_g: Vec<PixelGrads> = Vec::with_capacity(xs.len() * ys.len());
    let mut g_feat = Vec::with_capacity(xs.len() * ys.len() * c);
    let mut g_bg = vec![0.0; splats.background.len()];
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
                g_n += cam.r_cw
                    * DVec3::new(
                        gw[pix].to_f64(),
                        gw[hw + pix].to_f64(),
                        gw[2 * hw + pix].to_f64(),
                    );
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
                (g_depth / a_tot, g_alpha - g_depth * st.depth / a_tot)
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
    let mut g_f = vec![0.0; c];
    for j in (0..last).rev() {
        if let Some(ahead) = j.checked_sub(PREFETCH_AHEAD) {
            projected.prefetch(list[ahead] as usize);
            prefetch(cache.feature(splats, list[ahead] as usize));
            projected.prefetch_cold(list[ahead] as usize);
        }
        let i = list[j] as usize;
        let sp = projected.hot(i);
        let f = cache.feature(splats, i);
        let rows = (sp.rows[0] as usize).max(ys.start)..(sp.rows[1] as usize).min(ys.end);
        let plane = Plane::new(sp);
        let mut acc = EntryGrad::default();
        g_f.fill(0.0);
        let mut blended = false;
        for py in rows {
            let row = Row::new(sp, &plane, py as f64 + 0.5);
            for px in row.span(sp, &plane, &xs) {
                let k = (py - ys.start) * tw + (px - xs.start);
                let pg = &mut pix_g[k];
                if j as u32 >= pg.st.n_contrib {
                    continue;
                }
                blended = true;
                let gf = &g_feat[k * c..(k + 1) * c];
                backward_hit::<L>(sp, &plane, f, j, &row, px, pg, gf, &mut acc, &mut g_f);
            }
        }
        if !blended {
            continue;
        }
        let dst = &mut slots[j * stride..(j + 1) * stride];
        let grad = acc.projected(sp);
        project_backward_camera(cam, sp, &projected.cold(i), &grad).write(&mut dst[..PARAMS]);
        dst[PARAMS..].copy_from_slice(&g_f);
        keys[j] = base + i as u32;
    }
    g_bg
}
}

/// One entry's gradient summed over its pixels (besides the features): with respect to the
/// [`Plane`] vectors `a, d, e` of `p = x·a + y·d + e`, to `Tw` directly (the hit depth), to the
/// centre, the opacity and the normal.
#[derive(Clone, Copy, Debug, Default)]
struct EntryGrad {
    a: DVec3,
    d: DVec3,
    e: DVec3,
    tw: DVec3,
    centre: DVec2,
    opacity: f64,
    normal: DVec3,
}

impl EntryGrad {
    /// Through `a = Tv × Tw`, `d = Tw × Tu`, `e = Tu × Tv` (for `c = u × v`:
    /// `∂c/∂u ↦ v × g_c`, `∂c/∂v ↦ g_c × u`) to the projected splat's rows.
    #[inline(always)]
    fn projected(&self, sp: &HotSplat) -> ProjectedGrad {
        ProjectedGrad {
            tu: self.d.cross(sp.tw) + sp.tv.cross(self.e),
            tv: sp.tw.cross(self.a) + self.e.cross(sp.tu),
            tw: self.tw + self.a.cross(sp.tv) + sp.tu.cross(self.d),
            centre: self.centre,
            opacity: self.opacity,
            normal: self.normal,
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

/// Entry `j` (splat features `f`) at pixel `(px, row.y)`, back to front: `∂L/∂α = T_before (Q − R)`,
/// then `R ← α Q + (1 − α) R` (module doc); adds this pixel's share to the entry's gradients
/// `acc` and `g_f` (features).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn backward_hit<L: ChannelLoops>(
    sp: &HotSplat,
    plane: &Plane,
    f: &[f64],
    j: usize,
    row: &Row,
    px: usize,
    g: &mut PixelGrads,
    g_feat: &[f64],
    acc: &mut EntryGrad,
    g_f: &mut [f64],
) {
    let (x, y) = (px as f64 + 0.5, row.y);
    let Some(hit) = eval_row(sp, plane, row, x) else {
        return;
    };
    let st = &g.st;
    let a_tot = g.a_tot;
    let alpha = hit.alpha;
    let t_before = g.t / (1.0 - alpha);
    let w = alpha * t_before;
    let inv_d = 1.0 / hit.depth;
    let m = distortion_m(inv_d);
    let e = m * m * a_tot - 2.0 * m * st.m1 + st.m2;
    let q = L::dot(g_feat, f) + g.g_a + g.g_s * hit.depth + g.normal.dot(sp.normal) + g.dist * e;
    let g_alpha = t_before * (q - g.r);
    g.r = alpha * q + (1.0 - alpha) * g.r;
    let mut g_depth = w * g.g_s + g.dist * 2.0 * w * (m * a_tot - st.m1) * distortion_dm_dd(inv_d);
    if j as u32 == st.median {
        g_depth += g.median;
    }

    L::axpy(g_f, w, g_feat);
    acc.normal += w * g.normal;

    // α = o·G unless clamped at 0.99 (then constant: exact zero gradient, see the module doc).
    let g_rho = if hit.clamped {
        0.0
    } else {
        acc.opacity += hit.gauss * g_alpha;
        -0.5 * sp.opacity * hit.gauss * g_alpha
    };
    if hit.low_pass {
        // ρ = 2|c − pix|², depth = Tw.z.
        acc.centre +=
            g_rho * 2.0 * super::FILTER_INV_SQUARE * DVec2::new(sp.centre.x - x, sp.centre.y - y);
        acc.tw.z += g_depth;
    } else {
        // ρ = u² + v², depth = u·Tw.x + v·Tw.y + Tw.z, (u, v) = p.xy / p.z, p = x·a + y·d + e.
        let gu = 2.0 * hit.u * g_rho + g_depth * sp.tw.x;
        let gv = 2.0 * hit.v * g_rho + g_depth * sp.tw.y;
        acc.tw += g_depth * DVec3::new(hit.u, hit.v, 1.0);
        let gp = hit.inv_pz * DVec3::new(gu, gv, -(gu * hit.u + gv * hit.v));
        acc.a += x * gp;
        acc.d += y * gp;
        acc.e += gp;
    }
    g.t = t_before;
}
