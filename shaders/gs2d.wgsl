// The 2DGS rasterizer on wgpu (lgaa-render, crates/render/src/gpu.rs): the rules of the CPU
// rasterizer (crates/render/src/raster/mod.rs, docs/facts.md §6) in f32, for J = B·V views at once.
//
// Pipeline: `project` (per view × splat: the ray–splat transform, camera-facing normal, 3σ box,
// tile rectangle and its tile count) → exclusive scan of the counts (`scan_block` / `scan_add`,
// multi-level, no cross-workgroup waits) → `emit` (one (tile, depth) key pair per touched tile) →
// a stable LSD radix sort by depth, then by tile (`radix_count` / scan / `radix_scatter`, 4-bit
// digits; WGSL has no u64 keys) → `tile_ranges` → `raster_forward` (a 16×16 workgroup per tile,
// front to back) and, for gradients, `raster_backward` (back to front, scattering each hit's
// gradient with `grad_add`, defined by gs2d_atomic_f32.wgsl or gs2d_atomic_cas.wgsl) →
// `project_backward` (per view × splat: through the camera) → `splat_backward` (per splat: the
// views summed in order, then through the rotation).
//
// Composition: common.wgsl + one gs2d_atomic_*.wgsl + this file (see gpu.rs).

struct Gs2d {
    n: u32,          // splats per object
    views: u32,      // J = B·V
    vpo: u32,        // views per object (V)
    channels: u32,   // feature channels C (≤ MAX_C)
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
    c_bg: u32,       // background channels
    count: u32,      // elements of a generic pass (scan, sort, pairs)
    shift: u32,      // radix pass: digit shift
    blocks: u32,     // radix pass: blocks of 256 elements
    objects: u32,    // B
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> P: Gs2d;

// Splat parameters (f32, contiguous): [B·N·3], [B·N·4], [B·N·2], [B·N], [B·N·C], [B·C_bg].
@group(0) @binding(1) var<storage, read> s_pos: array<f32>;
@group(0) @binding(2) var<storage, read> s_quat: array<f32>;
@group(0) @binding(3) var<storage, read> s_scale: array<f32>;
@group(0) @binding(4) var<storage, read> s_opac: array<f32>;
@group(0) @binding(5) var<storage, read> s_feat: array<f32>;
@group(0) @binding(6) var<storage, read> s_bg: array<f32>;
// Per view: R_cw row-major (9), t_cw (3), fx, fy, cx, cy; then each object's background (C_bg).
@group(0) @binding(7) var<storage, read> cams: array<f32>;
@group(0) @binding(44) var<storage, read_write> cams_rw: array<f32>;
// Per (view, splat): Tu, Tv, Tw, centre (2), opacity, camera-facing normal (3), flip (±1; 0 = culled).
@group(0) @binding(8) var<storage, read> proj: array<f32>;
@group(0) @binding(9) var<storage, read_write> proj_rw: array<f32>;
// Per (view, splat): tile count [J·N], then the tile rectangle [J·N·4] (x0, x1, y0, y1).
@group(0) @binding(10) var<storage, read_write> meta_rw: array<u32>;
@group(0) @binding(12) var<storage, read> meta_r: array<u32>;
// [0]: first bad input (inverted code, atomicMax: the smallest code wins); [1]: total pairs.
@group(0) @binding(11) var<storage, read_write> flags: array<atomic<u32>>;
// Scans.
@group(0) @binding(13) var<storage, read> scan_src: array<u32>;
@group(0) @binding(14) var<storage, read_write> scan_dst: array<u32>;
@group(0) @binding(15) var<storage, read_write> scan_sums: array<u32>;
@group(0) @binding(16) var<storage, read> scan_add_src: array<u32>;
@group(0) @binding(17) var<storage, read> offsets: array<u32>;
// Pairs: tile key, depth key, view·N + splat; and the pair index (the sort's initial values).
@group(0) @binding(18) var<storage, read_write> pair_tile: array<u32>;
@group(0) @binding(19) var<storage, read_write> pair_depth: array<u32>;
@group(0) @binding(20) var<storage, read_write> pair_proj: array<u32>;
@group(0) @binding(21) var<storage, read_write> pair_id: array<u32>;
@group(0) @binding(22) var<storage, read> pair_tile_r: array<u32>;
@group(0) @binding(23) var<storage, read> pair_proj_r: array<u32>;
// Radix sort.
@group(0) @binding(30) var<storage, read> sort_keys: array<u32>;
@group(0) @binding(31) var<storage, read_write> sort_hist: array<u32>;
@group(0) @binding(32) var<storage, read> sort_vals: array<u32>;
@group(0) @binding(33) var<storage, read> sort_offsets: array<u32>;
@group(0) @binding(34) var<storage, read_write> sort_keys_out: array<u32>;
@group(0) @binding(35) var<storage, read_write> sort_vals_out: array<u32>;
// Tiles: [start, end) of each global tile's entries; entries = view·N + splat in (tile, depth) order.
@group(0) @binding(36) var<storage, read_write> ranges_rw: array<u32>;
@group(0) @binding(37) var<storage, read> ranges: array<u32>;
@group(0) @binding(38) var<storage, read> entries: array<u32>;
// Images: features [J,C,H,W], alpha, depth, median depth [J,1,H,W], normal_cam, normal_world
// [J,3,H,W], distortion [J,1,H,W], one after the other; the same layout for their gradients.
@group(0) @binding(39) var<storage, read_write> images: array<f32>;
@group(0) @binding(42) var<storage, read> grad_images: array<f32>;
// Per pixel: T_final, M1, M2, n_contrib (u32 bits), median position (u32 bits), expected depth.
// (Stored as u32 bits: the positions are not floats.)
@group(0) @binding(40) var<storage, read_write> state_rw: array<u32>;
@group(0) @binding(41) var<storage, read> state: array<u32>;
// Gradient sums (binding 43, declared by the atomic variant): per (view, splat) 18 values
// (the plane vectors a, d, e, Tw, centre, opacity, normal), then the features [B·N·C].
@group(0) @binding(45) var<storage, read> grads_r: array<f32>;
// Per (view, splat): μ, world tangents u and v, normal axis, opacity (13).
@group(0) @binding(46) var<storage, read_write> world_rw: array<f32>;
@group(0) @binding(47) var<storage, read> world: array<f32>;
// Per splat: positions [B·N·3], quaternions [B·N·4], scales [B·N·2], opacity [B·N].
@group(0) @binding(48) var<storage, read_write> param_grads: array<f32>;

const TILE: u32 = 16u;
const BATCH: u32 = 64u;
const MAX_C: u32 = 16u;
const PROJ: u32 = 16u;
const EGRAD: u32 = 18u;
const WGRAD: u32 = 13u;
const NEAR: f32 = 0.2;
const FAR: f32 = 100.0;
const ALPHA_MAX: f32 = 0.99;
const ALPHA_MIN: f32 = 0.003921568627451; // 1/255
const T_MIN: f32 = 0.0001;
const T_MEDIAN: f32 = 0.5;
const MIN_RADIUS: f32 = 2.121318; // 3 · 0.707106
const BAD_POSITION: u32 = 0u;
const BAD_QUATERNION: u32 = 1u;
const BAD_SCALE: u32 = 2u;
const BAD_OPACITY: u32 = 3u;
const BAD_FEATURE: u32 = 4u;
const BAD_BACKGROUND: u32 = 5u;

fn lin(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.y * (nwg.x * 256u) + gid.x;
}

fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn finite3(v: vec3<f32>) -> bool {
    return finite(v.x) && finite(v.y) && finite(v.z);
}

// Records bad input `code` (= element · 8 + field); the smallest code is reported.
fn flag_bad(code: u32) {
    atomicMax(&flags[0], 0xffffffffu - code);
}

fn cam_r(v: u32) -> mat3x3<f32> {
    let b = v * 16u;
    // Columns of R_cw from its row-major storage.
    return mat3x3<f32>(
        vec3<f32>(cams[b], cams[b + 3u], cams[b + 6u]),
        vec3<f32>(cams[b + 1u], cams[b + 4u], cams[b + 7u]),
        vec3<f32>(cams[b + 2u], cams[b + 5u], cams[b + 8u]),
    );
}

fn quat_rot(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

// q/|q| scaled by its largest component first (no overflow); a zero quaternion reads as the
// identity. `.w` of the result's second part is |q| (0 for a zero quaternion).
struct NormQuat {
    q: vec4<f32>,
    norm: f32,
}

fn normalise_quat(raw: vec4<f32>) -> NormQuat {
    let m = max(max(abs(raw.x), abs(raw.y)), max(abs(raw.z), abs(raw.w)));
    if m == 0.0 {
        return NormQuat(vec4<f32>(1.0, 0.0, 0.0, 0.0), 0.0);
    }
    let s = raw / m;
    let n = sqrt(dot(s, s));
    return NormQuat(s / n, n * m);
}

fn load_quat(i: u32) -> vec4<f32> {
    return vec4<f32>(s_quat[4u * i], s_quat[4u * i + 1u], s_quat[4u * i + 2u], s_quat[4u * i + 3u]);
}

// ----- background into the camera buffer ---------------------------------------------------------

@compute @workgroup_size(256)
fn pack_background(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = lin(gid, nwg);
    if i >= P.objects * P.c_bg {
        return;
    }
    let v = s_bg[i];
    if !finite(v) {
        flag_bad((i / max(P.c_bg, 1u)) * 8u + BAD_BACKGROUND);
    }
    cams_rw[P.views * 16u + i] = v;
}

@compute @workgroup_size(256)
fn check_features(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = lin(gid, nwg);
    if i >= P.objects * P.n * P.channels {
        return;
    }
    if !finite(s_feat[i]) {
        flag_bad((i / P.channels) * 8u + BAD_FEATURE);
    }
}

// ----- projection ---------------------------------------------------------------------------------

@compute @workgroup_size(256)
fn project(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = lin(gid, nwg);
    if k >= P.views * P.n {
        return;
    }
    let view = k / P.n;
    let i = k % P.n;
    let obj = view / P.vpo;
    let s = obj * P.n + i;
    let ob = k * PROJ;
    for (var c = 0u; c < PROJ; c += 1u) {
        proj_rw[ob + c] = 0.0;
    }
    let jn = P.views * P.n;
    meta_rw[k] = 0u;
    let mu = vec3<f32>(s_pos[3u * s], s_pos[3u * s + 1u], s_pos[3u * s + 2u]);
    let raw_q = load_quat(s);
    let sc = vec2<f32>(s_scale[2u * s], s_scale[2u * s + 1u]);
    let o = s_opac[s];
    // Non-finite inputs are reported (by the first view only) and the splat is culled.
    var bad = false;
    if !finite3(mu) {
        bad = true;
        if view % P.vpo == 0u { flag_bad(s * 8u + BAD_POSITION); }
    }
    if !(finite(raw_q.x) && finite(raw_q.y) && finite(raw_q.z) && finite(raw_q.w)) {
        bad = true;
        if view % P.vpo == 0u { flag_bad(s * 8u + BAD_QUATERNION); }
    }
    if !(finite(sc.x) && finite(sc.y)) {
        bad = true;
        if view % P.vpo == 0u { flag_bad(s * 8u + BAD_SCALE); }
    }
    if !finite(o) {
        bad = true;
        if view % P.vpo == 0u { flag_bad(s * 8u + BAD_OPACITY); }
    }
    if bad {
        return;
    }
    let r = quat_rot(normalise_quat(raw_q).q);
    let rc = cam_r(view);
    let cb = view * 16u;
    let t_cw = vec3<f32>(cams[cb + 9u], cams[cb + 10u], cams[cb + 11u]);
    let fx = cams[cb + 12u];
    let fy = cams[cb + 13u];
    let cx = cams[cb + 14u];
    let cy = cams[cb + 15u];
    let a = rc * (sc.x * r[0]);
    let b = rc * (sc.y * r[1]);
    let pc = rc * mu + t_cw;
    if !(pc.z > NEAR) {
        return;
    }
    let n = rc * r[2];
    let cosv = -dot(pc, n);
    if cosv == 0.0 {
        return;
    }
    let flip = select(-1.0, 1.0, cosv > 0.0);
    let tu = vec3<f32>(fx * a.x + cx * a.z, fx * b.x + cx * b.z, fx * pc.x + cx * pc.z);
    let tv = vec3<f32>(fy * a.y + cy * a.z, fy * b.y + cy * b.z, fy * pc.y + cy * pc.z);
    let tw = vec3<f32>(a.z, b.z, pc.z);
    let t = vec3<f32>(9.0, 9.0, -1.0);
    let d = dot(t, tw * tw);
    if d == 0.0 {
        return;
    }
    let f = t / d;
    let centre = vec2<f32>(dot(f, tu * tw), dot(f, tv * tw));
    let temp = vec2<f32>(dot(f, tu * tu), dot(f, tv * tv));
    let half = sqrt(max(centre * centre - temp, vec2<f32>(1e-4)));
    let radius = ceil(max(max(half.x, half.y), MIN_RADIUS));
    if !(finite3(tu) && finite3(tv) && finite3(tw) && finite(centre.x) && finite(centre.y)
        && finite3(n) && finite(d) && finite(radius)) {
        return;
    }
    if !(o >= ALPHA_MIN) {
        return;
    }
    let gx = f32(P.tiles_x);
    let gy = f32(P.tiles_y);
    let x0 = u32(clamp(trunc((centre.x - radius) / 16.0), 0.0, gx));
    let x1 = u32(clamp(trunc((centre.x + radius + 15.0) / 16.0), 0.0, gx));
    let y0 = u32(clamp(trunc((centre.y - radius) / 16.0), 0.0, gy));
    let y1 = u32(clamp(trunc((centre.y + radius + 15.0) / 16.0), 0.0, gy));
    if x1 <= x0 || y1 <= y0 {
        return;
    }
    proj_rw[ob] = tu.x;
    proj_rw[ob + 1u] = tu.y;
    proj_rw[ob + 2u] = tu.z;
    proj_rw[ob + 3u] = tv.x;
    proj_rw[ob + 4u] = tv.y;
    proj_rw[ob + 5u] = tv.z;
    proj_rw[ob + 6u] = tw.x;
    proj_rw[ob + 7u] = tw.y;
    proj_rw[ob + 8u] = tw.z;
    proj_rw[ob + 9u] = centre.x;
    proj_rw[ob + 10u] = centre.y;
    proj_rw[ob + 11u] = o;
    let nf = flip * n;
    proj_rw[ob + 12u] = nf.x;
    proj_rw[ob + 13u] = nf.y;
    proj_rw[ob + 14u] = nf.z;
    proj_rw[ob + 15u] = flip;
    meta_rw[k] = (x1 - x0) * (y1 - y0);
    meta_rw[jn + 4u * k] = x0;
    meta_rw[jn + 4u * k + 1u] = x1;
    meta_rw[jn + 4u * k + 2u] = y0;
    meta_rw[jn + 4u * k + 3u] = y1;
}

// ----- exclusive scan (blocks of 256; the host recurses over the block sums) ----------------------

var<workgroup> sh_scan: array<u32, 256>;

@compute @workgroup_size(256)
fn scan_block(@builtin(local_invocation_index) li: u32, @builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wg.y * nwg.x + wg.x;
    let i = block * 256u + li;
    var v = 0u;
    if i < P.count {
        v = scan_src[i];
    }
    sh_scan[li] = v;
    workgroupBarrier();
    // Hillis–Steele inclusive scan.
    for (var off = 1u; off < 256u; off = off * 2u) {
        var add = 0u;
        if li >= off {
            add = sh_scan[li - off];
        }
        workgroupBarrier();
        sh_scan[li] = sh_scan[li] + add;
        workgroupBarrier();
    }
    if i < P.count {
        scan_dst[i] = sh_scan[li] - v;
    }
    if li == 255u {
        scan_sums[block] = sh_scan[255];
    }
}

@compute @workgroup_size(256)
fn scan_add(@builtin(local_invocation_index) li: u32, @builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wg.y * nwg.x + wg.x;
    let i = block * 256u + li;
    if i < P.count {
        scan_dst[i] = scan_dst[i] + scan_add_src[block];
    }
}

// flags[1] = offsets[last] + counts[last]: the number of (tile, splat) pairs.
@compute @workgroup_size(1)
fn pair_total() {
    let last = P.views * P.n - 1u;
    atomicStore(&flags[1], offsets[last] + meta_r[last]);
}

// ----- pairs --------------------------------------------------------------------------------------

@compute @workgroup_size(256)
fn emit(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = lin(gid, nwg);
    let jn = P.views * P.n;
    if k >= jn || meta_r[k] == 0u {
        return;
    }
    let view = k / P.n;
    let x0 = meta_r[jn + 4u * k];
    let x1 = meta_r[jn + 4u * k + 1u];
    let y0 = meta_r[jn + 4u * k + 2u];
    let y1 = meta_r[jn + 4u * k + 3u];
    // Centre depths are > NEAR > 0: their bits order as the values.
    let depth = bitcast<u32>(proj[k * PROJ + 8u]);
    let tiles = P.tiles_x * P.tiles_y;
    var p = offsets[k];
    // `P.count`: the pair buffers' length (the exact total, or a capacity guessed from earlier
    // calls: pairs past it are dropped and the deferred check asks for a recompute).
    for (var ty = y0; ty < y1; ty += 1u) {
        for (var tx = x0; tx < x1; tx += 1u) {
            if p < P.count {
                pair_tile[p] = view * tiles + ty * P.tiles_x + tx;
                pair_depth[p] = depth;
                pair_proj[p] = k;
                pair_id[p] = p;
            }
            p += 1u;
        }
    }
}

// Capacity mode: the slots past the true total (flags[1]) get a tile key one past the last tile
// and the largest depth key, so both stable sorts put them after every real pair (whose order
// they leave as it is), and `tile_ranges` skips them.
@compute @workgroup_size(256)
fn pad_pairs(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = lin(gid, nwg);
    if i >= P.count || i < atomicLoad(&flags[1]) {
        return;
    }
    pair_tile[i] = P.views * P.tiles_x * P.tiles_y;
    pair_depth[i] = 0xffffffffu;
    pair_proj[i] = 0u;
    pair_id[i] = i;
}

// After the depth sort: the tile key and the (view, splat) of each sorted pair.
@compute @workgroup_size(256)
fn gather_pairs(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = lin(gid, nwg);
    if i >= P.count {
        return;
    }
    let p = sort_vals[i];
    sort_keys_out[i] = pair_tile_r[p];
    sort_vals_out[i] = pair_proj_r[p];
}

// ----- stable LSD radix sort, 4-bit digits --------------------------------------------------------

var<workgroup> sh_hist: array<atomic<u32>, 16>;
var<workgroup> sh_digit: array<u32, 256>;

@compute @workgroup_size(256)
fn radix_count(@builtin(local_invocation_index) li: u32, @builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wg.y * nwg.x + wg.x;
    if li < 16u {
        atomicStore(&sh_hist[li], 0u);
    }
    workgroupBarrier();
    let i = block * 256u + li;
    if i < P.count {
        atomicAdd(&sh_hist[(sort_keys[i] >> P.shift) & 15u], 1u);
    }
    workgroupBarrier();
    if li < 16u && block < P.blocks {
        sort_hist[li * P.blocks + block] = atomicLoad(&sh_hist[li]);
    }
}

@compute @workgroup_size(256)
fn radix_scatter(@builtin(local_invocation_index) li: u32, @builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wg.y * nwg.x + wg.x;
    let i = block * 256u + li;
    var digit = 16u;
    if i < P.count {
        digit = (sort_keys[i] >> P.shift) & 15u;
    }
    sh_digit[li] = digit;
    workgroupBarrier();
    if i >= P.count {
        return;
    }
    // Rank among the block's earlier elements with the same digit: stable.
    var rank = 0u;
    for (var j = 0u; j < li; j += 1u) {
        rank += select(0u, 1u, sh_digit[j] == digit);
    }
    let dst = sort_offsets[digit * P.blocks + block] + rank;
    sort_keys_out[dst] = sort_keys[i];
    sort_vals_out[dst] = sort_vals[i];
}

// ----- per-tile ranges ----------------------------------------------------------------------------

@compute @workgroup_size(256)
fn tile_ranges(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = lin(gid, nwg);
    if i >= P.count {
        return;
    }
    let t = sort_keys[i];
    if t >= P.views * P.tiles_x * P.tiles_y {
        return; // a padding slot (capacity mode)
    }
    if i == 0u || sort_keys[i - 1u] != t {
        ranges_rw[2u * t] = i;
    }
    if i + 1u == P.count || sort_keys[i + 1u] != t {
        ranges_rw[2u * t + 1u] = i + 1u;
    }
}

// ----- per-pixel evaluation -----------------------------------------------------------------------

struct Splat {
    tu: vec3<f32>,
    tv: vec3<f32>,
    tw: vec3<f32>,
    centre: vec2<f32>,
    opacity: f32,
    normal: vec3<f32>,
}

struct Hit {
    ok: bool,
    alpha: f32,
    gauss: f32,
    clamped: bool,
    low_pass: bool,
    u: f32,
    v: f32,
    inv_pz: f32,
    depth: f32,
}

var<workgroup> sh_splat: array<array<f32, 16>, 64>;
var<workgroup> sh_entry: array<u32, 64>;
var<workgroup> sh_count: atomic<u32>;
var<workgroup> sh_value: u32;
var<workgroup> sh_start: u32;
var<workgroup> sh_end: u32;

fn shared_splat(k: u32) -> Splat {
    let s = sh_splat[k];
    return Splat(
        vec3<f32>(s[0], s[1], s[2]),
        vec3<f32>(s[3], s[4], s[5]),
        vec3<f32>(s[6], s[7], s[8]),
        vec2<f32>(s[9], s[10]),
        s[11],
        vec3<f32>(s[12], s[13], s[14]),
    );
}

// The splat at pixel centre (x, y): p = x·(Tv × Tw) + y·(Tw × Tu) + Tu × Tv, (u, v) = p.xy / p.z,
// ρ = min(u² + v², 2|c − pix|²), the hit depth of the winning branch; skipped (ok = false) where
// p.z = 0, the depth is below the near plane or α < 1/255 (as the CPU's eval_row).
fn eval_hit(sp: Splat, x: f32, y: f32) -> Hit {
    var h: Hit;
    h.ok = false;
    let pa = cross(sp.tv, sp.tw);
    let pd = cross(sp.tw, sp.tu);
    let pe = cross(sp.tu, sp.tv);
    let p = x * pa + y * pd + pe;
    if p.z == 0.0 {
        return h;
    }
    h.inv_pz = 1.0 / p.z;
    h.u = p.x * h.inv_pz;
    h.v = p.y * h.inv_pz;
    let rho3d = h.u * h.u + h.v * h.v;
    let dx = sp.centre.x - x;
    let dy = sp.centre.y - y;
    let rho2d = 2.0 * (dx * dx + dy * dy);
    h.low_pass = !(rho3d <= rho2d);
    var rho = rho3d;
    h.depth = h.u * sp.tw.x + h.v * sp.tw.y + sp.tw.z;
    if h.low_pass {
        rho = rho2d;
        h.depth = sp.tw.z;
    }
    if !(h.depth >= NEAR) || !(rho < 1e30) {
        return h;
    }
    h.gauss = exp(-0.5 * rho);
    let raw = sp.opacity * h.gauss;
    h.clamped = raw > ALPHA_MAX;
    h.alpha = select(raw, ALPHA_MAX, h.clamped);
    h.ok = h.alpha >= ALPHA_MIN;
    return h;
}

fn distortion_m(inv_d: f32) -> f32 {
    return FAR / (FAR - NEAR) * (1.0 - NEAR * inv_d);
}

fn distortion_dm_dd(inv_d: f32) -> f32 {
    return FAR * NEAR / (FAR - NEAR) * (inv_d * inv_d);
}

// Loads `count` entries starting at `first` of the tile list into shared memory.
fn load_batch(li: u32, first: u32, count: u32) {
    if li < count {
        let e = entries[first + li];
        sh_entry[li] = e;
        for (var c = 0u; c < 15u; c += 1u) {
            sh_splat[li][c] = proj[e * PROJ + c];
        }
    }
}

// Segment offsets of the image buffer (in elements) for J views of H·W pixels.
fn seg_alpha() -> u32 { return P.views * P.channels * P.width * P.height; }
fn hw() -> u32 { return P.width * P.height; }

// The tile's entry range and a zeroed shared counter, as workgroup-uniform values.
struct TileRange {
    start: u32,
    end: u32,
}

fn tile_range(li: u32, tile: u32) -> TileRange {
    if li == 0u {
        atomicStore(&sh_count, 0u);
        sh_start = ranges[2u * tile];
        sh_end = ranges[2u * tile + 1u];
    }
    let start = workgroupUniformLoad(&sh_start);
    let end = workgroupUniformLoad(&sh_end);
    return TileRange(start, end);
}

@compute @workgroup_size(16, 16, 1)
fn raster_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let view = wg.z;
    let obj = view / P.vpo;
    let px = wg.x * TILE + lid.x;
    let py = wg.y * TILE + lid.y;
    let inside = px < P.width && py < P.height;
    let tile = view * P.tiles_x * P.tiles_y + wg.y * P.tiles_x + wg.x;
    let range = tile_range(li, tile);
    var done = !inside;
    if done {
        atomicAdd(&sh_count, 1u);
    }
    let x = f32(px) + 0.5;
    let y = f32(py) + 0.5;
    var t = 1.0;
    var depth_sum = 0.0;
    var m1 = 0.0;
    var m2 = 0.0;
    var dist = 0.0;
    var normal = vec3<f32>(0.0);
    var median = 0.0;
    var median_pos = 0xffffffffu;
    var n_contrib = 0u;
    var acc: array<f32, 16>;
    for (var c = 0u; c < MAX_C; c += 1u) {
        acc[c] = 0.0;
    }
    var base = range.start;
    loop {
        if base >= range.end {
            break;
        }
        workgroupBarrier();
        if li == 0u {
            sh_value = atomicLoad(&sh_count);
        }
        if workgroupUniformLoad(&sh_value) == 256u {
            break; // every pixel of the tile has stopped
        }
        let count = min(BATCH, range.end - base);
        load_batch(li, base, count);
        workgroupBarrier();
        if !done {
            for (var k = 0u; k < count; k += 1u) {
                let sp = shared_splat(k);
                let h = eval_hit(sp, x, y);
                if !h.ok {
                    continue;
                }
                let test_t = t * (1.0 - h.alpha);
                if test_t < T_MIN {
                    // the splat that would saturate the pixel is not blended
                    done = true;
                    atomicAdd(&sh_count, 1u);
                    break;
                }
                let w = h.alpha * t;
                let m = distortion_m(1.0 / h.depth);
                dist += (m * m * (1.0 - t) + m2 - 2.0 * m * m1) * w;
                m1 += m * w;
                m2 += m * m * w;
                let j = base + k - range.start;
                if t > T_MEDIAN {
                    median = h.depth;
                    median_pos = j;
                }
                let fi = (obj * P.n + sh_entry[k] % P.n) * P.channels;
                for (var c = 0u; c < P.channels; c += 1u) {
                    acc[c] += w * s_feat[fi + c];
                }
                depth_sum += w * h.depth;
                normal += w * sp.normal;
                t = test_t;
                n_contrib = j + 1u;
            }
        }
        base += BATCH;
    }
    if !inside {
        return;
    }
    let pix = py * P.width + px;
    let n_hw = hw();
    let jhw = P.views * n_hw;
    for (var c = 0u; c < P.channels; c += 1u) {
        var v = acc[c];
        if c < P.c_bg {
            v += t * cams[P.views * 16u + obj * P.c_bg + c];
        }
        images[(view * P.channels + c) * n_hw + pix] = v;
    }
    let alpha = 1.0 - t;
    var depth = 0.0;
    if alpha > 0.0 {
        depth = depth_sum / alpha;
    }
    let sa = seg_alpha() + view * n_hw + pix;
    images[sa] = alpha;
    images[sa + jhw] = depth;
    images[sa + 2u * jhw] = median;
    let world = transpose(cam_r(view)) * normal;
    let sn = seg_alpha() + 3u * jhw + view * 3u * n_hw + pix;
    for (var c = 0u; c < 3u; c += 1u) {
        images[sn + c * n_hw] = normal[c];
        images[sn + 3u * jhw + c * n_hw] = world[c];
    }
    images[sa + 9u * jhw] = dist;
    let s = view * n_hw + pix;
    state_rw[s] = bitcast<u32>(t);
    state_rw[jhw + s] = bitcast<u32>(m1);
    state_rw[2u * jhw + s] = bitcast<u32>(m2);
    state_rw[3u * jhw + s] = n_contrib;
    state_rw[4u * jhw + s] = median_pos;
    state_rw[5u * jhw + s] = bitcast<u32>(depth);
}

// Back to front over each pixel's blended entries (T rebuilt by division from T_final, the suffix
// sum R of the later contributions carried along), every hit's gradient scattered to its
// (view, splat) sums; the same formulas as the CPU's backward_hit.
@compute @workgroup_size(16, 16, 1)
fn raster_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let view = wg.z;
    let obj = view / P.vpo;
    let px = wg.x * TILE + lid.x;
    let py = wg.y * TILE + lid.y;
    let inside = px < P.width && py < P.height;
    let tile = view * P.tiles_x * P.tiles_y + wg.y * P.tiles_x + wg.x;
    let range = tile_range(li, tile);
    let x = f32(px) + 0.5;
    let y = f32(py) + 0.5;
    let n_hw = hw();
    let jhw = P.views * n_hw;
    var gfeat: array<f32, 16>;
    for (var c = 0u; c < MAX_C; c += 1u) {
        gfeat[c] = 0.0;
    }
    var t = 1.0;
    var m1 = 0.0;
    var m2 = 0.0;
    var n_contrib = 0u;
    var median_pos = 0xffffffffu;
    var a_tot = 0.0;
    var g_s = 0.0;
    var g_a = 0.0;
    var g_median = 0.0;
    var g_n = vec3<f32>(0.0);
    var g_dist = 0.0;
    var r = 0.0;
    if inside {
        let pix = py * P.width + px;
        let s = view * n_hw + pix;
        t = bitcast<f32>(state[s]);
        m1 = bitcast<f32>(state[jhw + s]);
        m2 = bitcast<f32>(state[2u * jhw + s]);
        n_contrib = state[3u * jhw + s];
        median_pos = state[4u * jhw + s];
        let depth = bitcast<f32>(state[5u * jhw + s]);
        for (var c = 0u; c < P.channels; c += 1u) {
            gfeat[c] = grad_images[(view * P.channels + c) * n_hw + pix];
        }
        let sa = seg_alpha() + view * n_hw + pix;
        let g_alpha = grad_images[sa];
        let g_depth = grad_images[sa + jhw];
        g_median = grad_images[sa + 2u * jhw];
        let sn = seg_alpha() + 3u * jhw + view * 3u * n_hw + pix;
        var g_cam = vec3<f32>(0.0);
        var g_world = vec3<f32>(0.0);
        for (var c = 0u; c < 3u; c += 1u) {
            g_cam[c] = grad_images[sn + c * n_hw];
            g_world[c] = grad_images[sn + 3u * jhw + c * n_hw];
        }
        // normal_world = R_cwᵀ · normal_cam
        g_n = g_cam + cam_r(view) * g_world;
        g_dist = grad_images[sa + 9u * jhw];
        a_tot = 1.0 - t;
        // Expected depth D = S / A: gradients to S = Σ w·d and to A.
        if a_tot > 0.0 {
            g_s = g_depth / a_tot;
            g_a = g_alpha - g_depth * depth / a_tot;
        } else {
            g_a = g_alpha;
        }
        for (var c = 0u; c < P.c_bg; c += 1u) {
            r += gfeat[c] * cams[P.views * 16u + obj * P.c_bg + c];
        }
        atomicMax(&sh_count, n_contrib);
    }
    workgroupBarrier();
    if li == 0u {
        sh_value = atomicLoad(&sh_count);
    }
    var hi = workgroupUniformLoad(&sh_value);
    let feat_base = P.views * P.n * EGRAD;
    loop {
        if hi == 0u {
            break;
        }
        var lo = 0u;
        if hi > BATCH {
            lo = hi - BATCH;
        }
        let count = hi - lo;
        workgroupBarrier();
        load_batch(li, range.start + lo, count);
        workgroupBarrier();
        if inside {
            for (var kk = count; kk > 0u; kk -= 1u) {
                let k = kk - 1u;
                let j = lo + k;
                if j >= n_contrib {
                    continue;
                }
                let sp = shared_splat(k);
                let h = eval_hit(sp, x, y);
                if !h.ok {
                    continue;
                }
                let e = sh_entry[k];
                let fi = (obj * P.n + e % P.n) * P.channels;
                let eb = e * EGRAD;
                let alpha = h.alpha;
                let t_before = t / (1.0 - alpha);
                let w = alpha * t_before;
                let inv_d = 1.0 / h.depth;
                let m = distortion_m(inv_d);
                let ed = m * m * a_tot - 2.0 * m * m1 + m2;
                var fdot = 0.0;
                for (var c = 0u; c < P.channels; c += 1u) {
                    fdot += gfeat[c] * s_feat[fi + c];
                }
                let q = fdot + g_a + g_s * h.depth + dot(g_n, sp.normal) + g_dist * ed;
                let g_alpha = t_before * (q - r);
                r = alpha * q + (1.0 - alpha) * r;
                var g_depth = w * g_s + g_dist * 2.0 * w * (m * a_tot - m1) * distortion_dm_dd(inv_d);
                if j == median_pos {
                    g_depth += g_median;
                }
                for (var c = 0u; c < P.channels; c += 1u) {
                    grad_add(feat_base + fi + c, w * gfeat[c]);
                }
                grad_add(eb + 15u, w * g_n.x);
                grad_add(eb + 16u, w * g_n.y);
                grad_add(eb + 17u, w * g_n.z);
                // α = o·G unless clamped at 0.99 (then constant: zero gradient).
                var g_rho = 0.0;
                if !h.clamped {
                    grad_add(eb + 14u, h.gauss * g_alpha);
                    g_rho = -0.5 * sp.opacity * h.gauss * g_alpha;
                }
                if h.low_pass {
                    // ρ = 2|c − pix|², depth = Tw.z.
                    grad_add(eb + 12u, g_rho * 4.0 * (sp.centre.x - x));
                    grad_add(eb + 13u, g_rho * 4.0 * (sp.centre.y - y));
                    grad_add(eb + 11u, g_depth);
                } else {
                    let gu = 2.0 * h.u * g_rho + g_depth * sp.tw.x;
                    let gv = 2.0 * h.v * g_rho + g_depth * sp.tw.y;
                    grad_add(eb + 9u, g_depth * h.u);
                    grad_add(eb + 10u, g_depth * h.v);
                    grad_add(eb + 11u, g_depth);
                    let gp = h.inv_pz * vec3<f32>(gu, gv, -(gu * h.u + gv * h.v));
                    for (var c = 0u; c < 3u; c += 1u) {
                        grad_add(eb + c, x * gp[c]);
                        grad_add(eb + 3u + c, y * gp[c]);
                        grad_add(eb + 6u + c, gp[c]);
                    }
                }
                t = t_before;
            }
        }
        hi = lo;
    }
}

fn grads3(b: u32) -> vec3<f32> {
    return vec3<f32>(grads_r[b], grads_r[b + 1u], grads_r[b + 2u]);
}

fn proj3(b: u32) -> vec3<f32> {
    return vec3<f32>(proj[b], proj[b + 1u], proj[b + 2u]);
}

// Per (view, splat): the hit sums through the plane vectors a = Tv × Tw, d = Tw × Tu, e = Tu × Tv
// and the bounding-box centre to Tu, Tv, Tw, then through the camera to world space.
@compute @workgroup_size(256)
fn project_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = lin(gid, nwg);
    if k >= P.views * P.n {
        return;
    }
    let ob = k * PROJ;
    let wb = k * WGRAD;
    let flip = proj[ob + 15u];
    if flip == 0.0 {
        for (var c = 0u; c < WGRAD; c += 1u) {
            world_rw[wb + c] = 0.0;
        }
        return; // culled
    }
    let tu = proj3(ob);
    let tv = proj3(ob + 3u);
    let tw = proj3(ob + 6u);
    let centre = vec2<f32>(proj[ob + 9u], proj[ob + 10u]);
    let eb = k * EGRAD;
    let ga = grads3(eb);
    let gd = grads3(eb + 3u);
    let ge = grads3(eb + 6u);
    let gtw0 = grads3(eb + 9u);
    let gc = vec2<f32>(grads_r[eb + 12u], grads_r[eb + 13u]);
    let go = grads_r[eb + 14u];
    let gn = grads3(eb + 15u);
    let ptu = cross(gd, tw) + cross(tv, ge);
    let ptv = cross(tw, ga) + cross(ge, tu);
    let ptw = gtw0 + cross(ga, tv) + cross(tu, gd);
    let t = vec3<f32>(9.0, 9.0, -1.0);
    let d = dot(t, tw * tw);
    let gtu = ptu + gc.x * t * tw / d;
    let gtv = ptv + gc.y * t * tw / d;
    let gtw = ptw + (gc.x * t * tu + gc.y * t * tv) / d
        - (gc.x * centre.x + gc.y * centre.y) * 2.0 * t * tw / d;
    let cb = (k / P.n) * 16u;
    let fx = cams[cb + 12u];
    let fy = cams[cb + 13u];
    let cx = cams[cb + 14u];
    let cy = cams[cb + 15u];
    let rt = transpose(cam_r(k / P.n));
    let col0 = vec3<f32>(fx * gtu.x, fy * gtv.x, cx * gtu.x + cy * gtv.x + gtw.x);
    let col1 = vec3<f32>(fx * gtu.y, fy * gtv.y, cx * gtu.y + cy * gtv.y + gtw.y);
    let col2 = vec3<f32>(fx * gtu.z, fy * gtv.z, cx * gtu.z + cy * gtv.z + gtw.z);
    let mu = rt * col2;
    let wu = rt * col0;
    let wv = rt * col1;
    let wn = flip * (rt * gn);
    for (var c = 0u; c < 3u; c += 1u) {
        world_rw[wb + c] = mu[c];
        world_rw[wb + 3u + c] = wu[c];
        world_rw[wb + 6u + c] = wv[c];
        world_rw[wb + 9u + c] = wn[c];
    }
    world_rw[wb + 12u] = go;
}

// ∂L/∂q of R(q) (unit q = (w, x, y, z)) from ∂L/∂R (g[j][i] = ∂L/∂R_ij).
fn quat_rot_backward(q: vec4<f32>, g: mat3x3<f32>) -> vec4<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    let r00 = g[0][0];
    let r01 = g[1][0];
    let r02 = g[2][0];
    let r10 = g[0][1];
    let r11 = g[1][1];
    let r12 = g[2][1];
    let r20 = g[0][2];
    let r21 = g[1][2];
    let r22 = g[2][2];
    let gw = 2.0 * (-z * r01 + y * r02 + z * r10 - x * r12 - y * r20 + x * r21);
    let gx = 2.0 * (y * r01 + z * r02 + y * r10 - 2.0 * x * r11 - w * r12 + z * r20 + w * r21 - 2.0 * x * r22);
    let gy = 2.0 * (-2.0 * y * r00 + x * r01 + w * r02 + x * r10 + z * r12 - w * r20 + z * r21 - 2.0 * y * r22);
    let gz = 2.0 * (-2.0 * z * r00 - w * r01 + x * r02 + w * r10 - 2.0 * z * r11 + y * r12 + x * r20 + y * r21);
    return vec4<f32>(gw, gx, gy, gz);
}

// Per splat: its views' world gradients summed in view order, then through s·R(q/|q|).
@compute @workgroup_size(256)
fn splat_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = lin(gid, nwg);
    let bn = P.objects * P.n;
    if s >= bn {
        return;
    }
    let obj = s / P.n;
    let i = s % P.n;
    var g: array<f32, 13>;
    for (var c = 0u; c < WGRAD; c += 1u) {
        g[c] = 0.0;
    }
    for (var v = 0u; v < P.vpo; v += 1u) {
        let wb = ((obj * P.vpo + v) * P.n + i) * WGRAD;
        for (var c = 0u; c < WGRAD; c += 1u) {
            g[c] += world[wb + c];
        }
    }
    let g_mu = vec3<f32>(g[0], g[1], g[2]);
    let g_tu = vec3<f32>(g[3], g[4], g[5]);
    let g_tv = vec3<f32>(g[6], g[7], g[8]);
    let g_n = vec3<f32>(g[9], g[10], g[11]);
    let nq = normalise_quat(load_quat(s));
    let rot = quat_rot(nq.q);
    let su = s_scale[2u * s];
    let sv = s_scale[2u * s + 1u];
    var gq = vec4<f32>(0.0);
    if nq.norm != 0.0 {
        let raw = quat_rot_backward(nq.q, mat3x3<f32>(su * g_tu, sv * g_tv, g_n));
        // Through q̂ = q/|q|: (g − q̂ (q̂·g)) / |q|.
        gq = (raw - nq.q * dot(raw, nq.q)) / nq.norm;
    }
    for (var c = 0u; c < 3u; c += 1u) {
        param_grads[3u * s + c] = g_mu[c];
    }
    for (var c = 0u; c < 4u; c += 1u) {
        param_grads[3u * bn + 4u * s + c] = gq[c];
    }
    param_grads[7u * bn + 2u * s] = dot(g_tu, rot[0]);
    param_grads[7u * bn + 2u * s + 1u] = dot(g_tv, rot[1]);
    param_grads[9u * bn + s] = g[12];
}
