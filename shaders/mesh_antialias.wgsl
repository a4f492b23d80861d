// The triangle rasterizer's `antialias` op on wgpu (lgaa-mesh, crates/mesh/src/raster/gpu_ops.rs):
// the blending of crates/mesh/src/raster/antialias.rs in f32 for colours on the device.
//
// Which pixel pairs blend depends only on the rasterization and the positions' value, both read
// on the host (the CPU op does the same analysis): the host uploads the blending pairs ("items",
// in the CPU's order) with their weight a and, in f64 rounded to f32, the derivatives of a with
// respect to the world positions of the chosen edge's two vertices (0 where the crossing was
// clamped), plus three lists built in item order:
// - per pixel, the items whose target it is (forward),
// - per pixel, the items it is one end of (colour gradients),
// - per vertex, the (item, edge end) pairs it takes part in (position gradients).
// Every kernel gathers over its list in that order and owns what it writes: deterministic, no
// atomics, and the sums run in the CPU's order (in f32 instead of f64).
//
// Composition: common.wgsl + this file (see gpu_ops.rs).

struct MeshAa {
    n: u32,        // pixels V·H·W
    hw: u32,       // pixels per view
    channels: u32, // C
    vertices: u32, // N
}

// view, q0, q1, target (in-view pixel indices); (a, d a/d x_0); (d a/d x_1, unused).
struct AaItem {
    idx: vec4<u32>,
    w0: vec4<f32>,
    w1: vec4<f32>,
}

@group(0) @binding(0) var<uniform> A: MeshAa;
@group(0) @binding(1) var<storage, read> aa_items: array<AaItem>;
// Colours [V, C, H·W].
@group(0) @binding(2) var<storage, read> aa_color: array<f32>;
// Per pixel (view·H·W + pixel) p: aa_list[aa_offsets[p] .. aa_offsets[p + 1]] are item indices
// (forward: the items targeting p; colour backward: the items with p as an end).
@group(0) @binding(3) var<storage, read> aa_offsets: array<u32>;
@group(0) @binding(4) var<storage, read> aa_list: array<u32>;
// Forward out [V, C, H·W]; colour backward out [V, C, H·W].
@group(0) @binding(5) var<storage, read_write> aa_out: array<f32>;
// The output's gradient [V, C, H·W].
@group(0) @binding(6) var<storage, read> aa_grad: array<f32>;
// Per vertex i: aa_vlist[aa_voffsets[i] .. aa_voffsets[i + 1]] are (item·2 + edge end) pairs; out:
// the positions' gradient [N, 3].
@group(0) @binding(7) var<storage, read> aa_voffsets: array<u32>;
@group(0) @binding(8) var<storage, read> aa_vlist: array<u32>;
@group(0) @binding(9) var<storage, read_write> aa_grad_pos: array<f32>;

@compute @workgroup_size(256)
fn mesh_aa_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= A.n {
        return;
    }
    let v = i / A.hw;
    let q = i % A.hw;
    let lo = aa_offsets[i];
    let hi = aa_offsets[i + 1u];
    for (var ch = 0u; ch < A.channels; ch = ch + 1u) {
        let plane = (v * A.channels + ch) * A.hw;
        var o = aa_color[plane + q];
        for (var j = lo; j < hi; j = j + 1u) {
            let it = aa_items[aa_list[j]];
            o = o + it.w0.x * (aa_color[plane + it.idx.z] - aa_color[plane + it.idx.y]);
        }
        aa_out[plane + q] = o;
    }
}

@compute @workgroup_size(256)
fn mesh_aa_backward_color(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= A.n {
        return;
    }
    let v = i / A.hw;
    let q = i % A.hw;
    let lo = aa_offsets[i];
    let hi = aa_offsets[i + 1u];
    for (var ch = 0u; ch < A.channels; ch = ch + 1u) {
        let plane = (v * A.channels + ch) * A.hw;
        var g = aa_grad[plane + q];
        for (var j = lo; j < hi; j = j + 1u) {
            let it = aa_items[aa_list[j]];
            let gy = it.w0.x * aa_grad[plane + it.idx.w];
            // out[target] += a·(c[q1] − c[q0]).
            if it.idx.y == q {
                g = g - gy;
            } else {
                g = g + gy;
            }
        }
        aa_out[plane + q] = g;
    }
}

@compute @workgroup_size(256)
fn mesh_aa_backward_vertex(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= A.vertices {
        return;
    }
    var gp = vec3<f32>(0.0);
    let end = aa_voffsets[i + 1u];
    for (var j = aa_voffsets[i]; j < end; j = j + 1u) {
        let e = aa_vlist[j];
        let it = aa_items[e >> 1u];
        let v = it.idx.x;
        var dd = 0.0;
        for (var ch = 0u; ch < A.channels; ch = ch + 1u) {
            let plane = (v * A.channels + ch) * A.hw;
            dd = dd + aa_grad[plane + it.idx.w] * (aa_color[plane + it.idx.z] - aa_color[plane + it.idx.y]);
        }
        if (e & 1u) == 0u {
            gp = gp + dd * it.w0.yzw;
        } else {
            gp = gp + dd * it.w1.xyz;
        }
    }
    aa_grad_pos[3u * i] = gp.x;
    aa_grad_pos[3u * i + 1u] = gp.y;
    aa_grad_pos[3u * i + 2u] = gp.z;
}
