// Group norm and layer norm, forward (with the saved statistics) and fused backward. Both are the
// same computation over "blocks" of `len` consecutive elements of a contiguous input: a (sample,
// group) of group norm ([N, C, S] with C/G channels of S elements per block) or a row of layer norm.
// They differ only in which affine parameter an element uses: channel `(block % groups)·cpg + i / S`
// for group norm, element `i` of the row for layer norm (`inner` = 0).
//
// Statistics are two-pass (mean, then squared deviations: no E[x²] − E[x]² cancellation) with the
// biased variance, as the CPU kernels; the CPU accumulates in f64, here f32 with per-lane partial
// sums and a tree reduction. A block is handled by `lanes` invocations (a power of two ≤ 256 chosen
// by the host, as in reduce.wgsl), so short rows share a workgroup. Lanes of blocks past the end
// take part in the barriers (uniform control flow) but read and write nothing.

const WG: u32 = 256u;

struct Norm {
    blocks: u32,
    len: u32,
    // Group norm: elements per channel (S ≥ 1); layer norm: 0.
    inner: u32,
    groups: u32,
    cpg: u32,
    // Bit 0: a weight is bound; bit 1: a bias is bound.
    flags: u32,
    eps: f32,
    lanes: u32,
    // Offsets of x, dy, weight and bias in their buffers (outputs start at 0).
    x_offset: u32,
    g_offset: u32,
    w_offset: u32,
    b_offset: u32,
    // Weight gradients: rows per chunk of the layer-norm column sums, and the channel count.
    chunk: u32,
    channels: u32,
    // Offsets of the saved mean and rstd (backward).
    m_offset: u32,
    r_offset: u32,
}

@group(0) @binding(0) var<uniform> P: Norm;
@group(0) @binding(1) var<storage, read> x_buf: array<f32>;
@group(0) @binding(2) var<storage, read> dy_buf: array<f32>;
@group(0) @binding(3) var<storage, read> w_buf: array<f32>;
@group(0) @binding(4) var<storage, read> b_buf: array<f32>;
@group(0) @binding(5) var<storage, read> mean_in: array<f32>;
@group(0) @binding(6) var<storage, read> rstd_in: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_buf: array<f32>;
@group(0) @binding(8) var<storage, read_write> mean_out: array<f32>;
@group(0) @binding(9) var<storage, read_write> rstd_out: array<f32>;
// Weight-gradient partial sums: Σ dy·x̂ and Σ dy.
@group(0) @binding(10) var<storage, read_write> dw_out: array<f32>;
@group(0) @binding(11) var<storage, read_write> db_out: array<f32>;

var<workgroup> part_a: array<f32, WG>;
var<workgroup> part_b: array<f32, WG>;

struct Slot {
    block: u32,
    lane: u32,
    // Elements this invocation may touch: 0 for blocks past the end.
    len: u32,
}

fn slot(wid: vec3<u32>, nwg: vec3<u32>, lid: u32, count: u32, len: u32) -> Slot {
    let lanes = P.lanes;
    let block = (wid.y * nwg.x + wid.x) * (WG / lanes) + lid / lanes;
    return Slot(block, lid % lanes, select(0u, len, block < count));
}

// Sums of `a` and `b` over the lanes of each block (tree reduction); every lane gets its block's
// sums. Must be called in uniform control flow.
fn lanes_sum2(lid: u32, lane: u32, a: f32, b: f32) -> vec2<f32> {
    part_a[lid] = a;
    part_b[lid] = b;
    workgroupBarrier();
    var s = P.lanes / 2u;
    loop {
        if s == 0u {
            break;
        }
        if lane < s {
            part_a[lid] = part_a[lid] + part_a[lid + s];
            part_b[lid] = part_b[lid] + part_b[lid + s];
        }
        workgroupBarrier();
        s = s / 2u;
    }
    let r = vec2<f32>(part_a[lid - lane], part_b[lid - lane]);
    workgroupBarrier();
    return r;
}

// Index of the affine parameter of element `i` of `block`.
fn param_index(block: u32, i: u32) -> u32 {
    if P.inner == 0u {
        return i;
    }
    return (block % P.groups) * P.cpg + i / P.inner;
}

fn weight(block: u32, i: u32) -> f32 {
    if (P.flags & 1u) == 0u {
        return 1.0;
    }
    return w_buf[P.w_offset + param_index(block, i)];
}

fn bias(block: u32, i: u32) -> f32 {
    if (P.flags & 2u) == 0u {
        return 0.0;
    }
    return b_buf[P.b_offset + param_index(block, i)];
}

@compute @workgroup_size(256)
fn norm_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let at = slot(wid, nwg, lid, P.blocks, P.len);
    let base = at.block * P.len;
    let step = P.lanes;
    // An empty block has mean 0 and variance 0 (the CPU divides by max(len, 1)).
    let n = f32(max(P.len, 1u));
    var s = 0.0;
    for (var i = at.lane; i < at.len; i = i + step) {
        s = s + x_buf[P.x_offset + base + i];
    }
    let mean = lanes_sum2(lid, at.lane, s, 0.0).x / n;
    var ss = 0.0;
    for (var i = at.lane; i < at.len; i = i + step) {
        let d = x_buf[P.x_offset + base + i] - mean;
        ss = ss + d * d;
    }
    let variance = lanes_sum2(lid, at.lane, ss, 0.0).x / n;
    let rstd = 1.0 / sqrt(variance + P.eps);
    for (var i = at.lane; i < at.len; i = i + step) {
        let x = x_buf[P.x_offset + base + i];
        var y: f32;
        if P.inner == 0u {
            y = (x - mean) * rstd * weight(at.block, i) + bias(at.block, i);
        } else {
            // Group norm's fused form y = x·a + (b − mean·a), a = rstd·w, as the CPU.
            let a = rstd * weight(at.block, i);
            y = x * a + (bias(at.block, i) - mean * a);
        }
        out_buf[base + i] = y;
    }
    if at.lane == 0u && at.block < P.blocks {
        mean_out[at.block] = mean;
        rstd_out[at.block] = rstd;
    }
}

// Input gradient of one block. With g = dy·w and x̂ = (x − mean)·rstd over the block's M elements:
// dx = rstd·(g − mean(g) − x̂·mean(g·x̂)), evaluated as the CPU does,
// dx = (rstd·w)·dy − rstd²·mean(g·x̂)·(x − mean) − rstd·mean(g).
@compute @workgroup_size(256)
fn norm_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let at = slot(wid, nwg, lid, P.blocks, P.len);
    let base = at.block * P.len;
    let step = P.lanes;
    let n = f32(max(P.len, 1u));
    var mean = 0.0;
    var rstd = 0.0;
    if at.block < P.blocks {
        mean = mean_in[P.m_offset + at.block];
        rstd = rstd_in[P.r_offset + at.block];
    }
    var sg = 0.0;
    var sgx = 0.0;
    for (var i = at.lane; i < at.len; i = i + step) {
        let g = dy_buf[P.g_offset + base + i] * weight(at.block, i);
        sg = sg + g;
        sgx = sgx + g * (x_buf[P.x_offset + base + i] - mean);
    }
    let sums = lanes_sum2(lid, at.lane, sg, sgx);
    let mg = sums.x / n;
    let mgx = sums.y * rstd / n;
    let bcoef = -rstd * rstd * mgx;
    let ccoef = -rstd * mg;
    for (var i = at.lane; i < at.len; i = i + step) {
        let x = x_buf[P.x_offset + base + i];
        let dy = dy_buf[P.g_offset + base + i];
        out_buf[base + i] = rstd * weight(at.block, i) * dy + bcoef * (x - mean) + ccoef;
    }
}

// Group norm weight gradients, first stage: for each (sample, channel) row of S elements,
// Σ dy·(x − mean)·rstd and Σ dy into dw_out / db_out [N, C] (the host then sums over samples).
@compute @workgroup_size(256)
fn group_norm_channel_sums(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let rows = P.blocks / P.groups * P.channels;
    let at = slot(wid, nwg, lid, rows, P.inner);
    let base = at.block * P.inner;
    let step = P.lanes;
    // Row (n, c) belongs to block (n, c / cpg).
    let stat = (at.block / P.channels) * P.groups + (at.block % P.channels) / P.cpg;
    var mean = 0.0;
    var rstd = 0.0;
    if at.block < rows {
        mean = mean_in[P.m_offset + stat];
        rstd = rstd_in[P.r_offset + stat];
    }
    var sdy = 0.0;
    var sdyx = 0.0;
    for (var i = at.lane; i < at.len; i = i + step) {
        let dy = dy_buf[P.g_offset + base + i];
        sdy = sdy + dy;
        sdyx = sdyx + dy * (x_buf[P.x_offset + base + i] - mean);
    }
    let sums = lanes_sum2(lid, at.lane, sdy, sdyx);
    if at.lane == 0u && at.block < rows {
        db_out[at.block] = sums.x;
        dw_out[at.block] = sums.y * rstd;
    }
}

// Layer norm weight gradients, first stage: one invocation per (chunk of `chunk` rows, column)
// sums dy·x̂ and dy over its rows in order into dw_out / db_out [chunks, len] (the host then sums
// over chunks). Neighbouring invocations read neighbouring columns, so loads coalesce.
@compute @workgroup_size(256)
fn layer_norm_column_sums(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg);
    let chunks = (P.blocks + P.chunk - 1u) / P.chunk;
    if t >= chunks * P.len {
        return;
    }
    let col = t % P.len;
    let k = t / P.len;
    let r0 = k * P.chunk;
    let r1 = min(r0 + P.chunk, P.blocks);
    var sdy = 0.0;
    var sdyx = 0.0;
    for (var r = r0; r < r1; r = r + 1u) {
        let j = r * P.len + col;
        let dy = dy_buf[P.g_offset + j];
        sdy = sdy + dy;
        sdyx = sdyx + dy * (x_buf[P.x_offset + j] - mean_in[P.m_offset + r]) * rstd_in[P.r_offset + r];
    }
    db_out[t] = sdy;
    dw_out[t] = sdyx;
}
