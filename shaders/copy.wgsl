// Data movement: strided gather with dtype conversion (`contiguous`, `to_dtype`) and a strided
// 32-bit scatter (`cat`). Buffers are untyped u32 words; 16-bit dtypes pack two elements per word,
// element 2w in the low half of word w (little-endian, the host byte layout of `[f16]`).
//
// Dtype kinds: 0 = f32, 1 = u32, 2 = f16, 3 = bf16.

@group(0) @binding(0) var<uniform> P: Elementwise;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

fn load_raw(kind: u32, idx: u32) -> u32 {
    if kind >= 2u {
        return (src[idx >> 1u] >> ((idx & 1u) * 16u)) & 0xffffu;
    }
    return src[idx];
}

// f16 → f32 is exact; done on the bits so that subnormals survive devices that flush them.
fn f16_to_f32(h: u32) -> f32 {
    let sign = (h & 0x8000u) << 16u;
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    if e == 0x1fu {
        // Inf, or NaN with the quiet bit set (as the `half` crate).
        return bitcast<f32>(sign | 0x7f800000u | select(0u, 0x400000u | (m << 13u), m != 0u));
    }
    if e == 0u {
        // Zero or subnormal: m · 2^-24 is exact in f32.
        let v = f32(m) * 5.9604644775390625e-8;
        return bitcast<f32>(sign | bitcast<u32>(v));
    }
    return bitcast<f32>(sign | ((e + 112u) << 23u) | (m << 13u));
}

// f32 → f16 with round-to-nearest-even, overflow to ±inf and RNE subnormals: the `half` crate's
// algorithm, so CPU and GPU casts agree bit for bit.
fn f32_to_f16(x: f32) -> u32 {
    let b = bitcast<u32>(x);
    let sign = (b >> 16u) & 0x8000u;
    let exp_bits = b & 0x7f800000u;
    let man = b & 0x7fffffu;
    if exp_bits == 0x7f800000u {
        return sign | 0x7c00u | select(0u, 0x200u, man != 0u) | (man >> 13u);
    }
    let half_exp = i32(exp_bits >> 23u) - 127 + 15;
    if half_exp >= 0x1f {
        return sign | 0x7c00u;
    }
    if half_exp <= 0 {
        if 14 - half_exp > 24 {
            return sign;
        }
        let m = man | 0x800000u;
        let shift = u32(14 - half_exp);
        var half_man = m >> shift;
        let round_bit = 1u << (shift - 1u);
        if (m & round_bit) != 0u && (m & (3u * round_bit - 1u)) != 0u {
            half_man = half_man + 1u;
        }
        return sign | half_man;
    }
    let h = sign | (u32(half_exp) << 10u) | (man >> 13u);
    let round_bit = 0x1000u;
    if (man & round_bit) != 0u && (man & (3u * round_bit - 1u)) != 0u {
        return h + 1u;
    }
    return h;
}

fn f32_to_bf16(x: f32) -> u32 {
    let b = bitcast<u32>(x);
    if (b & 0x7fffffffu) > 0x7f800000u {
        return (b >> 16u) | 0x40u;
    }
    let round_bit = 0x8000u;
    if (b & round_bit) != 0u && (b & (3u * round_bit - 1u)) != 0u {
        return (b >> 16u) + 1u;
    }
    return b >> 16u;
}

// Truncation toward zero, saturating, NaN → 0: Rust's `as u32`.
fn f32_to_u32(x: f32) -> u32 {
    if is_nan(x) || x <= 0.0 {
        return 0u;
    }
    if x >= 4294967296.0 {
        return 0xffffffffu;
    }
    return u32(x);
}

// `v` rounded to `bits` significant bits (round-to-nearest-even), as an f32 (exact: bits ≤ 24).
// Integers reach the 16-bit floats through this rather than through f32: rounding to f32 first
// and then to bf16 rounds twice (0xff7fffff would become 2^32 instead of 0xff000000), while the
// CPU rounds the exact integer once. Also fixes the rounding of u32 → f32 itself, which WGSL
// leaves to the implementation.
fn u32_rounded(v: u32, bits: u32) -> f32 {
    if v < (1u << bits) {
        return f32(v);
    }
    let shift = firstLeadingBit(v) + 1u - bits;
    var m = v >> shift;
    let rest = v & ((1u << shift) - 1u);
    let half = 1u << (shift - 1u);
    if rest > half || (rest == half && (m & 1u) == 1u) {
        m = m + 1u;
    }
    // m ≤ 2^bits and the scale is a power of two: both steps are exact.
    return f32(m) * exp2(f32(shift));
}

// Significant bits of each float kind (f32, -, f16, bf16).
fn significant_bits(kind: u32) -> u32 {
    switch kind {
        case 2u: {
            return 11u;
        }
        case 3u: {
            return 8u;
        }
        default: {
            return 24u;
        }
    }
}

fn convert(v: u32, src_kind: u32, dst_kind: u32) -> u32 {
    if src_kind == dst_kind {
        return v;
    }
    var f: f32;
    switch src_kind {
        case 0u: {
            f = bitcast<f32>(v);
        }
        case 1u: {
            f = u32_rounded(v, significant_bits(dst_kind));
        }
        case 2u: {
            f = f16_to_f32(v);
        }
        default: {
            f = bitcast<f32>(v << 16u);
        }
    }
    switch dst_kind {
        case 0u: {
            return bitcast<u32>(f);
        }
        case 1u: {
            return f32_to_u32(f);
        }
        case 2u: {
            return f32_to_f16(f);
        }
        default: {
            return f32_to_bf16(f);
        }
    }
}

fn load_converted(i: u32) -> u32 {
    return convert(load_raw(P.src_kind, operand_index(P, 0u, i)), P.src_kind, P.dst_kind);
}

// One invocation per output word: dst is contiguous from 0, of kind `dst_kind`.
@compute @workgroup_size(256)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let w = linear_id(gid, nwg);
    if P.dst_kind >= 2u {
        let i0 = 2u * w;
        if i0 >= P.n {
            return;
        }
        var word = load_converted(i0);
        if i0 + 1u < P.n {
            word = word | (load_converted(i0 + 1u) << 16u);
        }
        dst[w] = word;
    } else {
        if w >= P.n {
            return;
        }
        dst[w] = load_converted(w);
    }
}

// dst[view 3] = src[view 0] for 32-bit elements (writes into a window of a larger output).
@compute @workgroup_size(256)
fn scatter32(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    dst[operand_index(P, 3u, i)] = src[operand_index(P, 0u, i)];
}
