// Memory-efficient scaled-dot-product attention, backward (FlashAttention-2, Dao 2023): the
// probabilities are recomputed tile by tile from the forward's saved row log-sum-exp, as the CPU
// kernel (crates/tensor/src/ops/attention.rs), never materialising the Lq×Lk matrices.
//
//   P = exp2(q·kᵀ·c2 − lse·log2 e)   (c2 = scale·log2 e; masked entries 0)
//   D = rowsum(dO ∘ O)              (sdpa_backward_delta, one invocation per query row)
//   dP = dO·vᵀ,  dS = P ∘ (dP − D)·scale
//   dQ = dS·k                       (sdpa_backward_dq: a workgroup owns 16 query rows)
//   dV = Pᵀ·dO,  dK = dSᵀ·q          (sdpa_backward_dkdv: a workgroup owns 16 key rows)
//
// Every gradient element is accumulated by one invocation in a fixed order (no atomics, nothing
// shared across workgroups), so results are deterministic. A workgroup's 256 invocations are 16
// per owned row; each accumulates 2 entries of the 16×32 score tile and owns the gradient columns
// ≡ lane (mod 16) of its row in registers (head dims ≤ 256, checked on the host). Operands stream
// through workgroup memory in chunks of 32 columns: 512 + 1024 + 512 + 512 + 64 floats ≈ 10.3 KiB
// (WebGPU's baseline is 16 KiB). q, k, v, dO and O are read in place through their strides.
//
// Causal masking is torch's `is_causal`: query i sees keys j ≤ i (top-left aligned).

const ROWS: u32 = 16u;
const TILE: u32 = 32u;
const DC: u32 = 32u;
const LANES: u32 = 16u;
const MAX_COLS: u32 = 16u;
const LOG2E: f32 = 1.4426950408889634;

struct AttentionBwd {
    b: u32,
    h: u32,
    lq: u32,
    lk: u32,
    d: u32,
    dv: u32,
    causal: u32,
    // scale · log2(e)
    c2: f32,
    scale: f32,
    q_offset: u32,
    k_offset: u32,
    v_offset: u32,
    g_offset: u32,
    o_offset: u32,
    // Element offset of the log-sum-exp [B, H, Lq] (contiguous from there).
    l_offset: u32,
    _pad1: u32,
    // Element strides of the [B, H, L, D] views (g is the output gradient dO, o the output).
    q_strides: vec4<u32>,
    k_strides: vec4<u32>,
    v_strides: vec4<u32>,
    g_strides: vec4<u32>,
    o_strides: vec4<u32>,
}

@group(0) @binding(0) var<uniform> P: AttentionBwd;
@group(0) @binding(1) var<storage, read> q_buf: array<f32>;
@group(0) @binding(2) var<storage, read> k_buf: array<f32>;
@group(0) @binding(3) var<storage, read> v_buf: array<f32>;
@group(0) @binding(4) var<storage, read> g_buf: array<f32>;
@group(0) @binding(5) var<storage, read> lse_buf: array<f32>;
@group(0) @binding(6) var<storage, read> delta_buf: array<f32>;
@group(0) @binding(7) var<storage, read> o_buf: array<f32>;
@group(0) @binding(8) var<storage, read_write> delta_out: array<f32>;
@group(0) @binding(9) var<storage, read_write> dq_buf: array<f32>;
@group(0) @binding(10) var<storage, read_write> dk_buf: array<f32>;
@group(0) @binding(11) var<storage, read_write> dv_buf: array<f32>;

// Operand chunks: `a_tile` holds 16 rows × 32 columns of the owned side, `b_tile` 32 × 32 of the
// other side; `p_tile` and `ds_tile` the 16×32 probabilities and score gradients.
var<workgroup> a_tile: array<f32, 512>;
var<workgroup> b_tile: array<f32, 1024>;
var<workgroup> p_tile: array<f32, 512>;
var<workgroup> ds_tile: array<f32, 512>;
var<workgroup> lse2_s: array<f32, 32>;
var<workgroup> delta_s: array<f32, 32>;

fn base(off: u32, st: vec4<u32>, bi: u32, hi: u32) -> u32 {
    return off + bi * st.x + hi * st.y;
}

// D = rowsum(dO ∘ O), one invocation per (batch, head, query row).
@compute @workgroup_size(256)
fn sdpa_backward_delta(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = linear_id(gid, nwg);
    if row >= P.b * P.h * P.lq {
        return;
    }
    let bh = row / P.lq;
    let i = row % P.lq;
    let bi = bh / P.h;
    let hi = bh % P.h;
    let gb = base(P.g_offset, P.g_strides, bi, hi) + i * P.g_strides.z;
    let ob = base(P.o_offset, P.o_strides, bi, hi) + i * P.o_strides.z;
    var s = 0.0;
    for (var c = 0u; c < P.dv; c = c + 1u) {
        s = s + g_buf[gb + c * P.g_strides.w] * o_buf[ob + c * P.o_strides.w];
    }
    delta_out[row] = s;
}

// dQ for 16 query rows of one (batch, head), over every key tile they see.
@compute @workgroup_size(256)
fn sdpa_backward_dq(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let q_tiles = (P.lq + ROWS - 1u) / ROWS;
    let g = wid.y * nwg.x + wid.x;
    // Workgroups past the end still run the loops (uniform control flow) but load and store nothing.
    let live = g < P.b * P.h * q_tiles;
    let bh = min(g / q_tiles, P.b * P.h - 1u);
    let bi = bh / P.h;
    let hi = bh % P.h;
    let q0 = (g % q_tiles) * ROWS;
    let r = lid / LANES;
    let lane = lid % LANES;
    let qi = q0 + r;
    let q_base = base(P.q_offset, P.q_strides, bi, hi);
    let k_base = base(P.k_offset, P.k_strides, bi, hi);
    let v_base = base(P.v_offset, P.v_strides, bi, hi);
    let g_base = base(P.g_offset, P.g_strides, bi, hi);

    var acc: array<f32, MAX_COLS>;
    for (var c = 0u; c < MAX_COLS; c = c + 1u) {
        acc[c] = 0.0;
    }
    if lid < ROWS {
        var l = 0.0;
        var dl = 0.0;
        if live && q0 + lid < P.lq {
            l = lse_buf[P.l_offset + bh * P.lq + q0 + lid] * LOG2E;
            dl = delta_buf[bh * P.lq + q0 + lid];
        }
        lse2_s[lid] = l;
        delta_s[lid] = dl;
    }
    var k_end = P.lk;
    if P.causal != 0u {
        k_end = min(P.lk, q0 + ROWS);
    }
    for (var k0 = 0u; k0 < k_end; k0 = k0 + TILE) {
        // S = q·kᵀ for (row r, keys k0 + lane, k0 + lane + 16).
        var s0 = 0.0;
        var s1 = 0.0;
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < ROWS * DC; t = t + 256u) {
                let row = q0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && row < P.lq && dd < P.d {
                    v = q_buf[q_base + row * P.q_strides.z + dd * P.q_strides.w];
                }
                a_tile[t] = v;
            }
            for (var t = lid; t < TILE * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && dd < P.d {
                    v = k_buf[k_base + key * P.k_strides.z + dd * P.k_strides.w];
                }
                b_tile[t] = v;
            }
            workgroupBarrier();
            for (var dd = 0u; dd < DC; dd = dd + 1u) {
                let qv = a_tile[r * DC + dd];
                s0 = s0 + qv * b_tile[lane * DC + dd];
                s1 = s1 + qv * b_tile[(lane + LANES) * DC + dd];
            }
        }
        let j0 = k0 + lane;
        let j1 = j0 + LANES;
        let row_ok = live && qi < P.lq;
        let ok0 = row_ok && j0 < P.lk && !(P.causal != 0u && j0 > qi);
        let ok1 = row_ok && j1 < P.lk && !(P.causal != 0u && j1 > qi);
        let p0 = select(0.0, exp2(s0 * P.c2 - lse2_s[r]), ok0);
        let p1 = select(0.0, exp2(s1 * P.c2 - lse2_s[r]), ok1);
        // dP = dO·vᵀ over chunks of 32 value columns.
        var dp0 = 0.0;
        var dp1 = 0.0;
        for (var c0 = 0u; c0 < P.dv; c0 = c0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < ROWS * DC; t = t + 256u) {
                let row = q0 + t / DC;
                let cc = c0 + t % DC;
                var v = 0.0;
                if live && row < P.lq && cc < P.dv {
                    v = g_buf[g_base + row * P.g_strides.z + cc * P.g_strides.w];
                }
                a_tile[t] = v;
            }
            for (var t = lid; t < TILE * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let cc = c0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && cc < P.dv {
                    v = v_buf[v_base + key * P.v_strides.z + cc * P.v_strides.w];
                }
                b_tile[t] = v;
            }
            workgroupBarrier();
            for (var cc = 0u; cc < DC; cc = cc + 1u) {
                let gv = a_tile[r * DC + cc];
                dp0 = dp0 + gv * b_tile[lane * DC + cc];
                dp1 = dp1 + gv * b_tile[(lane + LANES) * DC + cc];
            }
        }
        let dl = delta_s[r];
        ds_tile[r * TILE + lane] = p0 * (dp0 - dl) * P.scale;
        ds_tile[r * TILE + lane + LANES] = p1 * (dp1 - dl) * P.scale;
        // dQ += dS·k over chunks of 32 head-dim columns.
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < TILE * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && dd < P.d {
                    v = k_buf[k_base + key * P.k_strides.z + dd * P.k_strides.w];
                }
                b_tile[t] = v;
            }
            workgroupBarrier();
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = lane + hh * LANES;
                let slot = (d0 / DC) * 2u + hh;
                var a = acc[slot];
                for (var j = 0u; j < TILE; j = j + 1u) {
                    a = a + ds_tile[r * TILE + j] * b_tile[j * DC + col];
                }
                acc[slot] = a;
            }
        }
    }
    if live && qi < P.lq {
        let o_base = (bh * P.lq + qi) * P.d;
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = d0 + lane + hh * LANES;
                if col < P.d {
                    dq_buf[o_base + col] = acc[(d0 / DC) * 2u + hh];
                }
            }
        }
    }
}

// dK and dV for 16 key rows of one (batch, head), over every query tile that sees them.
@compute @workgroup_size(256)
fn sdpa_backward_dkdv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let k_tiles = (P.lk + ROWS - 1u) / ROWS;
    let g = wid.y * nwg.x + wid.x;
    let live = g < P.b * P.h * k_tiles;
    let bh = min(g / k_tiles, P.b * P.h - 1u);
    let bi = bh / P.h;
    let hi = bh % P.h;
    let k0 = (g % k_tiles) * ROWS;
    let r = lid / LANES;
    let lane = lid % LANES;
    let kj = k0 + r;
    let q_base = base(P.q_offset, P.q_strides, bi, hi);
    let k_base = base(P.k_offset, P.k_strides, bi, hi);
    let v_base = base(P.v_offset, P.v_strides, bi, hi);
    let g_base = base(P.g_offset, P.g_strides, bi, hi);

    var acc_k: array<f32, MAX_COLS>;
    var acc_v: array<f32, MAX_COLS>;
    for (var c = 0u; c < MAX_COLS; c = c + 1u) {
        acc_k[c] = 0.0;
        acc_v[c] = 0.0;
    }
    // Causal: queries before the tile's first key see none of its keys.
    var i_start = 0u;
    if P.causal != 0u {
        i_start = k0;
    }
    for (var i0 = i_start; i0 < P.lq; i0 = i0 + TILE) {
        workgroupBarrier();
        if lid < TILE {
            var l = 0.0;
            var dl = 0.0;
            if live && i0 + lid < P.lq {
                l = lse_buf[P.l_offset + bh * P.lq + i0 + lid] * LOG2E;
                dl = delta_buf[bh * P.lq + i0 + lid];
            }
            lse2_s[lid] = l;
            delta_s[lid] = dl;
        }
        // Sᵀ = k·qᵀ for (key row r, queries i0 + lane, i0 + lane + 16).
        var s0 = 0.0;
        var s1 = 0.0;
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < ROWS * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && dd < P.d {
                    v = k_buf[k_base + key * P.k_strides.z + dd * P.k_strides.w];
                }
                a_tile[t] = v;
            }
            for (var t = lid; t < TILE * DC; t = t + 256u) {
                let row = i0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && row < P.lq && dd < P.d {
                    v = q_buf[q_base + row * P.q_strides.z + dd * P.q_strides.w];
                }
                b_tile[t] = v;
            }
            workgroupBarrier();
            for (var dd = 0u; dd < DC; dd = dd + 1u) {
                let kv = a_tile[r * DC + dd];
                s0 = s0 + kv * b_tile[lane * DC + dd];
                s1 = s1 + kv * b_tile[(lane + LANES) * DC + dd];
            }
        }
        let i_0 = i0 + lane;
        let i_1 = i_0 + LANES;
        let key_ok = live && kj < P.lk;
        let ok0 = key_ok && i_0 < P.lq && !(P.causal != 0u && kj > i_0);
        let ok1 = key_ok && i_1 < P.lq && !(P.causal != 0u && kj > i_1);
        let p0 = select(0.0, exp2(s0 * P.c2 - lse2_s[lane]), ok0);
        let p1 = select(0.0, exp2(s1 * P.c2 - lse2_s[lane + LANES]), ok1);
        p_tile[r * TILE + lane] = p0;
        p_tile[r * TILE + lane + LANES] = p1;
        // Per chunk of 32 value columns: dPᵀ += v·dOᵀ and dV += Pᵀ·dO.
        var dp0 = 0.0;
        var dp1 = 0.0;
        for (var c0 = 0u; c0 < P.dv; c0 = c0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < ROWS * DC; t = t + 256u) {
                let key = k0 + t / DC;
                let cc = c0 + t % DC;
                var v = 0.0;
                if live && key < P.lk && cc < P.dv {
                    v = v_buf[v_base + key * P.v_strides.z + cc * P.v_strides.w];
                }
                a_tile[t] = v;
            }
            for (var t = lid; t < TILE * DC; t = t + 256u) {
                let row = i0 + t / DC;
                let cc = c0 + t % DC;
                var v = 0.0;
                if live && row < P.lq && cc < P.dv {
                    v = g_buf[g_base + row * P.g_strides.z + cc * P.g_strides.w];
                }
                b_tile[t] = v;
            }
            workgroupBarrier();
            for (var cc = 0u; cc < DC; cc = cc + 1u) {
                let vv = a_tile[r * DC + cc];
                dp0 = dp0 + vv * b_tile[lane * DC + cc];
                dp1 = dp1 + vv * b_tile[(lane + LANES) * DC + cc];
            }
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = lane + hh * LANES;
                let slot = (c0 / DC) * 2u + hh;
                var a = acc_v[slot];
                for (var j = 0u; j < TILE; j = j + 1u) {
                    a = a + p_tile[r * TILE + j] * b_tile[j * DC + col];
                }
                acc_v[slot] = a;
            }
        }
        ds_tile[r * TILE + lane] = p0 * (dp0 - delta_s[lane]) * P.scale;
        ds_tile[r * TILE + lane + LANES] = p1 * (dp1 - delta_s[lane + LANES]) * P.scale;
        // dK += dSᵀ·q over chunks of 32 head-dim columns.
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            workgroupBarrier();
            for (var t = lid; t < TILE * DC; t = t + 256u) {
                let row = i0 + t / DC;
                let dd = d0 + t % DC;
                var v = 0.0;
                if live && row < P.lq && dd < P.d {
                    v = q_buf[q_base + row * P.q_strides.z + dd * P.q_strides.w];
                }
                b_tile[t] = v;
            }
            workgroupBarrier();
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = lane + hh * LANES;
                let slot = (d0 / DC) * 2u + hh;
                var a = acc_k[slot];
                for (var j = 0u; j < TILE; j = j + 1u) {
                    a = a + ds_tile[r * TILE + j] * b_tile[j * DC + col];
                }
                acc_k[slot] = a;
            }
        }
    }
    // Keys no query sees (causal, key ≥ Lq) keep zero gradients.
    if live && kj < P.lk {
        let kb = (bh * P.lk + kj) * P.d;
        for (var d0 = 0u; d0 < P.d; d0 = d0 + DC) {
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = d0 + lane + hh * LANES;
                if col < P.d {
                    dk_buf[kb + col] = acc_k[(d0 / DC) * 2u + hh];
                }
            }
        }
        let vb = (bh * P.lk + kj) * P.dv;
        for (var c0 = 0u; c0 < P.dv; c0 = c0 + DC) {
            for (var hh = 0u; hh < 2u; hh = hh + 1u) {
                let col = c0 + lane + hh * LANES;
                if col < P.dv {
                    dv_buf[vb + col] = acc_v[(c0 / DC) * 2u + hh];
                }
            }
        }
    }
}
