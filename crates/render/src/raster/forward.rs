//! The forward pass: per (view, tile) work item (in parallel), per pixel, front-to-back alpha
//! blending (docs/facts.md §6).
//!
//! A batch is a list of [`ViewJob`]s — (object, camera) pairs, all of one image size. They are
//! rendered in waves of consecutive jobs holding at most [`Budget::wave_splats`] splats in all: a wave
//! projects its views (parallel over splats), bins them (parallel over tiles), then shades every
//! (view, tile) of the wave as one parallel loop, so small views still fill the threads while the
//! per-view projections alive at once stay bounded.

use super::{
    distortion_m, eval_row, prefetch, tile_pixels, Bins, Budget, ChannelLoops, Frame, Plane,
    Projections, Row, PREFETCH_AHEAD, T_MEDIAN, T_MIN,
};
use crate::camera::Camera;
use crate::splats::Splats;
use glam::DVec3;
use rayon::prelude::*;

/// One view of a batch: the object (an index into the batch's objects) seen from `camera`.
#[derive(Clone, Copy, Debug)]
pub struct ViewJob<'a> {
    pub object: usize,
    pub camera: &'a Camera,
}

/// The images of `views` views of one size, f64, view- then channel-major (`[V, C, H, W]`
/// flattened; `[V, 1, H, W]` for the one-channel outputs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ViewImages {
    pub views: usize,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// `[V, C, H, W]`: `Σ w·f` plus `T_final·bg` on the first `C_bg` channels.
    pub features: Vec<f64>,
    /// `[V, H, W]`: `1 − T_final`.
    pub alpha: Vec<f64>,
    /// `[V, H, W]`: expected depth `Σ w·d / alpha` (0 where alpha is 0).
    pub depth: Vec<f64>,
    /// `[V, H, W]`: hit depth of the last blended splat with `T > 0.5` before it (0 if none).
    pub median_depth: Vec<f64>,
    /// `[V, 3, H, W]`: `Σ w·n` of the camera-facing normals in camera space (not normalised).
    pub normal_cam: Vec<f64>,
    /// `[V, 3, H, W]`: the same in world space (`R_cwᵀ · normal_cam`).
    pub normal_world: Vec<f64>,
    /// `[V, H, W]`: the depth distortion `Σ_i Σ_{j<i} w_i w_j (m_i − m_j)²`.
    pub distortion: Vec<f64>,
}

/// What the reverse pass needs of one pixel.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PixelState {
    pub t_final: f64,
    /// `Σ m·w` and `Σ m²·w` over the blended splats (the distortion's backward uses the final sums).
    pub m1: f64,
    pub m2: f64,
    /// The expected depth output (its gradient goes to both sums of `Σ w·d / alpha`).
    pub depth: f64,
    /// One past the tile-list position of the last blended splat.
    pub n_contrib: u32,
    /// Tile-list position of the median splat, `u32::MAX` if none.
    pub median: u32,
}

/// Everything the reverse pass needs of one view: the tile lists and the per-pixel states. The
/// projected splats are not kept (~200 bytes per splat and view, they would dominate the memory);
/// the reverse pass recomputes them, bit for bit, with [`Projections::new`].
#[derive(Clone, Debug, Default)]
pub struct ViewState {
    pub bins: Bins,
    /// `[H·W]`, row-major.
    pub pixels: Vec<PixelState>,
}

impl ViewState {
    /// Bytes of its buffers (for memory accounting: the reverse pass keeps this per view).
    pub fn heap_bytes(&self) -> usize {
        self.bins.heap_bytes() + self.pixels.len() * std::mem::size_of::<PixelState>()
    }

    /// The splat index of each entry of tile `t`, in blending order.
    pub fn tile_splats(&self, t: usize) -> impl Iterator<Item = usize> + '_ {
        let (s, e) = self.bins.ranges[t];
        self.bins.entries[s..e].iter().map(|&i| i as usize)
    }
}

impl ViewImages {
    /// Black images of `views` views (every output zero).
    pub fn zeros(views: usize, width: usize, height: usize, channels: usize) -> ViewImages {
        let n = views * width * height;
        ViewImages {
            views,
            width,
            height,
            channels,
            features: vec![0.0; channels * n],
            alpha: vec![0.0; n],
            depth: vec![0.0; n],
            median_depth: vec![0.0; n],
            normal_cam: vec![0.0; 3 * n],
            normal_world: vec![0.0; 3 * n],
            distortion: vec![0.0; n],
        }
    }

    /// Bytes of its images.
    pub fn heap_bytes(&self) -> usize {
        let n = self.features.len() + self.alpha.len() + self.depth.len() + self.median_depth.len();
        (n + self.normal_cam.len() + self.normal_world.len() + self.distortion.len())
            * std::mem::size_of::<f64>()
    }

    /// Each view's part of every image, for filling the views in parallel.
    fn views_mut(&mut self) -> Vec<ViewOut<'_>> {
        let hw = self.width * self.height;
        let c = self.channels;
        let mut features = self.features.chunks_mut((c * hw).max(1));
        let mut normal_cam = self.normal_cam.chunks_mut(3 * hw);
        let mut normal_world = self.normal_world.chunks_mut(3 * hw);
        let mut alpha = self.alpha.chunks_mut(hw);
        let mut depth = self.depth.chunks_mut(hw);
        let mut median_depth = self.median_depth.chunks_mut(hw);
        let mut distortion = self.distortion.chunks_mut(hw);
        (0..self.views)
            .map(|_| ViewOut {
                // Invariant: each image holds `views` chunks (a zero-channel feature image none).
                features: if c > 0 { features.next() } else { None }.unwrap_or_default(),
                alpha: alpha.next().unwrap_or_default(),
                depth: depth.next().unwrap_or_default(),
                median_depth: median_depth.next().unwrap_or_default(),
                normal_cam: normal_cam.next().unwrap_or_default(),
                normal_world: normal_world.next().unwrap_or_default(),
                distortion: distortion.next().unwrap_or_default(),
            })
            .collect()
    }
}

/// One view's part of a [`ViewImages`].
struct ViewOut<'a> {
    features: &'a mut [f64],
    alpha: &'a mut [f64],
    depth: &'a mut [f64],
    median_depth: &'a mut [f64],
    normal_cam: &'a mut [f64],
    normal_world: &'a mut [f64],
    distortion: &'a mut [f64],
}

const PIXEL_BYTES: usize = std::mem::size_of::<PixelState>();

/// Number of scalar outputs per pixel besides the features: alpha, depth, median, normal(3),
/// distortion.
const EXTRA: usize = 7;

/// The end of the wave of jobs starting at `start`: the following jobs while their splats add up to
/// at most `max_splats` (at least one job).
pub(crate) fn wave_end(
    objects: &[&Splats],
    jobs: &[ViewJob],
    start: usize,
    max_splats: usize,
) -> usize {
    let mut end = start + 1;
    let mut splats = objects[jobs[start].object].len();
    while end < jobs.len() && splats + objects[jobs[end].object].len() <= max_splats {
        splats += objects[jobs[end].object].len();
        end += 1;
    }
    end
}

/// What the views of one object share within a call: the splats' [`Frame`]s, and their features
/// in rows aligned to cache lines (for `C ≤ 8`, one line per splat, where the features' own array
/// puts a row across two lines; the loops read them at random places, so lines count).
pub(crate) struct ObjectCache {
    pub(crate) frames: Vec<Frame>,
    /// Empty for `C > 8` (the loops then read [`Splats::feature`]).
    lines: Vec<FeatureLine>,
    channels: usize,
}

/// Eight f64 on one cache line.
#[derive(Clone, Copy, Debug, Default)]
#[repr(C, align(64))]
struct FeatureLine([f64; 8]);

impl ObjectCache {
    fn new(splats: &Splats) -> ObjectCache {
        let c = splats.channels;
        let lines = if c <= 8 {
            (0..splats.len())
                .into_par_iter()
                .with_min_len(4096)
                .map(|i| {
                    let mut l = FeatureLine::default();
                    l.0[..c].copy_from_slice(splats.feature(i));
                    l
                })
                .collect()
        } else {
            vec![]
        };
        ObjectCache {
            frames: Frame::all(splats),
            lines,
            channels: c,
        }
    }

    /// Splat `i`'s features (the same values as `splats.feature(i)`).
    #[inline(always)]
    pub(crate) fn feature<'a>(&'a self, splats: &'a Splats, i: usize) -> &'a [f64] {
        match self.lines.get(i) {
            Some(l) => &l.0[..self.channels],
            None => splats.feature(i),
        }
    }

    fn heap_bytes(&self) -> usize {
        self.frames.len() * std::mem::size_of::<Frame>()
            + self.lines.len() * std::mem::size_of::<FeatureLine>()
    }
}

/// The [`ObjectCache`]s of the objects of the current wave, kept while the following waves use
/// them.
pub(crate) struct FrameCache {
    objects: Vec<Option<ObjectCache>>,
}

impl FrameCache {
    pub(crate) fn new(objects: usize) -> FrameCache {
        FrameCache {
            objects: (0..objects).map(|_| None).collect(),
        }
    }

    /// Drops the caches of objects outside `wave` and computes the missing ones.
    pub(crate) fn prepare(&mut self, objects: &[&Splats], wave: &[ViewJob]) {
        let needed = |b: usize| wave.iter().any(|j| j.object == b);
        for (b, f) in self.objects.iter_mut().enumerate() {
            if !needed(b) {
                *f = None;
            } else if f.is_none() {
                *f = Some(ObjectCache::new(objects[b]));
            }
        }
    }

    /// Object `b`'s cache (after [`FrameCache::prepare`] for a wave holding it).
    pub(crate) fn get(&self, b: usize) -> &ObjectCache {
        // Invariant: `prepare` filled every object of the wave being processed.
        self.objects[b].as_ref().expect("prepared object")
    }

    pub(crate) fn heap_bytes(&self) -> usize {
        self.objects.iter().flatten().map(|o| o.heap_bytes()).sum()
    }
}

/// Renders one object from one camera.
pub fn render_view(splats: &Splats, cam: &Camera) -> (ViewImages, ViewState) {
    let (img, mut states) = render_views(
        &[splats],
        &[ViewJob {
            object: 0,
            camera: cam,
        }],
    );
    // Invariant: one job gives one state.
    (img, states.pop().expect("one view state"))
}

/// Renders every job (`objects[job.object]` from `job.camera`); the images are stacked in job order
/// (`[J, C, H, W]`), one [`ViewState`] per job. The cameras must share one image size and the
/// objects one channel count (the caller checks; [`crate::op`] does). The result is the same for any
/// grouping of the jobs into calls and any thread count.
pub fn render_views(objects: &[&Splats], jobs: &[ViewJob]) -> (ViewImages, Vec<ViewState>) {
    render_views_with(objects, jobs, &Budget::default())
}

/// [`render_views`] with an explicit [`Budget`] (the images and states do not depend on it).
pub fn render_views_with(
    objects: &[&Splats],
    jobs: &[ViewJob],
    budget: &Budget,
) -> (ViewImages, Vec<ViewState>) {
    let Some(first) = jobs.first() else {
        return (ViewImages::default(), vec![]);
    };
    let (w, h) = (first.camera.width, first.camera.height);
    let c = objects[first.object].channels;
    let hw = w * h;
    let mut img = ViewImages::zeros(jobs.len(), w, h, c);
    let _image_memory = lgaa_tensor::memory::ScratchGuard::new(img.heap_bytes());
    let mut outs = img.views_mut();
    let mut states = Vec::with_capacity(jobs.len());
    let mut frames = FrameCache::new(objects.len());
    let mut start = 0;
    while start < jobs.len() {
        let end = wave_end(objects, jobs, start, budget.wave_splats);
        let wave = &jobs[start..end];
        frames.prepare(objects, wave);
        let views: Vec<(Projections, Bins)> = wave
            .par_iter()
            .map(|job| {
                Projections::new_binned(
                    objects[job.object],
                    &frames.get(job.object).frames,
                    job.camera,
                )
            })
            .collect();
        let _wave_memory = lgaa_tensor::memory::ScratchGuard::new(
            views
                .iter()
                .map(|(p, b)| p.heap_bytes() + b.heap_bytes())
                .sum::<usize>()
                + frames.heap_bytes(),
        );
        let n_tiles = views[0].1.ranges.len();
        let tiles: Vec<(Vec<f64>, Vec<PixelState>)> = (0..wave.len() * n_tiles)
            .into_par_iter()
            .map(|item| {
                let (j, t) = (item / n_tiles, item % n_tiles);
                let (projected, bins) = &views[j];
                let (xs, ys) = tile_pixels(t, bins.tiles_x, w, h);
                let (s, e) = bins.ranges[t];
                let splats = objects[wave[j].object];
                let cache = frames.get(wave[j].object);
                let list = &bins.entries[s..e];
                with_channels!(c, L => shade_tile::<L>(splats, cache, projected, list, xs, ys))
            })
            .collect();
        let _tile_memory = lgaa_tensor::memory::ScratchGuard::new(
            wave.len() * hw * ((c + EXTRA) * std::mem::size_of::<f64>() + 2 * PIXEL_BYTES),
        );
        let pixels: Vec<Vec<PixelState>> = outs[start..end]
            .par_iter_mut()
            .zip(wave)
            .zip(tiles.par_chunks(n_tiles))
            .map(|((out, job), tiles)| {
                let mut pixels = vec![PixelState::default(); hw];
                let rt = job.camera.r_cw.transpose();
                let stride = c + EXTRA;
                for (t, (vals, states)) in tiles.iter().enumerate() {
                    let (xs, ys) = tile_pixels(t, views[0].1.tiles_x, w, h);
                    let mut k = 0;
                    for py in ys {
                        for px in xs.clone() {
                            let pix = py * w + px;
                            let o = &vals[k * stride..(k + 1) * stride];
                            for ch in 0..c {
                                out.features[ch * hw + pix] = o[ch];
                            }
                            out.alpha[pix] = o[c];
                            out.depth[pix] = o[c + 1];
                            out.median_depth[pix] = o[c + 2];
                            let n = DVec3::new(o[c + 3], o[c + 4], o[c + 5]);
                            let nw = rt * n;
                            for j in 0..3 {
                                out.normal_cam[j * hw + pix] = n[j];
                                out.normal_world[j * hw + pix] = nw[j];
                            }
                            out.distortion[pix] = o[c + 6];
                            pixels[pix] = states[k];
                            k += 1;
                        }
                    }
                }
                pixels
            })
            .collect();
        drop(tiles);
        for ((_, bins), pixels) in views.into_iter().zip(pixels) {
            states.push(ViewState { bins, pixels });
        }
        start = end;
    }
    drop(outs);
    (img, states)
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

multiversion! {
/// Front-to-back blending of one tile's pixels over its sorted list (docs/facts.md §6), entry by entry: each
/// entry visits only the pixels of its [`super::hit_bounds`] box, so each pixel still sees the
/// entries in list order and the sums are the per-pixel loop's, operation for operation. Returns
/// `C + 7` outputs per pixel (row-major in the tile) and the pixels' states.
fn shade_tile<L: ChannelLoops>(
    splats: &Splats,
    cache: &ObjectCache,
    projected: &Projections,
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
            projected.prefetch(ahead as usize);
            prefetch(cache.feature(splats, ahead as usize));
        }
        // Each entry is visited once per tile, so it is read in place (no gather).
        let sp = projected.hot(si as usize);
        let rows = (sp.rows[0] as usize).max(ys.start)..(sp.rows[1] as usize).min(ys.end);
        let feat = cache.feature(splats, si as usize);
        let plane = Plane::new(sp);
        for py in rows {
            let row = Row::new(sp, &plane, py as f64 + 0.5);
            for px in row.span(sp, &plane, &xs) {
                let k = (py - ys.start) * tw + (px - xs.start);
                let b = &mut px_state[k];
                if b.done {
                    continue;
                }
                let Some(hit) = eval_row(sp, &plane, &row, px as f64 + 0.5) else {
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
                // Distortion, L2 form (docs/facts.md §6): A = 1 − T before this splat, M1/M2 over the earlier ones.
                let m = distortion_m(1.0 / hit.depth);
                b.dist += (m * m * (1.0 - b.t) + b.m2 - 2.0 * m * b.m1) * w;
                b.m1 += m * w;
                b.m2 += m * m * w;
                if b.t > T_MEDIAN {
                    b.median = hit.depth;
                    b.median_pos = j as u32;
                }
                L::axpy(&mut out[k * stride..k * stride + c], w, feat);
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
        let depth = if alpha > 0.0 {
            b.depth_sum / alpha
        } else {
            0.0
        };
        o[c] = alpha;
        o[c + 1] = depth;
        o[c + 2] = b.median;
        o[c + 3] = b.normal.x;
        o[c + 4] = b.normal.y;
        o[c + 5] = b.normal.z;
        o[c + 6] = b.dist;
        states.push(PixelState {
            t_final: b.t,
            m1: b.m1,
            m2: b.m2,
            depth,
            n_contrib: b.n_contrib,
            median: b.median_pos,
        });
    }
    (out, states)
}
}
