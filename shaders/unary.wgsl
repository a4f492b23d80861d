// Unary elementwise ops and their fused backward `grad · f'(x)`. One kernel serves every op: the
// op code `P.op` (the order of `UnaryOp` in crates/tensor/src/ops/unary.rs, mapped by
// `wgpu::ops::elementwise::unary_code`) selects the formula, `P.p0`/`P.p1` carry its parameters.
// The formulas mirror `ops::unary::apply` and `ops::unary::derivative`.
//
// Operands: 0 = x, 1 = grad (backward only), 3 = output (contiguous).

@group(0) @binding(0) var<uniform> P: Elementwise;
@group(0) @binding(1) var<storage, read> x_buf: array<f32>;
@group(0) @binding(2) var<storage, read> g_buf: array<f32>;
@group(0) @binding(3) var<storage, read_write> out_buf: array<f32>;

const SQRT_2_OVER_PI: f32 = 0.7978845608028654;
const INV_SQRT_2PI: f32 = 0.3989422804014327;
const GELU_C: f32 = 0.044715;

fn apply(op: u32, x: f32, p0: f32, p1: f32) -> f32 {
    switch op {
        case 0u: {
            return -x;
        }
        case 1u: {
            return abs(x);
        }
        case 2u: {
            return exp(x);
        }
        case 3u: {
            return log_f(x);
        }
        case 4u: {
            return sqrt_f(x);
        }
        case 5u: {
            return 1.0 / sqrt_f(x);
        }
        case 6u: {
            return sin_f(x);
        }
        case 7u: {
            return cos_f(x);
        }
        case 8u: {
            return tanh_f(x);
        }
        case 9u: {
            return sigmoid_f(x);
        }
        case 10u: {
            return select(0.0, x, x > 0.0);
        }
        case 11u: {
            return x * sigmoid_f(x);
        }
        case 12u: {
            // x·Φ(x); Φ from erfc in the lower tail (see normal_cdf), which the CPU's
            // 0.5·(1 + erf) cannot resolve in f32.
            return x * normal_cdf(x);
        }
        case 13u: {
            return 0.5 * x * (1.0 + tanh_f(SQRT_2_OVER_PI * (x + GELU_C * x * x * x)));
        }
        case 14u: {
            // softplus(beta = p0, threshold = p1)
            let bx = x * p0;
            if bx > p1 {
                return x;
            }
            return log1p_f(exp(bx)) / p0;
        }
        case 15u: {
            // clamp(lo = p0, hi = p1); NaN propagates.
            if x < p0 {
                return p0;
            }
            if x > p1 {
                return p1;
            }
            return x;
        }
        case 16u: {
            return pow_f(x, p0);
        }
        case 17u: {
            if x > 0.0 {
                return 1.0;
            }
            if x < 0.0 {
                return -1.0;
            }
            return x * 0.0;
        }
        case 18u: {
            return x + p0;
        }
        case 19u: {
            return x * p0;
        }
        default: {
            return nan_f32();
        }
    }
}

fn derivative(op: u32, x: f32, p0: f32, p1: f32) -> f32 {
    switch op {
        case 0u: {
            return -1.0;
        }
        case 1u: {
            if x > 0.0 {
                return 1.0;
            }
            if x < 0.0 {
                return -1.0;
            }
            return 0.0;
        }
        case 2u: {
            return exp(x);
        }
        case 3u: {
            return 1.0 / x;
        }
        case 4u: {
            return 0.5 / sqrt_f(x);
        }
        case 5u: {
            return -0.5 / (x * sqrt_f(x));
        }
        case 6u: {
            return cos_f(x);
        }
        case 7u: {
            return -sin_f(x);
        }
        case 8u: {
            let t = tanh_f(x);
            return 1.0 - t * t;
        }
        case 9u: {
            let s = sigmoid_f(x);
            return s * (1.0 - s);
        }
        case 10u: {
            return select(0.0, 1.0, x > 0.0);
        }
        case 11u: {
            let s = sigmoid_f(x);
            return s * (1.0 + x * (1.0 - s));
        }
        case 12u: {
            return normal_cdf(x) + x * INV_SQRT_2PI * exp(-0.5 * x * x);
        }
        case 13u: {
            let inner = SQRT_2_OVER_PI * (x + GELU_C * x * x * x);
            let t = tanh_f(inner);
            let dinner = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * x * x);
            return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * dinner;
        }
        case 14u: {
            if x * p0 > p1 {
                return 1.0;
            }
            return sigmoid_f(x * p0);
        }
        case 15u: {
            return select(0.0, 1.0, x >= p0 && x <= p1);
        }
        case 16u: {
            if p0 == 0.0 {
                return 0.0;
            }
            return p0 * pow_f(x, p0 - 1.0);
        }
        case 17u: {
            return 0.0;
        }
        case 18u: {
            return 1.0;
        }
        case 19u: {
            return p0;
        }
        default: {
            return nan_f32();
        }
    }
}

@compute @workgroup_size(256)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    out_buf[i] = apply(P.op, x_buf[operand_index(P, 0u, i)], P.p0, P.p1);
}

@compute @workgroup_size(256)
fn unary_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.n {
        return;
    }
    let x = x_buf[operand_index(P, 0u, i)];
    let g = g_buf[operand_index(P, 1u, i)];
    // ReLU (10), clamp (15) and sign (17) select, as torch does: zero where masked even for a
    // NaN or infinite upstream gradient; ReLU masks x <= 0 (torch's threshold_backward), so a NaN
    // input passes g.
    switch P.op {
        case 10u: {
            out_buf[i] = select(g, 0.0, x <= 0.0);
        }
        case 15u: {
            out_buf[i] = select(0.0, g, x >= P.p0 && x <= P.p1);
        }
        case 17u: {
            out_buf[i] = 0.0;
        }
        default: {
            out_buf[i] = g * derivative(P.op, x, P.p0, P.p1);
        }
    }
}
