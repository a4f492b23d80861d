//! Memory-efficient attention forward (shaders/attention.wgsl): tiled online softmax, the
//! device version of `crate::ops::attention::sdpa_fwd` (which validates the shapes). Half inputs
//! compute in f32; the log-sum-exp is f32.

use super::{f32_compute, storage, tensor, u32_of};
use crate::wgpu::device::Bind;
use crate::wgpu::shaders::ATTENTION;
use crate::wgpu::WgpuDevice;
use crate::{DType, Error, Result, Tensor};

/// Query rows per workgroup (`BQ` in attention.wgsl).
const BQ: usize = 16;
/// Largest value head dim: 16 invocations per row × 16 register columns each.
const MAX_DV: usize = 256;

/// `Attention` in attention.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct AttentionParams {
    b: u32,
    h: u32,
    lq: u32,
    lk: u32,
    d: u32,
    dv: u32,
    causal: u32,
    c2: f32,
    q_offset: u32,
    k_offset: u32,
    v_offset: u32,
    _pad: u32,
    q_strides: [u32; 4],
    k_strides: [u32; 4],
    v_strides: [u32; 4],
}

fn strides(op: &'static str, t: &Tensor) -> Result<([u32; 4], u32)> {
    u32_of(op, "storage extent", t.layout().storage_extent())?;
    let s = t.layout().strides();
    Ok((
        [s[0] as u32, s[1] as u32, s[2] as u32, s[3] as u32],
        t.layout().offset() as u32,
    ))
}

/// `(out [B, H, Lq, Dv], lse [B, H, Lq])` of `softmax(q·kᵀ·scale [+ causal mask])·v` for q
/// `[B, H, Lq, D]`, k `[B, H, Lk, D]`, v `[B, H, Lk, Dv]` (any strides).
pub fn sdpa_fwd(
    d: &WgpuDevice,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: bool,
) -> Result<(Tensor, Tensor)> {
    let op = "sdpa";
    for t in [q, k, v] {
        storage(d, t, op)?;
    }
    let (qc, dt) = f32_compute(op, q)?;
    let (kc, _) = f32_compute(op, k)?;
    let (vc, _) = f32_compute(op, v)?;
    let (b, h, lq, dh) = (q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]);
    let (lk, dv) = (k.shape()[2], v.shape()[3]);
    if dv > MAX_DV {
        return Err(Error::shape(
            op,
            format!(
                "value head dim {dv} of v {:?}: the wgpu kernel supports up to {MAX_DV}",
                v.shape()
            ),
        ));
    }
    let out = d.alloc(b * h * lq * dv * 4)?;
    let lse = d.alloc(b * h * lq * 4)?;
    let groups = b * h * lq.div_ceil(BQ);
    if groups > 0 {
        let (q_strides, q_offset) = strides(op, &qc)?;
        let (k_strides, k_offset) = strides(op, &kc)?;
        let (v_strides, v_offset) = strides(op, &vc)?;
        u32_of(op, "output size", b * h * lq * dv)?;
        let p = AttentionParams {
            b: b as u32,
            h: h as u32,
            lq: lq as u32,
            lk: u32_of(op, "keys", lk)?,
            d: u32_of(op, "head dim", dh)?,
            dv: dv as u32,
            causal: causal as u32,
            c2: (scale * std::f64::consts::LOG2_E) as f32,
            q_offset,
            k_offset,
            v_offset,
            _pad: 0,
            q_strides,
            k_strides,
            v_strides,
        };
        d.dispatch(
            &ATTENTION,
            "sdpa_forward",
            bytemuck::bytes_of(&p),
            &[
                Bind(1, storage(d, &qc, op)?.buffer()),
                Bind(2, storage(d, &kc, op)?.buffer()),
                Bind(3, storage(d, &vc, op)?.buffer()),
            ],
            &[Bind(4, &out), Bind(5, &lse)],
            d.grid(groups)?,
        )?;
    }
    Ok((
        tensor(d, out, DType::F32, &[b, h, lq, dv]).to_dtype(dt)?,
        tensor(d, lse, DType::F32, &[b, h, lq]),
    ))
}
