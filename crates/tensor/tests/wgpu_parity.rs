//! CPU/wgpu parity: every op with a wgpu kernel, on random inputs (non-contiguous and broadcast
//! views, sizes that are not multiples of the tiles), against the CPU implementation — or, for
//! conv2d, a naive f64 direct convolution written here.
//!
//! Tolerances (|gpu − ref| ≤ atol + rtol·|ref|):
//! - f32 elementwise: rtol 1e-5, atol 1e-6 (GPU exp/log are a few ulp; the rest is ≤ 1 ulp);
//! - f32 reductions, softmax, matmul, conv2d: rtol 1e-4, atol 1e-5 (different summation order);
//! - f16/bf16 results (computed in f32, rounded once): 2 ulp of the half type;
//! - dtype conversions and data movement: exact.
//!
//! These tests need a wgpu adapter. Without one they fail, telling how to install lavapipe: CI
//! installs it, and a silently skipped parity suite would hide a broken backend.

#![cfg(feature = "wgpu")]

use lgaa_tensor::ops::reduce::ReduceOp;
use lgaa_tensor::{BinaryOp, DType, Device, Tensor, UnaryOp};

fn gpu() -> Device {
    Device::wgpu().unwrap_or_else(|e| {
        panic!(
            "no wgpu adapter ({e}).\nThe wgpu parity tests need a Vulkan driver: on Debian/Ubuntu install Mesa's software \
             driver lavapipe with `apt-get install mesa-vulkan-drivers` (CI does), or a GPU driver."
        )
    })
}

fn cpu() -> Device {
    Device::Cpu
}

fn randn(seed: u64, shape: &[usize]) -> Tensor {
    Tensor::randn(seed, 0.0, 1.0, shape, DType::F32, &cpu()).unwrap()
}

fn up(t: &Tensor) -> Tensor {
    t.to_device(&gpu()).unwrap()
}

fn multi_index(mut i: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for d in (0..shape.len()).rev() {
        idx[d] = i % shape[d].max(1);
        i /= shape[d].max(1);
    }
    idx
}

/// Fails with the worst element (index, both values) when any element is outside the tolerance.
fn assert_close(what: &str, got: &Tensor, want: &Tensor, rtol: f64, atol: f64) {
    assert_eq!(got.shape(), want.shape(), "{what}: shapes");
    assert_eq!(got.dtype(), want.dtype(), "{what}: dtypes");
    let g = got.to_vec_f64().unwrap();
    let w = want.to_vec_f64().unwrap();
    let mut worst: Option<(usize, f64)> = None;
    for (i, (&a, &b)) in g.iter().zip(&w).enumerate() {
        let excess = if a.is_nan() || b.is_nan() {
            if a.is_nan() && b.is_nan() {
                continue;
            }
            f64::INFINITY
        } else if a == b {
            continue;
        } else {
            (a - b).abs() - (atol + rtol * b.abs())
        };
        if excess > 0.0 && worst.is_none_or(|(_, e)| excess > e) {
            worst = Some((i, excess));
        }
    }
    if let Some((i, _)) = worst {
        let bad = g
            .iter()
            .zip(&w)
            .filter(|(a, b)| {
                !((a.is_nan() && b.is_nan()) || (*a - *b).abs() <= atol + rtol * b.abs())
            })
            .count();
        panic!(
            "{what}: {bad} of {} elements outside rtol {rtol:e}, atol {atol:e}; worst at {:?} (flat {i}): wgpu {:e} vs reference {:e} (diff {:e})",
            g.len(),
            multi_index(i, got.shape()),
            g[i],
            w[i],
            (g[i] - w[i]).abs()
        );
    }
}

fn assert_exact(what: &str, got: &Tensor, want: &Tensor) {
    assert_close(what, got, want, 0.0, 0.0);
}

const EW: (f64, f64) = (1e-5, 1e-6);
const ACC: (f64, f64) = (1e-4, 1e-5);

#[test]
fn adapter_opens_and_reports_its_name() {
    let d = gpu();
    assert!(d.to_string().starts_with("wgpu:"), "{d}");
    assert!(d.same(&gpu()), "the default device is cached");
    eprintln!("wgpu adapter: {d}");
}

#[test]
fn transfers_round_trip_every_supported_dtype_exactly() {
    let x = randn(1, &[3, 5, 7]);
    for dt in [DType::F32, DType::F16, DType::BF16] {
        let c = x.to_dtype(dt).unwrap();
        assert_exact(
            &format!("{dt} round trip"),
            &up(&c).to_device(&cpu()).unwrap(),
            &c,
        );
    }
    // Odd element counts and odd offsets exercise the packed 16-bit words.
    let h = x
        .to_dtype(DType::F16)
        .unwrap()
        .flatten_all()
        .unwrap()
        .narrow(0, 3, 10)
        .unwrap();
    assert_exact("f16 narrowed", &up(&h).to_device(&cpu()).unwrap(), &h);
    let g = up(&x.to_dtype(DType::F16).unwrap())
        .flatten_all()
        .unwrap()
        .narrow(0, 1, 7)
        .unwrap();
    let want = x
        .to_dtype(DType::F16)
        .unwrap()
        .flatten_all()
        .unwrap()
        .narrow(0, 1, 7)
        .unwrap();
    assert_exact(
        "f16 downloaded at odd offset",
        &g.to_device(&cpu()).unwrap(),
        &want,
    );
    let u = Tensor::from_vec((0..11u32).map(|v| v * 7919).collect(), &[11]).unwrap();
    assert_exact("u32 round trip", &up(&u).to_device(&cpu()).unwrap(), &u);
    for dt in [DType::F64, DType::I64] {
        let e = x
            .to_dtype(dt)
            .unwrap()
            .to_device(&gpu())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&dt.to_string()) && e.contains("CPU-only"), "{e}");
    }
}

#[test]
fn dtype_casts_match_the_cpu_bit_for_bit() {
    // Ties, subnormals, overflow, infinities, NaN and the float → u32 saturation edges.
    let special = [
        0.0f32,
        -0.0,
        1.0,
        -1.5,
        0.5,
        1.0 + 2f32.powi(-11),
        1.0 + 3.0 * 2f32.powi(-11),
        1.0 + 2f32.powi(-8),
        65504.0,
        65520.0,
        1e5,
        -1e5,
        6e-8,
        3e-8,
        2.9e-8,
        1e-6,
        6.1e-5,
        1e-40,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        3.7,
        255.9,
        4.2e9,
        5e9,
        -0.7,
        16777217.0,
        3.4e38,
    ];
    let mut v: Vec<f32> = special.to_vec();
    v.extend(
        randn(2, &[101])
            .to_vec::<f32>()
            .unwrap()
            .iter()
            .map(|x| x * 300.0),
    );
    let x = Tensor::from_vec(v.clone(), &[v.len()]).unwrap();
    let xg = up(&x);
    for dt in [DType::F16, DType::BF16, DType::U32] {
        let want = x.to_dtype(dt).unwrap();
        let got = xg.to_dtype(dt).unwrap();
        let (gb, wb): (Vec<u8>, Vec<u8>) = (
            got.to_device(&cpu()).unwrap().storage_bytes(),
            want.storage_bytes(),
        );
        assert_eq!(gb, wb, "f32 → {dt}: bits differ");
        // and back to f32 (exact on both devices)
        assert_exact(
            &format!("{dt} → f32"),
            &got.to_dtype(DType::F32).unwrap(),
            &want.to_dtype(DType::F32).unwrap(),
        );
    }
    let u = Tensor::from_vec(vec![0u32, 1, 7, 65535, 16777216, 123456], &[6]).unwrap();
    assert_exact(
        "u32 → f32",
        &up(&u).to_dtype(DType::F32).unwrap(),
        &u.to_dtype(DType::F32).unwrap(),
    );
}

#[test]
fn every_dtype_pair_casts_like_the_cpu_from_strided_views() {
    // Integers that are not representable in the target: rounding ties at 2^24 (f32), at 8 and 11
    // significant bits (bf16, f16), each direction of the tie, and the top of the u32 range.
    let mut ints: Vec<u32> = vec![
        0,
        1,
        255,
        257,
        2047,
        2049,
        2051,
        4097,
        65504,
        65519,
        65520,
        65535,
        (1 << 24) + 1,
        (1 << 24) + 3,
        (1 << 24) + (1 << 16),
        (1 << 24) + (1 << 16) + 1,
        (1 << 24) + 3 * (1 << 16),
        (1 << 25) + (1 << 17) + 2,
        0x8000_0080,
        0x8080_0000,
        0xff7f_ffff,
        u32::MAX,
    ];
    ints.extend((0..21u32).map(|i| i.wrapping_mul(2_654_435_761)));
    let u = Tensor::from_vec(ints.clone(), &[ints.len()]).unwrap();
    let f = randn(7, &[ints.len()]).scale(1e3).unwrap();
    let dts = [DType::F32, DType::U32, DType::F16, DType::BF16];
    for src in dts {
        // Every source dtype holds both the integer and the float values (cast on the CPU).
        let base = Tensor::cat(&[&u.to_dtype(src).unwrap(), &f.to_dtype(src).unwrap()], 0).unwrap();
        // A strided view at an odd offset: packed 16-bit sources are read across word halves.
        let n = base.numel();
        let view = base
            .narrow(0, 1, n - 2)
            .unwrap()
            .reshape(&[(n - 2) / 2, 2])
            .unwrap()
            .t()
            .unwrap();
        let gview = up(&base)
            .narrow(0, 1, n - 2)
            .unwrap()
            .reshape(&[(n - 2) / 2, 2])
            .unwrap()
            .t()
            .unwrap();
        for dst in dts {
            let want = view.to_dtype(dst).unwrap();
            let got = gview.to_dtype(dst).unwrap().to_device(&cpu()).unwrap();
            assert_eq!(
                got.storage_bytes(),
                want.storage_bytes(),
                "{src} → {dst}: bits differ (gpu {:?} vs cpu {:?})",
                got.to_vec_f64().unwrap(),
                want.to_vec_f64().unwrap()
            );
        }
    }
    // Frozen weights stored as bf16/f16 on the device, cast per use: a linear layer matches the
    // CPU doing the same.
    let x = randn(8, &[5, 24]);
    let w = randn(9, &[24, 7]);
    for dt in [DType::F16, DType::BF16] {
        let wh = w.to_dtype(dt).unwrap();
        let want = x.matmul(&wh.to_dtype(DType::F32).unwrap()).unwrap();
        let got = up(&x)
            .matmul(&up(&wh).to_dtype(DType::F32).unwrap())
            .unwrap();
        assert_close(
            &format!("matmul with {dt} weights"),
            &got,
            &want,
            ACC.0,
            ACC.1,
        );
    }
}

/// Raw bytes of a CPU tensor's elements (bit-level comparisons, NaN payloads included).
trait StorageBytes {
    fn storage_bytes(&self) -> Vec<u8>;
}

impl StorageBytes for Tensor {
    fn storage_bytes(&self) -> Vec<u8> {
        let t = self.contiguous().unwrap();
        let es = t.dtype().size_in_bytes();
        let off = t.layout().offset();
        match &**t.storage() {
            lgaa_tensor::Storage::Cpu(s) => s.bytes()[off * es..(off + t.numel()) * es].to_vec(),
            _ => panic!("storage_bytes needs a CPU tensor"),
        }
    }
}

#[test]
fn contiguous_gathers_strided_and_broadcast_views() {
    let x = randn(3, &[4, 6, 5]);
    let views = |t: &Tensor| -> Vec<(&'static str, Tensor)> {
        vec![
            ("permute", t.permute(&[2, 0, 1]).unwrap()),
            (
                "narrow",
                t.narrow(1, 1, 4).unwrap().narrow(2, 2, 3).unwrap(),
            ),
            (
                "broadcast",
                t.narrow(1, 2, 1)
                    .unwrap()
                    .broadcast_to(&[2, 4, 3, 5])
                    .unwrap(),
            ),
            (
                "transpose of narrow",
                t.narrow(0, 1, 2).unwrap().transpose(1, 2).unwrap(),
            ),
        ]
    };
    for dt in [DType::F32, DType::F16, DType::BF16] {
        let c = x.to_dtype(dt).unwrap();
        let g = up(&c);
        for ((name, vc), (_, vg)) in views(&c).into_iter().zip(views(&g)) {
            let got = vg.contiguous().unwrap();
            assert!(got.is_contiguous());
            assert_exact(&format!("{dt} {name}"), &got, &vc.contiguous().unwrap());
            // A strided cast gathers and converts in one pass.
            assert_exact(
                &format!("{dt} {name} → f32"),
                &vg.to_dtype(DType::F32).unwrap(),
                &vc.to_dtype(DType::F32).unwrap(),
            );
        }
    }
}

/// Every `UnaryOp` with an input that fits its domain.
fn unary_cases() -> Vec<(UnaryOp, Tensor)> {
    let x = randn(10, &[7, 13]).scale(2.0).unwrap();
    let pos = x.abs().unwrap().add_scalar(0.05).unwrap();
    let wide = x.scale(20.0).unwrap(); // exp/tanh/sigmoid saturation
    vec![
        (UnaryOp::Neg, x.clone()),
        (UnaryOp::Abs, x.clone()),
        (UnaryOp::Exp, x.clone()),
        (UnaryOp::Log, pos.clone()),
        (UnaryOp::Sqrt, pos.clone()),
        (UnaryOp::Rsqrt, pos.clone()),
        (UnaryOp::Sin, x.scale(3.0).unwrap()),
        (UnaryOp::Cos, x.scale(3.0).unwrap()),
        (UnaryOp::Tanh, x.clone()),
        (UnaryOp::Tanh, wide.clone()),
        (UnaryOp::Sigmoid, wide.clone()),
        (UnaryOp::Relu, x.clone()),
        (UnaryOp::Silu, wide.clone()),
        (UnaryOp::GeluErf, x.clone()),
        (UnaryOp::GeluErf, wide.clone()),
        (UnaryOp::GeluTanh, x.clone()),
        (
            UnaryOp::Softplus {
                beta: 1.0,
                threshold: 20.0,
            },
            wide.clone(),
        ),
        (
            UnaryOp::Softplus {
                beta: 2.0,
                threshold: 5.0,
            },
            x.clone(),
        ),
        (UnaryOp::Clamp { lo: -0.5, hi: 1.25 }, x.clone()),
        (UnaryOp::Powf(2.0), x.clone()),
        (UnaryOp::Powf(3.0), x.clone()),
        (UnaryOp::Powf(-1.5), pos.clone()),
        (UnaryOp::Powf(0.37), pos.clone()),
        (UnaryOp::Sign, x.clone()),
        (UnaryOp::AddScalar(0.75), x.clone()),
        (UnaryOp::MulScalar(-1.5), x.clone()),
    ]
}

#[test]
fn unary_ops_and_their_backward_match_the_cpu() {
    let g = randn(11, &[13, 7]);
    for (op, x) in unary_cases() {
        // Transposed (non-contiguous) inputs.
        let xt = x.t().unwrap();
        let name = format!("{op:?}");
        assert_close(
            &name,
            &up(&xt).unary(op).unwrap(),
            &xt.unary(op).unwrap(),
            EW.0,
            EW.1,
        );
        assert_close(
            &format!("{name} backward"),
            &up(&xt).unary_backward(op, &up(&g)).unwrap(),
            &xt.unary_backward(op, &g).unwrap(),
            EW.0,
            EW.1,
        );
    }
}

#[test]
fn erf_based_gelu_is_accurate_far_into_the_tails() {
    // Against the exact (f64) gelu: an erf with 1e-7 absolute error (Abramowitz–Stegun 7.1.26)
    // misses Φ(x) by orders of magnitude in the lower tail, and so does 0.5·(1 + erf) in f32 (the
    // CPU formula, which the parity test above tolerates only through its absolute tolerance).
    let v: Vec<f32> = (0..1301).map(|i| -9.0 + i as f32 * 0.01).collect();
    let n = v.len();
    let x = Tensor::from_vec(v.clone(), &[n]).unwrap();
    let ones = Tensor::ones(&[n], DType::F32, &cpu()).unwrap();
    let cdf = |x: f64| 0.5 * libm::erfc(-x / std::f64::consts::SQRT_2);
    let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let exact = |f: &dyn Fn(f64) -> f64| {
        Tensor::from_vec(v.iter().map(|&x| f(x as f64)).collect::<Vec<f64>>(), &[n])
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
    };
    assert_close(
        "gelu vs exact",
        &up(&x).gelu().unwrap(),
        &exact(&|x| x * cdf(x)),
        1e-5,
        0.0,
    );
    let d = up(&x).unary_backward(UnaryOp::GeluErf, &up(&ones)).unwrap();
    // gelu' crosses 0 near x = −0.75: an absolute floor there.
    assert_close(
        "gelu' vs exact",
        &d,
        &exact(&|x| cdf(x) + x * pdf(x)),
        1e-5,
        1e-7,
    );
}

#[test]
fn half_inputs_compute_in_f32_and_round_once() {
    let x = randn(12, &[5, 9]);
    for dt in [DType::F16, DType::BF16] {
        let ulp2 = if dt == DType::F16 {
            2.0 * 2f64.powi(-10)
        } else {
            2.0 * 2f64.powi(-7)
        };
        let h = x.to_dtype(dt).unwrap();
        assert_close(
            &format!("{dt} gelu"),
            &up(&h).gelu().unwrap(),
            &h.gelu().unwrap(),
            ulp2,
            1e-6,
        );
        assert_close(
            &format!("{dt} mul"),
            &up(&h).mul(&up(&h)).unwrap(),
            &h.mul(&h).unwrap(),
            ulp2,
            1e-6,
        );
        assert_close(
            &format!("{dt} sum"),
            &up(&h).sum(&[1], false).unwrap(),
            &h.sum(&[1], false).unwrap(),
            ulp2,
            1e-3,
        );
        let m = h.matmul(&h.t().unwrap()).unwrap();
        assert_close(
            &format!("{dt} matmul"),
            &up(&h).matmul(&up(&h).t().unwrap()).unwrap(),
            &m,
            ulp2,
            1e-3,
        );
    }
}

const BINARY_OPS: [BinaryOp; 7] = [
    BinaryOp::Add,
    BinaryOp::Sub,
    BinaryOp::Mul,
    BinaryOp::Div,
    BinaryOp::Maximum,
    BinaryOp::Minimum,
    BinaryOp::Pow,
];

#[test]
fn binary_ops_broadcast_and_their_backward_match_the_cpu() {
    // a: a transposed view [3, 1, 5]; b: [4, 1] → output [3, 4, 5].
    let a = randn(20, &[5, 1, 3]).permute(&[2, 1, 0]).unwrap();
    let b = randn(21, &[4, 1]);
    let g = randn(22, &[3, 4, 5]);
    // Ties for maximum/minimum: the gradient splits.
    let ties = Tensor::from_vec(vec![1.0f32, 2.0, 3.0, 4.0], &[4, 1]).unwrap();
    let a_ties = Tensor::full(2.0, &[3, 1, 5], DType::F32, &cpu()).unwrap();
    for op in BINARY_OPS {
        let (a, b) = if op == BinaryOp::Pow {
            (a.abs().unwrap().add_scalar(0.1).unwrap(), b.clone())
        } else {
            (a.clone(), b.clone())
        };
        let cases = [
            ("random", a.clone(), b.clone()),
            ("ties", a_ties.clone(), ties.clone()),
        ];
        for (case, a, b) in cases {
            let name = format!("{op:?} {case}");
            let want = a.broadcast_binary(&b, op).unwrap();
            assert_close(
                &name,
                &up(&a).broadcast_binary(&up(&b), op).unwrap(),
                &want,
                EW.0,
                EW.1,
            );
            let (wa, wb) = Tensor::binary_backward(&a, &b, op, &g).unwrap();
            let (ga, gb) = Tensor::binary_backward(&up(&a), &up(&b), op, &up(&g)).unwrap();
            assert_close(&format!("{name} backward a"), &ga, &wa, EW.0, EW.1);
            assert_close(&format!("{name} backward b"), &gb, &wb, EW.0, EW.1);
            // The caller reduces to the input shapes with sum_to_shape (a wgpu reduction).
            assert_close(
                &format!("{name} grad a to shape"),
                &ga.sum_to_shape(a.shape()).unwrap(),
                &wa.sum_to_shape(a.shape()).unwrap(),
                ACC.0,
                ACC.1,
            );
            assert_close(
                &format!("{name} grad b to shape"),
                &gb.sum_to_shape(b.shape()).unwrap(),
                &wb.sum_to_shape(b.shape()).unwrap(),
                ACC.0,
                ACC.1,
            );
        }
    }
    // Negative bases with integer exponents are real; NaN propagates through maximum.
    let base = Tensor::from_vec(vec![-2.0f32, -0.5, 0.0, 3.0, f32::NAN], &[5]).unwrap();
    let exps = Tensor::from_vec(vec![3.0f32, 2.0, 0.0, -1.0, 1.0], &[5]).unwrap();
    for op in [BinaryOp::Pow, BinaryOp::Maximum, BinaryOp::Minimum] {
        assert_close(
            &format!("{op:?} specials"),
            &up(&base).binary(&up(&exps), op).unwrap(),
            &base.binary(&exps, op).unwrap(),
            EW.0,
            EW.1,
        );
    }
}

#[test]
fn reductions_over_any_axes_match_the_cpu() {
    let x = randn(30, &[3, 5, 7]);
    let xt = x.permute(&[2, 0, 1]).unwrap(); // non-contiguous [7, 3, 5]
    let ops = [
        ReduceOp::Sum,
        ReduceOp::Mean,
        ReduceOp::Max,
        ReduceOp::Min,
        ReduceOp::Var { unbiased: true },
        ReduceOp::Var { unbiased: false },
        ReduceOp::LogSumExp,
    ];
    let axes: [&[usize]; 7] = [&[], &[0], &[1], &[2], &[0, 2], &[2, 0], &[0, 1, 2]];
    for t in [&x, &xt] {
        let tg = up(t);
        for op in ops {
            for ax in axes {
                for keepdim in [false, true] {
                    let name = format!("{op:?} over {ax:?} keepdim {keepdim} of {:?}", t.shape());
                    assert_close(
                        &name,
                        &tg.reduce(op, ax, keepdim).unwrap(),
                        &t.reduce(op, ax, keepdim).unwrap(),
                        ACC.0,
                        ACC.1,
                    );
                }
            }
        }
    }
    // Rows longer than a workgroup, and more rows than threads.
    let long = randn(31, &[3, 1000]);
    let many = randn(32, &[700, 3]);
    for op in ops {
        for (t, ax) in [(&long, 1usize), (&many, 1), (&many, 0)] {
            let name = format!("{op:?} over {ax} of {:?}", t.shape());
            assert_close(
                &name,
                &up(t).reduce(op, &[ax], false).unwrap(),
                &t.reduce(op, &[ax], false).unwrap(),
                ACC.0,
                ACC.1,
            );
        }
    }
    // NaN propagates through max/min; sum over an empty axis is 0.
    let nan = Tensor::from_vec(vec![1.0f32, f32::NAN, 3.0, 0.5], &[2, 2]).unwrap();
    for op in [ReduceOp::Max, ReduceOp::Min] {
        assert_close(
            &format!("{op:?} with NaN"),
            &up(&nan).reduce(op, &[1], false).unwrap(),
            &nan.reduce(op, &[1], false).unwrap(),
            0.0,
            0.0,
        );
    }
    let empty = Tensor::zeros(&[3, 0], DType::F32, &cpu()).unwrap();
    assert_exact(
        "sum over empty axis",
        &up(&empty).sum(&[1], false).unwrap(),
        &empty.sum(&[1], false).unwrap(),
    );
}

#[test]
fn softmax_and_log_softmax_with_backward_match_the_cpu() {
    let x = randn(40, &[4, 37, 3]).scale(3.0).unwrap();
    let g = randn(41, &[4, 37, 3]);
    let xt = randn(42, &[3, 37, 4]).permute(&[2, 1, 0]).unwrap(); // non-contiguous
    for t in [&x, &xt] {
        for axis in 0..3 {
            for log in [false, true] {
                let name = format!(
                    "{} axis {axis} of {:?}",
                    if log { "log_softmax" } else { "softmax" },
                    t.shape()
                );
                let (want, got) = if log {
                    (
                        t.log_softmax(axis).unwrap(),
                        up(t).log_softmax(axis).unwrap(),
                    )
                } else {
                    (t.softmax(axis).unwrap(), up(t).softmax(axis).unwrap())
                };
                assert_close(&name, &got, &want, ACC.0, ACC.1);
                let wb = Tensor::softmax_backward(&want, &g, axis, log).unwrap();
                let gb = Tensor::softmax_backward(&up(&want), &up(&g), axis, log).unwrap();
                assert_close(&format!("{name} backward"), &gb, &wb, ACC.0, ACC.1);
            }
        }
    }
    let long = randn(43, &[2, 600]);
    assert_close(
        "softmax over 600",
        &up(&long).softmax(1).unwrap(),
        &long.softmax(1).unwrap(),
        ACC.0,
        ACC.1,
    );
}

#[test]
fn matmul_tiles_batches_and_broadcasts_match_the_cpu() {
    // (m, k, n) around and across the 64×64×16 tiles.
    for (i, &(m, k, n)) in [
        (1, 1, 1),
        (5, 7, 3),
        (65, 17, 70),
        (130, 33, 67),
        (16, 64, 16),
        (3, 200, 2),
    ]
    .iter()
    .enumerate()
    {
        let a = randn(50 + i as u64, &[m, k]);
        let b = randn(60 + i as u64, &[k, n]);
        assert_close(
            &format!("matmul {m}×{k}×{n}"),
            &up(&a).matmul(&up(&b)).unwrap(),
            &a.matmul(&b).unwrap(),
            ACC.0,
            ACC.1,
        );
    }
    // Broadcast batch dims and transposed operands.
    let a = randn(70, &[2, 1, 9, 20]);
    let bt = randn(71, &[3, 11, 20]).transpose(1, 2).unwrap(); // [3, 20, 11], non-contiguous
    assert_close(
        "batched broadcast matmul",
        &up(&a).matmul(&up(&bt)).unwrap(),
        &a.matmul(&bt).unwrap(),
        ACC.0,
        ACC.1,
    );
    let at = randn(72, &[4, 20, 9]).transpose(1, 2).unwrap();
    let b = randn(73, &[1, 20, 5]);
    assert_close(
        "transposed lhs",
        &up(&at).matmul(&up(&b)).unwrap(),
        &at.matmul(&b).unwrap(),
        ACC.0,
        ACC.1,
    );
    // Many batch dims that cannot merge (a permuted batch).
    let a5 = randn(74, &[2, 3, 2, 2, 3, 4, 5])
        .permute(&[4, 3, 2, 1, 0, 5, 6])
        .unwrap();
    let b5 = randn(75, &[5, 2]);
    let b5b = b5.broadcast_to(&[3, 2, 2, 3, 2, 5, 2]).unwrap();
    assert_close(
        "5 unmergeable batch dims",
        &up(&a5).matmul(&up(&b5b)).unwrap(),
        &a5.matmul(&b5b).unwrap(),
        ACC.0,
        ACC.1,
    );
    // k = 0 is a zero matrix.
    let (z1, z2) = (
        Tensor::zeros(&[3, 0], DType::F32, &cpu()).unwrap(),
        Tensor::zeros(&[0, 4], DType::F32, &cpu()).unwrap(),
    );
    assert_exact(
        "k = 0",
        &up(&z1).matmul(&up(&z2)).unwrap(),
        &z1.matmul(&z2).unwrap(),
    );
}

#[test]
fn cat_matches_the_cpu() {
    let a = randn(80, &[2, 3, 4]);
    let b = randn(81, &[2, 5, 4]).narrow(1, 1, 2).unwrap();
    let c = randn(82, &[4, 1, 2])
        .permute(&[2, 1, 0])
        .unwrap()
        .broadcast_to(&[2, 3, 4])
        .unwrap();
    for dt in [DType::F32, DType::F16] {
        let (a, b) = (a.to_dtype(dt).unwrap(), b.to_dtype(dt).unwrap());
        let want = Tensor::cat(&[&a, &b, &a], 1).unwrap();
        assert_exact(
            &format!("{dt} cat dim 1"),
            &Tensor::cat(&[&up(&a), &up(&b), &up(&a)], 1).unwrap(),
            &want,
        );
    }
    let want = Tensor::cat(&[&a, &c], 0).unwrap();
    assert_exact(
        "cat dim 0 of broadcast",
        &Tensor::cat(&[&up(&a), &up(&c)], 0).unwrap(),
        &want,
    );
}

// ----- conv2d against a naive f64 direct convolution ------------------------------------------

struct Conv {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    k: (usize, usize),
    stride: (usize, usize),
    padding: (usize, usize),
    dilation: (usize, usize),
    groups: usize,
}

impl Conv {
    fn out(&self) -> (usize, usize) {
        let o = |s: usize, k: usize, st: usize, p: usize, d: usize| {
            (s + 2 * p - d * (k - 1) - 1) / st + 1
        };
        (
            o(
                self.h,
                self.k.0,
                self.stride.0,
                self.padding.0,
                self.dilation.0,
            ),
            o(
                self.w,
                self.k.1,
                self.stride.1,
                self.padding.1,
                self.dilation.1,
            ),
        )
    }

    /// Calls `f(n, o, oy, ox, c, ky, kx, iy, ix)` for every tap that reads an in-bounds pixel.
    fn taps(&self, mut f: impl FnMut([usize; 9])) {
        let (ho, wo) = self.out();
        let (cg, og) = (self.c / self.groups, self.o / self.groups);
        for n in 0..self.n {
            for o in 0..self.o {
                let g = o / og;
                for oy in 0..ho {
                    for ox in 0..wo {
                        for cl in 0..cg {
                            for ky in 0..self.k.0 {
                                for kx in 0..self.k.1 {
                                    let iy = (oy * self.stride.0 + ky * self.dilation.0) as isize
                                        - self.padding.0 as isize;
                                    let ix = (ox * self.stride.1 + kx * self.dilation.1) as isize
                                        - self.padding.1 as isize;
                                    if iy >= 0
                                        && ix >= 0
                                        && (iy as usize) < self.h
                                        && (ix as usize) < self.w
                                    {
                                        f([
                                            n,
                                            o,
                                            oy,
                                            ox,
                                            g * cg + cl,
                                            ky,
                                            kx,
                                            iy as usize,
                                            ix as usize,
                                        ]);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// (output, grad_x, grad_w, grad_bias) in f64.
    fn reference(&self, x: &[f64], w: &[f64], b: &[f64], go: &[f64]) -> [Vec<f64>; 4] {
        let (ho, wo) = self.out();
        let cg = self.c / self.groups;
        let xi =
            |n: usize, c: usize, y: usize, xx: usize| ((n * self.c + c) * self.h + y) * self.w + xx;
        let wi = |o: usize, cl: usize, ky: usize, kx: usize| {
            ((o * cg + cl) * self.k.0 + ky) * self.k.1 + kx
        };
        let oi = |n: usize, o: usize, y: usize, xx: usize| ((n * self.o + o) * ho + y) * wo + xx;
        let mut out: Vec<f64> = (0..self.n * self.o * ho * wo)
            .map(|i| b[(i / (ho * wo)) % self.o])
            .collect();
        let mut gx = vec![0.0; x.len()];
        let mut gw = vec![0.0; w.len()];
        let mut gb = vec![0.0; self.o];
        self.taps(|[n, o, oy, ox, c, ky, kx, iy, ix]| {
            let (wv, xv, g) = (
                w[wi(o, c % cg, ky, kx)],
                x[xi(n, c, iy, ix)],
                go[oi(n, o, oy, ox)],
            );
            out[oi(n, o, oy, ox)] += wv * xv;
            gx[xi(n, c, iy, ix)] += g * wv;
            gw[wi(o, c % cg, ky, kx)] += g * xv;
        });
        for (i, g) in go.iter().enumerate() {
            gb[(i / (ho * wo)) % self.o] += g;
        }
        [out, gx, gw, gb]
    }
}

#[test]
fn conv2d_forward_and_backward_match_a_direct_convolution() {
    let dev = gpu();
    let Device::Wgpu(d) = &dev else {
        unreachable!("Device::wgpu returns a wgpu device")
    };
    let cases = [
        Conv {
            n: 2,
            c: 3,
            h: 9,
            w: 8,
            o: 4,
            k: (3, 3),
            stride: (1, 1),
            padding: (1, 1),
            dilation: (1, 1),
            groups: 1,
        },
        Conv {
            n: 1,
            c: 2,
            h: 11,
            w: 10,
            o: 3,
            k: (3, 2),
            stride: (2, 3),
            padding: (0, 1),
            dilation: (2, 1),
            groups: 1,
        },
        Conv {
            n: 2,
            c: 6,
            h: 7,
            w: 7,
            o: 4,
            k: (3, 3),
            stride: (2, 2),
            padding: (1, 1),
            dilation: (1, 1),
            groups: 2,
        },
        Conv {
            n: 3,
            c: 4,
            h: 5,
            w: 6,
            o: 4,
            k: (3, 3),
            stride: (1, 1),
            padding: (2, 2),
            dilation: (2, 2),
            groups: 4,
        },
        Conv {
            n: 2,
            c: 70,
            h: 3,
            w: 5,
            o: 65,
            k: (1, 1),
            stride: (1, 1),
            padding: (0, 0),
            dilation: (1, 1),
            groups: 1,
        },
    ];
    for (i, cv) in cases.iter().enumerate() {
        let (ho, wo) = cv.out();
        let seed = 100 + 10 * i as u64;
        let x = randn(seed, &[cv.n, cv.c, cv.h, cv.w]);
        let w = randn(seed + 1, &[cv.o, cv.c / cv.groups, cv.k.0, cv.k.1]);
        let b = randn(seed + 2, &[cv.o]);
        let go = randn(seed + 3, &[cv.n, cv.o, ho, wo]);
        let f = |t: &Tensor| t.to_vec_f64().unwrap();
        let [out, gx, gw, gb] = cv.reference(&f(&x), &f(&w), &f(&b), &f(&go));
        let as_tensor = |v: Vec<f64>, shape: &[usize]| {
            Tensor::from_vec(v, shape)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
        };
        let name = format!(
            "conv case {i} (stride {:?}, padding {:?}, dilation {:?}, groups {})",
            cv.stride, cv.padding, cv.dilation, cv.groups
        );
        let (xg, wg, bg, gog) = (up(&x), up(&w), up(&b), up(&go));
        let y = lgaa_tensor::wgpu::ops::conv2d(
            d,
            &xg,
            &wg,
            Some(&bg),
            cv.stride,
            cv.padding,
            cv.dilation,
            cv.groups,
        )
        .unwrap();
        assert_close(
            &format!("{name} forward"),
            &y,
            &as_tensor(out, &[cv.n, cv.o, ho, wo]),
            ACC.0,
            ACC.1,
        );
        let y0 = lgaa_tensor::wgpu::ops::conv2d(
            d,
            &xg,
            &wg,
            None,
            cv.stride,
            cv.padding,
            cv.dilation,
            cv.groups,
        )
        .unwrap();
        assert_close(
            &format!("{name} forward without bias"),
            &y0.broadcast_add(&bg.reshape(&[1, cv.o, 1, 1]).unwrap())
                .unwrap(),
            &y,
            ACC.0,
            ACC.1,
        );
        // A non-contiguous input gives the same result.
        let xnc = up(&x.permute(&[0, 1, 3, 2]).unwrap().contiguous().unwrap())
            .permute(&[0, 1, 3, 2])
            .unwrap();
        let ync = lgaa_tensor::wgpu::ops::conv2d(
            d,
            &xnc,
            &wg,
            Some(&bg),
            cv.stride,
            cv.padding,
            cv.dilation,
            cv.groups,
        )
        .unwrap();
        assert_close(
            &format!("{name} forward, strided input"),
            &ync,
            &y,
            0.0,
            0.0,
        );
        let (dx, dw, db) = lgaa_tensor::wgpu::ops::conv2d_backward(
            d,
            &xg,
            &wg,
            &gog,
            cv.stride,
            cv.padding,
            cv.dilation,
            cv.groups,
        )
        .unwrap();
        assert_close(
            &format!("{name} grad_x"),
            &dx,
            &as_tensor(gx, x.shape()),
            ACC.0,
            ACC.1,
        );
        assert_close(
            &format!("{name} grad_w"),
            &dw,
            &as_tensor(gw, w.shape()),
            ACC.0,
            ACC.1,
        );
        assert_close(
            &format!("{name} grad_bias"),
            &db,
            &as_tensor(gb, &[cv.o]),
            ACC.0,
            ACC.1,
        );
    }
    // Shape errors name the problem instead of panicking.
    let x = up(&randn(1, &[1, 3, 4, 4]));
    let w = up(&randn(2, &[2, 2, 3, 3]));
    let e = lgaa_tensor::wgpu::ops::conv2d(d, &x, &w, None, (1, 1), (0, 0), (1, 1), 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("conv2d"), "{e}");
}

#[test]
fn mixing_devices_is_an_error() {
    let a = randn(90, &[3]);
    let e = up(&a).add(&a).unwrap_err().to_string();
    assert!(e.contains("device"), "{e}");
    let e = up(&randn(91, &[2, 2]))
        .matmul(&randn(92, &[2, 2]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("device"), "{e}");
}

/// Tolerance of a gradient summed over `terms` O(1) products: the f32 summation error grows
/// like √terms (the CPU sums in f64), so atol = 1e-5·√terms on top of ACC's rtol.
fn sum_atol(terms: usize) -> f64 {
    1e-5 * (terms as f64).sqrt().max(1.0)
}

#[test]
fn group_norm_forward_and_backward_match_the_cpu() {
    // (shape, groups, affine): blocks of 70, 1122 and 2400 elements (more than 4 per lane of a
    // 256-invocation workgroup), 2 (no spatial dims: many blocks share a workgroup) and 27 over
    // three spatial dims.
    let cases: [(&[usize], usize, bool); 5] = [
        (&[2, 6, 5, 7], 3, true),
        (&[3, 64, 33, 17], 32, true),
        (&[2, 8, 300], 1, false),
        (&[3, 4], 2, true),
        (&[1, 6, 3, 3, 3], 6, true),
    ];
    for (i, &(shape, groups, affine)) in cases.iter().enumerate() {
        let seed = 100 + 10 * i as u64;
        // A large common offset: the two-pass variance must not cancel.
        let x = randn(seed, shape).affine(2.0, 50.0).unwrap();
        let c = shape[1];
        let w = randn(seed + 1, &[c]);
        let b = randn(seed + 2, &[c]);
        let dy = randn(seed + 3, shape);
        let (wo, bo) = if affine {
            (Some(&w), Some(&b))
        } else {
            (None, None)
        };
        let (gw, gb) = (up(&w), up(&b));
        let (gwo, gbo) = if affine {
            (Some(&gw), Some(&gb))
        } else {
            (None, None)
        };
        let name = format!("group_norm {shape:?} groups {groups}");
        let (y, mean, rstd) = x.group_norm_fwd(groups, wo, bo, 1e-5).unwrap();
        let xg = up(&x);
        let (yg, meang, rstdg) = xg.group_norm_fwd(groups, gwo, gbo, 1e-5).unwrap();
        assert_close(&format!("{name} out"), &yg, &y, ACC.0, ACC.1);
        assert_close(&format!("{name} mean"), &meang, &mean, ACC.0, ACC.1);
        assert_close(&format!("{name} rstd"), &rstdg, &rstd, ACC.0, ACC.1);
        let want = x
            .group_norm_backward(wo, &mean, &rstd, &dy, groups)
            .unwrap();
        let got = xg
            .group_norm_backward(gwo, &meang, &rstdg, &up(&dy), groups)
            .unwrap();
        let terms = x.numel() / c;
        assert_close(
            &format!("{name} grad_input"),
            &got.grad_input,
            &want.grad_input,
            ACC.0,
            ACC.1,
        );
        assert_close(
            &format!("{name} grad_weight"),
            &got.grad_weight,
            &want.grad_weight,
            ACC.0,
            sum_atol(terms),
        );
        assert_close(
            &format!("{name} grad_bias"),
            &got.grad_bias,
            &want.grad_bias,
            ACC.0,
            sum_atol(terms),
        );
    }
    // A non-contiguous input, and bf16 storage computed in f32 (2 ulp of bf16 on the outputs).
    let xt = randn(150, &[5, 7, 8, 2]).permute(&[0, 2, 3, 1]).unwrap();
    assert_close(
        "group_norm of a permuted view",
        &up(&xt).group_norm(4, None, None, 1e-6).unwrap(),
        &xt.group_norm(4, None, None, 1e-6).unwrap(),
        ACC.0,
        ACC.1,
    );
    let h = randn(151, &[2, 8, 9, 5]).to_dtype(DType::BF16).unwrap();
    let hw = randn(152, &[8]).to_dtype(DType::BF16).unwrap();
    let (y, m, r) = h.group_norm_fwd(4, Some(&hw), None, 1e-5).unwrap();
    let (yg, mg, rg) = up(&h)
        .group_norm_fwd(4, Some(&up(&hw)), None, 1e-5)
        .unwrap();
    assert_close("bf16 group_norm", &yg, &y, 2.0 * 2f64.powi(-7), 1e-3);
    assert_close("bf16 group_norm mean", &mg, &m, ACC.0, ACC.1);
    assert_close("bf16 group_norm rstd", &rg, &r, ACC.0, ACC.1);
    // Bad input is an error, on the device as on the CPU.
    let e = up(&randn(153, &[2, 6, 3]))
        .group_norm(4, None, None, 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("group_norm") && e.contains("groups"), "{e}");
    let e = up(&randn(154, &[2, 6, 3]))
        .group_norm(3, Some(&randn(155, &[6])), None, 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("device"), "{e}");
}

#[test]
fn layer_norm_forward_and_backward_match_the_cpu() {
    // (shape, normalized dims): rows of 33, 128 (a 2-D normalised shape), 1000 (one workgroup a
    // row), 16 over 517 rows (many rows a workgroup; column sums over 64-row chunks and a ragged
    // last chunk) and 1.
    let cases: [(&[usize], usize, bool); 5] = [
        (&[4, 7, 33], 1, true),
        (&[3, 5, 2, 64], 2, true),
        (&[2, 1000], 1, true),
        (&[517, 16], 1, false),
        (&[6, 1], 1, true),
    ];
    for (i, &(shape, nd, affine)) in cases.iter().enumerate() {
        let seed = 200 + 10 * i as u64;
        let x = randn(seed, shape).affine(3.0, -20.0).unwrap();
        let pshape = &shape[shape.len() - nd..];
        let len: usize = pshape.iter().product();
        let w = randn(seed + 1, pshape);
        let b = randn(seed + 2, pshape);
        let dy = randn(seed + 3, shape);
        let (wo, bo) = if affine {
            (Some(&w), Some(&b))
        } else {
            (None, None)
        };
        let (gw, gb) = (up(&w), up(&b));
        let (gwo, gbo) = if affine {
            (Some(&gw), Some(&gb))
        } else {
            (None, None)
        };
        let name = format!("layer_norm {shape:?} over {len}");
        let (y, mean, rstd) = x.layer_norm_fwd(len, wo, bo, 1e-5).unwrap();
        let xg = up(&x);
        let (yg, meang, rstdg) = xg.layer_norm_fwd(len, gwo, gbo, 1e-5).unwrap();
        assert_close(&format!("{name} out"), &yg, &y, ACC.0, ACC.1);
        assert_close(&format!("{name} mean"), &meang, &mean, ACC.0, ACC.1);
        assert_close(&format!("{name} rstd"), &rstdg, &rstd, ACC.0, ACC.1);
        let want = x.layer_norm_backward(wo, &mean, &rstd, &dy, len).unwrap();
        let got = xg
            .layer_norm_backward(gwo, &meang, &rstdg, &up(&dy), len)
            .unwrap();
        let rows = x.numel() / len;
        assert_close(
            &format!("{name} grad_input"),
            &got.grad_input,
            &want.grad_input,
            ACC.0,
            ACC.1,
        );
        assert_close(
            &format!("{name} grad_weight"),
            &got.grad_weight,
            &want.grad_weight,
            ACC.0,
            sum_atol(rows),
        );
        assert_close(
            &format!("{name} grad_bias"),
            &got.grad_bias,
            &want.grad_bias,
            ACC.0,
            sum_atol(rows),
        );
    }
    // Statistics given as views with an offset, and a transposed input.
    let x = randn(260, &[9, 40]).t().unwrap();
    let (y, mean, rstd) = x.layer_norm_fwd(9, None, None, 1e-5).unwrap();
    let (yg, meang, rstdg) = up(&x).layer_norm_fwd(9, None, None, 1e-5).unwrap();
    assert_close("layer_norm of a transposed view", &yg, &y, ACC.0, ACC.1);
    let dy = randn(261, &[40, 9]);
    let pad = |t: &Tensor| Tensor::cat(&[&randn(262, &[3]), t], 0).unwrap();
    let (mv, rv) = (
        up(&pad(&meang.to_device(&cpu()).unwrap()))
            .narrow(0, 3, 40)
            .unwrap(),
        up(&pad(&rstdg.to_device(&cpu()).unwrap()))
            .narrow(0, 3, 40)
            .unwrap(),
    );
    let want = x.layer_norm_backward(None, &mean, &rstd, &dy, 9).unwrap();
    let got = up(&x)
        .layer_norm_backward(None, &mv, &rv, &up(&dy), 9)
        .unwrap();
    assert_close(
        "layer_norm backward, offset stats",
        &got.grad_input,
        &want.grad_input,
        ACC.0,
        ACC.1,
    );
    assert_close(
        "layer_norm backward, offset stats, grad_weight",
        &got.grad_weight,
        &want.grad_weight,
        ACC.0,
        sum_atol(40),
    );
    let h = randn(263, &[6, 48]).to_dtype(DType::F16).unwrap();
    assert_close(
        "f16 layer_norm",
        &up(&h).layer_norm(48, None, None, 1e-5).unwrap(),
        &h.layer_norm(48, None, None, 1e-5).unwrap(),
        2.0 * 2f64.powi(-10),
        1e-3,
    );
}

/// Values on a coarse grid (many exact ties) with a NaN and −inf planted, for max pooling.
fn pool_input(seed: u64, shape: &[usize]) -> Tensor {
    let mut v: Vec<f32> = randn(seed, shape)
        .to_vec::<f32>()
        .unwrap()
        .iter()
        .map(|x| (x * 2.0).round())
        .collect();
    v[5] = f32::NAN;
    v[17] = f32::NEG_INFINITY;
    Tensor::from_vec(v, shape).unwrap()
}

#[test]
fn pooling_forward_and_backward_match_the_cpu() {
    use lgaa_tensor::ops::pool::{avg_pool2d_backward, max_pool2d_backward};
    use lgaa_tensor::Pool2dParams;
    let pp = |k: (usize, usize), s: (usize, usize), p: (usize, usize)| Pool2dParams {
        kernel: k,
        stride: s,
        padding: p,
    };
    let cases = [
        (vec![2, 3, 11, 13], pp((3, 3), (2, 2), (1, 1))),
        (vec![2, 3, 11, 13], Pool2dParams::square(2)),
        (vec![1, 4, 9, 8], pp((3, 2), (1, 2), (1, 0))),
        (vec![1, 2, 37, 301], pp((5, 4), (3, 3), (2, 2))),
    ];
    for (i, (shape, p)) in cases.iter().enumerate() {
        let x = pool_input(300 + i as u64, shape);
        let xg = up(&x);
        let name = format!("{shape:?} {p:?}");
        let y = x.max_pool2d(*p).unwrap();
        // Same window order and NaN rule: exact, NaN positions included.
        assert_exact(
            &format!("max_pool2d {name}"),
            &xg.max_pool2d(*p).unwrap(),
            &y,
        );
        let dy = randn(310 + i as u64, y.shape());
        // Each input sums its windows' gradients in the CPU's order: exact.
        assert_exact(
            &format!("max_pool2d_backward {name}"),
            &max_pool2d_backward(&xg, &up(&dy), *p).unwrap(),
            &max_pool2d_backward(&x, &dy, *p).unwrap(),
        );
        let xs = randn(320 + i as u64, shape);
        for cip in [false, true] {
            let n = format!("{name} count_include_pad {cip}");
            assert_close(
                &format!("avg_pool2d {n}"),
                &up(&xs).avg_pool2d(*p, cip).unwrap(),
                &xs.avg_pool2d(*p, cip).unwrap(),
                EW.0,
                EW.1,
            );
            assert_close(
                &format!("avg_pool2d_backward {n}"),
                &avg_pool2d_backward(shape, &up(&dy), *p, cip).unwrap(),
                &avg_pool2d_backward(shape, &dy, *p, cip).unwrap(),
                EW.0,
                EW.1,
            );
        }
    }
    // A permuted view and f16 storage.
    let xt = randn(330, &[2, 9, 3, 10]).permute(&[0, 2, 1, 3]).unwrap();
    let p = pp((3, 3), (2, 1), (1, 1));
    assert_exact(
        "max_pool2d of a permuted view",
        &up(&xt).max_pool2d(p).unwrap(),
        &xt.max_pool2d(p).unwrap(),
    );
    let h = xt.to_dtype(DType::F16).unwrap();
    assert_close(
        "f16 avg_pool2d",
        &up(&h).avg_pool2d(p, true).unwrap(),
        &h.avg_pool2d(p, true).unwrap(),
        2.0 * 2f64.powi(-10),
        1e-6,
    );
    let e = up(&randn(331, &[2, 3, 4]))
        .max_pool2d(p)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("max_pool2d") && e.contains("[N, C, H, W]"),
        "{e}"
    );
}

#[test]
fn resampling_forward_and_backward_match_the_cpu() {
    use lgaa_tensor::ops::resample::{resize_bilinear_backward, upsample_nearest2x_backward};
    // Nearest 2×: a copy for every dtype (exact), a 2×2 block sum backward (CPU's order: exact).
    let x = randn(400, &[2, 3, 7, 150]);
    let xt = randn(401, &[2, 7, 3, 9]).permute(&[0, 2, 1, 3]).unwrap();
    for t in [&x, &xt] {
        assert_exact(
            &format!("upsample_nearest2x {:?}", t.shape()),
            &up(t).upsample_nearest2x().unwrap(),
            &t.upsample_nearest2x().unwrap(),
        );
        let g = randn(402, &[2, 3, 2 * t.shape()[2], 2 * t.shape()[3]]);
        assert_exact(
            &format!("upsample_nearest2x_backward {:?}", t.shape()),
            &upsample_nearest2x_backward(&up(&g)).unwrap(),
            &upsample_nearest2x_backward(&g).unwrap(),
        );
    }
    let u = Tensor::from_vec((0..105u32).map(|v| v * 40_000_017).collect(), &[1, 3, 5, 7]).unwrap();
    for t in [
        u,
        xt.to_dtype(DType::F16).unwrap(),
        xt.to_dtype(DType::BF16).unwrap(),
    ] {
        let got = up(&t)
            .upsample_nearest2x()
            .unwrap()
            .to_device(&cpu())
            .unwrap();
        assert_eq!(
            got.storage_bytes(),
            t.upsample_nearest2x().unwrap().storage_bytes(),
            "upsample_nearest2x {}: bits differ",
            t.dtype()
        );
    }
    // Bilinear: the CPU's taps and expression, so the forward agrees to rounding; the backward
    // gathers in another association order than the CPU's scatter.
    let x = randn(410, &[2, 3, 7, 9]);
    for (oh, ow) in [(13, 5), (3, 20), (7, 9), (1, 1), (16, 300)] {
        let name = format!("resize_bilinear {:?} → ({oh}, {ow})", x.shape());
        assert_close(
            &name,
            &up(&x).resize_bilinear(oh, ow).unwrap(),
            &x.resize_bilinear(oh, ow).unwrap(),
            EW.0,
            EW.1,
        );
        let g = randn(411, &[2, 3, oh, ow]);
        assert_close(
            &format!("{name} backward"),
            &resize_bilinear_backward(x.shape(), &up(&g)).unwrap(),
            &resize_bilinear_backward(x.shape(), &g).unwrap(),
            EW.0,
            1e-5,
        );
    }
    let h = x.to_dtype(DType::BF16).unwrap();
    assert_close(
        "bf16 resize_bilinear",
        &up(&h).resize_bilinear(11, 4).unwrap(),
        &h.resize_bilinear(11, 4).unwrap(),
        2.0 * 2f64.powi(-7),
        1e-6,
    );
}

#[test]
fn padding_every_mode_forward_and_backward_matches_the_cpu() {
    use lgaa_tensor::ops::pad::pad2d_backward;
    use lgaa_tensor::PadMode;
    let shapes: [&[usize]; 3] = [&[2, 3, 5, 6], &[7, 4], &[2, 2, 3, 4, 5]];
    for (i, shape) in shapes.iter().enumerate() {
        let x = randn(500 + i as u64, shape);
        for mode in [PadMode::Zero, PadMode::Reflect, PadMode::Replicate] {
            // (left, right, top, bottom); reflection needs pads smaller than the dims.
            for pads in [(2, 1, 2, 0), (0, 3, 1, 2), (1, 1, 1, 1)] {
                let (l, r, t, b) = pads;
                let name = format!("pad2d {shape:?} {pads:?} {mode:?}");
                let want = x.pad2d(l, r, t, b, mode).unwrap();
                assert_exact(&name, &up(&x).pad2d(l, r, t, b, mode).unwrap(), &want);
                let g = randn(510 + i as u64, want.shape());
                assert_close(
                    &format!("{name} backward"),
                    &pad2d_backward(&up(&g), l, r, t, b, mode).unwrap(),
                    &pad2d_backward(&g, l, r, t, b, mode).unwrap(),
                    EW.0,
                    EW.1,
                );
            }
        }
    }
    // Large replicate pads (a corner gathers (pad + 1)² gradients), every dtype bit for bit.
    let x = randn(520, &[3, 4, 5]).transpose(1, 2).unwrap();
    let g = randn(521, &[3, 5 + 20, 4 + 17]);
    assert_close(
        "replicate pad backward, large pads",
        &pad2d_backward(&up(&g), 9, 8, 10, 10, PadMode::Replicate).unwrap(),
        &pad2d_backward(&g, 9, 8, 10, 10, PadMode::Replicate).unwrap(),
        EW.0,
        1e-5,
    );
    let u = Tensor::from_vec((0..60u32).map(|v| v * 70_000_001).collect(), &[3, 4, 5]).unwrap();
    for t in [
        u,
        x.to_dtype(DType::F16).unwrap(),
        x.to_dtype(DType::BF16).unwrap(),
        x.clone(),
    ] {
        for mode in [PadMode::Zero, PadMode::Reflect, PadMode::Replicate] {
            let got = up(&t)
                .pad2d(3, 0, 1, 2, mode)
                .unwrap()
                .to_device(&cpu())
                .unwrap();
            assert_eq!(
                got.storage_bytes(),
                t.pad2d(3, 0, 1, 2, mode).unwrap().storage_bytes(),
                "pad2d {} {mode:?}: bits differ",
                t.dtype()
            );
        }
    }
    // 16-bit views at an odd element offset on the device (read across packed word halves).
    let base = randn(522, &[61]).to_dtype(DType::BF16).unwrap();
    let view = |t: &Tensor| t.narrow(0, 1, 60).unwrap().reshape(&[3, 4, 5]).unwrap();
    let (cv, gv) = (view(&base), view(&up(&base)));
    assert_eq!(
        gv.pad2d(2, 1, 0, 3, PadMode::Reflect)
            .unwrap()
            .to_device(&cpu())
            .unwrap()
            .storage_bytes(),
        cv.pad2d(2, 1, 0, 3, PadMode::Reflect)
            .unwrap()
            .storage_bytes(),
        "pad2d of a bf16 view at an odd offset"
    );
    let idx = Tensor::from_vec(vec![3u32, 0, 3, 1], &[4]).unwrap();
    assert_eq!(
        gv.index_select(&up(&idx), 1)
            .unwrap()
            .to_device(&cpu())
            .unwrap()
            .storage_bytes(),
        cv.index_select(&idx, 1).unwrap().storage_bytes(),
        "index_select of a bf16 view at an odd offset"
    );
    let e = up(&x)
        .pad2d(5, 0, 0, 0, PadMode::Reflect)
        .unwrap_err()
        .to_string();
    assert!(e.contains("reflect"), "{e}");
}

/// Index values in [0, bound) with repeats, as u32.
fn index_values(seed: u64, n: usize, bound: usize) -> Vec<u32> {
    Tensor::rand(seed, 0.0, bound as f64, &[n.max(1)], DType::F64, &cpu())
        .unwrap()
        .to_vec::<f64>()
        .unwrap()[..n]
        .iter()
        .map(|v| (v.floor() as u32).min(bound as u32 - 1))
        .collect()
}

#[test]
fn index_select_and_gather_move_every_dtype_like_the_cpu() {
    let x = randn(600, &[5, 7, 3]);
    let xt = randn(601, &[3, 7, 5]).permute(&[2, 1, 0]).unwrap();
    let u = Tensor::from_vec((0..105u32).map(|v| v * 40_000_017).collect(), &[5, 7, 3]).unwrap();
    let sources = [
        x.clone(),
        xt.clone(),
        u,
        xt.to_dtype(DType::F16).unwrap(),
        x.to_dtype(DType::BF16).unwrap(),
    ];
    for (si, t) in sources.iter().enumerate() {
        let gt = up(t);
        for dim in 0..3 {
            let bound = t.shape()[dim];
            for len in [0usize, 1, 9] {
                let v = index_values(610 + 10 * si as u64 + dim as u64, len, bound);
                let idx = Tensor::from_vec(v.clone(), &[len]).unwrap();
                let want = t.index_select(&idx, dim).unwrap();
                let name = format!(
                    "index_select {} {:?} dim {dim} index {v:?}",
                    t.dtype(),
                    t.shape()
                );
                // An index left on the host is refused (nothing moves between devices unasked).
                let e = gt.index_select(&idx, dim).unwrap_err().to_string();
                assert!(e.contains("index_select") && e.contains("to_device"), "{e}");
                let got = gt.index_select(&up(&idx), dim).unwrap();
                assert_eq!(
                    got.to_device(&cpu()).unwrap().storage_bytes(),
                    want.storage_bytes(),
                    "{name}: bits differ"
                );
            }
            // gather: an index smaller than the source in the other dims, longer along dim.
            let mut ishape = vec![4, 6, 2];
            ishape[dim] = 8;
            let n: usize = ishape.iter().product();
            let idx = Tensor::from_vec(index_values(650 + dim as u64, n, bound), &ishape).unwrap();
            let want = t.gather(&idx, dim).unwrap();
            let got = gt
                .gather(&up(&idx), dim)
                .unwrap()
                .to_device(&cpu())
                .unwrap();
            assert_eq!(
                got.storage_bytes(),
                want.storage_bytes(),
                "gather {} dim {dim}: bits differ",
                t.dtype()
            );
            // A transposed (non-contiguous) index on the device; an i64 index on the host.
            let it = idx
                .transpose(0, 2)
                .unwrap()
                .contiguous()
                .unwrap()
                .transpose(0, 2)
                .unwrap();
            let got = gt.gather(&up(&it), dim).unwrap().to_device(&cpu()).unwrap();
            assert_eq!(
                got.storage_bytes(),
                want.storage_bytes(),
                "gather, strided index"
            );
            // An i64 index on the host is refused by name: wgpu has no i64 storage, so the
            // caller converts (to u32) and moves it.
            let i64_idx = idx.to_dtype(DType::I64).unwrap();
            let e = gt.gather(&i64_idx, dim).unwrap_err().to_string();
            assert!(e.contains("gather") && e.contains("to_device"), "{e}");
        }
    }
    // An embedding lookup: many rows, a long index.
    let table = randn(660, &[1000, 33]);
    let ids = Tensor::from_vec(index_values(661, 777, 1000), &[777]).unwrap();
    assert_exact(
        "embedding rows",
        &up(&table).index_select(&up(&ids), 0).unwrap(),
        &table.index_select(&ids, 0).unwrap(),
    );
}

#[test]
fn scatter_add_gathers_contributions_deterministically_like_the_cpu() {
    let x = randn(700, &[4, 6, 5]);
    for dim in 0..3 {
        let bound = x.shape()[dim];
        let mut ishape = vec![3, 5, 4];
        ishape[dim] = 11; // longer than the target dim: many duplicates
        let n: usize = ishape.iter().product();
        let idx = Tensor::from_vec(index_values(710 + dim as u64, n, bound), &ishape).unwrap();
        let src = randn(720 + dim as u64, &ishape);
        let want = x.scatter_add(&idx, &src, dim).unwrap();
        let name = format!("scatter_add dim {dim}");
        // Contributions are added in the CPU's order: f32 sums are bit-identical.
        assert_exact(
            &name,
            &up(&x).scatter_add(&up(&idx), &up(&src), dim).unwrap(),
            &want,
        );
        // A host index is never uploaded behind the caller's back.
        let e = up(&x)
            .scatter_add(&idx, &up(&src), dim)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("scatter_add") && e.contains("to_device"),
            "{name}: {e}"
        );
        // f16: the CPU rounds after every addition, the kernel once (≤ 11 additions here).
        let (xh, sh) = (
            x.to_dtype(DType::F16).unwrap(),
            src.to_dtype(DType::F16).unwrap(),
        );
        assert_close(
            &format!("{name} f16"),
            &up(&xh).scatter_add(&up(&idx), &up(&sh), dim).unwrap(),
            &xh.scatter_add(&idx, &sh, dim).unwrap(),
            12.0 * 2f64.powi(-11),
            1e-3,
        );
    }
    // u32 sums are exact and saturate as the CPU's.
    let base = Tensor::from_vec(vec![0u32, 5, u32::MAX - 3, 7], &[4]).unwrap();
    let idx = Tensor::from_vec(vec![2u32, 0, 2, 3, 0], &[5]).unwrap();
    let src = Tensor::from_vec(vec![2u32, 9, 2, 1, 4_000_000_000], &[5]).unwrap();
    let want = base.scatter_add(&idx, &src, 0).unwrap();
    assert_exact(
        "u32 scatter_add",
        &up(&base).scatter_add(&up(&idx), &up(&src), 0).unwrap(),
        &want,
    );
}

#[test]
fn out_of_range_indices_are_errors_on_the_device() {
    // A device of its own: a deferred error is reported to whichever thread syncs next.
    let dev = Device::Wgpu(lgaa_tensor::wgpu::WgpuDevice::new().unwrap());
    let x = randn(800, &[4, 3]).to_device(&dev).unwrap();
    let bad = Tensor::from_vec(vec![1u32, 4, 2], &[3]).unwrap();
    // A host index is refused before anything runs: indices move with to_device only.
    let e = x.index_select(&bad, 0).unwrap_err().to_string();
    assert!(e.contains("index_select") && e.contains("to_device"), "{e}");
    // Device indices: the op is recorded, the next synchronisation reports it.
    let y = x.index_select(&bad.to_device(&dev).unwrap(), 0).unwrap();
    let e = y.to_device(&cpu()).unwrap_err().to_string();
    assert!(
        e.contains("index_select") && e.contains("index 4") && e.contains("size 4"),
        "{e}"
    );
    // Reported once; the device works afterwards.
    assert_exact(
        "after the error",
        &x.to_device(&cpu()).unwrap(),
        &randn(800, &[4, 3]),
    );
    let big = Tensor::from_vec(vec![0u32, 7, 3, 1, 9, 0], &[2, 3])
        .unwrap()
        .to_device(&dev)
        .unwrap();
    let _ = x.gather(&big, 1).unwrap();
    let src = randn(801, &[2, 3]).to_device(&dev).unwrap();
    let _ = x.scatter_add(&big, &src, 1).unwrap();
    let Device::Wgpu(d) = &dev else {
        unreachable!()
    };
    let e = d.synchronize().unwrap_err().to_string();
    assert!(
        e.contains("gather") && e.contains("index 9") && e.contains("size 3"),
        "{e}"
    );
    // The scatter's check was taken by the same synchronisation; a clean one follows.
    d.synchronize().unwrap();
}

#[test]
fn memory_efficient_attention_forward_matches_the_cpu_sdpa() {
    use lgaa_tensor::sdpa_fwd;
    // (B, H, Lq, Lk, D, Dv): rows, keys and head dims that are not multiples of the 16-row,
    // 32-key and 32-wide tiles; Lq ≠ Lk both ways for the causal mask; Dv over several chunks.
    let cases = [
        (2, 3, 37, 53, 40, 24),
        (1, 2, 100, 100, 64, 64),
        (1, 1, 70, 20, 8, 160),
        (2, 1, 1, 1, 3, 5),
    ];
    for (i, &(b, h, lq, lk, dh, dv)) in cases.iter().enumerate() {
        let s = 900 + 10 * i as u64;
        let q = randn(s, &[b, h, lq, dh]);
        let k = randn(s + 1, &[b, h, lk, dh]);
        let v = randn(s + 2, &[b, h, lk, dv]);
        let scale = 1.0 / (dh as f64).sqrt();
        for causal in [false, true] {
            let name = format!("sdpa {:?} causal {causal}", (b, h, lq, lk, dh, dv));
            let (o, lse) = sdpa_fwd(&q, &k, &v, scale, causal).unwrap();
            let (og, lseg) = sdpa_fwd(&up(&q), &up(&k), &up(&v), scale, causal).unwrap();
            assert_close(&format!("{name} out"), &og, &o, ACC.0, ACC.1);
            assert_close(&format!("{name} lse"), &lseg, &lse, ACC.0, ACC.1);
        }
    }
    // [B, L, H, D] tensors permuted to [B, H, L, D] are read in place; sharper scores (scale 1).
    let perm = |seed: u64, l: usize, dd: usize| {
        randn(seed, &[2, l, 4, dd])
            .scale(2.0)
            .unwrap()
            .permute(&[0, 2, 1, 3])
            .unwrap()
    };
    let (q, k, v) = (perm(950, 45, 16), perm(951, 33, 16), perm(952, 33, 16));
    let (o, lse) = sdpa_fwd(&q, &k, &v, 1.0, false).unwrap();
    let (og, lseg) = sdpa_fwd(&up(&q), &up(&k), &up(&v), 1.0, false).unwrap();
    assert_close("sdpa of permuted views", &og, &o, ACC.0, ACC.1);
    assert_close("sdpa of permuted views, lse", &lseg, &lse, ACC.0, ACC.1);
    let hq = q.to_dtype(DType::BF16).unwrap();
    let (hk, hv) = (
        k.to_dtype(DType::BF16).unwrap(),
        v.to_dtype(DType::BF16).unwrap(),
    );
    assert_close(
        "bf16 sdpa",
        &sdpa_fwd(&up(&hq), &up(&hk), &up(&hv), 0.25, true)
            .unwrap()
            .0,
        &sdpa_fwd(&hq, &hk, &hv, 0.25, true).unwrap().0,
        2.0 * 2f64.powi(-7),
        1e-3,
    );
    // A value head past the fused kernel's 256 runs composed (wgpu_coverage.rs tests it further).
    let wide = randn(953, &[2, 4, 33, 300]);
    assert_close(
        "sdpa with a 300-wide value head",
        &sdpa_fwd(&up(&q), &up(&k), &up(&wide), 1.0, false)
            .unwrap()
            .0,
        &sdpa_fwd(&q, &k, &wide, 1.0, false).unwrap().0,
        ACC.0,
        ACC.1,
    );
}
