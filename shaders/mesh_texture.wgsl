// The triangle rasterizer's `texture` op on wgpu (lgaa-mesh, crates/mesh/src/raster/gpu_ops.rs):
// the bilinear clamp-to-edge lookup of crates/mesh/src/raster/texture.rs in f32, one invocation
// per pixel (all channels).
//
// - `mesh_texture_forward`: the lookup. A non-finite uv element (an error on the CPU, which reads
//   uv anyway) raises the flag words: flags[0] = max(2^32 − 1 − element), so the host reports the
//   lowest such element at the next synchronisation whatever order invocations run in.
// - `mesh_texture_backward`: the uv gradient per pixel (summed over channels in channel order,
//   deterministic), and the texel gradients scattered with `grad_add` (binding 43, defined by
//   gs2d_atomic_f32.wgsl or gs2d_atomic_cas.wgsl): several pixels reach one texel, and the order
//   of their additions is the order the adapter runs them in, so the texel gradients may change
//   in their last bits from run to run.
//
// Every index is clamped into its buffer, so any uv (NaN included) stays memory-safe.
//
// Composition: common.wgsl + one gs2d_atomic_*.wgsl + this file (see gpu_ops.rs).

struct MeshTexture {
    n: u32,        // pixels V·H·W
    hw: u32,       // pixels per view
    channels: u32, // C
    tw: u32,       // texels along u (width)
    th: u32,       // texels along v (height)
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> T: MeshTexture;
// Texels [C, Th, Tw], uv [V, 2, H·W].
@group(0) @binding(1) var<storage, read> tex_texels: array<f32>;
@group(0) @binding(2) var<storage, read> tex_uv: array<f32>;
// Forward: the values [V, C, H·W] and the two flag words.
@group(0) @binding(3) var<storage, read_write> tex_out: array<f32>;
@group(0) @binding(4) var<storage, read_write> tex_flags: array<atomic<u32>>;
// Backward: the values' gradient [V, C, H·W] in, uv's [V, 2, H·W] out (texels': binding 43).
@group(0) @binding(5) var<storage, read> tex_grad: array<f32>;
@group(0) @binding(6) var<storage, read_write> tex_grad_uv: array<f32>;

struct Taps {
    i0: u32,
    i1: u32,
    f: f32, // weight of i1
}

fn tex_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// Texel k of n is centred at (k + 0.5)/n; the two taps around t, clamped to the edge.
fn tex_taps(t: f32, n: u32) -> Taps {
    let s = t * f32(n) - 0.5;
    let f0 = floor(s);
    // Clamp in float first, so a huge coordinate cannot overflow the integer conversion.
    let i0 = i32(clamp(f0, -1.0, f32(n)));
    let hi = i32(n) - 1;
    return Taps(u32(clamp(i0, 0, hi)), u32(clamp(i0 + 1, 0, hi)), s - f0);
}

@compute @workgroup_size(256)
fn mesh_texture_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= T.n {
        return;
    }
    let v = i / T.hw;
    let p = i % T.hw;
    let iu = 2u * v * T.hw + p;
    let iv = iu + T.hw;
    let u = tex_uv[iu];
    let w = tex_uv[iv];
    if !tex_finite(u) {
        atomicMax(&tex_flags[0], 0xffffffffu - iu);
    }
    if !tex_finite(w) {
        atomicMax(&tex_flags[0], 0xffffffffu - iv);
    }
    let x = tex_taps(u, T.tw);
    let y = tex_taps(w, T.th);
    let plane = T.th * T.tw;
    for (var c = 0u; c < T.channels; c = c + 1u) {
        let b = c * plane;
        let t00 = tex_texels[b + y.i0 * T.tw + x.i0];
        let t01 = tex_texels[b + y.i0 * T.tw + x.i1];
        let t10 = tex_texels[b + y.i1 * T.tw + x.i0];
        let t11 = tex_texels[b + y.i1 * T.tw + x.i1];
        tex_out[(v * T.channels + c) * T.hw + p] = (1.0 - y.f) * ((1.0 - x.f) * t00 + x.f * t01)
            + y.f * ((1.0 - x.f) * t10 + x.f * t11);
    }
}

@compute @workgroup_size(256)
fn mesh_texture_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= T.n {
        return;
    }
    let v = i / T.hw;
    let p = i % T.hw;
    let iu = 2u * v * T.hw + p;
    let iv = iu + T.hw;
    let x = tex_taps(tex_uv[iu], T.tw);
    let y = tex_taps(tex_uv[iv], T.th);
    let plane = T.th * T.tw;
    var gu = 0.0;
    var gv = 0.0;
    for (var c = 0u; c < T.channels; c = c + 1u) {
        let g = tex_grad[(v * T.channels + c) * T.hw + p];
        if g == 0.0 {
            continue;
        }
        let b = c * plane;
        let k00 = b + y.i0 * T.tw + x.i0;
        let k01 = b + y.i0 * T.tw + x.i1;
        let k10 = b + y.i1 * T.tw + x.i0;
        let k11 = b + y.i1 * T.tw + x.i1;
        grad_add(k00, g * (1.0 - y.f) * (1.0 - x.f));
        grad_add(k01, g * (1.0 - y.f) * x.f);
        grad_add(k10, g * y.f * (1.0 - x.f));
        grad_add(k11, g * y.f * x.f);
        let t00 = tex_texels[k00];
        let t01 = tex_texels[k01];
        let t10 = tex_texels[k10];
        let t11 = tex_texels[k11];
        gu = gu + g * f32(T.tw) * ((1.0 - y.f) * (t01 - t00) + y.f * (t11 - t10));
        gv = gv + g * f32(T.th) * ((1.0 - x.f) * (t10 - t00) + x.f * (t11 - t01));
    }
    tex_grad_uv[iu] = gu;
    tex_grad_uv[iv] = gv;
}
