//! Every differentiable op against central finite differences in f64.

use lgaa_autodiff::{gradcheck, Var};
use lgaa_tensor::{DType, Device, Result, Tensor};

fn randn(seed: u64, shape: &[usize]) -> Tensor {
    Tensor::randn(seed, 0.0, 1.0, shape, DType::F64, &Device::Cpu).unwrap()
}

fn rand(seed: u64, lo: f64, hi: f64, shape: &[usize]) -> Tensor {
    Tensor::rand(seed, lo, hi, shape, DType::F64, &Device::Cpu).unwrap()
}

/// Relative tolerance of the central difference at eps 1e-6 in f64.
const TOL: f64 = 1e-6;

fn check(name: &str, inputs: &[Tensor], f: impl Fn(&[Var]) -> Result<Var>) {
    let r = gradcheck(f, inputs, 1e-6).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert!(r.worst_error < TOL, "{name}: {r}");
}

#[test]
fn unary_ops_match_finite_differences() {
    use lgaa_tensor::UnaryOp::*;
    let x = randn(1, &[3, 5]);
    let pos = rand(2, 0.2, 3.0, &[3, 5]);
    let ops = [
        (Neg, &x),
        (Abs, &x),
        (Exp, &x),
        (Log, &pos),
        (Sqrt, &pos),
        (Rsqrt, &pos),
        (Sin, &x),
        (Cos, &x),
        (Tanh, &x),
        (Sigmoid, &x),
        (Relu, &x),
        (Silu, &x),
        (GeluErf, &x),
        (GeluTanh, &x),
        (
            Softplus {
                beta: 1.0,
                threshold: 20.0,
            },
            &x,
        ),
        (
            Softplus {
                beta: 2.0,
                threshold: 1.0,
            },
            &x,
        ),
        (Clamp { lo: -0.5, hi: 0.7 }, &x),
        (Powf(2.5), &pos),
        (Powf(-1.5), &pos),
        (AddScalar(0.3), &x),
        (MulScalar(-1.7), &x),
    ];
    for (op, input) in ops {
        check(op.name(), std::slice::from_ref(input), |v| v[0].unary(op));
    }
}

#[test]
fn binary_ops_with_broadcasting_match_finite_differences() {
    use lgaa_tensor::BinaryOp::*;
    let a = randn(3, &[2, 3, 4]);
    let b = randn(4, &[3, 1]);
    let bpos = rand(5, 0.5, 2.0, &[3, 1]);
    let apos = rand(6, 0.5, 2.0, &[2, 3, 4]);
    for op in [Add, Sub, Mul, Div, Maximum, Minimum] {
        let rhs = if op == Div { &bpos } else { &b };
        check(op.name(), &[a.clone(), rhs.clone()], |v| {
            v[0].broadcast_binary(&v[1], op)
        });
    }
    check("pow", &[apos, b.clone()], |v| v[0].broadcast_pow(&v[1]));
    // Non-contiguous operand: a transposed view.
    let at = randn(7, &[4, 3]).t().unwrap();
    check("mul_transposed", &[at, randn(8, &[3, 4])], |v| {
        v[0].mul(&v[1])
    });
}

#[test]
fn reductions_match_finite_differences() {
    let x = randn(9, &[3, 4, 5]);
    for axes in [vec![0], vec![1, 2], vec![0, 2], vec![0, 1, 2]] {
        for keep in [false, true] {
            check("sum", std::slice::from_ref(&x), |v| v[0].sum(&axes, keep));
            check("mean", std::slice::from_ref(&x), |v| v[0].mean(&axes, keep));
            check("max", std::slice::from_ref(&x), |v| v[0].max(&axes, keep));
            check("min", std::slice::from_ref(&x), |v| v[0].min(&axes, keep));
            check("var", std::slice::from_ref(&x), |v| {
                v[0].var(&axes, keep, true)
            });
            check("var_biased", std::slice::from_ref(&x), |v| {
                v[0].var(&axes, keep, false)
            });
            check("logsumexp", std::slice::from_ref(&x), |v| {
                v[0].logsumexp(&axes, keep)
            });
        }
    }
    for axis in 0..3 {
        check("softmax", std::slice::from_ref(&x), |v| v[0].softmax(axis));
        check("log_softmax", std::slice::from_ref(&x), |v| {
            v[0].log_softmax(axis)
        });
    }
}

#[test]
fn matmul_matches_finite_differences() {
    check("matmul", &[randn(10, &[3, 4]), randn(11, &[4, 5])], |v| {
        v[0].matmul(&v[1])
    });
    check(
        "bmm_broadcast",
        &[randn(12, &[2, 1, 3, 4]), randn(13, &[3, 4, 2])],
        |v| v[0].matmul(&v[1]),
    );
    check(
        "matmul_transposed",
        &[randn(14, &[5, 3]), randn(15, &[4, 5])],
        |v| v[0].t()?.matmul(&v[1].t()?),
    );
}

#[test]
fn shape_and_index_ops_match_finite_differences() {
    let x = randn(16, &[2, 3, 4]);
    check("permute", std::slice::from_ref(&x), |v| {
        v[0].permute(&[2, 0, 1])?.contiguous()
    });
    check("reshape", std::slice::from_ref(&x), |v| {
        v[0].reshape(&[6, 4])
    });
    check("narrow", std::slice::from_ref(&x), |v| v[0].narrow(2, 1, 2));
    check("broadcast_to", &[randn(17, &[3, 1])], |v| {
        v[0].broadcast_to(&[2, 3, 4])
    });
    check("cat", &[x.clone(), randn(18, &[2, 2, 4])], |v| {
        Var::cat(&[&v[0], &v[1]], 1)
    });
    check("stack", &[x.clone(), randn(19, &[2, 3, 4])], |v| {
        Var::stack(&[&v[0], &v[1]], 0)
    });
    check("chunk", std::slice::from_ref(&x), |v| {
        let c = v[0].chunk(2, 2)?;
        c[0].mul(&c[1])
    });
    let idx = Tensor::from_vec(vec![2i64, 0, 2, 1], &[4]).unwrap();
    check("index_select", std::slice::from_ref(&x), |v| {
        v[0].index_select(&idx, 1)
    });
    let gidx = Tensor::from_vec(vec![0i64, 2, 1, 1, 0, 0, 2, 2], &[2, 1, 4]).unwrap();
    check("gather", std::slice::from_ref(&x), |v| {
        v[0].gather(&gidx, 1)
    });
    check("scatter_add", &[x.clone(), randn(20, &[2, 1, 4])], |v| {
        v[0].scatter_add(&gidx, &v[1], 1)
    });
    let cond = Tensor::from_vec(vec![1u32, 0, 1, 0], &[4]).unwrap();
    check("where", &[x.clone(), randn(21, &[3, 4])], |v| {
        Var::where_cond(&cond, &v[0], &v[1])
    });
    check("masked_fill", std::slice::from_ref(&x), |v| {
        v[0].masked_fill(&cond, 0.5)
    });
}

#[test]
fn conv_pool_resample_pad_match_finite_differences() {
    use lgaa_tensor::{Conv2dParams, ConvTranspose2dParams, PadMode, Pool2dParams};
    let x = randn(30, &[2, 4, 6, 5]);
    let p = Conv2dParams {
        stride: (2, 1),
        padding: (1, 2),
        dilation: (1, 2),
        groups: 2,
    };
    check(
        "conv2d",
        &[x.clone(), randn(31, &[6, 2, 3, 2]), randn(32, &[6])],
        |v| v[0].conv2d(&v[1], Some(&v[2]), p),
    );
    check("conv2d_1x1", &[x.clone(), randn(33, &[3, 4, 1, 1])], |v| {
        v[0].conv2d(&v[1], None, Conv2dParams::default())
    });
    let tp = ConvTranspose2dParams {
        stride: (2, 2),
        padding: (1, 0),
        output_padding: (1, 0),
        dilation: (1, 1),
        groups: 2,
    };
    check(
        "conv_transpose2d",
        &[x.clone(), randn(34, &[4, 3, 3, 3]), randn(35, &[6])],
        |v| v[0].conv_transpose2d(&v[1], Some(&v[2]), tp),
    );
    let pp = Pool2dParams {
        kernel: (3, 2),
        stride: (2, 1),
        padding: (1, 1),
    };
    check("max_pool2d", std::slice::from_ref(&x), |v| {
        v[0].max_pool2d(pp)
    });
    check("avg_pool2d", std::slice::from_ref(&x), |v| {
        v[0].avg_pool2d(pp, false)
    });
    check("avg_pool2d_incl", std::slice::from_ref(&x), |v| {
        v[0].avg_pool2d(pp, true)
    });
    check("upsample_nearest2x", std::slice::from_ref(&x), |v| {
        v[0].upsample_nearest2x()
    });
    check("resize_bilinear_up", std::slice::from_ref(&x), |v| {
        v[0].resize_bilinear(9, 7)
    });
    check("resize_bilinear_down", std::slice::from_ref(&x), |v| {
        v[0].resize_bilinear(3, 2)
    });
    for mode in [PadMode::Zero, PadMode::Reflect, PadMode::Replicate] {
        check("pad2d", std::slice::from_ref(&x), |v| {
            v[0].pad2d(2, 1, 0, 3, mode)
        });
    }
}

#[test]
fn norms_and_attention_match_finite_differences() {
    let x = randn(40, &[2, 6, 3, 2])
        .scale(2.0)
        .unwrap()
        .add_scalar(0.5)
        .unwrap();
    check(
        "group_norm",
        &[x.clone(), randn(41, &[6]), randn(42, &[6])],
        |v| v[0].group_norm(3, Some(&v[1]), Some(&v[2]), 1e-5),
    );
    check("group_norm_plain", std::slice::from_ref(&x), |v| {
        v[0].group_norm(2, None, None, 1e-5)
    });
    check(
        "layer_norm",
        &[
            randn(43, &[3, 2, 5]),
            randn(44, &[2, 5]),
            randn(45, &[2, 5]),
        ],
        |v| v[0].layer_norm(10, Some(&v[1]), Some(&v[2]), 1e-5),
    );
    let (q, k, v) = (
        randn(46, &[1, 2, 7, 4]),
        randn(47, &[1, 2, 9, 4]),
        randn(48, &[1, 2, 9, 3]),
    );
    check("sdpa", &[q.clone(), k.clone(), v.clone()], |a| {
        Var::sdpa(&a[0], &a[1], &a[2], 0.5, false)
    });
    let (q, k, v) = (
        randn(49, &[1, 2, 7, 4]),
        randn(50, &[1, 2, 7, 4]),
        randn(51, &[1, 2, 7, 3]),
    );
    check("sdpa_causal", &[q, k, v], |a| {
        Var::sdpa(&a[0], &a[1], &a[2], 0.5, true)
    });
}
