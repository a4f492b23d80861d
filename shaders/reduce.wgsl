// Row reductions and softmax. The host permutes the reduced axes last and makes the input
// contiguous, so a reduction is over rows of `len` consecutive elements; softmax rows are strided
// (`inner` apart, the layout [outer, len, inner] of a contiguous tensor), so no transposes are needed.
//
// A row is handled by `lanes` invocations (a power of two ≤ 256 chosen by the host from the row
// length), so a workgroup serves 256 / lanes rows: one row per workgroup for long rows, many short
// rows per workgroup otherwise. Each lane folds a strided slice of its row, then a tree reduction
// over the row's segment of workgroup memory combines the lanes. Lanes of rows past the end still
// take part in the barriers (uniform control flow) but read and write nothing.

const WG: u32 = 256u;

struct Rows {
    rows: u32,
    len: u32,
    // reduce: ReduceOp code (0 sum, 1 mean, 2 max, 3 min, 4 var, 5 logsumexp); softmax: 1 = log.
    op: u32,
    // reduce: 1 = unbiased variance; softmax: elements between consecutive members of a row.
    extra: u32,
    // Offsets of the (contiguous) inputs in their buffers; the output starts at 0.
    x_offset: u32,
    g_offset: u32,
    lanes: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> P: Rows;
@group(0) @binding(1) var<storage, read> x_buf: array<f32>;
@group(0) @binding(2) var<storage, read> g_buf: array<f32>;
@group(0) @binding(3) var<storage, read_write> out_buf: array<f32>;

var<workgroup> partial: array<f32, WG>;

const K_SUM: u32 = 0u;
const K_MAX: u32 = 1u;
const K_MIN: u32 = 2u;

// NaN-propagating max/min, as the CPU folds (`v > m || v.is_nan()`).
fn combine(kind: u32, a: f32, b: f32) -> f32 {
    switch kind {
        case 1u: {
            return select(a, b, b > a || is_nan(b));
        }
        case 2u: {
            return select(a, b, b < a || is_nan(b));
        }
        default: {
            return a + b;
        }
    }
}

// Where an invocation works: its row, its lane in the row, and the number of elements it may
// touch (0 for rows past the end).
struct Slot {
    row: u32,
    lane: u32,
    len: u32,
}

fn slot(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> Slot {
    let lanes = P.lanes;
    let row = (wid.y * nwg.x + wid.x) * (WG / lanes) + lid / lanes;
    return Slot(row, lid % lanes, select(0u, P.len, row < P.rows));
}

// Tree reduction over the lanes of each row; every lane gets its row's result. Must be called in
// uniform control flow.
fn lanes_reduce(kind: u32, lid: u32, lane: u32, v: f32) -> f32 {
    partial[lid] = v;
    workgroupBarrier();
    var s = P.lanes / 2u;
    loop {
        if s == 0u {
            break;
        }
        if lane < s {
            partial[lid] = combine(kind, partial[lid], partial[lid + s]);
        }
        workgroupBarrier();
        s = s / 2u;
    }
    let r = partial[lid - lane];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(256)
fn reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let at = slot(wid, nwg, lid);
    let base = P.x_offset + at.row * P.len;
    let n = f32(P.len);
    let step = P.lanes;
    var r: f32;
    switch P.op {
        case 2u, 3u: {
            let kind = select(K_MIN, K_MAX, P.op == 2u);
            var m = select(inf_f32(), -inf_f32(), P.op == 2u);
            for (var i = at.lane; i < at.len; i = i + step) {
                m = combine(kind, m, x_buf[base + i]);
            }
            r = lanes_reduce(kind, lid, at.lane, m);
        }
        case 4u: {
            // Two passes (mean, then squared deviations), as the CPU: no cancellation of E[x²] − E[x]².
            var s = 0.0;
            for (var i = at.lane; i < at.len; i = i + step) {
                s = s + x_buf[base + i];
            }
            let mean = lanes_reduce(K_SUM, lid, at.lane, s) / n;
            var ss = 0.0;
            for (var i = at.lane; i < at.len; i = i + step) {
                let d = x_buf[base + i] - mean;
                ss = ss + d * d;
            }
            r = lanes_reduce(K_SUM, lid, at.lane, ss) / (n - f32(P.extra));
        }
        case 5u: {
            // The CPU's max for logsumexp skips NaN (`v > m`); a NaN then poisons the sum.
            var m = -inf_f32();
            for (var i = at.lane; i < at.len; i = i + step) {
                let v = x_buf[base + i];
                m = select(m, v, v > m);
            }
            let mx = lanes_reduce(K_MAX, lid, at.lane, m);
            var s = 0.0;
            for (var i = at.lane; i < at.len; i = i + step) {
                s = s + exp(x_buf[base + i] - mx);
            }
            let total = lanes_reduce(K_SUM, lid, at.lane, s);
            r = select(mx + log(total), mx, abs(mx) == inf_f32());
        }
        default: {
            var s = 0.0;
            for (var i = at.lane; i < at.len; i = i + step) {
                s = s + x_buf[base + i];
            }
            r = lanes_reduce(K_SUM, lid, at.lane, s);
            if P.op == 1u {
                r = r / n;
            }
        }
    }
    if at.lane == 0u && at.row < P.rows {
        out_buf[at.row] = r;
    }
}

// Start of row `row` of a contiguous [outer, len, inner] tensor; members are `inner` apart.
fn softmax_base(row: u32) -> u32 {
    let inner = P.extra;
    return (row / inner) * P.len * inner + row % inner;
}

// Max-subtracted softmax / log-softmax, as `Tensor::softmax` on the CPU.
@compute @workgroup_size(256)
fn softmax(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let at = slot(wid, nwg, lid);
    let base = softmax_base(at.row);
    let st = P.extra;
    let step = P.lanes;
    var m = -inf_f32();
    for (var i = at.lane; i < at.len; i = i + step) {
        let v = x_buf[P.x_offset + base + i * st];
        m = select(m, v, v > m);
    }
    let mx = lanes_reduce(K_MAX, lid, at.lane, m);
    var s = 0.0;
    for (var i = at.lane; i < at.len; i = i + step) {
        s = s + exp(x_buf[P.x_offset + base + i * st] - mx);
    }
    let total = lanes_reduce(K_SUM, lid, at.lane, s);
    let log_total = log(total);
    let inv = 1.0 / total;
    for (var i = at.lane; i < at.len; i = i + step) {
        let v = x_buf[P.x_offset + base + i * st] - mx;
        out_buf[base + i * st] = select(exp(v) * inv, v - log_total, P.op == 1u);
    }
}

// Fused backward from the output y: softmax `y ⊙ (g − Σ g⊙y)`, log-softmax `g − exp(y) Σ g`.
@compute @workgroup_size(256)
fn softmax_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let at = slot(wid, nwg, lid);
    let base = softmax_base(at.row);
    let st = P.extra;
    let step = P.lanes;
    let log_mode = P.op == 1u;
    var s = 0.0;
    for (var i = at.lane; i < at.len; i = i + step) {
        let j = base + i * st;
        let g = g_buf[P.g_offset + j];
        s = s + select(x_buf[P.x_offset + j] * g, g, log_mode);
    }
    let total = lanes_reduce(K_SUM, lid, at.lane, s);
    for (var i = at.lane; i < at.len; i = i + step) {
        let j = base + i * st;
        let y = x_buf[P.x_offset + j];
        let g = g_buf[P.g_offset + j];
        out_buf[j] = select(y * (g - total), g - exp(y) * total, log_mode);
    }
}
