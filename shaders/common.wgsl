// Shared declarations, prepended by the loader (crates/tensor/src/wgpu/shaders.rs) to every other
// kernel family file in this folder. WGSL has no `#include`; keeping the prelude in one file avoids
// copy-pasting index arithmetic and the accurate math functions between families.

// Threads per workgroup for one-thread-per-element kernels (the WebGPU baseline allows 256).
const ELEM_WG: u32 = 256u;

// Parameters of the elementwise families (copy, unary, binary). Operands 0..2 are inputs, operand 3
// is the output. Shapes are already broadcast to the output shape (a 0 stride marks a broadcast dim)
// and adjacent dims that are contiguous for every operand are merged on the host, so rank ≤ 8.
// Uniform arrays need a 16-byte element stride, hence the vec4 packing.
struct Elementwise {
    n: u32,
    rank: u32,
    op: u32,
    // Bit k set: operand k is contiguous from its offset, so element i is at offset + i.
    contiguous: u32,
    p0: f32,
    p1: f32,
    src_kind: u32,
    dst_kind: u32,
    offset: vec4<u32>,
    shape: array<vec4<u32>, 2>,
    strides: array<array<vec4<u32>, 2>, 4>,
}

// Storage index of the `i`-th element (row-major over `shape`) of a strided view.
fn strided_index(i: u32, rank: u32, shape: array<vec4<u32>, 2>, strides: array<vec4<u32>, 2>, offset: u32) -> u32 {
    // Local copies: dynamic indexing of function-argument arrays is not portable across backends.
    var sh = shape;
    var st = strides;
    var rem = i;
    var off = offset;
    var d = rank;
    loop {
        if d == 0u {
            break;
        }
        d = d - 1u;
        let extent = sh[d / 4u][d % 4u];
        off = off + (rem % extent) * st[d / 4u][d % 4u];
        rem = rem / extent;
    }
    return off;
}

// Index of operand `k` for element `i` of an `Elementwise` dispatch.
fn operand_index(p: Elementwise, k: u32, i: u32) -> u32 {
    if (p.contiguous & (1u << k)) != 0u {
        return p.offset[k] + i;
    }
    var all = p.strides;
    return strided_index(i, p.rank, p.shape, all[k], p.offset[k]);
}

// Linear invocation index of a 2-D grid of 1-D workgroups (grids wrap at 65535 groups per dim).
fn linear_id(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.y * (nwg.x * ELEM_WG) + gid.x;
}

// NaN tests on the bits: compilers may fold `x != x` to false.
fn is_nan(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7fffffffu) > 0x7f800000u;
}

fn nan_f32() -> f32 {
    return bitcast<f32>(0x7fc00000u);
}

fn inf_f32() -> f32 {
    return bitcast<f32>(0x7f800000u);
}

// ----- accurate math (parity with the CPU's libm within a few ulp) ------------------------------

fn sigmoid_f(x: f32) -> f32 {
    // Split on the sign so exp never overflows (as the CPU kernel).
    if x >= 0.0 {
        return 1.0 / (1.0 + exp(-x));
    }
    let e = exp(x);
    return e / (1.0 + e);
}

// tanh from Cephes tanhf: a polynomial near 0 (where 1 − e^{−2x} cancels) and the exponential form
// elsewhere; the builtin may be (e^x − e^−x)/(e^x + e^−x), which is NaN for |x| > 88.
fn tanh_f(x: f32) -> f32 {
    let z = abs(x);
    if z < 0.625 {
        let s = x * x;
        return ((((-5.70498872745e-3 * s + 2.06390887954e-2) * s - 5.37397155531e-2) * s + 1.33314422036e-1) * s - 3.33332819422e-1) * s * x + x;
    }
    if is_nan(x) {
        return x;
    }
    let r = 1.0 - 2.0 / (exp(2.0 * z) + 1.0);
    return select(r, -r, x < 0.0);
}

// log(1 + u) without the cancellation of log(1 + u) for small u (Goldberg's trick).
fn log1p_f(u: f32) -> f32 {
    if u > 16777216.0 {
        return log(u);
    }
    let v = 1.0 + u;
    if v == 1.0 {
        return u;
    }
    return log(v) * u / (v - 1.0);
}

// sin/cos from Cephes sinf/cosf: Cody–Waite reduction by π/4 in three parts, then minimax
// polynomials; ~1 ulp for |x| < 8192. GPU builtins may only promise 2^-11 absolute error.
fn sincos_reduced(x: f32, want_cos: bool) -> f32 {
    let ax = abs(x);
    if ax > 8192.0 || is_nan(x) {
        return select(sin(x), cos(x), want_cos);
    }
    var j = u32(1.27323954473516 * ax);
    var y = f32(j);
    if (j & 1u) != 0u {
        j = j + 1u;
        y = y + 1.0;
    }
    j = j & 7u;
    var neg = false;
    if want_cos {
        if j > 3u {
            j = j - 4u;
            neg = !neg;
        }
        if j > 1u {
            neg = !neg;
        }
    } else {
        neg = x < 0.0;
        if j > 3u {
            j = j - 4u;
            neg = !neg;
        }
    }
    let z = ((ax - y * 0.78515625) - y * 2.4187564849853515625e-4) - y * 3.77489497744594108e-8;
    let zz = z * z;
    let cos_poly = ((2.443315711809948e-5 * zz - 1.388731625493765e-3) * zz + 4.166664568298827e-2) * zz * zz - 0.5 * zz + 1.0;
    let sin_poly = ((-1.9515295891e-4 * zz + 8.3321608736e-3) * zz - 1.6666654611e-1) * zz * z + z;
    var r: f32;
    if want_cos {
        r = select(cos_poly, sin_poly, j == 1u || j == 2u);
    } else {
        r = select(sin_poly, cos_poly, j == 1u || j == 2u);
    }
    return select(r, -r, neg);
}

fn sin_f(x: f32) -> f32 {
    return sincos_reduced(x, false);
}

fn cos_f(x: f32) -> f32 {
    return sincos_reduced(x, true);
}

// erf, a port of FreeBSD s_erff.c (the CPU's libm::erff): rational approximations on
// [0, 0.84375), [0.84375, 1.25), [1.25, 1/0.35), [1/0.35, 6); ≤ 1 ulp given an accurate exp.
fn erfc_tail(ax: f32) -> f32 {
    let ix = bitcast<u32>(ax);
    if ix < 0x3fa00000u {
        let s = ax - 1.0;
        let p = -2.3621185683e-03 + s * (4.1485610604e-01 + s * (-3.7220788002e-01 + s * (3.1834661961e-01 + s * (-1.1089469492e-01 + s * (3.5478305072e-02 + s * -2.1663755178e-03)))));
        let q = 1.0 + s * (1.0642088205e-01 + s * (5.4039794207e-01 + s * (7.1828655899e-02 + s * (1.2617121637e-01 + s * (1.3637083583e-02 + s * 1.1984500103e-02)))));
        return 1.0 - 8.4506291151e-01 - p / q;
    }
    let s = 1.0 / (ax * ax);
    var r: f32;
    var big_s: f32;
    if ix < 0x4036db6du {
        r = -9.8649440333e-03 + s * (-6.9385856390e-01 + s * (-1.0558626175e+01 + s * (-6.2375331879e+01 + s * (-1.6239666748e+02 + s * (-1.8460508728e+02 + s * (-8.1287437439e+01 + s * -9.8143291473e+00))))));
        big_s = 1.0 + s * (1.9651271820e+01 + s * (1.3765776062e+02 + s * (4.3456588745e+02 + s * (6.4538726807e+02 + s * (4.2900814819e+02 + s * (1.0863500214e+02 + s * (6.5702495575e+00 + s * -6.0424413532e-02)))))));
    } else {
        r = -9.8649431020e-03 + s * (-7.9928326607e-01 + s * (-1.7757955551e+01 + s * (-1.6063638306e+02 + s * (-6.3756646729e+02 + s * (-1.0250950928e+03 + s * -4.8351919556e+02)))));
        big_s = 1.0 + s * (3.0338060379e+01 + s * (3.2579251099e+02 + s * (1.5367296143e+03 + s * (3.1998581543e+03 + s * (2.5530502930e+03 + s * (4.7452853394e+02 + s * -2.2440952301e+01))))));
    }
    // Splitting x² as z² + (x − z)(x + z) with z = x truncated to 12 bits keeps exp's argument exact.
    let z = bitcast<f32>(ix & 0xffffe000u);
    return exp(-z * z - 0.5625) * exp((z - ax) * (z + ax) + r / big_s) / ax;
}

fn erf_f(x: f32) -> f32 {
    let ix = bitcast<u32>(x) & 0x7fffffffu;
    let neg = x < 0.0;
    if ix > 0x7f800000u {
        return x;
    }
    if ix < 0x3f580000u {
        if ix < 0x31800000u {
            return 0.125 * (8.0 * x + 1.0270333290e+00 * x);
        }
        let z = x * x;
        let r = 1.2837916613e-01 + z * (-3.2504209876e-01 + z * (-2.8481749818e-02 + z * (-5.7702702470e-03 + z * -2.3763017452e-05)));
        let s = 1.0 + z * (3.9791721106e-01 + z * (6.5022252500e-02 + z * (5.0813062117e-03 + z * (1.3249473704e-04 + z * -3.9602282413e-06))));
        return x + x * (r / s);
    }
    var y: f32;
    if ix < 0x40c00000u {
        y = 1.0 - erfc_tail(abs(x));
    } else {
        y = 1.0;
    }
    return select(y, -y, neg);
}

// erfc(z) for z ≥ 0, accurate relative to its (tiny) value: no 1 − erf cancellation.
fn erfc_pos(z: f32) -> f32 {
    if z < 0.84375 {
        return 1.0 - erf_f(z);
    }
    if z >= 10.0 || is_nan(z) {
        return select(0.0, z, is_nan(z));
    }
    return erfc_tail(z);
}

// Φ(x), the standard normal CDF. The lower tail uses erfc directly, so Φ(x) keeps ~1e-6 relative
// accuracy down to x ≈ −9 where 0.5·(1 + erf(x/√2)) in f32 has lost every digit.
fn normal_cdf(x: f32) -> f32 {
    let z = abs(x) * 0.7071067811865476;
    let tail = 0.5 * erfc_pos(z);
    return select(1.0 - tail, tail, x < 0.0);
}

// x^e with the real-valued semantics of C `powf` (what the CPU's f32::powf does): negative bases
// need an integer exponent, x^0 = 1 and 1^e = 1 even for NaN. Small integer exponents multiply,
// which is exact to a few roundings; otherwise exp2(e·log2|x|).
fn pow_f(x: f32, e: f32) -> f32 {
    if e == 0.0 || x == 1.0 {
        return 1.0;
    }
    if is_nan(x) || is_nan(e) {
        return nan_f32();
    }
    let e_int = floor(e) == e;
    let odd = e_int && abs(e) < 16777216.0 && (i32(abs(e)) & 1) == 1;
    if e_int && abs(e) <= 8.0 {
        var base = select(x, 1.0 / x, e < 0.0);
        var k = u32(abs(e));
        var acc = 1.0;
        loop {
            if k == 0u {
                break;
            }
            if (k & 1u) != 0u {
                acc = acc * base;
            }
            base = base * base;
            k = k >> 1u;
        }
        return acc;
    }
    if x < 0.0 && !e_int {
        return nan_f32();
    }
    let ax = abs(x);
    var r: f32;
    if ax == 0.0 {
        r = select(inf_f32(), 0.0, e > 0.0);
    } else {
        r = exp2(e * log2(ax));
    }
    return select(r, -r, x < 0.0 && odd);
}

fn sqrt_f(x: f32) -> f32 {
    if x < 0.0 {
        return nan_f32();
    }
    return sqrt(x);
}

// log that maps 0 to −inf and negatives to NaN on every backend.
fn log_f(x: f32) -> f32 {
    if x == 0.0 {
        return -inf_f32();
    }
    if x < 0.0 {
        return nan_f32();
    }
    return log(x);
}
