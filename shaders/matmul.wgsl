// Batched matmul `[…, m, k] @ […, k, n] → […, m, n]` (output contiguous). Operands are read through
// strides, so transposed views and broadcast batch dims (stride 0) cost no copy.
//
// Each workgroup computes a 64×64 output tile; its 16×16 invocations each own a 4×4 register block
// (rows ty + 16i, columns tx + 16j, so neighbouring invocations read neighbouring tile entries).
// The k dimension is walked in slabs of 16 staged through workgroup memory: 2 × 64×16 f32 = 8 KiB,
// half the 16 KiB WebGPU baseline. Edges are zero-padded on load, so any m, n, k work.

const TILE: u32 = 64u;
const SLAB: u32 = 16u;

struct Matmul {
    m: u32,
    n: u32,
    k: u32,
    batch_rank: u32,
    a_row_stride: u32,
    a_col_stride: u32,
    b_row_stride: u32,
    b_col_stride: u32,
    a_offset: u32,
    b_offset: u32,
    // First batch index of this dispatch (batches beyond 65535 take several dispatches).
    batch_base: u32,
    // matmul_small: batch · m · n, the invocation count.
    total: u32,
    // Up to 4 batch dims (merged on the host) with each operand's batch strides.
    batch_shape: vec4<u32>,
    a_batch_strides: vec4<u32>,
    b_batch_strides: vec4<u32>,
}

@group(0) @binding(0) var<uniform> P: Matmul;
@group(0) @binding(1) var<storage, read> a_buf: array<f32>;
@group(0) @binding(2) var<storage, read> b_buf: array<f32>;
@group(0) @binding(3) var<storage, read_write> out_buf: array<f32>;

// a_tile[kk * TILE + row], b_tile[kk * TILE + col]
var<workgroup> a_tile: array<f32, 1024>;
var<workgroup> b_tile: array<f32, 1024>;

// Offsets of batch `batch`'s matrices in a_buf and b_buf.
fn batch_offsets(batch: u32) -> vec2<u32> {
    var off = vec2<u32>(P.a_offset, P.b_offset);
    var rem = batch;
    var d = P.batch_rank;
    loop {
        if d == 0u {
            break;
        }
        d = d - 1u;
        let c = rem % P.batch_shape[d];
        rem = rem / P.batch_shape[d];
        off = off + c * vec2<u32>(P.a_batch_strides[d], P.b_batch_strides[d]);
    }
    return off;
}

@compute @workgroup_size(16, 16)
fn matmul(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let batch = P.batch_base + wid.z;
    let offs = batch_offsets(batch);
    let a_off = offs.x;
    let b_off = offs.y;
    let row0 = wid.y * TILE;
    let col0 = wid.x * TILE;
    let tx = lid3.x;
    let ty = lid3.y;

    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i = i + 1u) {
        acc[i] = vec4<f32>(0.0);
    }

    let slabs = (P.k + SLAB - 1u) / SLAB;
    for (var s = 0u; s < slabs; s = s + 1u) {
        let k0 = s * SLAB;
        for (var l = 0u; l < 4u; l = l + 1u) {
            let idx = lid + l * 256u;
            // A: 64 rows × 16 k, row-major in idx.
            let ar = idx / SLAB;
            let ak = idx % SLAB;
            let gr = row0 + ar;
            let gk = k0 + ak;
            var av = 0.0;
            if gr < P.m && gk < P.k {
                av = a_buf[a_off + gr * P.a_row_stride + gk * P.a_col_stride];
            }
            a_tile[ak * TILE + ar] = av;
            // B: 16 k × 64 columns, row-major in idx.
            let bk = idx / TILE;
            let bc = idx % TILE;
            let hk = k0 + bk;
            let gc = col0 + bc;
            var bv = 0.0;
            if hk < P.k && gc < P.n {
                bv = b_buf[b_off + hk * P.b_row_stride + gc * P.b_col_stride];
            }
            b_tile[bk * TILE + bc] = bv;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < SLAB; kk = kk + 1u) {
            let a = vec4<f32>(a_tile[kk * TILE + ty], a_tile[kk * TILE + ty + 16u], a_tile[kk * TILE + ty + 32u], a_tile[kk * TILE + ty + 48u]);
            let b = vec4<f32>(b_tile[kk * TILE + tx], b_tile[kk * TILE + tx + 16u], b_tile[kk * TILE + tx + 32u], b_tile[kk * TILE + tx + 48u]);
            acc[0] = acc[0] + a.x * b;
            acc[1] = acc[1] + a.y * b;
            acc[2] = acc[2] + a.z * b;
            acc[3] = acc[3] + a.w * b;
        }
        workgroupBarrier();
    }

    let out_base = batch * P.m * P.n;
    for (var i = 0u; i < 4u; i = i + 1u) {
        let r = row0 + ty + 16u * i;
        if r < P.m {
            for (var j = 0u; j < 4u; j = j + 1u) {
                let c = col0 + tx + 16u * j;
                if c < P.n {
                    out_buf[out_base + r * P.n + c] = acc[i][j];
                }
            }
        }
    }
}

// Skinny products (m or n below 16, where most of a 64×64 tile would idle, e.g. matrix–vector
// and batches of tiny matrices): one invocation per output element over all batches.
@compute @workgroup_size(256)
fn matmul_small(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.total {
        return;
    }
    let mn = P.m * P.n;
    let offs = batch_offsets(i / mn);
    let r = (i % mn) / P.n;
    let c = i % P.n;
    var a_idx = offs.x + r * P.a_row_stride;
    var b_idx = offs.y + c * P.b_col_stride;
    var acc = 0.0;
    for (var kk = 0u; kk < P.k; kk = kk + 1u) {
        acc = acc + a_buf[a_idx] * b_buf[b_idx];
        a_idx = a_idx + P.a_col_stride;
        b_idx = b_idx + P.b_row_stride;
    }
    out_buf[i] = acc;
}
