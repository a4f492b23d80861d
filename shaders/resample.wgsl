// Separable resampling of the last two dims: nearest 2× upsampling, bilinear resizing and 2-D
// padding (an index remap: one unit tap or none per output position) with their backward passes.
//
// Every one of these maps a source [planes, sh, sw] to a destination [planes, dh, dw] through two
// tap tables built on the host, one per axis: destination row `y` reads source rows
// `row_src[row_off[y] .. row_off[y + 1]]` with weights `row_w[..]`, likewise for columns, and
//     dst[p, y, x] = Σ_rows wr · (Σ_cols wc · src[p, r, c]).
// A backward pass is the same kernel with the transposed tables (each input position lists the
// outputs that read it, in increasing order), so gradients are gathered, not scattered: no atomics
// and a deterministic summation order. Bilinear taps come from the CPU's own tap function, so the
// forward evaluates the CPU's expression `(r0·l0 + r0'·l1)·a0 + (…)·a1` in the same order.
//
// Copy modes move elements bit for bit (padding and nearest upsampling work for every dtype):
// positions with no tap get 0. Mode 2 is 16-bit elements packed two per word (element 2k in the
// low half of word k), one invocation per output word.

struct Resample {
    planes: u32,
    sh: u32,
    sw: u32,
    dh: u32,
    dw: u32,
    // 0: weighted f32 sum; 1: copy 32-bit elements; 2: copy 16-bit elements.
    mode: u32,
    src_offset: u32,
    // Invocations: destination elements (modes 0, 1) or words (mode 2).
    total: u32,
    // Word offsets of the six tables in `taps`.
    row_off: u32,
    row_src: u32,
    row_w: u32,
    col_off: u32,
    col_src: u32,
    col_w: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> P: Resample;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read> taps: array<u32>;
@group(0) @binding(3) var<storage, read_write> dst: array<u32>;

// Source element index (without the offset) copied to destination element `i`, or 0xffffffff.
fn copy_source(i: u32) -> u32 {
    let x = i % P.dw;
    let t = i / P.dw;
    let y = t % P.dh;
    let p = t / P.dh;
    let r0 = taps[P.row_off + y];
    let c0 = taps[P.col_off + x];
    if r0 == taps[P.row_off + y + 1u] || c0 == taps[P.col_off + x + 1u] {
        return 0xffffffffu;
    }
    return (p * P.sh + taps[P.row_src + r0]) * P.sw + taps[P.col_src + c0];
}

fn load_half(idx: u32) -> u32 {
    return (src[idx >> 1u] >> ((idx & 1u) * 16u)) & 0xffffu;
}

@compute @workgroup_size(256)
fn resample(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.total {
        return;
    }
    if P.mode == 1u {
        let s = copy_source(i);
        dst[i] = select(src[P.src_offset + s], 0u, s == 0xffffffffu);
        return;
    }
    if P.mode == 2u {
        let n = P.planes * P.dh * P.dw;
        var word = 0u;
        for (var k = 0u; k < 2u; k = k + 1u) {
            let e = 2u * i + k;
            if e < n {
                let s = copy_source(e);
                if s != 0xffffffffu {
                    word = word | (load_half(P.src_offset + s) << (16u * k));
                }
            }
        }
        dst[i] = word;
        return;
    }
    let x = i % P.dw;
    let t = i / P.dw;
    let y = t % P.dh;
    let p = t / P.dh;
    let c_begin = taps[P.col_off + x];
    let c_end = taps[P.col_off + x + 1u];
    var acc = 0.0;
    for (var a = taps[P.row_off + y]; a < taps[P.row_off + y + 1u]; a = a + 1u) {
        let row = P.src_offset + (p * P.sh + taps[P.row_src + a]) * P.sw;
        var inner = 0.0;
        for (var b = c_begin; b < c_end; b = b + 1u) {
            inner = inner + bitcast<f32>(src[row + taps[P.col_src + b]]) * bitcast<f32>(taps[P.col_w + b]);
        }
        acc = acc + inner * bitcast<f32>(taps[P.row_w + a]);
    }
    dst[i] = bitcast<u32>(acc);
}
