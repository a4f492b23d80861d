// Memory-efficient scaled-dot-product attention, forward: softmax(q·kᵀ·scale [+ causal mask])·v
// without the Lq×Lk score matrix, by FlashAttention's tiling and online softmax (Dao et al. 2022),
// as the CPU kernel (crates/tensor/src/ops/attention.rs). Scores are kept in base 2 (q·k scaled by
// scale·log2 e, then exp2), and the row log-sum-exp is returned in natural log for the backward.
//
// A workgroup owns BQ = 16 query rows of one (batch, head); its 256 invocations are 16 per row.
// For each tile of BK = 32 keys:
//   1. S = q·kᵀ for the 16×32 tile: the head dim is walked in chunks of 32 through workgroup
//      memory (q chunk 16×32, k chunk 32×32); each invocation accumulates 2 scores.
//   2. One invocation per row folds the tile into the running max m and sum l, turns S into
//      P = exp2(S − m_new) and records the rescale factor exp2(m_old − m_new).
//   3. out_acc = out_acc·rescale + P·v, v walked in chunks of 32 columns through workgroup memory;
//      each invocation owns the output columns ≡ lane (mod 16) of its row, in registers.
// Workgroup memory: 16·32 + 32·32 + 16·32 + 32·32 + 3·16 floats ≈ 12.2 KiB (WebGPU's baseline is
// 16 KiB). Any strides (permuted [B, L, H, D] inputs, broadcast heads) are read in place.
//
// Causal masking is torch's `is_causal`: query i sees keys j ≤ i; key tiles past a workgroup's
// last query are skipped. Every row sees key 0, so l > 0.

const BQ: u32 = 16u;
const BK: u32 = 32u;
const DC: u32 = 32u;
const LANES: u32 = 16u;
// Output columns per invocation: Dv ≤ LANES · MAX_COLS (checked on the host).
const MAX_COLS: u32 = 16u;

struct Attention {
    b: u32,
    h: u32,
    lq: u32,
    lk: u32,
    d: u32,
    dv: u32,
    causal: u32,
    // scale · log2(e)
    c2: f32,
    q_offset: u32,
    k_offset: u32,
    v_offset: u32,
    _pad: u32,
    // Element strides of the [B, H, L, D] views.
    q_strides: vec4<u32>,
    k_strides: vec4<u32>,
    v_strides: vec4<u32>,
}

@group(0) @binding(0) var<uniform> P: Attention;
@group(0) @binding(1) var<storage, read> q_buf: array<f32>;
@group(0) @binding(2) var<storage, read> k_buf: array<f32>;
@group(0) @binding(3) var<storage, read> v_buf: array<f32>;
@group(0) @binding(4) var<storage, read_write> out_buf: array<f32>;
@group(0) @binding(5) var<storage, read_write> lse_buf: array<f32>;

var<workgroup> q_tile: array<f32, 512>;
var<workgroup> k_tile: array<f32, 1024>;
var<workgroup> s_tile: array<f32, 512>;
var<workgroup> v_tile: array<f32, 1024>;
var<workgroup> row_max: array<f32, 16>;
var<workgroup> row_sum: array<f32, 16>;
var<workgroup> row_scale: array<f32, 16>;

@compute @workgroup_size(256)
fn sdpa_forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let q_tiles = (P.lq + BQ - 1u) / BQ;
    let g = wid.y * nwg.x + wid.x;
    // Workgroups past the end still run the loops (uniform control flow) but load and store nothing.
    let live = g < P.b * P.h * q_tiles;
    let bh = min(g / q_tiles, P.b * P.h - 1u);
    let bi = bh / P.h;
    let hi = bh % P.h;
    let q0 = (g % q_tiles) * BQ;
    let r = lid / LANES;
    let lane = lid % LANES;
    let qi = q0 + r;
    let q_base = P.q_offset + bi * P.q_strides.x + hi * P.q_strides.y;
    let k_base = P.k_offset + bi * P.k_strides.x + hi * P.k_strides.y;
    let v_base = P.v_offset + bi * P.v_strides.x + hi * P.v_strides.y;

    var acc: array<f32, MAX_COLS>;
    for (var c = 0u; c < MAX_COLS; c = c + 1u) {
        acc[c] = 0.0;
    }
    if lid < BQ {
        row_max[lid] = -inf_f32();
        row_sum[lid] = 0.0;
    }
    // Key tiles this workgroup needs: all, or (causal) those starting at or before its last query.
    var k_end = P.lk;
    if P.causal != 0u {
        k_end = min(P.lk, q0 + BQ);
    }
    for (var k0 = 0u; k0 < k_end; k0 = k0 + BK) {
        // 1. Scores of (row r, keys k0 + lane and k0 + lane + 16).
        var s0 = 0.0;
        var s1 = 0.0;
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < BQ * DC; t = t + 256u) {
                let row = q0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && row < P.lq && dd < P.d {
                    v = q_buf[q_base + row * P.q_strides.z + dd * P.q_strides.w];
                }
                q_tile[t] = v;
            }
            for (var t = lid; t < BK * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && dd < P.d {
                    v = k_buf[k_base + key * P.k_strides.z + dd * P.k_strides.w];
                }
                k_tile[t] = v;
            }
            workgroupBarrier();
            for (var dd = 0u; dd < DC; dd = dd + 1u) {
                let qv = q_tile[r * DC + dd];
                s0 = s0 + qv * k_tile[lane * DC + dd];
                s1 = s1 + qv * k_tile[(lane + LANES) * DC + dd];
            }
        }
        let j0 = k0 + lane;
        let j1 = j0 + LANES;
        let masked0 = j0 >= P.lk || (P.causal != 0u && j0 > qi);
        let masked1 = j1 >= P.lk || (P.causal != 0u && j1 > qi);
        s_tile[r * BK + lane] = select(s0 * P.c2, -inf_f32(), masked0);
        s_tile[r * BK + lane + LANES] = select(s1 * P.c2, -inf_f32(), masked1);
        workgroupBarrier();
        // 2. Online softmax, one invocation per row.
        if lid < BQ {
            let m_old = row_max[lid];
            var m = m_old;
            for (var j = 0u; j < BK; j = j + 1u) {
                m = max(m, s_tile[lid * BK + j]);
            }
            var sum = 0.0;
            if m == -inf_f32() {
                // Nothing visible yet (a causal tile past this row): no change.
                for (var j = 0u; j < BK; j = j + 1u) {
                    s_tile[lid * BK + j] = 0.0;
                }
                row_scale[lid] = 1.0;
            } else {
                for (var j = 0u; j < BK; j = j + 1u) {
                    let p = exp2(s_tile[lid * BK + j] - m);
                    s_tile[lid * BK + j] = p;
                    sum = sum + p;
                }
                let scale = exp2(m_old - m);
                row_scale[lid] = scale;
                row_sum[lid] = row_sum[lid] * scale + sum;
                row_max[lid] = m;
            }
        }
        // 3. out_acc = out_acc·scale + P·v over chunks of 32 value columns.
        for (var c0 = 0u; c0 < P.dv; c0 = c0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < BK * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let cc = c0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && cc < P.dv {
                    v = v_buf[v_base + key * P.v_strides.z + cc * P.v_strides.w];
                }
                v_tile[t] = v;
            }
            workgroupBarrier();
            let scale = row_scale[r];
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = lane + hh * LANES;
                let slot = (c0 / DC) * 2u + hh;
                var a = acc[slot] * scale;
                for (var j = 0u; j < BK; j = j + 1u) {
                    a = a + s_tile[r * BK + j] * v_tile[j * DC + col];
                }
                acc[slot] = a;
            }
        }
        workgroupBarrier();
    }
    if live && qi < P.lq {
        let l = row_sum[r];
        let o_base = (bh * P.lq + qi) * P.dv;
        for (var c0 = 0u; c0 < P.dv; c0 = c0 + DC) {
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = c0 + lane + hh * LANES;
                if col < P.dv {
                    out_buf[o_base + col] = acc[(c0 / DC) * 2u + hh] / l;
                }
            }
        }
        if lane == 0u {
            // Natural-log lse from the base-2 running max and sum.
            lse_buf[bh * P.lq + qi] = (row_max[r] + log2(l)) * 0.6931471805599453;
        }
    }
}
