// The deferred-shading lookups on wgpu (lgaa-losses, crates/losses/src/shading/gpu.rs): the rules
// of the CPU ops in f32, one invocation per pixel (or element).
//
// - `cube_forward` / `cube_backward`: trilinear seamless cube-map sampling (sample.rs; face and
//   seam conventions of cube.rs). The backward writes the direction and level-coordinate
//   gradients per pixel and, when asked (P.mode = 1), scatters the texel gradients with
//   `grad_add` (binding 43, defined by gs2d_atomic_f32.wgsl or gs2d_atomic_cas.wgsl).
// - `lut_forward` / `lut_backward`: the bilinear clamp-to-edge BRDF lookup (lut.rs).
// - `pointwise`: the elementwise maps of the shading with their derivative (mod.rs): the sRGB
//   transfer both ways and the roughness → mip-level schedule.
//
// Non-finite or zero directions and non-finite LUT coordinates (errors on the CPU, where the
// check is free) give NaN here: a check would cost a device read per call, and the training loop
// stops on a non-finite loss. Every index stays inside its buffer for any input.
//
// Composition: common.wgsl + one gs2d_atomic_*.wgsl + this file (see gpu.rs).

const MAX_LEVELS: u32 = 16u;
const LUT_N: u32 = 256u;

struct Shading {
    n: u32,         // pixels B·P (elements for `pointwise`)
    pixels: u32,    // P, pixels per image
    channels: u32,  // C, cube channels
    levels: u32,    // M, cube levels (`pointwise` mode 2: the specular levels of the schedule)
    mode: u32,      // `pointwise`: 0 sRGB encode, 1 sRGB decode, 2 mip level; `cube_backward`: 1 = texel gradients
    pad0: u32,
    pad1: u32,
    pad2: u32,
    rot: array<vec4<f32>, 3>,              // world → environment, rows
    size: array<vec4<u32>, 4>,             // face size S_l of level l
    offset: array<vec4<u32>, 4>,           // first element of level l in the concatenated texels
}

@group(0) @binding(0) var<uniform> P: Shading;

// Cube sampling: directions [B, 3, P], level coordinate [B, 1, P] (any buffer when M = 1), the
// levels [6, S_l, S_l, C] one after the other, values [B, C, P].
@group(0) @binding(1) var<storage, read> dirs: array<f32>;
@group(0) @binding(2) var<storage, read> lods: array<f32>;
@group(0) @binding(3) var<storage, read> texels: array<f32>;
@group(0) @binding(4) var<storage, read_write> cube_out: array<f32>;
// Backward: the values' gradient [B, C, P]; out: the directions' [B, 3, P], then the level
// coordinate's [B, P].
@group(0) @binding(5) var<storage, read> grad_cube: array<f32>;
@group(0) @binding(6) var<storage, read_write> grad_pixel: array<f32>;
// LUT: the table [256 (roughness), 256 (n·v), 2], n·v and roughness [B, 1, P]; (A, B) as [B, 2, P].
@group(0) @binding(7) var<storage, read> lut: array<f32>;
@group(0) @binding(8) var<storage, read> lut_nv: array<f32>;
@group(0) @binding(9) var<storage, read> lut_rough: array<f32>;
@group(0) @binding(10) var<storage, read_write> lut_out: array<f32>;
// LUT backward: the gradient of (A, B) [B, 2, P]; out: n·v's [B·P], then roughness' [B·P].
@group(0) @binding(11) var<storage, read> grad_lut: array<f32>;
@group(0) @binding(12) var<storage, read_write> grad_lut_in: array<f32>;
// Pointwise: x [n]; out: f(x) [n], then f'(x) [n].
@group(0) @binding(13) var<storage, read> pw_in: array<f32>;
@group(0) @binding(14) var<storage, read_write> pw_out: array<f32>;

fn rot_row(i: u32) -> vec3<f32> {
    return P.rot[i].xyz;
}

fn level_size(l: u32) -> u32 {
    return P.size[l / 4u][l % 4u];
}

fn level_offset(l: u32) -> u32 {
    return P.offset[l / 4u][l % 4u];
}

// ----- cube geometry (cube.rs) --------------------------------------------------------------------

// Face f = 2k + (negative): major axis k; sc = a·d[p]/|d[k]|, tc = b·d[q]/|d[k]| (the AXES table).
struct Axes {
    k: u32,
    sign: f32,
    p: u32,
    a: f32,
    q: u32,
    b: f32,
}

fn axes(f: u32) -> Axes {
    let k = f / 2u;
    let sign = select(1.0, -1.0, (f & 1u) == 1u);
    if k == 0u {
        return Axes(0u, sign, 2u, -sign, 1u, -1.0);
    }
    if k == 1u {
        return Axes(1u, sign, 0u, 1.0, 2u, sign);
    }
    return Axes(2u, sign, 0u, sign, 1u, -1.0);
}

fn face_dir(f: u32, sc: f32, tc: f32) -> vec3<f32> {
    let ax = axes(f);
    var d = vec3<f32>(0.0);
    d[ax.k] = ax.sign;
    d[ax.p] = ax.a * sc;
    d[ax.q] = ax.b * tc;
    return d;
}

struct FaceCoord {
    face: u32,
    sc: f32,
    tc: f32,
}

// The face of the largest absolute component (ties to x, then y, then z).
fn dir_to_face(d: vec3<f32>) -> FaceCoord {
    let m = abs(d);
    var k = 2u;
    if m.x >= m.y && m.x >= m.z {
        k = 0u;
    } else if m.y >= m.z {
        k = 1u;
    }
    let f = 2u * k + select(0u, 1u, d[k] < 0.0);
    let ax = axes(f);
    let ma = abs(d[k]);
    return FaceCoord(f, ax.a * d[ax.p] / ma, ax.b * d[ax.q] / ma);
}

fn texel_coord(i: i32, s: u32) -> f32 {
    return 2.0 * (f32(i) + 0.5) / f32(s) - 1.0;
}

// The neighbour-face texel of a texel one step past exactly one edge of face f.
fn across_edge(f: u32, row: i32, col: i32, s: u32) -> u32 {
    let g = dir_to_face(face_dir(f, texel_coord(col, s), texel_coord(row, s)));
    let hi = i32(s) - 1;
    let r = u32(clamp(i32(floor((g.tc + 1.0) * 0.5 * f32(s))), 0, hi));
    let c = u32(clamp(i32(floor((g.sc + 1.0) * 0.5 * f32(s))), 0, hi));
    return g.face * s * s + r * s + c;
}

// Up to three texels whose mean is texel (row, col) of face f (row, col may be one step outside).
struct Tap {
    i0: u32,
    i1: u32,
    i2: u32,
    n: u32,
}

fn seamless_texel(f: u32, row: i32, col: i32, s: u32) -> Tap {
    let hi = i32(s) - 1;
    let row_in = row >= 0 && row <= hi;
    let col_in = col >= 0 && col <= hi;
    if row_in && col_in {
        return Tap(f * s * s + u32(row) * s + u32(col), 0u, 0u, 1u);
    }
    if row_in || col_in {
        return Tap(across_edge(f, row, col, s), 0u, 0u, 1u);
    }
    let rc = clamp(row, 0, hi);
    let cc = clamp(col, 0, hi);
    return Tap(f * s * s + u32(rc) * s + u32(cc), across_edge(f, rc, col, s), across_edge(f, row, cc, s), 3u);
}

// One level's bilinear footprint: taps 00, 01, 10, 11 (row-major) and the fractions.
struct Footprint {
    t00: Tap,
    t01: Tap,
    t10: Tap,
    t11: Tap,
    fx: f32,
    fy: f32,
}

fn footprint(fc: FaceCoord, s: u32) -> Footprint {
    let fs = f32(s);
    let x = (fc.sc + 1.0) * 0.5 * fs - 0.5;
    let y = (fc.tc + 1.0) * 0.5 * fs - 0.5;
    // |sc|, |tc| ≤ 1 keeps x, y in [−½, S − ½]; the clamps guard rounding (and NaN, which the
    // caller has replaced already).
    let x0 = clamp(floor(x), -1.0, fs - 1.0);
    let y0 = clamp(floor(y), -1.0, fs - 1.0);
    let xi = i32(x0);
    let yi = i32(y0);
    return Footprint(
        seamless_texel(fc.face, yi, xi, s),
        seamless_texel(fc.face, yi, xi + 1, s),
        seamless_texel(fc.face, yi + 1, xi, s),
        seamless_texel(fc.face, yi + 1, xi + 1, s),
        clamp(x - x0, 0.0, 1.0),
        clamp(y - y0, 0.0, 1.0),
    );
}

fn tap_value(t: Tap, base: u32, c: u32) -> f32 {
    let ch = P.channels;
    if t.n == 1u {
        return texels[base + t.i0 * ch + c];
    }
    return (texels[base + t.i0 * ch + c] + texels[base + t.i1 * ch + c] + texels[base + t.i2 * ch + c]) / 3.0;
}

// Value and derivatives w.r.t. (sc, tc) of channel c at level l.
fn eval(fp: Footprint, l: u32, c: u32) -> vec3<f32> {
    let base = level_offset(l);
    let t00 = tap_value(fp.t00, base, c);
    let t01 = tap_value(fp.t01, base, c);
    let t10 = tap_value(fp.t10, base, c);
    let t11 = tap_value(fp.t11, base, c);
    let fx = fp.fx;
    let fy = fp.fy;
    let v = (1.0 - fx) * (1.0 - fy) * t00 + fx * (1.0 - fy) * t01 + (1.0 - fx) * fy * t10 + fx * fy * t11;
    let dx = (1.0 - fy) * (t01 - t00) + fy * (t11 - t10);
    let dy = (1.0 - fx) * (t10 - t00) + fx * (t11 - t01);
    let k = 0.5 * f32(level_size(l));
    return vec3<f32>(v, dx * k, dy * k);
}

// Lookup state of one pixel: env-frame direction, face coordinates, the two levels and their mix.
struct Lookup {
    d: vec3<f32>,
    fc: FaceCoord,
    l0: u32,
    l1: u32,
    f: f32,
    lod_inside: bool,
    valid: bool,
}

fn lookup(p: u32) -> Lookup {
    let np = P.pixels;
    let b = p / np;
    let k = p % np;
    let w = vec3<f32>(dirs[(b * 3u) * np + k], dirs[(b * 3u + 1u) * np + k], dirs[(b * 3u + 2u) * np + k]);
    let d = vec3<f32>(dot(rot_row(0u), w), dot(rot_row(1u), w), dot(rot_row(2u), w));
    let m = P.levels;
    var raw = 0.0;
    if m > 1u {
        raw = lods[p];
    }
    let finite = !(is_nan(w.x) || is_nan(w.y) || is_nan(w.z) || is_nan(raw))
        && max(max(abs(w.x), abs(w.y)), max(abs(w.z), abs(raw))) < inf_f32();
    let valid = finite && any(w != vec3<f32>(0.0));
    // An invalid pixel looks up +y at level 0 (its outputs are replaced by NaN).
    let fc = dir_to_face(select(vec3<f32>(0.0, 1.0, 0.0), d, valid));
    if m == 1u || !valid {
        return Lookup(d, fc, 0u, 0u, 0.0, false, valid);
    }
    let top = f32(m - 1u);
    let l = clamp(raw, 0.0, top);
    let l0 = min(u32(floor(l)), m - 2u);
    return Lookup(d, fc, l0, l0 + 1u, l - f32(l0), raw > 0.0 && raw < top, valid);
}

@compute @workgroup_size(256)
fn cube_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_id(gid, nwg);
    if p >= P.n {
        return;
    }
    let np = P.pixels;
    let ch = P.channels;
    let b = p / np;
    let k = p % np;
    let lk = lookup(p);
    let fp0 = footprint(lk.fc, level_size(lk.l0));
    let two = lk.l1 != lk.l0;
    let fp1 = footprint(lk.fc, level_size(lk.l1));
    for (var c = 0u; c < ch; c++) {
        var v = eval(fp0, lk.l0, c).x;
        if two {
            v = (1.0 - lk.f) * v + lk.f * eval(fp1, lk.l1, c).x;
        }
        cube_out[(b * ch + c) * np + k] = select(nan_f32(), v, lk.valid);
    }
}

// Adds `scale · ∂L/∂value` of pixel (b, k) to the texels of one tap of level l.
fn scatter_tap(t: Tap, base: u32, w: f32, b: u32, k: u32) {
    let np = P.pixels;
    let ch = P.channels;
    let wt = w / f32(t.n);
    for (var c = 0u; c < ch; c++) {
        let g = wt * grad_cube[(b * ch + c) * np + k];
        grad_add(base + t.i0 * ch + c, g);
        if t.n == 3u {
            grad_add(base + t.i1 * ch + c, g);
            grad_add(base + t.i2 * ch + c, g);
        }
    }
}

fn scatter_level(fp: Footprint, l: u32, wl: f32, b: u32, k: u32) {
    let base = level_offset(l);
    let fx = fp.fx;
    let fy = fp.fy;
    scatter_tap(fp.t00, base, wl * ((1.0 - fx) * (1.0 - fy)), b, k);
    scatter_tap(fp.t01, base, wl * (fx * (1.0 - fy)), b, k);
    scatter_tap(fp.t10, base, wl * ((1.0 - fx) * fy), b, k);
    scatter_tap(fp.t11, base, wl * (fx * fy), b, k);
}

@compute @workgroup_size(256)
fn cube_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_id(gid, nwg);
    if p >= P.n {
        return;
    }
    let np = P.pixels;
    let ch = P.channels;
    let b = p / np;
    let k = p % np;
    let lk = lookup(p);
    let two = lk.l1 != lk.l0;
    let fp0 = footprint(lk.fc, level_size(lk.l0));
    let fp1 = footprint(lk.fc, level_size(lk.l1));
    let w0 = 1.0 - lk.f;
    var g_sc = 0.0;
    var g_tc = 0.0;
    var g_lod = 0.0;
    for (var c = 0u; c < ch; c++) {
        let go = grad_cube[(b * ch + c) * np + k];
        let e0 = eval(fp0, lk.l0, c);
        g_sc += go * w0 * e0.y;
        g_tc += go * w0 * e0.z;
        if two {
            let e1 = eval(fp1, lk.l1, c);
            g_sc += go * lk.f * e1.y;
            g_tc += go * lk.f * e1.z;
            if lk.lod_inside {
                g_lod += go * (e1.x - e0.x);
            }
        }
    }
    // sc = a·d[p]/|d[k]|, tc = b·d[q]/|d[k]|.
    let ax = axes(lk.fc.face);
    let ma = abs(lk.d[ax.k]);
    var gd = vec3<f32>(0.0);
    gd[ax.p] += g_sc * ax.a / ma;
    gd[ax.q] += g_tc * ax.b / ma;
    gd[ax.k] += -(g_sc * lk.fc.sc + g_tc * lk.fc.tc) * ax.sign / ma;
    // Back to the world frame: Rᵀ·gd.
    let gw = rot_row(0u) * gd.x + rot_row(1u) * gd.y + rot_row(2u) * gd.z;
    for (var c = 0u; c < 3u; c++) {
        grad_pixel[(b * 3u + c) * np + k] = select(nan_f32(), gw[c], lk.valid);
    }
    grad_pixel[3u * P.n + p] = select(nan_f32(), g_lod, lk.valid);
    if P.mode == 1u && lk.valid {
        scatter_level(fp0, lk.l0, w0, b, k);
        if two {
            scatter_level(fp1, lk.l1, lk.f, b, k);
        }
    }
}

// ----- BRDF lookup table (lut.rs) -----------------------------------------------------------------

// Column (or row) coordinate of t: the lower texel, the fraction and ∂x/∂t (0 outside the
// texel-centre range, where the value is the clamped edge value).
fn lut_coord(t: f32) -> vec3<f32> {
    let n = f32(LUT_N);
    let x = t * n - 0.5;
    let inside = x > 0.0 && x < n - 1.0;
    let xc = clamp(x, 0.0, n - 1.0);
    let x0 = min(floor(xc), n - 2.0);
    return vec3<f32>(x0, xc - x0, select(0.0, n, inside));
}

fn lut_at(row: u32, col: u32, k: u32) -> f32 {
    return lut[(row * LUT_N + col) * 2u + k];
}

// For k = A (0), B (1): the bilinear value, ∂/∂(n·v), ∂/∂r.
fn lut_bilinear(nv: f32, r: f32, k: u32) -> vec3<f32> {
    let cx = lut_coord(nv);
    let cy = lut_coord(r);
    let c0 = u32(cx.x);
    let r0 = u32(cy.x);
    let fx = cx.y;
    let fy = cy.y;
    let t00 = lut_at(r0, c0, k);
    let t01 = lut_at(r0, c0 + 1u, k);
    let t10 = lut_at(r0 + 1u, c0, k);
    let t11 = lut_at(r0 + 1u, c0 + 1u, k);
    let v = (1.0 - fy) * ((1.0 - fx) * t00 + fx * t01) + fy * ((1.0 - fx) * t10 + fx * t11);
    let dnv = cx.z * ((1.0 - fy) * (t01 - t00) + fy * (t11 - t10));
    let dr = cy.z * ((1.0 - fx) * (t10 - t00) + fx * (t11 - t01));
    return vec3<f32>(v, dnv, dr);
}

fn lut_valid(nv: f32, r: f32) -> bool {
    return !(is_nan(nv) || is_nan(r)) && max(abs(nv), abs(r)) < inf_f32();
}

@compute @workgroup_size(256)
fn lut_forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_id(gid, nwg);
    if p >= P.n {
        return;
    }
    let np = P.pixels;
    let b = p / np;
    let k = p % np;
    let nv = lut_nv[p];
    let r = lut_rough[p];
    let ok = lut_valid(nv, r);
    let nv_s = select(0.5, nv, ok);
    let r_s = select(0.5, r, ok);
    for (var c = 0u; c < 2u; c++) {
        lut_out[(b * 2u + c) * np + k] = select(nan_f32(), lut_bilinear(nv_s, r_s, c).x, ok);
    }
}

@compute @workgroup_size(256)
fn lut_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = linear_id(gid, nwg);
    if p >= P.n {
        return;
    }
    let np = P.pixels;
    let b = p / np;
    let k = p % np;
    let nv = lut_nv[p];
    let r = lut_rough[p];
    let ok = lut_valid(nv, r);
    let da = lut_bilinear(select(0.5, nv, ok), select(0.5, r, ok), 0u);
    let db = lut_bilinear(select(0.5, nv, ok), select(0.5, r, ok), 1u);
    let ga = grad_lut[(b * 2u) * np + k];
    let gb = grad_lut[(b * 2u + 1u) * np + k];
    grad_lut_in[p] = select(nan_f32(), ga * da.y + gb * db.y, ok);
    grad_lut_in[P.n + p] = select(nan_f32(), ga * da.z + gb * db.z, ok);
}

// ----- pointwise maps (mod.rs) --------------------------------------------------------------------

// sRGB transfer on [0, 1] (clamped first; zero derivative outside, NaN ↦ 0).
fn srgb_encode_d(x: f32) -> vec2<f32> {
    if is_nan(x) || x <= 0.0 {
        return vec2<f32>(0.0, 0.0);
    }
    if x >= 1.0 {
        return vec2<f32>(1.0, 0.0);
    }
    if x <= 0.0031308 {
        return vec2<f32>(12.92 * x, 12.92);
    }
    let p = pow_f(x, 1.0 / 2.4);
    return vec2<f32>(1.055 * p - 0.055, 1.055 / 2.4 * p / x);
}

fn srgb_decode_d(x: f32) -> vec2<f32> {
    if is_nan(x) || x <= 0.0 {
        return vec2<f32>(0.0, 0.0);
    }
    if x >= 1.0 {
        return vec2<f32>(1.0, 0.0);
    }
    if x <= 0.04045 {
        return vec2<f32>(x / 12.92, 1.0 / 12.92);
    }
    let b = (x + 0.055) / 1.055;
    return vec2<f32>(pow_f(b, 2.4), 2.4 / 1.055 * pow_f(b, 1.4));
}

// roughness_to_lod: piecewise linear with kinks at 0.08 and 0.5, constant outside [0.08, 1].
fn mip_level_d(r: f32, m: u32) -> vec2<f32> {
    if is_nan(r) {
        return vec2<f32>(nan_f32(), 0.0);
    }
    let top = f32(m - 2u);
    if r < 0.5 {
        let slope = top / (0.5 - 0.08);
        return vec2<f32>((clamp(r, 0.08, 0.5) - 0.08) * slope, select(0.0, slope, r > 0.08));
    }
    let slope = 1.0 / (1.0 - 0.5);
    return vec2<f32>((clamp(r, 0.5, 1.0) - 0.5) * slope + top, select(0.0, slope, r < 1.0));
}

@compute @workgroup_size(256)
fn pointwise(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    let x = pw_in[i];
    var y: vec2<f32>;
    if P.mode == 0u {
        y = srgb_encode_d(x);
    } else if P.mode == 1u {
        y = srgb_decode_d(x);
    } else {
        y = mip_level_d(x, P.levels);
    }
    pw_out[i] = y.x;
    pw_out[P.n + i] = y.y;
}
