// The triangle rasterizer's `interpolate` op on wgpu (lgaa-mesh, crates/mesh/src/raster/gpu_ops.rs):
// the rules of crates/mesh/src/raster/interpolate.rs in f32. The rasterization (face id per pixel)
// is host data, uploaded with the faces and cameras; positions and attributes are device tensors.
//
// - `mesh_interp_check`: one invocation per vertex; a non-finite position raises the flag words
//   (flags[0] = max(2^32 − 1 − vertex): the lowest such vertex, whatever the order), reported by
//   the host at the next synchronisation (the CPU path reads the positions and errors at once).
// - `mesh_interp_forward`: one invocation per pixel: the barycentrics of the pixel's triangle
//   recomputed from the positions (e_k = r·(P_{k+1} × P_{k+2}), b_k = e_k/Σe), then Σ b_k·attr.
// - `mesh_interp_backward`: one invocation per vertex, which walks the host-built list of the
//   (pixel, corner) pairs the vertex appears in (in pixel order) and sums their contributions to
//   its attribute and position gradients itself. No two invocations write one cell and the order
//   of the sums is fixed: deterministic, no atomics. Each pixel's barycentrics are recomputed
//   once per corner (three times in all), cheaper than a buffer of per-pixel contributions.
//
// The f32 camera-space positions carry an error of ~1e-7 of the camera distance, so the
// barycentrics carry ~1e-7·(focal length in pixels)/(triangle size in pixels) (see `ip_bary`),
// divided by the cosine between the pixel's ray and the triangle's plane.
//
// Composition: common.wgsl + this file (see gpu_ops.rs).

struct MeshInterp {
    n: u32,        // pixels V·H·W
    hw: u32,       // pixels per view
    width: u32,    // W
    channels: u32, // C
    vertices: u32, // N
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// A camera: the rows of r_cw with t_cw in w, and (fx, fy, cx, cy).
struct Cam {
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    k: vec4<f32>,
}

@group(0) @binding(0) var<uniform> I: MeshInterp;
// Positions [N, 3], faces [F, 3], face id per pixel [V, H·W] (−1: background), cameras [V].
@group(0) @binding(1) var<storage, read> ip_pos: array<f32>;
@group(0) @binding(2) var<storage, read> ip_faces: array<u32>;
@group(0) @binding(3) var<storage, read> ip_tri: array<i32>;
@group(0) @binding(4) var<storage, read> ip_cams: array<Cam>;
// Attributes [N, C]; forward out [V, C, H·W]; the check's two flag words.
@group(0) @binding(5) var<storage, read> ip_attr: array<f32>;
@group(0) @binding(6) var<storage, read_write> ip_out: array<f32>;
@group(0) @binding(7) var<storage, read_write> ip_flags: array<atomic<u32>>;
// Backward: the output's gradient [V, C, H·W]; per vertex i, ip_entries[ip_offsets[i] ..
// ip_offsets[i + 1]] are its (pixel·4 + corner) pairs; out: the attributes' gradient [N, C], then
// the positions' [N, 3].
@group(0) @binding(8) var<storage, read> ip_grad: array<f32>;
@group(0) @binding(9) var<storage, read> ip_offsets: array<u32>;
@group(0) @binding(10) var<storage, read> ip_entries: array<u32>;
@group(0) @binding(11) var<storage, read_write> ip_grads: array<f32>;

fn ip_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn ip_world(i: u32) -> vec3<f32> {
    return vec3<f32>(ip_pos[3u * i], ip_pos[3u * i + 1u], ip_pos[3u * i + 2u]);
}

fn ip_rotate(cam: Cam, x: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(dot(cam.r0.xyz, x), dot(cam.r1.xyz, x), dot(cam.r2.xyz, x));
}

fn ip_face(t: u32) -> vec3<u32> {
    return vec3<u32>(ip_faces[3u * t], ip_faces[3u * t + 1u], ip_faces[3u * t + 2u]);
}

// p × r for a camera-space point p (z > 0) and a ray r (z = 1), as p × (r − p/p.z): the same
// vector, without the cancellation of two nearly parallel factors of the camera's scale.
fn ip_cross_ray(p: vec3<f32>, r: vec3<f32>) -> vec3<f32> {
    return cross(p, vec3<f32>(r.x - p.x / p.z, r.y - p.y / p.z, 0.0));
}

// One pixel's barycentrics recomputed from the camera-space vertices p0, p1, p2, with Σe (s) and
// the pixel's ray r; ok = false where Σe = 0 (the CPU skips such a pixel too).
struct PixelBary {
    b: vec3<f32>,
    s: f32,
    r: vec3<f32>,
    p0: vec3<f32>,
    p1: vec3<f32>,
    p2: vec3<f32>,
    ok: bool,
}

// The CPU's e_k = r·(P_{k+1} × P_{k+2}) rewritten with d_k = P_k − P_0 (rotated world differences,
// which f32 holds to its precision): Σe = r·(d_1 × d_2), e_1 = d_2·(P_0 × r), e_2 = −d_1·(P_0 × r).
// Evaluated directly, the cross products of camera-scale vectors would lose (distance / triangle
// size)² of f32's precision; this way only (distance / triangle size).
fn ip_bary(pix: u32, f: vec3<u32>) -> PixelBary {
    let v = pix / I.hw;
    let q = pix % I.hw;
    let cam = ip_cams[v];
    let x0 = ip_world(f.x);
    let p0 = ip_rotate(cam, x0) + vec3<f32>(cam.r0.w, cam.r1.w, cam.r2.w);
    let d1 = ip_rotate(cam, ip_world(f.y) - x0);
    let d2 = ip_rotate(cam, ip_world(f.z) - x0);
    let r = vec3<f32>(
        (f32(q % I.width) + 0.5 - cam.k.z) / cam.k.x,
        (f32(q / I.width) + 0.5 - cam.k.w) / cam.k.y,
        1.0,
    );
    let s = dot(r, cross(d1, d2));
    let m = ip_cross_ray(p0, r);
    var out: PixelBary;
    out.s = s;
    out.r = r;
    out.p0 = p0;
    out.p1 = p0 + d1;
    out.p2 = p0 + d2;
    out.ok = s != 0.0;
    if out.ok {
        let b1 = dot(d2, m) / s;
        let b2 = -dot(d1, m) / s;
        out.b = vec3<f32>(1.0 - b1 - b2, b1, b2);
    }
    return out;
}

@compute @workgroup_size(256)
fn mesh_interp_check(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= I.vertices {
        return;
    }
    if !ip_finite(ip_pos[3u * i]) || !ip_finite(ip_pos[3u * i + 1u]) || !ip_finite(ip_pos[3u * i + 2u]) {
        atomicMax(&ip_flags[0], 0xffffffffu - i);
    }
}

@compute @workgroup_size(256)
fn mesh_interp_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= I.n {
        return;
    }
    let t = ip_tri[i];
    if t < 0 {
        return; // the output is zeroed
    }
    let f = ip_face(u32(t));
    let pb = ip_bary(i, f);
    if !pb.ok {
        return;
    }
    let v = i / I.hw;
    let q = i % I.hw;
    let c = I.channels;
    for (var ch = 0u; ch < c; ch = ch + 1u) {
        ip_out[(v * c + ch) * I.hw + q] = pb.b.x * ip_attr[f.x * c + ch] + pb.b.y * ip_attr[f.y * c + ch]
            + pb.b.z * ip_attr[f.z * c + ch];
    }
}

@compute @workgroup_size(256)
fn mesh_interp_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= I.vertices {
        return;
    }
    let c = I.channels;
    var gpos = vec3<f32>(0.0);
    let end = ip_offsets[i + 1u];
    for (var j = ip_offsets[i]; j < end; j = j + 1u) {
        let entry = ip_entries[j];
        let pix = entry >> 2u;
        let k = entry & 3u;
        let f = ip_face(u32(ip_tri[pix]));
        let pb = ip_bary(pix, f);
        if !pb.ok {
            continue;
        }
        let v = pix / I.hw;
        let q = pix % I.hw;
        let bk = pb.b[k];
        // d loss / d b_j for the three corners, and the attribute gradient of this corner.
        var gb = vec3<f32>(0.0);
        for (var ch = 0u; ch < c; ch = ch + 1u) {
            let g = ip_grad[(v * c + ch) * I.hw + q];
            gb = gb + g * vec3<f32>(ip_attr[f.x * c + ch], ip_attr[f.y * c + ch], ip_attr[f.z * c + ch]);
            ip_grads[i * c + ch] = ip_grads[i * c + ch] + bk * g;
        }
        // b2 = 1 − b0 − b1; b0 = e0/S, b1 = e1/S, S = e0 + e1 + e2.
        let g0 = gb.x - gb.z;
        let g1 = gb.y - gb.z;
        let m = g0 * pb.b.x + g1 * pb.b.y;
        let ge = vec3<f32>((g0 - m) / pb.s, (g1 - m) / pb.s, -m / pb.s);
        // e_j = r·(P_{j+1} × P_{j+2}): corner k is in e_{k+2} = r·(P_k × P_{k+1}) and
        // e_{k+1} = r·(P_{k+2} × P_k).
        var p = array<vec3<f32>, 3>(pb.p0, pb.p1, pb.p2);
        let k1 = (k + 1u) % 3u;
        let k2 = (k + 2u) % 3u;
        let gc = ge[k2] * ip_cross_ray(p[k1], pb.r) - ge[k1] * ip_cross_ray(p[k2], pb.r);
        let cam = ip_cams[v];
        gpos = gpos + cam.r0.xyz * gc.x + cam.r1.xyz * gc.y + cam.r2.xyz * gc.z;
    }
    let base = I.vertices * c + 3u * i;
    ip_grads[base] = gpos.x;
    ip_grads[base + 1u] = gpos.y;
    ip_grads[base + 2u] = gpos.z;
}
