// conv2d as im2col + the tiled matmul (matmul.wgsl). `im2col` unfolds the input [N, C, H, W] into
// columns [N, C·kh·kw, Ho·Wo] (= [N, groups, Cg·kh·kw, Ho·Wo], so each group is one matmul batch);
// `col2im` is its adjoint, summing column gradients back onto input pixels. col2im gathers (each
// input pixel visits the kernel taps that read it) instead of scattering with atomics, so the input
// gradient is deterministic.

struct Conv {
    n: u32,
    c: u32,
    h: u32,
    w: u32,
    kh: u32,
    kw: u32,
    stride_h: u32,
    stride_w: u32,
    pad_h: u32,
    pad_w: u32,
    dil_h: u32,
    dil_w: u32,
    ho: u32,
    wo: u32,
    // Element count of this dispatch's output and the source's offset in its buffer.
    total: u32,
    x_offset: u32,
    // The output rows the columns cover: row0 .. row0 + rows (all Ho rows unless the columns of
    // one sample are built in bands).
    row0: u32,
    rows: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> P: Conv;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn im2col(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.total {
        return;
    }
    var t = i;
    let ow = t % P.wo;
    t = t / P.wo;
    let oh = P.row0 + t % P.rows;
    t = t / P.rows;
    let kj = t % P.kw;
    t = t / P.kw;
    let ki = t % P.kh;
    t = t / P.kh;
    let c = t % P.c;
    let n = t / P.c;
    let hi = i32(oh * P.stride_h + ki * P.dil_h) - i32(P.pad_h);
    let wi = i32(ow * P.stride_w + kj * P.dil_w) - i32(P.pad_w);
    var v = 0.0;
    if hi >= 0 && hi < i32(P.h) && wi >= 0 && wi < i32(P.w) {
        v = src[P.x_offset + ((n * P.c + c) * P.h + u32(hi)) * P.w + u32(wi)];
    }
    dst[i] = v;
}

// Input gradient [N, C, H, W] from column gradients [N, C·kh·kw, Ho·Wo] (src from x_offset).
@compute @workgroup_size(256)
fn col2im(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.total {
        return;
    }
    var t = i;
    let x = t % P.w;
    t = t / P.w;
    let y = t % P.h;
    t = t / P.h;
    let c = t % P.c;
    let n = t / P.c;
    let plane = P.rows * P.wo;
    var sum = 0.0;
    for (var ki = 0u; ki < P.kh; ki = ki + 1u) {
        let hn = i32(y + P.pad_h) - i32(ki * P.dil_h);
        if hn < 0 || (u32(hn) % P.stride_h) != 0u {
            continue;
        }
        let oh = u32(hn) / P.stride_h;
        if oh < P.row0 || oh >= P.row0 + P.rows {
            continue;
        }
        for (var kj = 0u; kj < P.kw; kj = kj + 1u) {
            let wn = i32(x + P.pad_w) - i32(kj * P.dil_w);
            if wn < 0 || (u32(wn) % P.stride_w) != 0u {
                continue;
            }
            let ow = u32(wn) / P.stride_w;
            if ow >= P.wo {
                continue;
            }
            sum = sum + src[P.x_offset + (((n * P.c + c) * P.kh + ki) * P.kw + kj) * plane + (oh - P.row0) * P.wo + ow];
        }
    }
    dst[i] = sum;
}
