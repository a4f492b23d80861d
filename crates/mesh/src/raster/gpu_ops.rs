//! [`super::texture`], [`super::interpolate`] and [`super::antialias`] for tensors on a wgpu device,
//! with the kernels of `shaders/mesh_texture.wgsl`, `mesh_interp.wgsl` and `mesh_antialias.wgsl`,
//! called from the ops' `CustomOp::wgpu_forward`/`wgpu_backward`. Values and gradients stay on the
//! device; the host data (faces, cameras, the [`Rasterization`], antialiasing's blending pairs) is
//! uploaded once per op call, in the forward, and kept for its backward.
//!
//! Differences from the CPU path, all by design:
//! - **f32** throughout (the CPU computes in f64; wgpu tensors are f32).
//! - `texture`'s texel gradients are scattered with atomics — `atomicAdd` on `atomic<f32>` where
//!   the adapter has `SHADER_FLOAT32_ATOMIC`, the compare-and-swap loop of the 2DGS rasterizer
//!   otherwise (or when [`set_grad_scatter`] asks for it) — so their last bits may change from run
//!   to run (the uv gradient and the forward are deterministic). `interpolate` and `antialias`
//!   gather their gradients per vertex (and per pixel) over lists built on the host from the
//!   rasterization, in the CPU's order: deterministic.
//! - Non-finite uv (`texture`) or positions (`interpolate`) are found by the kernels and reported
//!   as the CPU's errors at the next synchronisation of the device (reading them back here would
//!   cost one), the engine's convention for what kernels find.

use super::Rasterization;
use glam::DVec3;
use lgaa_render::Camera;
use lgaa_tensor::wgpu::{
    tensor_buffer, Binding, DeviceBuffer, Family, GradScatter, ScatterChoice, WgpuDevice,
};
use lgaa_tensor::{DType, Error, Result, Tensor};
use std::sync::{Arc, Mutex};

/// `texture` with the compare-and-swap texel scatter (compiles on every adapter).
static TEX_CAS: Family = Family::new(
    "mesh_texture.wgsl+cas",
    concat!(
        include_str!("../../../../shaders/gs2d_atomic_cas.wgsl"),
        include_str!("../../../../shaders/mesh_texture.wgsl")
    ),
);

/// `texture` with the float-atomic texel scatter (needs `SHADER_FLOAT32_ATOMIC`).
static TEX_F32: Family = Family::new(
    "mesh_texture.wgsl+f32",
    concat!(
        include_str!("../../../../shaders/gs2d_atomic_f32.wgsl"),
        include_str!("../../../../shaders/mesh_texture.wgsl")
    ),
);

static INTERP: Family = Family::new(
    "mesh_interp.wgsl",
    include_str!("../../../../shaders/mesh_interp.wgsl"),
);

static AA: Family = Family::new(
    "mesh_antialias.wgsl",
    include_str!("../../../../shaders/mesh_antialias.wgsl"),
);

/// Every composition with its entry points, for validation tests.
pub fn families() -> Vec<(&'static str, String, &'static [&'static str])> {
    const TEX: &[&str] = &["mesh_texture_forward", "mesh_texture_backward"];
    vec![
        ("mesh_texture+cas", TEX_CAS.source(), TEX),
        ("mesh_texture+f32", TEX_F32.source(), TEX),
        (
            "mesh_interp",
            INTERP.source(),
            &[
                "mesh_interp_check",
                "mesh_interp_forward",
                "mesh_interp_backward",
            ],
        ),
        (
            "mesh_antialias",
            AA.source(),
            &[
                "mesh_aa_forward",
                "mesh_aa_backward_color",
                "mesh_aa_backward_vertex",
            ],
        ),
    ]
}

static SCATTER: ScatterChoice = ScatterChoice::new();

/// Process-wide choice of `texture`'s texel-gradient scatter (default [`GradScatter::Auto`]).
pub fn set_grad_scatter(mode: GradScatter) {
    SCATTER.set(mode);
}

/// Whether the next `texture` backward on `d` uses float atomics.
pub fn uses_float_atomics(d: &WgpuDevice) -> bool {
    SCATTER.uses_float_atomics(d)
}

/// Device data an op call uploads in its forward and reuses in its backward.
pub(crate) struct Cache<T>(Mutex<Option<Arc<T>>>);

impl<T> Cache<T> {
    pub(crate) fn new() -> Cache<T> {
        Cache(Mutex::new(None))
    }

    fn get_or(&self, make: impl FnOnce() -> Result<T>) -> Result<Arc<T>> {
        // A poisoned lock only means another thread panicked while holding it; the slot is
        // either empty or complete.
        let mut slot = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(v) = slot.as_ref() {
            return Ok(v.clone());
        }
        let v = Arc::new(make()?);
        *slot = Some(v.clone());
        Ok(v)
    }
}

fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32> {
    u32::try_from(v)
        .ok()
        .filter(|&x| x < u32::MAX)
        .ok_or_else(|| {
            Error::arg(
                op,
                format!("{what} = {v} exceeds what the wgpu kernels address (2^32 − 2)"),
            )
        })
}

/// Errors naming `op` when one binding of `elements` 32-bit words exceeds the device's limit.
fn fits(d: &WgpuDevice, op: &'static str, what: &str, elements: usize) -> Result<()> {
    let (bytes, limit) = (elements as u64 * 4, d.binding_limit());
    if bytes > limit {
        return Err(Error::arg(
            op,
            format!(
                "{what}: {bytes} bytes in one binding, the device {} binds at most {limit}",
                d.name()
            ),
        ));
    }
    Ok(())
}

/// The uniform: the words, zero-padded to a multiple of 16 bytes.
fn params(words: &[u32]) -> Vec<u8> {
    let mut w = words.to_vec();
    w.resize(words.len().next_multiple_of(4).max(4), 0);
    w.into_iter().flat_map(u32::to_le_bytes).collect()
}

/// `t` as f32, contiguous and at offset 0 of its own buffer.
fn f32_tensor(t: &Tensor) -> Result<Tensor> {
    let t = t.to_dtype(DType::F32)?.contiguous()?;
    if t.layout().offset() != 0 {
        return Tensor::cat(&[&t], 0); // a copy of its own
    }
    Ok(t)
}

/// A tensor made by [`f32_tensor`] bound at `slot`.
fn bind<'a>(d: &WgpuDevice, slot: u32, t: &'a Tensor, op: &'static str) -> Result<Binding<'a>> {
    let (buf, off) = tensor_buffer(d, t, op)?;
    if off != 0 {
        return Err(Error::arg(op, "internal: a bound tensor has an offset"));
    }
    Ok(Binding(slot, buf))
}

/// A storage buffer holding `words` (one zero word when empty: no empty bindings).
fn upload<T: bytemuck::Pod>(d: &WgpuDevice, words: &[T]) -> Result<DeviceBuffer> {
    if words.is_empty() {
        return d.buffer_from_bytes(bytemuck::cast_slice(&[<T as bytemuck::Zeroable>::zeroed()]));
    }
    d.buffer_from_bytes(bytemuck::cast_slice(words))
}

/// One-dimensional dispatch of `n` invocations (nothing when `n = 0`).
fn run(
    d: &WgpuDevice,
    family: &Family,
    entry: &'static str,
    p: &[u8],
    reads: &[Binding<'_>],
    writes: &[Binding<'_>],
    n: usize,
) -> Result<()> {
    if n == 0 {
        return Ok(());
    }
    let groups = d.grid_for(n.div_ceil(256))?;
    d.dispatch_family(family, entry, p, reads, writes, groups)
}

/// Registers `flags` (flags[0] = 2^32 − 1 − the lowest bad index, 0 if none) as an error of `op`
/// at the next synchronisation, `what(index)` saying what was bad.
fn defer_flags(
    d: &WgpuDevice,
    flags: DeviceBuffer,
    op: &'static str,
    what: impl FnOnce(u32) -> String + Send + 'static,
) {
    d.defer_verdict(
        flags,
        Box::new(move |w| {
            if w[0] == 0 {
                return Ok(());
            }
            Err(Error::arg(
                op,
                format!(
                    "{} (found by the wgpu kernel, reported at the next synchronisation)",
                    what(u32::MAX - w[0])
                ),
            ))
        }),
    );
}

/// A stable bucketing of `(key, value)` pairs by key: `(offsets [keys + 1], values)`, the values
/// of each key in the order given.
fn buckets(keys: usize, pairs: &[(u32, u32)]) -> (Vec<u32>, Vec<u32>) {
    let mut off = vec![0u32; keys + 1];
    for &(k, _) in pairs {
        off[k as usize + 1] += 1;
    }
    for i in 0..keys {
        off[i + 1] += off[i];
    }
    let mut at = off.clone();
    let mut vals = vec![0u32; pairs.len()];
    for &(k, v) in pairs {
        vals[at[k as usize] as usize] = v;
        at[k as usize] += 1;
    }
    (off, vals)
}

// ----- texture ------------------------------------------------------------------------------------

fn texture_params(op: &'static str, d: &WgpuDevice, tex: &Tensor, uv: &Tensor) -> Result<Vec<u8>> {
    let (t, u) = (tex.shape(), uv.shape());
    let (c, th, tw) = (t[0], t[1], t[2]);
    let (v, hw) = (u[0], u[2] * u[3]);
    let n = v * hw;
    fits(d, op, "tex", c * th * tw)?;
    fits(d, op, "uv", 2 * n)?;
    fits(d, op, "the output", c * n)?;
    u32_of(op, "texel elements", c * th * tw)?;
    u32_of(op, "uv elements", 2 * n)?;
    u32_of(op, "output elements", c * n)?;
    Ok(params(&[
        u32_of(op, "pixels", n)?,
        u32_of(op, "pixels per view", hw)?,
        u32_of(op, "channels", c)?,
        u32_of(op, "texels along u", tw)?,
        u32_of(op, "texels along v", th)?,
    ]))
}

/// `texture`'s forward: `tex [C, Ht, Wt]` at `uv [V, 2, H, W]` into `[V, C, H, W]`.
pub(crate) fn texture_forward(
    d: &WgpuDevice,
    op: &'static str,
    tex: &Tensor,
    uv: &Tensor,
) -> Result<Tensor> {
    let p = texture_params(op, d, tex, uv)?;
    let u = uv.shape();
    let (c, n) = (tex.shape()[0], u[0] * u[2] * u[3]);
    let (tex32, uv32) = (f32_tensor(tex)?, f32_tensor(uv)?);
    let out = d.zeroed_buffer(op, (c * n).max(1) * 4)?;
    let flags = d.zeroed_buffer(op, 8)?;
    run(
        d,
        &TEX_CAS,
        "mesh_texture_forward",
        &p,
        &[bind(d, 1, &tex32, op)?, bind(d, 2, &uv32, op)?],
        &[Binding(3, &out), Binding(4, &flags)],
        n,
    )?;
    defer_flags(d, flags, op, |i| format!("uv: element {i} is not finite"));
    d.tensor_from_buffer(out, DType::F32, &[u[0], c, u[2], u[3]])
        .to_dtype(tex.dtype())
}

/// `texture`'s backward: the gradients of `tex` and `uv` from the output's.
pub(crate) fn texture_backward(
    d: &WgpuDevice,
    op: &'static str,
    tex: &Tensor,
    uv: &Tensor,
    grad: &Tensor,
) -> Result<[Tensor; 2]> {
    let p = texture_params(op, d, tex, uv)?;
    let n = uv.numel() / 2;
    let (tex32, uv32, g32) = (f32_tensor(tex)?, f32_tensor(uv)?, f32_tensor(grad)?);
    let gtex = d.zeroed_buffer(op, tex.numel().max(1) * 4)?;
    let guv = d.zeroed_buffer(op, (2 * n).max(1) * 4)?;
    let family = if uses_float_atomics(d) {
        &TEX_F32
    } else {
        &TEX_CAS
    };
    run(
        d,
        family,
        "mesh_texture_backward",
        &p,
        &[
            bind(d, 1, &tex32, op)?,
            bind(d, 2, &uv32, op)?,
            bind(d, 5, &g32, op)?,
        ],
        &[Binding(6, &guv), Binding(43, &gtex)],
        n,
    )?;
    Ok([
        d.tensor_from_buffer(gtex, DType::F32, tex.shape())
            .to_dtype(tex.dtype())?,
        d.tensor_from_buffer(guv, DType::F32, uv.shape())
            .to_dtype(uv.dtype())?,
    ])
}

// ----- interpolate --------------------------------------------------------------------------------

/// `Cam` in mesh_interp.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Cam {
    rows: [[f32; 4]; 3],
    k: [f32; 4],
}

fn cam_of(c: &Camera) -> Cam {
    let r = c.r_cw.transpose(); // columns of the transpose = rows of r_cw
    let row = |i: usize| {
        let v = r.col(i);
        [v.x as f32, v.y as f32, v.z as f32, c.t_cw[i] as f32]
    };
    Cam {
        rows: [row(0), row(1), row(2)],
        k: [c.fx as f32, c.fy as f32, c.cx as f32, c.cy as f32],
    }
}

/// What `interpolate` uploads per call: faces, face id per pixel, cameras, and (backward only)
/// each vertex's (pixel, corner) list.
pub(crate) struct InterpData {
    faces: DeviceBuffer,
    tri: DeviceBuffer,
    cams: DeviceBuffer,
    lists: Cache<(DeviceBuffer, DeviceBuffer)>,
}

pub(crate) struct InterpCall<'a> {
    pub op: &'static str,
    pub faces: &'a [[u32; 3]],
    pub rast: &'a Rasterization,
    pub cameras: &'a [Camera],
    pub cache: &'a Cache<InterpData>,
}

impl InterpCall<'_> {
    fn data(&self, d: &WgpuDevice) -> Result<Arc<InterpData>> {
        self.cache.get_or(|| {
            let faces: Vec<u32> = self.faces.iter().flatten().copied().collect();
            let cams: Vec<Cam> = self.cameras.iter().map(cam_of).collect();
            Ok(InterpData {
                faces: upload(d, &faces)?,
                tri: upload(d, &self.rast.tri_id)?,
                cams: upload(d, &cams)?,
                lists: Cache::new(),
            })
        })
    }

    fn params(&self, d: &WgpuDevice, vertices: usize, channels: usize) -> Result<Vec<u8>> {
        let op = self.op;
        let r = self.rast;
        let n = r.len();
        fits(d, op, "attr", vertices * channels)?;
        fits(d, op, "positions", vertices * 3)?;
        fits(d, op, "the output", n * channels)?;
        fits(d, op, "the rasterization", n)?;
        fits(d, op, "faces", 3 * self.faces.len())?;
        fits(d, op, "the gradients", vertices * (channels + 3))?;
        u32_of(op, "pixel entries (4 per pixel)", 4 * n)?;
        u32_of(op, "output elements", n * channels)?;
        u32_of(op, "gradient elements", vertices * (channels + 3))?;
        u32_of(op, "face indices", 3 * self.faces.len())?;
        Ok(params(&[
            u32_of(op, "pixels", n)?,
            u32_of(op, "pixels per view", r.width * r.height)?,
            u32_of(op, "width", r.width)?,
            u32_of(op, "channels", channels)?,
            u32_of(op, "vertices", vertices)?,
        ]))
    }

    /// The forward: `attr [N, C]` at the barycentrics into `[V, C, H, W]`.
    pub(crate) fn forward(
        &self,
        d: &WgpuDevice,
        attr: &Tensor,
        positions: &Tensor,
    ) -> Result<Tensor> {
        let op = self.op;
        let (nv, c) = (attr.shape()[0], attr.shape()[1]);
        let p = self.params(d, nv, c)?;
        let data = self.data(d)?;
        let (a32, p32) = (f32_tensor(attr)?, f32_tensor(positions)?);
        let flags = d.zeroed_buffer(op, 8)?;
        run(
            d,
            &INTERP,
            "mesh_interp_check",
            &p,
            &[bind(d, 1, &p32, op)?],
            &[Binding(7, &flags)],
            nv,
        )?;
        defer_flags(d, flags, op, |i| {
            format!("positions: vertex {i} is not finite")
        });
        let r = self.rast;
        let out = d.zeroed_buffer(op, (r.len() * c).max(1) * 4)?;
        run(
            d,
            &INTERP,
            "mesh_interp_forward",
            &p,
            &[
                bind(d, 1, &p32, op)?,
                Binding(2, &data.faces),
                Binding(3, &data.tri),
                Binding(4, &data.cams),
                bind(d, 5, &a32, op)?,
            ],
            &[Binding(6, &out)],
            r.len(),
        )?;
        d.tensor_from_buffer(out, DType::F32, &[r.views, c, r.height, r.width])
            .to_dtype(attr.dtype())
    }

    /// The backward: the gradients of `attr` and `positions` from the output's.
    pub(crate) fn backward(
        &self,
        d: &WgpuDevice,
        attr: &Tensor,
        positions: &Tensor,
        grad: &Tensor,
    ) -> Result<[Tensor; 2]> {
        let op = self.op;
        let (nv, c) = (attr.shape()[0], attr.shape()[1]);
        let p = self.params(d, nv, c)?;
        let data = self.data(d)?;
        let lists = data.lists.get_or(|| {
            let mut pairs = Vec::with_capacity(3 * self.rast.len());
            for (pix, &t) in self.rast.tri_id.iter().enumerate() {
                if t >= 0 {
                    for (k, &vtx) in self.faces[t as usize].iter().enumerate() {
                        pairs.push((vtx, (4 * pix + k) as u32));
                    }
                }
            }
            u32_of(op, "(pixel, corner) pairs", pairs.len())?;
            fits(d, op, "the (pixel, corner) lists", pairs.len())?;
            let (off, list) = buckets(nv, &pairs);
            Ok((upload(d, &off)?, upload(d, &list)?))
        })?;
        let (a32, p32, g32) = (f32_tensor(attr)?, f32_tensor(positions)?, f32_tensor(grad)?);
        let grads = d.zeroed_buffer(op, (nv * (c + 3)).max(1) * 4)?;
        run(
            d,
            &INTERP,
            "mesh_interp_backward",
            &p,
            &[
                bind(d, 1, &p32, op)?,
                Binding(2, &data.faces),
                Binding(3, &data.tri),
                Binding(4, &data.cams),
                bind(d, 5, &a32, op)?,
                bind(d, 8, &g32, op)?,
                Binding(9, &lists.0),
                Binding(10, &lists.1),
            ],
            &[Binding(11, &grads)],
            nv,
        )?;
        let mut parts = d.tensors_in_buffer(
            grads,
            DType::F32,
            &[(0, vec![nv, c]), (nv * c, vec![nv, 3])],
        )?;
        let gp = parts
            .pop()
            .ok_or_else(|| Error::arg(op, "internal: parts"))?;
        let ga = parts
            .pop()
            .ok_or_else(|| Error::arg(op, "internal: parts"))?;
        Ok([ga.to_dtype(attr.dtype())?, gp.to_dtype(positions.dtype())?])
    }
}

// ----- antialias ----------------------------------------------------------------------------------

/// `AaItem` in mesh_antialias.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AaItem {
    idx: [u32; 4],
    w0: [f32; 4],
    w1: [f32; 4],
}

/// One blending pair as the host analysis found it.
pub(crate) struct AaPair {
    pub view: usize,
    pub q0: usize,
    pub q1: usize,
    pub alpha: f64,
    pub edge: [u32; 2],
    /// d alpha / d world position of the edge's two vertices (`None` where the crossing was
    /// clamped: no position gradient).
    pub jac: Option<[DVec3; 2]>,
}

/// What `antialias` uploads per call.
pub(crate) struct AaData {
    items: DeviceBuffer,
    targets: (DeviceBuffer, DeviceBuffer),
    ends: (DeviceBuffer, DeviceBuffer),
    vertices: (DeviceBuffer, DeviceBuffer),
}

pub(crate) struct AaCall<'a> {
    pub op: &'static str,
    /// Pixels per view.
    pub hw: usize,
    pub views: usize,
    pub vertices: usize,
    pub pairs: &'a dyn Fn() -> Vec<AaPair>,
    pub cache: &'a Cache<AaData>,
}

impl AaCall<'_> {
    fn data(&self, d: &WgpuDevice) -> Result<Arc<AaData>> {
        self.cache.get_or(|| {
            let op = self.op;
            let pairs = (self.pairs)();
            let n = self.views * self.hw;
            u32_of(op, "blending pairs (2 per vertex entry)", 2 * pairs.len())?;
            fits(d, op, "the blending pairs", 12 * pairs.len())?;
            fits(d, op, "the per-pixel offsets", n + 1)?;
            fits(d, op, "the per-pixel lists", 2 * pairs.len())?;
            let mut items = Vec::with_capacity(pairs.len());
            let (mut tgt, mut ends, mut vtx) = (vec![], vec![], vec![]);
            for (i, it) in pairs.iter().enumerate() {
                let i = i as u32;
                let target = if it.alpha > 0.0 { it.q0 } else { it.q1 };
                let base = it.view * self.hw;
                tgt.push(((base + target) as u32, i));
                ends.push(((base + it.q0) as u32, i));
                ends.push(((base + it.q1) as u32, i));
                let j = it.jac.unwrap_or([DVec3::ZERO; 2]);
                if it.jac.is_some() {
                    vtx.push((it.edge[0], 2 * i));
                    vtx.push((it.edge[1], 2 * i + 1));
                }
                items.push(AaItem {
                    idx: [it.view as u32, it.q0 as u32, it.q1 as u32, target as u32],
                    w0: [it.alpha as f32, j[0].x as f32, j[0].y as f32, j[0].z as f32],
                    w1: [j[1].x as f32, j[1].y as f32, j[1].z as f32, 0.0],
                });
            }
            let up = |(off, list): (Vec<u32>, Vec<u32>)| -> Result<(DeviceBuffer, DeviceBuffer)> {
                Ok((upload(d, &off)?, upload(d, &list)?))
            };
            Ok(AaData {
                items: upload(d, &items)?,
                targets: up(buckets(n, &tgt))?,
                ends: up(buckets(n, &ends))?,
                vertices: up(buckets(self.vertices, &vtx))?,
            })
        })
    }

    fn params(&self, d: &WgpuDevice, color: &Tensor) -> Result<Vec<u8>> {
        let op = self.op;
        fits(d, op, "color", color.numel())?;
        u32_of(op, "color elements", color.numel())?;
        Ok(params(&[
            u32_of(op, "pixels", self.views * self.hw)?,
            u32_of(op, "pixels per view", self.hw)?,
            u32_of(op, "channels", color.shape()[1])?,
            u32_of(op, "vertices", self.vertices)?,
        ]))
    }

    /// The forward: `color [V, C, H, W]` antialiased.
    pub(crate) fn forward(&self, d: &WgpuDevice, color: &Tensor) -> Result<Tensor> {
        let op = self.op;
        let p = self.params(d, color)?;
        let data = self.data(d)?;
        let c32 = f32_tensor(color)?;
        let out = d.zeroed_buffer(op, color.numel().max(1) * 4)?;
        run(
            d,
            &AA,
            "mesh_aa_forward",
            &p,
            &[
                Binding(1, &data.items),
                bind(d, 2, &c32, op)?,
                Binding(3, &data.targets.0),
                Binding(4, &data.targets.1),
            ],
            &[Binding(5, &out)],
            self.views * self.hw,
        )?;
        d.tensor_from_buffer(out, DType::F32, color.shape())
            .to_dtype(color.dtype())
    }

    /// The backward: the gradients of `color` and of the positions (`[N, 3]`, `dtype`).
    pub(crate) fn backward(
        &self,
        d: &WgpuDevice,
        color: &Tensor,
        grad: &Tensor,
        dtype: DType,
    ) -> Result<[Tensor; 2]> {
        let op = self.op;
        let p = self.params(d, color)?;
        let data = self.data(d)?;
        let (c32, g32) = (f32_tensor(color)?, f32_tensor(grad)?);
        let gc = d.zeroed_buffer(op, color.numel().max(1) * 4)?;
        run(
            d,
            &AA,
            "mesh_aa_backward_color",
            &p,
            &[
                Binding(1, &data.items),
                Binding(3, &data.ends.0),
                Binding(4, &data.ends.1),
                bind(d, 6, &g32, op)?,
            ],
            &[Binding(5, &gc)],
            self.views * self.hw,
        )?;
        let gp = d.zeroed_buffer(op, (3 * self.vertices).max(1) * 4)?;
        run(
            d,
            &AA,
            "mesh_aa_backward_vertex",
            &p,
            &[
                Binding(1, &data.items),
                bind(d, 2, &c32, op)?,
                bind(d, 6, &g32, op)?,
                Binding(7, &data.vertices.0),
                Binding(8, &data.vertices.1),
            ],
            &[Binding(9, &gp)],
            self.vertices,
        )?;
        Ok([
            d.tensor_from_buffer(gc, DType::F32, color.shape())
                .to_dtype(color.dtype())?,
            d.tensor_from_buffer(gp, DType::F32, &[self.vertices, 3])
                .to_dtype(dtype)?,
        ])
    }
}
