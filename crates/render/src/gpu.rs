//! The rasterizer on wgpu: the same op as the CPU rasterizer ([`crate::raster`], docs/facts.md §6) for
//! splat tensors that live on a wgpu device, with the WGSL kernels of `shaders/gs2d.wgsl` (its
//! header lists the pipeline). [`crate::render_splats`] and [`crate::render_splats_batch`] take
//! this path when their inputs are on wgpu; the images and gradients stay on the device.
//!
//! Differences from the CPU path, all by design:
//! - **f32** throughout (the CPU computes in f64): images agree to ~1e-5 relative; a decision
//!   taken within rounding of a threshold (`α ≥ 1/255`, the ρ branch, the early stop, the median,
//!   a tile rectangle edge) may go the other way, and centre depths equal in f32 but not in f64
//!   are ordered by splat index.
//! - The gradient sums are scattered with atomics — `atomicAdd` on `atomic<f32>` where the adapter
//!   has `SHADER_FLOAT32_ATOMIC`, a compare-and-swap loop on `atomic<u32>` otherwise (or when
//!   [`set_grad_scatter`] asks for it) — so their order, and the last bits of the gradients, may
//!   change from run to run (the CPU path is bit-reproducible). The views of a splat are summed in
//!   view order and the rotation's reverse runs once per splat, as on the CPU.
//! - Bad input: non-finite parameters are found by the kernels and reported, naming the object,
//!   splat and field, by the one readback of the forward (which also sizes the tile lists: the
//!   number of (tile, splat) pairs is read back, as the official rasterizer does).
//! - At most 16 feature channels and 65,535 views per call.

use crate::camera::Camera;
use lgaa_tensor::wgpu::{tensor_buffer, Binding, DeviceBuffer, Family, ScatterChoice, WgpuDevice};
use lgaa_tensor::{DType, Error, Result, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};

const OP: &str = "render_splats";

/// Kernels with the compare-and-swap gradient scatter (compiles on every adapter; the forward
/// kernels are taken from it too).
static CAS: Family = Family::new(
    "gs2d.wgsl+cas",
    concat!(
        include_str!("../../../shaders/gs2d_atomic_cas.wgsl"),
        include_str!("../../../shaders/gs2d.wgsl")
    ),
);

/// Kernels with the float-atomic gradient scatter (needs `SHADER_FLOAT32_ATOMIC`).
static FLOAT: Family = Family::new(
    "gs2d.wgsl+f32",
    concat!(
        include_str!("../../../shaders/gs2d_atomic_f32.wgsl"),
        include_str!("../../../shaders/gs2d.wgsl")
    ),
);

/// The two compositions, for validation tests.
pub fn families() -> [(&'static str, String); 2] {
    [("gs2d+cas", CAS.source()), ("gs2d+f32", FLOAT.source())]
}

/// Most feature channels the kernels take (`MAX_C` in gs2d.wgsl).
pub const MAX_CHANNELS: usize = 16;

pub use lgaa_tensor::wgpu::GradScatter;

thread_local! {
    static CAPACITY_MODE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}
/// The most splat–tile pairs a call has seen (0: none yet).
static PAIRS_SEEN: AtomicUsize = AtomicUsize::new(0);

/// Capacity mode (for the calling thread's rasterizer calls; off by default): instead of reading the number of splat–tile
/// pairs back in the middle of every forward (a device round trip, needed to size the sort),
/// the rasterizer sizes its pair buffers from the most pairs seen so far plus a quarter and
/// checks the guess with the next read (the training loop's one read per step). A call that
/// needed more pairs makes that read fail with [`Error::Retry`] (the guess is corrected; run the
/// step again). Results are bit-identical to the exact sizing (padding sorts after every pair).
/// The first call, with no guess yet, sizes exactly.
pub fn set_capacity_mode(on: bool) {
    CAPACITY_MODE.with(|m| m.set(on));
}

/// The most splat–tile pairs a call has needed so far (the exact count of the last exactly sized
/// call, raised by any larger count a capacity-mode check saw); 0 before any call.
pub fn pairs_seen() -> usize {
    PAIRS_SEEN.load(Ordering::Relaxed)
}

/// The pair capacity to use without a readback, in capacity mode with a guess.
fn capacity_guess() -> Option<usize> {
    let seen = PAIRS_SEEN.load(Ordering::Relaxed);
    (CAPACITY_MODE.with(|m| m.get()) && seen > 0).then(|| seen + seen / 4 + 256)
}

static SCATTER: ScatterChoice = ScatterChoice::new();

/// Process-wide choice of the gradient scatter (default [`GradScatter::Auto`]).
pub fn set_grad_scatter(mode: GradScatter) {
    SCATTER.set(mode);
}

/// Whether the next backward on `d` uses float atomics.
pub fn uses_float_atomics(d: &WgpuDevice) -> bool {
    SCATTER.uses_float_atomics(d)
}

/// `Gs2d` in gs2d.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    views: u32,
    vpo: u32,
    channels: u32,
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
    c_bg: u32,
    count: u32,
    shift: u32,
    blocks: u32,
    objects: u32,
    pad: [u32; 3],
}

/// Floats per projected splat, per hit-gradient sum and per world gradient (gs2d.wgsl).
const PROJ: usize = 16;
const EGRAD: usize = 18;
const WGRAD: usize = 13;
/// Image channels besides the features: alpha, depth, median, normal_cam (3), normal_world (3),
/// distortion.
const EXTRA: usize = 10;
const STATE: usize = 6;

/// What the forward keeps for the backward (device buffers).
pub(crate) struct GpuSaved {
    p: Params,
    cams: DeviceBuffer,
    proj: DeviceBuffer,
    ranges: DeviceBuffer,
    entries: DeviceBuffer,
    /// The per-pixel state (flat u32) and its first part, `T_final`, as `[J, 1, H, W]` f32.
    state: Tensor,
    t_final: Tensor,
}

/// `t` as f32, contiguous and at offset 0 of its buffer (bind it with [`raw`]).
fn f32_tensor(t: &Tensor) -> Result<Tensor> {
    let t = t.to_dtype(DType::F32)?.contiguous()?;
    if t.layout().offset() != 0 {
        return Tensor::cat(&[&t], 0); // a copy of its own
    }
    Ok(t)
}

/// The buffer of a tensor made by [`f32_tensor`] (or wrapping a whole buffer).
fn raw<'a>(d: &WgpuDevice, t: &'a Tensor) -> Result<&'a wgpu::Buffer> {
    let (buf, off) = tensor_buffer(d, t, OP)?;
    if off != 0 {
        return Err(Error::arg(OP, "internal: a bound tensor has an offset"));
    }
    Ok(buf)
}

fn u32_of(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| {
        Error::arg(
            OP,
            format!("{what} = {v} exceeds what the wgpu rasterizer addresses (2^32 − 1)"),
        )
    })
}

/// Shapes of one call: `[B, N, …]` (batched) or `[N, …]`.
struct Dims {
    b: usize,
    n: usize,
    c: usize,
    c_bg: usize,
}

fn dims(inputs: &[&Tensor], batched: bool, objects: usize) -> Result<Dims> {
    let lead = if batched { 2 } else { 1 };
    let shape = |k: usize| inputs[k].shape();
    let pos = shape(0);
    if pos.len() != lead + 1 || pos[lead] != 3 {
        return Err(Error::shape(
            OP,
            format!(
                "`positions` has shape {pos:?}, expected {}",
                if batched { "[B, N, 3]" } else { "[N, 3]" }
            ),
        ));
    }
    let (b, n) = if batched {
        (pos[0], pos[1])
    } else {
        (1, pos[0])
    };
    if b != objects {
        return Err(Error::arg(
            OP,
            format!("{b} objects (positions {pos:?}) but cameras for {objects}"),
        ));
    }
    let lead_dims: Vec<usize> = if batched { vec![b, n] } else { vec![n] };
    for (k, name, w) in [(1, "quaternions", 4), (2, "scales", 2), (3, "opacity", 1)] {
        let want = [lead_dims.as_slice(), &[w]].concat();
        if shape(k) != want.as_slice() {
            return Err(Error::shape(
                OP,
                format!("`{name}` has shape {:?}, expected {want:?}", shape(k)),
            ));
        }
    }
    let f = shape(4);
    if f.len() != lead + 1 || f[..lead] != lead_dims[..] {
        return Err(Error::shape(
            OP,
            format!("`features` has shape {f:?}, expected {lead_dims:?} + [C]"),
        ));
    }
    let c = f[lead];
    if c == 0 || c > MAX_CHANNELS {
        return Err(Error::arg(
            OP,
            format!("{c} feature channels: the wgpu rasterizer takes 1 to {MAX_CHANNELS}"),
        ));
    }
    let bg = shape(5);
    let want_lead: Vec<usize> = if batched { vec![b] } else { vec![] };
    if bg.len() != want_lead.len() + 1 || bg[..want_lead.len()] != want_lead[..] {
        return Err(Error::shape(
            OP,
            format!("`background` has shape {bg:?}, expected {want_lead:?} + [C_bg]"),
        ));
    }
    let c_bg = bg[want_lead.len()];
    if c_bg > c {
        return Err(Error::arg(
            OP,
            format!("{c_bg} background channels but only {c} feature channels"),
        ));
    }
    Ok(Dims { b, n, c, c_bg })
}

/// Bits needed for keys below `n`.
fn key_bits(n: usize) -> u32 {
    usize::BITS - n.saturating_sub(1).leading_zeros()
}

struct Ctx<'a> {
    d: &'a WgpuDevice,
    p: Params,
}

impl Ctx<'_> {
    fn run(
        &self,
        family: &Family,
        entry: &'static str,
        p: &Params,
        reads: &[Binding<'_>],
        writes: &[Binding<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        self.d
            .dispatch_family(family, entry, bytemuck::bytes_of(p), reads, writes, groups)
    }

    fn elementwise(
        &self,
        entry: &'static str,
        n: usize,
        reads: &[Binding<'_>],
        writes: &[Binding<'_>],
    ) -> Result<()> {
        let groups = self.d.grid_for(n.div_ceil(256))?;
        self.run(&CAS, entry, &self.p, reads, writes, groups)
    }

    fn alloc_u32(&self, n: usize) -> Result<DeviceBuffer> {
        self.d.zeroed_buffer(OP, n * 4)
    }

    /// Exclusive prefix sum of the first `n` u32 of `src` (multi-level over blocks of 256).
    fn scan(&self, src: &wgpu::Buffer, n: usize) -> Result<DeviceBuffer> {
        let dst = self.alloc_u32(n)?;
        let blocks = n.div_ceil(256);
        let sums = self.alloc_u32(blocks)?;
        let p = Params {
            count: u32_of("scan length", n)?,
            ..self.p
        };
        let groups = self.d.grid_for(blocks)?;
        self.run(
            &CAS,
            "scan_block",
            &p,
            &[Binding(13, src)],
            &[Binding(14, &dst), Binding(15, &sums)],
            groups,
        )?;
        if blocks > 1 {
            let scanned = self.scan(&sums, blocks)?;
            self.run(
                &CAS,
                "scan_add",
                &p,
                &[Binding(16, &scanned)],
                &[Binding(14, &dst)],
                groups,
            )?;
        }
        Ok(dst)
    }

    /// Stable LSD radix sort of `n` (key, value) pairs by the low `bits` bits of the keys (at
    /// least one pass); the inputs are left as they are.
    fn sort(
        &self,
        keys: &wgpu::Buffer,
        vals: &wgpu::Buffer,
        n: usize,
        bits: u32,
    ) -> Result<(DeviceBuffer, DeviceBuffer)> {
        let blocks = n.div_ceil(256);
        let hist = self.alloc_u32(16 * blocks)?;
        let groups = self.d.grid_for(blocks)?;
        // Ping-pong between two owned pairs; the first pass reads the inputs.
        let mut out = (self.alloc_u32(n)?, self.alloc_u32(n)?);
        let mut spare = (self.alloc_u32(n)?, self.alloc_u32(n)?);
        for pass in 0..bits.div_ceil(4).max(1) {
            let p = Params {
                count: u32_of("pairs", n)?,
                shift: 4 * pass,
                blocks: u32_of("sort blocks", blocks)?,
                ..self.p
            };
            if pass > 0 {
                std::mem::swap(&mut out, &mut spare);
            }
            let (k, v): (&wgpu::Buffer, &wgpu::Buffer) = if pass == 0 {
                (keys, vals)
            } else {
                (&spare.0, &spare.1)
            };
            self.run(
                &CAS,
                "radix_count",
                &p,
                &[Binding(30, k)],
                &[Binding(31, &hist)],
                groups,
            )?;
            let offsets = self.scan(&hist, 16 * blocks)?;
            self.run(
                &CAS,
                "radix_scatter",
                &p,
                &[Binding(30, k), Binding(32, v), Binding(33, &offsets)],
                &[Binding(34, &out.0), Binding(35, &out.1)],
                groups,
            )?;
        }
        Ok(out)
    }
}

/// The camera buffer: per view R_cw (row-major), t_cw, fx, fy, cx, cy; then `b · c_bg` zeros for
/// the backgrounds (filled on the device).
fn camera_floats(cameras: &[Vec<Camera>], c_bg: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for cam in cameras.iter().flatten() {
        for i in 0..3 {
            for j in 0..3 {
                out.push(cam.r_cw.col(j)[i] as f32);
            }
        }
        out.extend(cam.t_cw.to_array().map(|v| v as f32));
        out.extend([cam.fx, cam.fy, cam.cx, cam.cy].map(|v| v as f32));
    }
    out.resize(out.len() + cameras.len() * c_bg, 0.0);
    out
}

fn bad_input_error(code: u32, n: usize, batched: bool) -> Error {
    let (elem, field) = ((code / 8) as usize, code % 8);
    let name = match field {
        0 => "position",
        1 => "quaternion",
        2 => "scale",
        3 => "opacity",
        4 => "features",
        _ => "background",
    };
    if field == 5 {
        return Error::arg(
            OP,
            format!("object {elem}: the background has a non-finite value"),
        );
    }
    let (obj, i) = (elem / n.max(1), elem % n.max(1));
    let whose = if batched {
        format!("object {obj}, splat {i}")
    } else {
        format!("splat {i}")
    };
    Error::arg(OP, format!("{whose}: {name} has a non-finite value"))
}

/// The forward on `d`: the seven images (in the positions' dtype) and the state for the backward.
pub(crate) fn forward(
    d: &WgpuDevice,
    inputs: &[&Tensor],
    cameras: &[Vec<Camera>],
    batched: bool,
    image_shape: &dyn Fn(usize) -> Vec<usize>,
) -> Result<(Vec<Tensor>, GpuSaved)> {
    if inputs.len() != 6 {
        return Err(Error::arg(
            OP,
            format!("expected 6 inputs, got {}", inputs.len()),
        ));
    }
    let dm = dims(inputs, batched, cameras.len())?;
    let vpo = cameras[0].len();
    let j = dm.b * vpo;
    let (w, h) = (cameras[0][0].width, cameras[0][0].height);
    let (tx, ty) = (
        w.div_ceil(crate::raster::TILE),
        h.div_ceil(crate::raster::TILE),
    );
    if j > 65_535 {
        return Err(Error::arg(
            OP,
            format!("{j} views in one call: the wgpu rasterizer takes at most 65,535"),
        ));
    }
    let hw = w * h;
    u32_of("views × splats × 16", j * dm.n * PROJ)?;
    u32_of("image elements", j * hw * (dm.c + EXTRA))?;
    u32_of(
        "views × splats × gradient sums",
        j * dm.n * EGRAD + dm.b * dm.n * dm.c,
    )?;
    let p = Params {
        n: u32_of("splats", dm.n)?,
        views: j as u32,
        vpo: vpo as u32,
        channels: dm.c as u32,
        width: u32_of("width", w)?,
        height: u32_of("height", h)?,
        tiles_x: tx as u32,
        tiles_y: ty as u32,
        c_bg: dm.c_bg as u32,
        objects: dm.b as u32,
        ..Params::default()
    };
    let cx = Ctx { d, p };
    let ins: Vec<Tensor> = inputs
        .iter()
        .map(|t| f32_tensor(t))
        .collect::<Result<_>>()?;
    let bufs: Vec<&wgpu::Buffer> = ins.iter().map(|t| raw(d, t)).collect::<Result<_>>()?;
    let buf = |k: usize| bufs[k];
    let cams = d.buffer_from_bytes(bytemuck::cast_slice(&camera_floats(cameras, dm.c_bg)))?;
    let flags = cx.alloc_u32(2)?;
    if dm.b * dm.c_bg > 0 {
        cx.elementwise(
            "pack_background",
            dm.b * dm.c_bg,
            &[Binding(6, buf(5))],
            &[Binding(44, &cams), Binding(11, &flags)],
        )?;
    }
    cx.elementwise(
        "check_features",
        dm.b * dm.n * dm.c,
        &[Binding(5, buf(4))],
        &[Binding(11, &flags)],
    )?;
    let jn = j * dm.n;
    let proj = d.zeroed_buffer(OP, jn * PROJ * 4)?;
    let meta = cx.alloc_u32(jn * 5)?;
    let (mut entries, ranges) = (cx.alloc_u32(1)?, cx.alloc_u32(2 * j * tx * ty)?);
    if jn > 0 {
        cx.elementwise(
            "project",
            jn,
            &[
                Binding(1, buf(0)),
                Binding(2, buf(1)),
                Binding(3, buf(2)),
                Binding(4, buf(3)),
                Binding(7, &cams),
            ],
            &[Binding(9, &proj), Binding(10, &meta), Binding(11, &flags)],
        )?;
        let offsets = cx.scan(&meta, jn)?;
        cx.run(
            &CAS,
            "pair_total",
            &p,
            &[Binding(17, &offsets), Binding(12, &meta)],
            &[Binding(11, &flags)],
            [1, 1, 1],
        )?;
        // The pair buffers' length: the exact total (read back now), or in capacity mode a
        // guess from earlier calls, judged with the next read ([`set_capacity_mode`]).
        let (total, padded) = match capacity_guess() {
            None => {
                let words: Vec<u32> = bytemuck::pod_collect_to_vec(&d.read_bytes(&flags, 0, 8)?);
                if words[0] != 0 {
                    return Err(bad_input_error(u32::MAX - words[0], dm.n, batched));
                }
                PAIRS_SEEN.store(words[1] as usize, Ordering::Relaxed);
                (words[1] as usize, false)
            }
            Some(cap) => (cap, true),
        };
        if total > 0 {
            let pairs: Vec<DeviceBuffer> =
                (0..4).map(|_| cx.alloc_u32(total)).collect::<Result<_>>()?;
            let pc = Params {
                count: total as u32,
                ..p
            };
            // The pair outputs, then the flags (read by `pad_pairs` only).
            let w = [
                Binding(18, &pairs[0]),
                Binding(19, &pairs[1]),
                Binding(20, &pairs[2]),
                Binding(21, &pairs[3]),
                Binding(11, &flags),
            ];
            cx.run(
                &CAS,
                "emit",
                &pc,
                &[Binding(12, &meta), Binding(17, &offsets), Binding(8, &proj)],
                &w[..4],
                d.grid_for(jn.div_ceil(256))?,
            )?;
            if padded {
                let groups = d.grid_for(total.div_ceil(256))?;
                cx.run(&CAS, "pad_pairs", &pc, &[], &w, groups)?;
            }
            // Depth first, then a stable sort by tile: the order (tile, depth, index).
            let (_, by_depth) = cx.sort(&pairs[1], &pairs[3], total, 32)?;
            let (tile_keys, tile_vals) = (cx.alloc_u32(total)?, cx.alloc_u32(total)?);
            let pc = Params {
                count: total as u32,
                ..p
            };
            let groups = d.grid_for(total.div_ceil(256))?;
            cx.run(
                &CAS,
                "gather_pairs",
                &pc,
                &[
                    Binding(32, &by_depth),
                    Binding(22, &pairs[0]),
                    Binding(23, &pairs[2]),
                ],
                &[Binding(34, &tile_keys), Binding(35, &tile_vals)],
                groups,
            )?;
            // Padding slots carry the tile key j·tx·ty, which takes one more value to sort.
            let tile_bits = key_bits(j * tx * ty + usize::from(padded));
            let (sorted_tiles, sorted) = cx.sort(&tile_keys, &tile_vals, total, tile_bits)?;
            cx.run(
                &CAS,
                "tile_ranges",
                &pc,
                &[Binding(30, &sorted_tiles)],
                &[Binding(36, &ranges)],
                groups,
            )?;
            entries = sorted;
        }
        if padded {
            let (n, cap) = (dm.n, total);
            d.defer_verdict(
                flags,
                Box::new(move |w| {
                    if w[0] != 0 {
                        return Err(bad_input_error(u32::MAX - w[0], n, batched));
                    }
                    let seen = w[1] as usize;
                    PAIRS_SEEN.fetch_max(seen, Ordering::Relaxed);
                    if seen > cap {
                        return Err(Error::Retry {
                            op: OP,
                            details: format!(
                                "{seen} splat–tile pairs, more than the {cap} guessed from earlier calls"
                            ),
                        });
                    }
                    Ok(())
                }),
            );
        }
    }
    let images = d.zeroed_buffer(OP, j * hw * (dm.c + EXTRA) * 4)?;
    let mut state = d.tensors_in_buffer(
        cx.alloc_u32(STATE * j * hw)?,
        DType::F32,
        &[(0, vec![STATE * j * hw]), (0, vec![j, 1, h, w])],
    )?;
    let t_final = state
        .pop()
        .ok_or_else(|| Error::arg(OP, "internal: state views"))?;
    let state = state
        .pop()
        .ok_or_else(|| Error::arg(OP, "internal: state views"))?;
    if hw > 0 {
        cx.run(
            &CAS,
            "raster_forward",
            &p,
            &[
                Binding(8, &proj),
                Binding(37, &ranges),
                Binding(38, &entries),
                Binding(5, buf(4)),
                Binding(7, &cams),
            ],
            &[Binding(39, &images), Binding(40, raw(d, &state)?)],
            [tx as u32, ty as u32, j as u32],
        )?;
    }
    let jhw = j * hw;
    let s = dm.c * jhw;
    let parts = vec![
        (0, image_shape(dm.c)),
        (s, image_shape(1)),
        (s + jhw, image_shape(1)),
        (s + 2 * jhw, image_shape(1)),
        (s + 3 * jhw, image_shape(3)),
        (s + 6 * jhw, image_shape(3)),
        (s + 9 * jhw, image_shape(1)),
    ];
    let dtype = inputs[0].dtype();
    let outs = d
        .tensors_in_buffer(images, DType::F32, &parts)?
        .into_iter()
        .map(|t| t.to_dtype(dtype))
        .collect::<Result<Vec<_>>>()?;
    Ok((
        outs,
        GpuSaved {
            p,
            cams,
            proj,
            ranges,
            entries,
            state,
            t_final,
        },
    ))
}

/// The backward on `d`: gradients of the six inputs (in their dtypes).
pub(crate) fn backward(
    d: &WgpuDevice,
    saved: &GpuSaved,
    inputs: &[Tensor],
    outputs: &[Tensor],
    grad_outputs: &[Option<Tensor>],
    batched: bool,
) -> Result<Vec<Option<Tensor>>> {
    let p = saved.p;
    let (b, n, c, c_bg) = (
        p.objects as usize,
        p.n as usize,
        p.channels as usize,
        p.c_bg as usize,
    );
    let (j, vpo) = (p.views as usize, p.vpo as usize);
    let (w, h) = (p.width as usize, p.height as usize);
    let hw = w * h;
    let cx = Ctx { d, p };
    // Every image's gradient (zeros where none reaches the loss), packed as the image buffer.
    let flat: Vec<Tensor> = outputs
        .iter()
        .zip(grad_outputs.iter().chain(std::iter::repeat(&None)))
        .map(|(o, g)| -> Result<Tensor> {
            let g = match g {
                Some(g) => g.to_dtype(DType::F32)?,
                None => Tensor::zeros(o.shape(), DType::F32, o.device())?,
            };
            g.contiguous()?.reshape(&[o.numel()])
        })
        .collect::<Result<_>>()?;
    let refs: Vec<&Tensor> = flat.iter().collect();
    let packed = Tensor::cat(&refs, 0)?;
    let packed = f32_tensor(&packed)?;
    let (feat, quat, scale) = (
        f32_tensor(&inputs[4])?,
        f32_tensor(&inputs[1])?,
        f32_tensor(&inputs[2])?,
    );
    let (gout, feat, quat, scale) = (
        raw(d, &packed)?,
        raw(d, &feat)?,
        raw(d, &quat)?,
        raw(d, &scale)?,
    );
    let sums_len = j * n * EGRAD + b * n * c;
    let sums = d.zeroed_buffer(OP, sums_len * 4)?;
    let family = if uses_float_atomics(d) { &FLOAT } else { &CAS };
    if hw > 0 && j * n > 0 {
        cx.run(
            family,
            "raster_backward",
            &p,
            &[
                Binding(8, &saved.proj),
                Binding(37, &saved.ranges),
                Binding(38, &saved.entries),
                Binding(5, feat),
                Binding(7, &saved.cams),
                Binding(41, raw(d, &saved.state)?),
                Binding(42, gout),
            ],
            &[Binding(43, &sums)],
            [p.tiles_x, p.tiles_y, p.views],
        )?;
    }
    let world = d.zeroed_buffer(OP, j * n * WGRAD * 4)?;
    let params = d.zeroed_buffer(OP, b * n * 10 * 4)?;
    if j * n > 0 {
        cx.elementwise(
            "project_backward",
            j * n,
            &[
                Binding(8, &saved.proj),
                Binding(45, &sums),
                Binding(7, &saved.cams),
            ],
            &[Binding(46, &world)],
        )?;
        cx.elementwise(
            "splat_backward",
            b * n,
            &[Binding(47, &world), Binding(2, quat), Binding(3, scale)],
            &[Binding(48, &params)],
        )?;
    }
    // `[B, N, k]` or `[N, k]`, as the inputs.
    let lead_n = |k: usize| -> Vec<usize> {
        if batched {
            vec![b, n, k]
        } else {
            vec![n, k]
        }
    };
    let bn = b * n;
    let mut grads = d.tensors_in_buffer(
        params,
        DType::F32,
        &[
            (0, lead_n(3)),
            (3 * bn, lead_n(4)),
            (7 * bn, lead_n(2)),
            (9 * bn, lead_n(1)),
        ],
    )?;
    grads.extend(d.tensors_in_buffer(sums, DType::F32, &[(j * n * EGRAD, lead_n(c))])?);
    // Background: Σ over the object's views and pixels of T_final · ∂L/∂features[:C_bg].
    let bg_shape: Vec<usize> = if batched { vec![b, c_bg] } else { vec![c_bg] };
    let g_bg = match grad_outputs.first().and_then(|g| g.as_ref()) {
        Some(gf) if c_bg > 0 && hw > 0 => gf
            .to_dtype(DType::F32)?
            .reshape(&[j, c, h, w])?
            .narrow(1, 0, c_bg)?
            .broadcast_mul(&saved.t_final)?
            .reshape(&[b, vpo, c_bg, hw])?
            .sum(&[1, 3], false)?
            .reshape(&bg_shape)?,
        _ => Tensor::zeros(&bg_shape, DType::F32, inputs[5].device())?,
    };
    grads.push(g_bg);
    grads
        .into_iter()
        .zip(inputs)
        .map(|(g, x)| Ok(Some(g.to_dtype(x.dtype())?)))
        .collect()
}

/// One call of the kernels: objects `objects` (of the op's batch) seen from their views `views`.
pub(crate) struct Chunk {
    objects: std::ops::Range<usize>,
    views: std::ops::Range<usize>,
    saved: GpuSaved,
}

static CHUNKED: AtomicUsize = AtomicUsize::new(0);

/// Forward calls so far that ran in chunks (their buffers would have passed the binding limit).
pub fn chunked_renders() -> usize {
    CHUNKED.load(Ordering::Relaxed)
}

/// The largest buffer (bytes) the kernels bind for `b` objects of `n` splats with `c` feature
/// channels seen from `v` views each of `hw` pixels, besides the splat–tile pair buffers (whose
/// length depends on the splats' footprint).
fn largest_binding(b: usize, v: usize, n: usize, c: usize, hw: usize) -> usize {
    let j = b * v;
    4 * [
        j * n * PROJ.max(WGRAD),
        j * n * EGRAD + b * n * c,
        j * hw * (c + EXTRA),
        j * hw * STATE,
        b * n * 10,
        b * n * c,
    ]
    .into_iter()
    .max()
    .unwrap_or(0)
}

/// The chunks (object range, view range) of a call whose buffers pass the binding limit: whole
/// objects as many as fit, else one object's views as many as fit (at least one).
fn plan(
    b: usize,
    v: usize,
    n: usize,
    c: usize,
    hw: usize,
    limit: usize,
) -> Vec<(usize, usize, usize, usize)> {
    let fits = |bb: usize, vv: usize| largest_binding(bb, vv, n, c, hw) <= limit;
    if fits(b, v) {
        return vec![(0, b, 0, v)];
    }
    if fits(1, v) {
        let k = (1..=b).rev().find(|&k| fits(k, v)).unwrap_or(1);
        return (0..b)
            .step_by(k)
            .map(|o| (o, (o + k).min(b), 0, v))
            .collect();
    }
    let m = (1..=v).rev().find(|&m| fits(1, m)).unwrap_or(1);
    (0..b)
        .flat_map(|o| {
            (0..v)
                .step_by(m)
                .map(move |w| (o, o + 1, w, (w + m).min(v)))
        })
        .collect()
}

/// `t` narrowed to objects `o` (dim 0, batched calls) and views `w` along `view_dim` (`None`: no
/// view dim, e.g. the splat inputs).
fn part(
    t: &Tensor,
    batched: bool,
    o: &std::ops::Range<usize>,
    view_dim: Option<usize>,
    w: &std::ops::Range<usize>,
) -> Result<Tensor> {
    let mut t = t.clone();
    if batched {
        t = t.narrow(0, o.start, o.len())?;
    }
    if let Some(dim) = view_dim {
        t = t.narrow(dim, w.start, w.len())?;
    }
    t.contiguous()
}

/// [`forward`] in chunks of objects, or of one object's views, when the call's buffers would pass
/// the device's binding limit (one chunk otherwise); the images are joined in order. A chunk whose
/// splat–tile pairs still pass it is halved again.
pub(crate) fn forward_chunked(
    d: &WgpuDevice,
    inputs: &[&Tensor],
    cameras: &[Vec<Camera>],
    batched: bool,
    image_shape: &dyn Fn(usize) -> Vec<usize>,
) -> Result<(Vec<Tensor>, Vec<Chunk>)> {
    let dm = dims(inputs, batched, cameras.len())?;
    let vpo = cameras.first().map_or(0, |c| c.len());
    let hw = cameras
        .first()
        .and_then(|c| c.first())
        .map_or(0, |c| c.width * c.height);
    let limit = usize::try_from(d.binding_limit()).unwrap_or(usize::MAX);
    let chunks = plan(dm.b, vpo, dm.n, dm.c, hw, limit);
    if chunks.len() == 1 {
        let (outs, saved) = forward(d, inputs, cameras, batched, image_shape)?;
        return Ok((
            outs,
            vec![Chunk {
                objects: 0..dm.b,
                views: 0..vpo,
                saved,
            }],
        ));
    }
    CHUNKED.fetch_add(1, Ordering::Relaxed);
    let view_dim = usize::from(batched);
    let mut done: Vec<(Chunk, Vec<Tensor>)> = vec![];
    let mut todo: Vec<(usize, usize, usize, usize)> = chunks.into_iter().rev().collect();
    while let Some((o0, o1, w0, w1)) = todo.pop() {
        let (o, w) = (o0..o1, w0..w1);
        let ins = inputs
            .iter()
            .map(|t| part(t, batched, &o, None, &w))
            .collect::<Result<Vec<_>>>()?;
        let refs: Vec<&Tensor> = ins.iter().collect();
        let cams: Vec<Vec<Camera>> = cameras[o.clone()]
            .iter()
            .map(|c| c[w.clone()].to_vec())
            .collect();
        let shape = |ch: usize| {
            let mut s = image_shape(ch);
            if batched {
                s[0] = o.len();
            }
            s[view_dim] = w.len();
            s
        };
        match forward(d, &refs, &cams, batched, &shape) {
            Ok((outs, saved)) => done.push((
                Chunk {
                    objects: o,
                    views: w,
                    saved,
                },
                outs,
            )),
            // The pair buffers passed the limit: halve the chunk (objects first, then views).
            Err(Error::BindingLimit { .. }) if o.len() > 1 || w.len() > 1 => {
                let halves = if o.len() > 1 {
                    let m = o0 + o.len() / 2;
                    [(o0, m, w0, w1), (m, o1, w0, w1)]
                } else {
                    let m = w0 + w.len() / 2;
                    [(o0, o1, w0, m), (o0, o1, m, w1)]
                };
                todo.push(halves[1]);
                todo.push(halves[0]);
            }
            Err(e) => return Err(e),
        }
    }
    // Views joined per object range (chunks come in order), then the object ranges.
    let mut per_range: Vec<(std::ops::Range<usize>, Vec<&[Tensor]>)> = vec![];
    for (ch, outs) in &done {
        match per_range.last_mut() {
            Some((r, list)) if *r == ch.objects => list.push(outs),
            _ => per_range.push((ch.objects.clone(), vec![outs])),
        }
    }
    let outs = (0..done[0].1.len())
        .map(|k| {
            let ranges = per_range
                .iter()
                .map(|(_, list)| {
                    Tensor::cat(&list.iter().map(|o| &o[k]).collect::<Vec<_>>(), view_dim)
                })
                .collect::<Result<Vec<_>>>()?;
            Tensor::cat(&ranges.iter().collect::<Vec<_>>(), 0)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((outs, done.into_iter().map(|(c, _)| c).collect()))
}

/// [`backward`] of [`forward_chunked`]: per chunk on its part of the images' gradients; the
/// gradients of an object's view chunks are summed, object ranges joined.
pub(crate) fn backward_chunked(
    d: &WgpuDevice,
    chunks: &[Chunk],
    inputs: &[Tensor],
    outputs: &[Tensor],
    grad_outputs: &[Option<Tensor>],
    batched: bool,
) -> Result<Vec<Option<Tensor>>> {
    if let [one] = chunks {
        return backward(d, &one.saved, inputs, outputs, grad_outputs, batched);
    }
    let view_dim = Some(usize::from(batched));
    let mut per_range: Vec<(std::ops::Range<usize>, Vec<Tensor>)> = vec![];
    for ch in chunks {
        let (o, w) = (&ch.objects, &ch.views);
        let ins = inputs
            .iter()
            .map(|t| part(t, batched, o, None, w))
            .collect::<Result<Vec<_>>>()?;
        let outs = outputs
            .iter()
            .map(|t| part(t, batched, o, view_dim, w))
            .collect::<Result<Vec<_>>>()?;
        let gs = grad_outputs
            .iter()
            .map(|g| {
                g.as_ref()
                    .map(|t| part(t, batched, o, view_dim, w))
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        let g: Vec<Tensor> = backward(d, &ch.saved, &ins, &outs, &gs, batched)?
            .into_iter()
            .zip(&ins)
            .map(|(g, x)| g.map_or_else(|| Tensor::zeros(x.shape(), x.dtype(), x.device()), Ok))
            .collect::<Result<_>>()?;
        match per_range.last_mut() {
            Some((r, sum)) if r == o => {
                for (s, x) in sum.iter_mut().zip(&g) {
                    *s = s.add(x)?;
                }
            }
            _ => per_range.push((o.clone(), g)),
        }
    }
    (0..inputs.len())
        .map(|k| {
            let parts: Vec<&Tensor> = per_range.iter().map(|(_, g)| &g[k]).collect();
            Ok(Some(if batched {
                Tensor::cat(&parts, 0)?
            } else {
                parts[0].clone()
            }))
        })
        .collect()
}
