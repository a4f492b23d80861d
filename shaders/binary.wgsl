// Binary elementwise ops on inputs already broadcast to the output shape (0 strides), and the fused
// backward returning both full-shape gradients (the caller reduces them with `sum_to_shape`).
// `P.op` is the order of `BinaryOp` in crates/tensor/src/ops/binary.rs; the formulas and torch's
// conventions (NaN-propagating maximum/minimum, ties split the gradient, pow's exponent gradient 0
// where a = 0 and b ≥ 0) mirror `ops::binary::apply` and `ops::binary::derivative`.
//
// Operands: 0 = a, 1 = b, 2 = grad (backward only); outputs are contiguous.

@group(0) @binding(0) var<uniform> P: Elementwise;
@group(0) @binding(1) var<storage, read> a_buf: array<f32>;
@group(0) @binding(2) var<storage, read> b_buf: array<f32>;
@group(0) @binding(3) var<storage, read> g_buf: array<f32>;
@group(0) @binding(4) var<storage, read_write> out_a: array<f32>;
@group(0) @binding(5) var<storage, read_write> out_b: array<f32>;

fn apply(op: u32, a: f32, b: f32) -> f32 {
    switch op {
        case 0u: {
            return a + b;
        }
        case 1u: {
            return a - b;
        }
        case 2u: {
            return a * b;
        }
        case 3u: {
            return a / b;
        }
        case 4u: {
            if is_nan(a) || is_nan(b) {
                return nan_f32();
            }
            return select(b, a, a >= b);
        }
        case 5u: {
            if is_nan(a) || is_nan(b) {
                return nan_f32();
            }
            return select(b, a, a <= b);
        }
        case 6u: {
            return pow_f(a, b);
        }
        default: {
            return nan_f32();
        }
    }
}

fn derivative(op: u32, a: f32, b: f32, g: f32) -> vec2<f32> {
    switch op {
        case 0u: {
            return vec2<f32>(g, g);
        }
        case 1u: {
            return vec2<f32>(g, -g);
        }
        case 2u: {
            return vec2<f32>(g * b, g * a);
        }
        case 3u: {
            return vec2<f32>(g / b, -g * a / (b * b));
        }
        case 4u, 5u: {
            let first = select(a < b, a > b, op == 4u);
            if a == b {
                return vec2<f32>(g * 0.5, g * 0.5);
            }
            if first {
                return vec2<f32>(g, 0.0);
            }
            return vec2<f32>(0.0, g);
        }
        case 6u: {
            var da = 0.0;
            if b != 0.0 {
                da = g * b * pow_f(a, b - 1.0);
            }
            var db = 0.0;
            if !(a == 0.0 && b >= 0.0) {
                db = g * pow_f(a, b) * log_f(a);
            }
            return vec2<f32>(da, db);
        }
        default: {
            return vec2<f32>(nan_f32(), nan_f32());
        }
    }
}

@compute @workgroup_size(256)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    out_a[i] = apply(P.op, a_buf[operand_index(P, 0u, i)], b_buf[operand_index(P, 1u, i)]);
}

@compute @workgroup_size(256)
fn binary_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    let a = a_buf[operand_index(P, 0u, i)];
    let b = b_buf[operand_index(P, 1u, i)];
    let g = g_buf[operand_index(P, 2u, i)];
    let d = derivative(P.op, a, b, g);
    out_a[i] = d.x;
    out_b[i] = d.y;
}
