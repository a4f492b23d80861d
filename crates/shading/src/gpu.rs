//! The deferred-shading lookups on wgpu: the fused cube sampler ([`super::sample`]), the BRDF
//! lookup ([`super::lut`]) and the elementwise maps of [`super`] (sRGB transfer, the mip schedule)
//! for tensors on a wgpu device, with the kernels of `shaders/shading.wgsl`. The ops take this path
//! when their inputs are on wgpu; values and gradients stay on the device and nothing is read back.
//!
//! Differences from the CPU path, all by design:
//! - **f32** throughout (the CPU computes in f64): values agree to ~1e-6 relative; a face choice
//!   or `floor` within rounding of a texel or face boundary may go the other way (the sampled
//!   value is continuous there, its derivative is not).
//! - The texel gradients are scattered with atomics — `atomicAdd` on `atomic<f32>` where the
//!   adapter has `SHADER_FLOAT32_ATOMIC`, the rasterizer's compare-and-swap loop otherwise (or when
//!   [`set_grad_scatter`] asks for it) — so their last bits may change from run to run. They are
//!   only computed when a level is tracked (an environment being optimised).
//! - Bad input: a zero or non-finite direction, level coordinate, `n·v` or roughness gives NaN
//!   for that pixel instead of an error (checking would cost a device read per call; training
//!   stops on the non-finite loss and names the step).

use super::sample::{Dims, Mat3};
use lgaa_tensor::wgpu::{tensor_buffer, Binding, DeviceBuffer, Family, ScatterChoice, WgpuDevice};
use lgaa_tensor::{DType, Error, Result, Tensor};

/// Kernels with the compare-and-swap texel-gradient scatter (compiles on every adapter).
static CAS: Family = Family::new(
    "shading.wgsl+cas",
    concat!(
        include_str!("../../../shaders/gs2d_atomic_cas.wgsl"),
        include_str!("../../../shaders/shading.wgsl")
    ),
);

/// Kernels with the float-atomic texel-gradient scatter (needs `SHADER_FLOAT32_ATOMIC`).
static FLOAT: Family = Family::new(
    "shading.wgsl+f32",
    concat!(
        include_str!("../../../shaders/gs2d_atomic_f32.wgsl"),
        include_str!("../../../shaders/shading.wgsl")
    ),
);

/// The two compositions, for validation tests.
pub fn families() -> [(&'static str, String); 2] {
    [
        ("shading+cas", CAS.source()),
        ("shading+f32", FLOAT.source()),
    ]
}

/// Most cube levels one call samples (`MAX_LEVELS` in shading.wgsl).
pub const MAX_LEVELS: usize = 16;

pub use lgaa_tensor::wgpu::GradScatter;

static SCATTER: ScatterChoice = ScatterChoice::new();

/// Process-wide choice of the texel-gradient scatter (default [`GradScatter::Auto`]).
pub fn set_grad_scatter(mode: GradScatter) {
    SCATTER.set(mode);
}

/// Whether the next backward on `d` uses float atomics.
pub fn uses_float_atomics(d: &WgpuDevice) -> bool {
    SCATTER.uses_float_atomics(d)
}

/// `Shading` in shading.wgsl (52 words).
#[derive(Clone, Copy, Default)]
struct Params {
    n: u32,
    pixels: u32,
    channels: u32,
    levels: u32,
    mode: u32,
    rot: [[f32; 4]; 3],
    size: [u32; MAX_LEVELS],
    offset: [u32; MAX_LEVELS],
}

impl Params {
    fn bytes(&self) -> Vec<u8> {
        let mut w: Vec<u32> = vec![self.n, self.pixels, self.channels, self.levels, self.mode];
        w.resize(8, 0);
        w.extend(self.rot.iter().flatten().map(|x| x.to_bits()));
        w.extend(self.size);
        w.extend(self.offset);
        w.into_iter().flat_map(u32::to_le_bytes).collect()
    }
}

fn u32_of(op: &'static str, what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| {
        Error::arg(
            op,
            format!("{what} = {v} exceeds what the wgpu kernels address (2^32 − 1)"),
        )
    })
}

/// `t` as f32, contiguous and at offset 0 of its own buffer.
fn f32_tensor(t: &Tensor) -> Result<Tensor> {
    let t = t.to_dtype(DType::F32)?.contiguous()?;
    if t.layout().offset() != 0 {
        return Tensor::cat(&[&t], 0); // a copy of its own
    }
    Ok(t)
}

/// The buffer of a tensor made by [`f32_tensor`].
fn raw<'a>(d: &WgpuDevice, t: &'a Tensor, op: &'static str) -> Result<&'a wgpu::Buffer> {
    let (buf, off) = tensor_buffer(d, t, op)?;
    if off != 0 {
        return Err(Error::arg(op, "internal: a bound tensor has an offset"));
    }
    Ok(buf)
}

fn elementwise(
    d: &WgpuDevice,
    family: &Family,
    entry: &'static str,
    p: &Params,
    reads: &[Binding<'_>],
    writes: &[Binding<'_>],
) -> Result<()> {
    let groups = d.grid_for((p.n as usize).div_ceil(256))?;
    d.dispatch_family(family, entry, &p.bytes(), reads, writes, groups)
}

fn check_device(op: &'static str, d: &WgpuDevice, inputs: &[&Tensor]) -> Result<()> {
    let dev = lgaa_tensor::Device::Wgpu(d.clone());
    if let Some((i, t)) = inputs
        .iter()
        .enumerate()
        .find(|(_, t)| !t.device().same(&dev))
    {
        return Err(Error::arg(
            op,
            format!(
                "input {i} is on {} but input 0 is on {dev}: move every input to one device",
                t.device()
            ),
        ));
    }
    Ok(())
}

fn cube_params(dm: &Dims, rot: &Mat3) -> Result<Params> {
    const OP: &str = "cube_sample";
    let m = dm.sizes.len();
    if m > MAX_LEVELS {
        return Err(Error::arg(
            OP,
            format!("{m} cube levels: the wgpu sampler takes at most {MAX_LEVELS}"),
        ));
    }
    let mut p = Params {
        n: u32_of(OP, "pixels", dm.batch * dm.pixels)?,
        pixels: u32_of(OP, "pixels per image", dm.pixels)?,
        channels: u32_of(OP, "channels", dm.channels)?,
        levels: m as u32,
        ..Params::default()
    };
    u32_of(
        OP,
        "output elements",
        dm.batch * dm.pixels * dm.channels.max(4),
    )?;
    for (i, row) in rot.iter().enumerate() {
        p.rot[i] = [row[0] as f32, row[1] as f32, row[2] as f32, 0.0];
    }
    let mut off = 0usize;
    for (l, &s) in dm.sizes.iter().enumerate() {
        p.size[l] = u32_of(OP, "level size", s)?;
        p.offset[l] = u32_of(OP, "texel offset", off)?;
        off += 6 * s * s * dm.channels;
    }
    u32_of(OP, "texel elements", off)?;
    Ok(p)
}

/// The levels (inputs `first..`) flattened into one f32 buffer, in order.
fn concat_levels(levels: &[&Tensor]) -> Result<Tensor> {
    let flat: Vec<Tensor> = levels
        .iter()
        .map(|t| t.to_dtype(DType::F32)?.contiguous()?.reshape(&[t.numel()]))
        .collect::<Result<_>>()?;
    if flat.len() == 1 {
        return f32_tensor(&flat[0]);
    }
    Tensor::cat(&flat.iter().collect::<Vec<_>>(), 0)
}

/// The sampler's forward: inputs `dirs`, (`lod` when `M > 1`), the `M` levels; output `[B, C, …]`.
pub(crate) fn cube_forward(
    d: &WgpuDevice,
    inputs: &[&Tensor],
    dm: &Dims,
    rot: &Mat3,
) -> Result<Tensor> {
    const OP: &str = "cube_sample";
    check_device(OP, d, inputs)?;
    let m = dm.sizes.len();
    let p = cube_params(dm, rot)?;
    let dirs = f32_tensor(inputs[0])?;
    let lod = if m > 1 {
        f32_tensor(inputs[1])?
    } else {
        dirs.clone()
    };
    let tex = concat_levels(&inputs[inputs.len() - m..])?;
    let n_out = dm.batch * dm.channels * dm.pixels;
    let out = d.zeroed_buffer(OP, n_out.max(1) * 4)?;
    elementwise(
        d,
        &CAS,
        "cube_forward",
        &p,
        &[
            Binding(1, raw(d, &dirs, OP)?),
            Binding(2, raw(d, &lod, OP)?),
            Binding(3, raw(d, &tex, OP)?),
        ],
        &[Binding(4, &out)],
    )?;
    let mut shape = inputs[0].shape().to_vec();
    shape[1] = dm.channels;
    d.tensor_from_buffer(out, DType::F32, &shape)
        .to_dtype(inputs[0].dtype())
}

/// The sampler's backward: gradients of the directions, the level coordinate (when `M > 1`) and,
/// with `texel_grads`, the levels (else `None` for them).
pub(crate) fn cube_backward(
    d: &WgpuDevice,
    inputs: &[Tensor],
    grad: &Tensor,
    dm: &Dims,
    rot: &Mat3,
    texel_grads: bool,
) -> Result<Vec<Option<Tensor>>> {
    const OP: &str = "cube_sample";
    let refs: Vec<&Tensor> = inputs.iter().chain([grad]).collect();
    check_device(OP, d, &refs)?;
    let m = dm.sizes.len();
    let mut p = cube_params(dm, rot)?;
    p.mode = u32::from(texel_grads);
    let dirs = f32_tensor(&inputs[0])?;
    let lod = if m > 1 {
        f32_tensor(&inputs[1])?
    } else {
        dirs.clone()
    };
    let level_refs: Vec<&Tensor> = inputs[inputs.len() - m..].iter().collect();
    let tex = concat_levels(&level_refs)?;
    let g = f32_tensor(grad)?;
    let np = dm.batch * dm.pixels;
    let per_pixel = d.zeroed_buffer(OP, (4 * np).max(1) * 4)?;
    let texel_words: usize = dm.sizes.iter().map(|s| 6 * s * s * dm.channels).sum();
    let tex_grad = d.zeroed_buffer(OP, if texel_grads { texel_words.max(1) } else { 1 } * 4)?;
    let family = if uses_float_atomics(d) { &FLOAT } else { &CAS };
    elementwise(
        d,
        family,
        "cube_backward",
        &p,
        &[
            Binding(1, raw(d, &dirs, OP)?),
            Binding(2, raw(d, &lod, OP)?),
            Binding(3, raw(d, &tex, OP)?),
            Binding(5, raw(d, &g, OP)?),
        ],
        &[Binding(6, &per_pixel), Binding(43, &tex_grad)],
    )?;
    let dt = inputs[0].dtype();
    let mut lod_shape = inputs[0].shape().to_vec();
    lod_shape[1] = 1;
    let parts = d.tensors_in_buffer(
        per_pixel,
        DType::F32,
        &[(0, inputs[0].shape().to_vec()), (3 * np, lod_shape)],
    )?;
    let mut res = vec![Some(parts[0].to_dtype(dt)?)];
    if m > 1 {
        res.push(Some(parts[1].to_dtype(dt)?));
    }
    if texel_grads {
        let mut off = 0;
        let shapes: Vec<(usize, Vec<usize>)> = level_refs
            .iter()
            .map(|t| {
                let part = (off, t.shape().to_vec());
                off += t.numel();
                part
            })
            .collect();
        for (t, x) in d
            .tensors_in_buffer(tex_grad, DType::F32, &shapes)?
            .into_iter()
            .zip(&level_refs)
        {
            res.push(Some(t.to_dtype(x.dtype())?));
        }
    } else {
        res.extend(std::iter::repeat_n(None, m));
    }
    Ok(res)
}

/// The table `[256, 256, 2]` as f32 on `d` (see [`super::BrdfLut::table_on`]).
pub(crate) fn lut_forward(
    d: &WgpuDevice,
    table: &Tensor,
    nv: &Tensor,
    r: &Tensor,
    pixels: usize,
) -> Result<Tensor> {
    const OP: &str = "brdf_lut";
    check_device(OP, d, &[nv, r, table])?;
    let n = nv.numel();
    let p = Params {
        n: u32_of(OP, "pixels", n)?,
        pixels: u32_of(OP, "pixels per image", pixels)?,
        ..Params::default()
    };
    u32_of(OP, "output elements", 2 * n)?;
    let (nv32, r32) = (f32_tensor(nv)?, f32_tensor(r)?);
    let out = d.zeroed_buffer(OP, (2 * n).max(1) * 4)?;
    elementwise(
        d,
        &CAS,
        "lut_forward",
        &p,
        &[
            Binding(7, raw(d, table, OP)?),
            Binding(8, raw(d, &nv32, OP)?),
            Binding(9, raw(d, &r32, OP)?),
        ],
        &[Binding(10, &out)],
    )?;
    let mut shape = nv.shape().to_vec();
    shape[1] = 2;
    d.tensor_from_buffer(out, DType::F32, &shape)
        .to_dtype(nv.dtype())
}

/// Gradients of `n·v` and roughness from the gradient of `(A, B)`.
pub(crate) fn lut_backward(
    d: &WgpuDevice,
    table: &Tensor,
    nv: &Tensor,
    r: &Tensor,
    grad: &Tensor,
    pixels: usize,
) -> Result<[Tensor; 2]> {
    const OP: &str = "brdf_lut";
    check_device(OP, d, &[nv, r, grad, table])?;
    let n = nv.numel();
    let p = Params {
        n: u32_of(OP, "pixels", n)?,
        pixels: u32_of(OP, "pixels per image", pixels)?,
        ..Params::default()
    };
    let (nv32, r32, g32) = (f32_tensor(nv)?, f32_tensor(r)?, f32_tensor(grad)?);
    let out: DeviceBuffer = d.zeroed_buffer(OP, (2 * n).max(1) * 4)?;
    elementwise(
        d,
        &CAS,
        "lut_backward",
        &p,
        &[
            Binding(7, raw(d, table, OP)?),
            Binding(8, raw(d, &nv32, OP)?),
            Binding(9, raw(d, &r32, OP)?),
            Binding(11, raw(d, &g32, OP)?),
        ],
        &[Binding(12, &out)],
    )?;
    let shape = nv.shape().to_vec();
    let mut parts = d.tensors_in_buffer(out, DType::F32, &[(0, shape.clone()), (n, shape)])?;
    let gr = parts
        .pop()
        .ok_or_else(|| Error::arg(OP, "internal: parts"))?;
    let gnv = parts
        .pop()
        .ok_or_else(|| Error::arg(OP, "internal: parts"))?;
    Ok([gnv.to_dtype(nv.dtype())?, gr.to_dtype(r.dtype())?])
}

/// The elementwise maps of `pointwise` in shading.wgsl.
#[derive(Clone, Copy)]
pub(crate) enum Pointwise {
    SrgbEncode = 0,
    SrgbDecode = 1,
    /// The roughness → mip-level schedule for `levels` specular levels.
    MipLevel = 2,
}

/// `(f(x), f'(x))` elementwise, each shaped as `x`.
pub(crate) fn pointwise(
    d: &WgpuDevice,
    map: Pointwise,
    levels: usize,
    x: &Tensor,
    op: &'static str,
) -> Result<(Tensor, Tensor)> {
    let n = x.numel();
    let p = Params {
        n: u32_of(op, "elements", n)?,
        levels: u32_of(op, "levels", levels)?,
        mode: map as u32,
        ..Params::default()
    };
    u32_of(op, "output elements", 2 * n)?;
    let x32 = f32_tensor(x)?;
    let out = d.zeroed_buffer(op, (2 * n).max(1) * 4)?;
    elementwise(
        d,
        &CAS,
        "pointwise",
        &p,
        &[Binding(13, raw(d, &x32, op)?)],
        &[Binding(14, &out)],
    )?;
    let shape = x.shape().to_vec();
    let mut parts = d.tensors_in_buffer(out, DType::F32, &[(0, shape.clone()), (n, shape)])?;
    let dy = parts
        .pop()
        .ok_or_else(|| Error::arg(op, "internal: parts"))?;
    let y = parts
        .pop()
        .ok_or_else(|| Error::arg(op, "internal: parts"))?;
    Ok((y.to_dtype(x.dtype())?, dy.to_dtype(x.dtype())?))
}
