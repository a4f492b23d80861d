// Comparisons and selection on inputs already broadcast to the output shape (0 strides):
//   compare: out = (a op b) as u32 0/1, `P.op` the order of `CmpOp` in crates/tensor/src/ops/binary.rs
//            (Eq, Ne, Lt, Le, Gt, Ge); IEEE semantics, so every comparison with NaN is false but Ne.
//   select:  out = cond ≠ 0 ? a : b, moving 32-bit words unchanged (exact for f32 and u32).
// Buffers are read as raw u32 words. `P.src_kind` says how to read a and b (compare) or cond
// (select): 0 = f32 bits, 1 = u32. For f32, "nonzero" is any value but ±0 (NaN is true, as on the
// CPU). Half types are widened to f32 on the host first (exact).
//
// Operands: 0 = a, 1 = b, 2 = cond (select only); the output is contiguous.

@group(0) @binding(0) var<uniform> P: Elementwise;
@group(0) @binding(1) var<storage, read> a_buf: array<u32>;
@group(0) @binding(2) var<storage, read> b_buf: array<u32>;
@group(0) @binding(3) var<storage, read> c_buf: array<u32>;
@group(0) @binding(4) var<storage, read_write> out: array<u32>;

fn compare_f32(op: u32, a: f32, b: f32) -> bool {
    switch op {
        case 0u: {
            return a == b;
        }
        case 1u: {
            return a != b;
        }
        case 2u: {
            return a < b;
        }
        case 3u: {
            return a <= b;
        }
        case 4u: {
            return a > b;
        }
        default: {
            return a >= b;
        }
    }
}

fn compare_u32(op: u32, a: u32, b: u32) -> bool {
    switch op {
        case 0u: {
            return a == b;
        }
        case 1u: {
            return a != b;
        }
        case 2u: {
            return a < b;
        }
        case 3u: {
            return a <= b;
        }
        case 4u: {
            return a > b;
        }
        default: {
            return a >= b;
        }
    }
}

@compute @workgroup_size(256)
fn compare(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    let a = a_buf[operand_index(P, 0u, i)];
    let b = b_buf[operand_index(P, 1u, i)];
    var r: bool;
    if P.src_kind == 1u {
        r = compare_u32(P.op, a, b);
    } else {
        // NaN compares false (true for Ne) by IEEE rules; the explicit tests keep that so on
        // drivers that fold comparisons assuming no NaN.
        let x = bitcast<f32>(a);
        let y = bitcast<f32>(b);
        if is_nan(x) || is_nan(y) {
            r = P.op == 1u;
        } else {
            r = compare_f32(P.op, x, y);
        }
    }
    out[i] = select(0u, 1u, r);
}

@compute @workgroup_size(256)
fn select_where(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    var c = c_buf[operand_index(P, 2u, i)];
    if P.src_kind == 0u {
        // ±0.0 is false.
        c = c & 0x7fffffffu;
    }
    if c != 0u {
        out[i] = a_buf[operand_index(P, 0u, i)];
    } else {
        out[i] = b_buf[operand_index(P, 1u, i)];
    }
}

// argmax along one axis: element i of the output is the first index of the maximum of its row
// (the first NaN if the row has one, as torch). Operand 0 is the view of each row's first element
// (the axis narrowed to 1); `P.op` is the axis length and `P.src_kind` the axis stride (elements).
// Values are f32 (half types widened on the host); the output is u32.
@group(0) @binding(5) var<storage, read> x_buf: array<f32>;

@compute @workgroup_size(256)
fn argmax_axis(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    let base = operand_index(P, 0u, i);
    var best = 0u;
    var bv = x_buf[base];
    if !is_nan(bv) {
        for (var j = 1u; j < P.op; j = j + 1u) {
            let v = x_buf[base + j * P.src_kind];
            if is_nan(v) {
                best = j;
                break;
            }
            if v > bv {
                bv = v;
                best = j;
            }
        }
    }
    out[i] = best;
}
