// The triangle rasterizer's forward on wgpu (lgaa-mesh, crates/mesh/src/raster/gpu.rs): the rules
// of the CPU `rasterize` (crates/mesh/src/raster/mod.rs) with the per-pixel work in f32.
//
// The host sets the triangles up in f64 as the CPU path does (camera transform, near-plane skip,
// edge vectors c_k = P_{k+1} × P_{k+2}, det = P_0·(P_1 × P_2), pixel bounding box) and bins them
// into 16×16 tiles. Each (tile, triangle) entry carries the edge values as planes in the tile's
// local pixel index (lx, ly) ∈ [0, 16)²: e_k = a_k + lx·b_k + ly·c_k, with a_k = r_0·c_k for the
// ray r_0 of the tile's first pixel centre, b_k = c_k.x/fx and c_k = c_k.y/fy, all computed in
// f64 on the host — so the f32 evaluation here loses no more than ~16 ulp of the triangle's own
// edge-value scale, where r·c_k directly would cancel like its depth over its size. This kernel
// runs one workgroup per (view, tile) and one invocation per pixel, which walks its tile's list
// in ascending triangle id: a pixel is covered when the three e_k have one sign (zeros included)
// and Σe ≠ 0, and the nearest depth det/Σe wins, equal depths keeping the lower id (strict `<`).
// No atomics, no shared memory: deterministic.
//
// A shared edge's two triangles have exactly opposite edge vectors, hence exactly opposite plane
// coefficients (negated f64 values round to negated f32 values) and edge values here: closed
// meshes stay watertight in f32.
//
// Composition: common.wgsl + this file (see gpu.rs).

struct MeshRaster {
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
    views: u32,  // views of this dispatch
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// One (tile, triangle) entry: the planes a = (a_0, a_1, a_2, det), b = (b_0, b_1, b_2, unused),
// c = (c_0, c_1, c_2, unused) and info = (face id, x0 | x1 << 16, y0 | y1 << 16, unused) with
// x0..=x1, y0..=y1 the triangle's pixel range.
struct Tri {
    a: vec4<f32>,
    b: vec4<f32>,
    c: vec4<f32>,
    info: vec4<u32>,
}

@group(0) @binding(0) var<uniform> R: MeshRaster;
@group(0) @binding(1) var<storage, read> tris: array<Tri>;
// Tile k = view·tiles + tile lists tris[ranges[k] .. ranges[k + 1]].
@group(0) @binding(2) var<storage, read> ranges: array<u32>;
// Per pixel [views, H, W]: (tri_id as i32 bits, b0, b1, depth) as bits (u32 keeps −1 exact).
@group(0) @binding(3) var<storage, read_write> hits: array<vec4<u32>>;

const MESH_TILE: u32 = 16u;

@compute @workgroup_size(16, 16, 1)
fn mesh_raster(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let tiles = R.tiles_x * R.tiles_y;
    let k = wid.y * nwg.x + wid.x; // view·tiles + tile
    if k >= R.views * tiles {
        return;
    }
    let v = k / tiles;
    let t = k % tiles;
    let x = (t % R.tiles_x) * MESH_TILE + lid.x;
    let y = (t / R.tiles_x) * MESH_TILE + lid.y;
    if x >= R.width || y >= R.height {
        return;
    }
    let lx = f32(lid.x);
    let ly = f32(lid.y);
    var best_id = -1;
    var best = vec3<f32>(0.0, 0.0, inf_f32()); // (b0, b1, depth)
    let end = ranges[k + 1u];
    for (var i = ranges[k]; i < end; i = i + 1u) {
        let tri = tris[i];
        let bx = tri.info.y;
        let by = tri.info.z;
        if x < (bx & 0xffffu) || x > (bx >> 16u) || y < (by & 0xffffu) || y > (by >> 16u) {
            continue;
        }
        let e = tri.a.xyz + lx * tri.b.xyz + ly * tri.c.xyz;
        let e0 = e.x;
        let e1 = e.y;
        let e2 = e.z;
        let inside = (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0);
        let s = e0 + e1 + e2;
        if !inside || s == 0.0 {
            continue;
        }
        let z = tri.a.w / s;
        // Strictly nearer: ties keep the lower id (the list ascends in id).
        if z < best.z {
            best = vec3<f32>(e0 / s, e1 / s, z);
            best_id = i32(tri.info.x);
        }
    }
    var out = vec4<u32>(bitcast<u32>(-1), 0u, 0u, 0u);
    if best_id >= 0 {
        out = vec4<u32>(bitcast<u32>(best_id), bitcast<u32>(best.x), bitcast<u32>(best.y), bitcast<u32>(best.z));
    }
    hits[(v * R.height + y) * R.width + x] = out;
}
