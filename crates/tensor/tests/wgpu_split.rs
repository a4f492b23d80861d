//! Tensors past the adapter's per-binding limit, on a device opened with a 16 KiB limit (lavapipe
//! grants far more, so every tensor here past 4096 f32 elements exercises the chunked paths):
//! every op family with a split path against the CPU, with the tolerances of wgpu_parity.rs
//! (elementwise 1e-5/1e-6, reductions and products 1e-4/1e-5 relative/absolute; copies exact),
//! and ops that cannot split a slice report the limit by name.

#![cfg(feature = "wgpu")]

use lgaa_tensor::ops::conv::{conv2d_backward, conv_transpose2d_backward};
use lgaa_tensor::ops::pool::max_pool2d_backward;
use lgaa_tensor::ops::resample::resize_bilinear_backward;
use lgaa_tensor::wgpu::WgpuDevice;
use lgaa_tensor::{
    sdpa_backward, sdpa_fwd, BinaryOp, Conv2dParams, ConvTranspose2dParams, DType, Device, PadMode,
    Pool2dParams, Tensor, UnaryOp,
};
use std::sync::OnceLock;

/// The binding limit of the test device, in bytes.
const LIMIT: u64 = 16 << 10;

fn small() -> &'static WgpuDevice {
    static D: OnceLock<WgpuDevice> = OnceLock::new();
    D.get_or_init(|| {
        WgpuDevice::with_binding_limit(LIMIT).unwrap_or_else(|e| {
            panic!("no wgpu adapter ({e}): install Mesa's lavapipe (`apt-get install mesa-vulkan-drivers`)")
        })
    })
}

fn up(t: &Tensor) -> Tensor {
    t.to_device(&Device::Wgpu(small().clone())).unwrap()
}

fn randn(seed: u64, shape: &[usize]) -> Tensor {
    Tensor::randn(seed, 0.0, 1.0, shape, DType::F32, &Device::Cpu).unwrap()
}

/// Bytes of a tensor's elements.
fn bytes(t: &Tensor) -> u64 {
    (t.numel() * t.dtype().size_in_bytes()) as u64
}

fn assert_close(what: &str, got: &Tensor, want: &Tensor, rtol: f64, atol: f64) {
    assert_eq!(got.shape(), want.shape(), "{what}: shapes");
    assert_eq!(got.dtype(), want.dtype(), "{what}: dtypes");
    let g = got.to_vec_f64().unwrap();
    let w = want.to_vec_f64().unwrap();
    let bad: Vec<(usize, f64, f64)> = g
        .iter()
        .zip(&w)
        .enumerate()
        .filter(|(_, (a, b))| {
            !((a.is_nan() && b.is_nan()) || (*a - *b).abs() <= atol + rtol * b.abs())
        })
        .map(|(i, (a, b))| (i, *a, *b))
        .collect();
    assert!(
        bad.is_empty(),
        "{what}: {} of {} elements outside rtol {rtol:e} atol {atol:e}; first (index, wgpu, cpu): {:?}",
        bad.len(),
        g.len(),
        &bad[..bad.len().min(4)]
    );
}

const EW: (f64, f64) = (1e-5, 1e-6);
const ACC: (f64, f64) = (1e-4, 1e-5);

/// Checks the chunked result of `f` on the split device against the CPU, after checking that the
/// inputs are really past the limit.
fn check(what: &str, inputs: &[&Tensor], tol: (f64, f64), f: impl Fn(&[Tensor]) -> Vec<Tensor>) {
    assert!(
        inputs.iter().any(|t| bytes(t) > LIMIT),
        "{what}: no input past the {LIMIT}-byte limit: the test would not split"
    );
    compare(what, inputs, tol, f);
}

/// `f` on the split device against the CPU.
fn compare(what: &str, inputs: &[&Tensor], tol: (f64, f64), f: impl Fn(&[Tensor]) -> Vec<Tensor>) {
    let cpu: Vec<Tensor> = inputs.iter().map(|t| (*t).clone()).collect();
    let gpu: Vec<Tensor> = inputs.iter().map(|t| up(t)).collect();
    let (want, got) = (f(&cpu), f(&gpu));
    assert_eq!(want.len(), got.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_close(&format!("{what} output {i}"), g, w, tol.0, tol.1);
    }
}

#[test]
fn the_device_reports_the_lowered_limit_and_holds_bigger_tensors() {
    let d = small();
    assert_eq!(d.binding_limit(), LIMIT);
    // Transfers are buffer copies: any size within max_buffer_size round-trips.
    let x = randn(1, &[40_000]);
    assert!(bytes(&x) > 8 * LIMIT);
    assert_eq!(up(&x).to_vec::<f32>().unwrap(), x.to_vec::<f32>().unwrap());
}

#[test]
fn elementwise_ops_and_their_backward_split_like_the_cpu() {
    let x = randn(10, &[6, 8, 16, 16]);
    let g = randn(11, &[6, 8, 16, 16]);
    let b = randn(12, &[1, 8, 1, 1]);
    for op in [UnaryOp::Relu, UnaryOp::Silu, UnaryOp::Exp, UnaryOp::GeluErf] {
        check(&format!("{op:?}"), &[&x, &g], EW, |a| {
            vec![
                a[0].unary(op).unwrap(),
                a[0].unary_backward(op, &a[1]).unwrap(),
            ]
        });
    }
    // A broadcast operand (per channel) stays small; the other is split.
    check("broadcast mul", &[&x, &b], EW, |a| {
        vec![a[0].broadcast_mul(&a[1]).unwrap()]
    });
    check("binary backward", &[&x, &g], EW, |a| {
        let (ga, gb) = Tensor::binary_backward(&a[0], &a[1], BinaryOp::Div, &a[1]).unwrap();
        vec![ga, gb]
    });
    // One-sample batch: the split moves to the channel dim.
    let one = randn(13, &[1, 24, 16, 16]);
    check("relu over channels", &[&one], EW, |a| {
        vec![a[0].relu().unwrap()]
    });
}

#[test]
fn copies_casts_and_cat_split_bit_for_bit() {
    let x = randn(20, &[5, 12, 10, 9]);
    check("bf16 round trip", &[&x], (0.0, 0.0), |a| {
        vec![a[0]
            .to_dtype(DType::BF16)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()]
    });
    // A permuted view: its chunks are gathered run by run.
    check("contiguous of a permuted view", &[&x], (0.0, 0.0), |a| {
        vec![a[0].permute(&[3, 1, 0, 2]).unwrap().contiguous().unwrap()]
    });
    let y = randn(21, &[5, 4, 10, 9]);
    for dim in [0, 1, 3] {
        let z = if dim == 0 {
            randn(22, &[2, 12, 10, 9])
        } else {
            x.clone()
        };
        let w = if dim == 0 { &x } else { &y };
        let w = if dim == 3 {
            randn(23, &[5, 12, 10, 3])
        } else {
            w.clone()
        };
        check(&format!("cat along {dim}"), &[&z, &w], (0.0, 0.0), |a| {
            vec![Tensor::cat(&[&a[0], &a[1]], dim).unwrap()]
        });
    }
}

#[test]
fn reductions_and_softmax_split_like_the_cpu() {
    let x = randn(30, &[6, 8, 12, 10]);
    check("sum over spatial dims", &[&x], ACC, |a| {
        vec![
            a[0].sum(&[2, 3], false).unwrap(),
            a[0].max(&[1], true).unwrap(),
        ]
    });
    // Every dim reduced: partial results per chunk, then their reduction.
    check("full reductions", &[&x], ACC, |a| {
        vec![
            a[0].sum(&[0, 1, 2, 3], false).unwrap(),
            a[0].mean(&[0, 1, 2, 3], false).unwrap(),
            a[0].max(&[0, 1, 2, 3], true).unwrap(),
            a[0].min(&[0, 1, 2, 3], false).unwrap(),
            a[0].var(&[0, 1, 2, 3], false, true).unwrap(),
            a[0].logsumexp(&[0, 1, 2, 3], false).unwrap(),
        ]
    });
    let g = randn(31, &[6, 8, 12, 10]);
    check("softmax and backward", &[&x, &g], ACC, |a| {
        let y = a[0].softmax(3).unwrap();
        let dy = Tensor::softmax_backward(&y, &a[1], 3, false).unwrap();
        vec![y, dy]
    });
    let want: Vec<u32> = x
        .argmax(1, false)
        .unwrap()
        .to_vec::<i64>()
        .unwrap()
        .iter()
        .map(|&i| i as u32)
        .collect();
    assert!(bytes(&x) > LIMIT);
    assert_eq!(
        up(&x).argmax(1, false).unwrap().to_vec::<u32>().unwrap(),
        want
    );
}

#[test]
fn matmul_splits_batches_and_rows_like_the_cpu() {
    let a = randn(40, &[6, 40, 24]);
    let b = randn(41, &[24, 32]);
    check("batched matmul", &[&a, &b], ACC, |x| {
        vec![x[0].matmul(&x[1]).unwrap()]
    });
    let a = randn(42, &[300, 20]);
    let b = randn(43, &[20, 48]);
    check("one product, rows split", &[&a, &b], ACC, |x| {
        vec![x[0].matmul(&x[1]).unwrap()]
    });
}

/// conv2d of `a[0]` by `a[1]` (plus the bias `a[2]` when `bias`) and its three gradients for the
/// output gradient `a.last()`.
fn conv_and_grads(a: &[Tensor], p: Conv2dParams, bias: bool) -> Vec<Tensor> {
    let g = &a[a.len() - 1];
    let y = a[0].conv2d(&a[1], bias.then(|| &a[2]), p).unwrap();
    let (gx, gw, gb) = conv2d_backward(&a[0], &a[1], g, p, (true, true, true)).unwrap();
    vec![y, gx.unwrap(), gw.unwrap(), gb.unwrap()]
}

#[test]
fn conv2d_and_its_backward_split_over_samples_like_the_cpu() {
    let x = randn(50, &[16, 2, 12, 12]);
    let w = randn(51, &[3, 2, 3, 3]);
    let bias = randn(52, &[3]);
    let g = randn(53, &[16, 3, 12, 12]);
    let p = Conv2dParams {
        padding: (1, 1),
        ..Conv2dParams::default()
    };
    check("conv2d", &[&x, &w, &bias, &g], ACC, |a| {
        conv_and_grads(a, p, true)
    });
}

#[test]
fn norms_split_over_samples_and_rows_like_the_cpu() {
    let x = randn(60, &[6, 8, 12, 10]);
    let (w, b) = (randn(61, &[8]), randn(62, &[8]));
    let g = randn(63, &[6, 8, 12, 10]);
    check("group_norm", &[&x, &w, &b, &g], ACC, |a| {
        let (y, m, r) = a[0]
            .group_norm_fwd(4, Some(&a[1]), Some(&a[2]), 1e-5)
            .unwrap();
        let gr = a[0]
            .group_norm_backward(Some(&a[1]), &m, &r, &a[3], 4)
            .unwrap();
        vec![y, m, r, gr.grad_input, gr.grad_weight, gr.grad_bias]
    });
    // One sample past the limit (18 KiB): chunks of groups, the affine by elementwise ops.
    for n in [1, 2] {
        let x = randn(68, &[n, 8, 24, 24]);
        let g = randn(69, &[n, 8, 24, 24]);
        check(
            &format!("group_norm by groups, {n} samples"),
            &[&x, &w, &b, &g],
            ACC,
            |a| {
                let (y, m, r) = a[0]
                    .group_norm_fwd(4, Some(&a[1]), Some(&a[2]), 1e-5)
                    .unwrap();
                let gr = a[0]
                    .group_norm_backward(Some(&a[1]), &m, &r, &a[3], 4)
                    .unwrap();
                vec![y, m, r, gr.grad_input, gr.grad_weight, gr.grad_bias]
            },
        );
    }
    let x = randn(64, &[40, 10, 24]);
    let (w, b) = (randn(65, &[24]), randn(66, &[24]));
    let g = randn(67, &[40, 10, 24]);
    check("layer_norm", &[&x, &w, &b, &g], ACC, |a| {
        let (y, m, r) = a[0]
            .layer_norm_fwd(24, Some(&a[1]), Some(&a[2]), 1e-5)
            .unwrap();
        let gr = a[0]
            .layer_norm_backward(Some(&a[1]), &m, &r, &a[3], 24)
            .unwrap();
        vec![y, m, r, gr.grad_input, gr.grad_weight, gr.grad_bias]
    });
}

#[test]
fn pooling_resampling_and_padding_split_over_planes_like_the_cpu() {
    let x = randn(70, &[4, 6, 16, 14]);
    let p = Pool2dParams::square(2);
    let gy = randn(71, &[4, 6, 8, 7]);
    check("max_pool2d", &[&x, &gy], EW, |a| {
        vec![
            a[0].max_pool2d(p).unwrap(),
            max_pool2d_backward(&a[0], &a[1], p).unwrap(),
            a[0].avg_pool2d(p, true).unwrap(),
        ]
    });
    check("resampling", &[&x], EW, |a| {
        let up2 = a[0].upsample_nearest2x().unwrap();
        let r = a[0].resize_bilinear(24, 20).unwrap();
        let gr = resize_bilinear_backward(&[4, 6, 16, 14], &r).unwrap();
        let pad = a[0].pad2d(2, 1, 1, 2, PadMode::Reflect).unwrap();
        vec![up2, r, gr, pad]
    });
}

#[test]
fn attention_and_its_backward_split_over_heads_like_the_cpu() {
    let (b, h, l, d) = (2, 4, 40, 16);
    let q = randn(80, &[b, h, l, d]);
    let k = randn(81, &[b, h, l, d]);
    let v = randn(82, &[b, h, l, d]);
    let go = randn(83, &[b, h, l, d]);
    check("sdpa", &[&q, &k, &v, &go], ACC, |a| {
        let (o, lse) = sdpa_fwd(&a[0], &a[1], &a[2], 0.25, false).unwrap();
        let (dq, dk, dv) =
            sdpa_backward(&a[0], &a[1], &a[2], &o, &lse, &a[3], 0.25, false).unwrap();
        vec![o, lse, dq, dk, dv]
    });
}

#[test]
fn one_sample_convolutions_build_their_columns_in_bands_of_rows_like_the_cpu() {
    // One sample within the limit whose im2col columns (3·9·18·36·4 = 70 KiB) are 4.3× past it:
    // the columns are built for bands of output rows (the input gradient sums the bands).
    let x = randn(90, &[1, 3, 36, 36]);
    assert!(bytes(&x) <= LIMIT && 3 * 9 * 18 * 36 * 4 > LIMIT);
    let w = randn(91, &[3, 3, 3, 3]);
    let bias = randn(92, &[3]);
    let g = randn(93, &[1, 3, 18, 36]);
    let p = Conv2dParams {
        stride: (2, 1),
        padding: (1, 1),
        ..Conv2dParams::default()
    };
    compare("banded conv2d", &[&x, &w, &bias, &g], ACC, |a| {
        conv_and_grads(a, p, true)
    });
    // The transposed convolution's columns are those of its output: [1, 3, 36, 36] from [1, 3,
    // 18, 36] (weight [C_in, C_out, kh, kw]).
    let wt = randn(94, &[3, 3, 3, 3]);
    let pt = ConvTranspose2dParams {
        stride: (2, 1),
        padding: (1, 1),
        output_padding: (1, 0),
        ..ConvTranspose2dParams::default()
    };
    let gt = randn(95, &[1, 3, 36, 36]);
    compare("banded conv_transpose2d", &[&g, &wt, &gt], ACC, |a| {
        let y = a[0].conv_transpose2d(&a[1], None, pt).unwrap();
        let (gx, gw, _) =
            conv_transpose2d_backward(&a[0], &a[1], &a[2], pt, (true, true, false)).unwrap();
        vec![y, gx.unwrap(), gw.unwrap()]
    });
}

#[test]
fn one_sample_past_the_limit_splits_into_input_channels_like_the_cpu() {
    // x [1, 3, 48, 48] is 27 KiB: its convolution sums chunks of input channels (the input and
    // weight gradients are those chunks side by side).
    let x = randn(110, &[1, 3, 48, 48]);
    let w = randn(111, &[4, 3, 3, 3]);
    let bias = randn(112, &[4]);
    let g = randn(113, &[1, 4, 48, 48]);
    let p = Conv2dParams {
        padding: (1, 1),
        ..Conv2dParams::default()
    };
    check("conv2d, one big sample", &[&x, &w, &bias, &g], ACC, |a| {
        conv_and_grads(a, p, true)
    });
    // Two samples of 18 KiB, as in a VGG block: channels, then samples, then bands of rows.
    let x = randn(114, &[2, 8, 24, 24]);
    let w = randn(115, &[8, 8, 3, 3]);
    let g = randn(116, &[2, 8, 24, 24]);
    check("conv2d, two big samples", &[&x, &w, &g], ACC, |a| {
        conv_and_grads(a, p, false)
    });
}

#[test]
fn weights_past_the_limit_split_into_output_channels_like_the_cpu() {
    // conv2d weight [48, 12, 3, 3] (20.7 KiB): chunks of output channels, the input gradients
    // summed over them.
    let x = randn(100, &[2, 12, 8, 8]);
    let w = randn(101, &[48, 12, 3, 3]);
    let bias = randn(102, &[48]);
    let g = randn(103, &[2, 48, 8, 8]);
    let p = Conv2dParams {
        padding: (1, 1),
        ..Conv2dParams::default()
    };
    check("conv2d, big weight", &[&x, &w, &bias, &g], ACC, |a| {
        conv_and_grads(a, p, true)
    });
    // conv_transpose2d weight [12, 48, 3, 3] (output channels in dim 1).
    let wt = randn(104, &[12, 48, 3, 3]);
    let pt = ConvTranspose2dParams {
        padding: (1, 1),
        ..ConvTranspose2dParams::default()
    };
    check(
        "conv_transpose2d, big weight",
        &[&x, &wt, &bias, &g],
        ACC,
        |a| {
            let y = a[0].conv_transpose2d(&a[1], Some(&a[2]), pt).unwrap();
            let (gx, gw, gb) =
                conv_transpose2d_backward(&a[0], &a[1], &a[3], pt, (true, true, true)).unwrap();
            vec![y, gx.unwrap(), gw.unwrap(), gb.unwrap()]
        },
    );
    // A linear layer's weight [64, 96] (24 KiB) under a batched input: chunks of its columns.
    let xa = randn(105, &[3, 10, 64]);
    let wl = randn(106, &[64, 96]);
    check("matmul, big weight", &[&xa, &wl], ACC, |a| {
        vec![a[0].matmul(&a[1]).unwrap()]
    });
}

#[test]
fn index_select_from_a_table_past_the_limit_splits_its_columns_like_the_cpu() {
    // An embedding table [600, 24] (56 KiB): the rows are picked in chunks of columns, bit for bit.
    let table = randn(120, &[600, 24]);
    let rows: Vec<u32> = (0..37u32).map(|i| (i * 163) % 600).collect();
    let idx = Tensor::from_vec(rows, &[37]).unwrap();
    let want = table.index_select(&idx, 0).unwrap();
    let got = up(&table).index_select(&up(&idx), 0).unwrap();
    assert_close("index_select", &got, &want, 0.0, 0.0);
    // An index on the device out of range is still reported, once, at the read. On a device of
    // its own: a deferred verdict is reported by the device's next read, which on the shared test
    // device could be another test's.
    let own = Device::Wgpu(WgpuDevice::with_binding_limit(LIMIT).unwrap());
    let on_own = |t: &Tensor| t.to_device(&own).unwrap();
    let bad = on_own(&Tensor::from_vec(vec![3u32, 600], &[2]).unwrap());
    let e = on_own(&table)
        .index_select(&bad, 0)
        .and_then(|t| t.to_vec::<f32>())
        .unwrap_err()
        .to_string();
    assert!(e.contains("index 600 out of range for size 600"), "{e}");
}

#[test]
fn a_slice_that_cannot_split_further_reports_the_limit_by_name() {
    // One sample of one channel past the limit: conv2d splits samples, input and output channels
    // and bands of output rows, not a channel's plane.
    let x = up(&randn(97, &[1, 1, 80, 80]));
    let w = up(&randn(98, &[3, 1, 3, 3]));
    let e = x
        .conv2d(&w, None, Conv2dParams::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("im2col")
            && e.contains(&format!("of {LIMIT} bytes"))
            && e.contains("cannot split"),
        "{e}"
    );

    // A 1-D table past the limit has no other dim to split: the gather names the kernel.
    let table = up(&randn(96, &[8000]));
    let idx = up(&Tensor::from_vec(vec![0u32, 7999], &[2]).unwrap());
    let e = table.index_select(&idx, 0).unwrap_err().to_string();
    assert!(
        e.contains("index")
            && e.contains("max_storage_buffer_binding_size")
            && e.contains(&format!("of {LIMIT} bytes")),
        "{e}"
    );
}
