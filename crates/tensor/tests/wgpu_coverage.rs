//! CPU/wgpu parity for the ops added to the wgpu backend after `wgpu_parity.rs`: the
//! memory-efficient attention backward, the transposed convolution with its backward, and the
//! comparison / selection ops; and the device's buffer pool and size-limit errors. Each op runs on random inputs (strided views, sizes that are not
//! multiples of the tiles) against the CPU implementation, which its own unit tests check against
//! naive f64 references and finite differences.
//!
//! Tolerances (|gpu − cpu| ≤ atol + rtol·|cpu|): f32 results that sum over a contraction, rtol 1e-4
//! and atol 1e-5 scaled by the number of summed terms where stated (different summation order);
//! comparisons and selections: exact.
//!
//! Like `wgpu_parity.rs`, these tests need a wgpu adapter (CI installs lavapipe) and fail without one.

#![cfg(feature = "wgpu")]

use lgaa_tensor::wgpu::WgpuDevice;
use lgaa_tensor::{DType, Device, Tensor};

fn gpu() -> Device {
    Device::wgpu().unwrap_or_else(|e| {
        panic!(
            "no wgpu adapter ({e}).\nThe wgpu parity tests need a Vulkan driver: on Debian/Ubuntu install Mesa's software \
             driver lavapipe with `apt-get install mesa-vulkan-drivers` (CI does), or a GPU driver."
        )
    })
}

fn randn(seed: u64, shape: &[usize]) -> Tensor {
    Tensor::randn(seed, 0.0, 1.0, shape, DType::F32, &Device::Cpu).unwrap()
}

fn up(t: &Tensor) -> Tensor {
    t.to_device(&gpu()).unwrap()
}

/// Fails with the worst element when any element is outside `atol + rtol·|want|`.
fn assert_close(what: &str, got: &Tensor, want: &Tensor, rtol: f64, atol: f64) {
    assert_eq!(got.shape(), want.shape(), "{what}: shapes");
    assert_eq!(got.dtype(), want.dtype(), "{what}: dtypes");
    let g = got.to_vec_f64().unwrap();
    let w = want.to_vec_f64().unwrap();
    let mut worst: Option<(usize, f64)> = None;
    let mut bad = 0;
    for (i, (&a, &b)) in g.iter().zip(&w).enumerate() {
        if a == b || (a.is_nan() && b.is_nan()) {
            continue;
        }
        let excess = if a.is_nan() || b.is_nan() {
            f64::INFINITY
        } else {
            (a - b).abs() - (atol + rtol * b.abs())
        };
        if excess > 0.0 {
            bad += 1;
            if worst.is_none_or(|(_, e)| excess > e) {
                worst = Some((i, excess));
            }
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{what}: {bad} of {} elements outside rtol {rtol:e}, atol {atol:e}; worst at flat {i}: wgpu {:e} vs cpu {:e}",
            g.len(),
            g[i],
            w[i]
        );
    }
}

const ACC: (f64, f64) = (1e-4, 1e-5);

/// Heads wider than the fused kernels take (> 256: the SD VAE's one 512-channel head) run as
/// composed device ops; forward, log-sum-exp and backward against the CPU, causal too.
#[test]
fn attention_with_heads_past_the_kernels_width_matches_the_cpu() {
    use lgaa_tensor::{sdpa_backward, sdpa_fwd};
    for (b, h, lq, lk, dh, dv, causal) in [
        (2, 1, 37, 29, 300, 512, false),
        (1, 2, 21, 33, 64, 260, true),
    ] {
        let name = format!("sdpa {:?} causal {causal}", (b, h, lq, lk, dh, dv));
        let scale = 1.0 / (dh as f64).sqrt();
        let (q, k, v) = (
            randn(1, &[b, h, lq, dh]),
            randn(2, &[b, h, lk, dh]),
            randn(3, &[b, h, lk, dv]),
        );
        let go = randn(4, &[b, h, lq, dv]);
        let (o, lse) = sdpa_fwd(&q, &k, &v, scale, causal).unwrap();
        let want = sdpa_backward(&q, &k, &v, &o, &lse, &go, scale, causal).unwrap();
        let (og, lseg) = sdpa_fwd(&up(&q), &up(&k), &up(&v), scale, causal).unwrap();
        assert!(
            og.device().same(&gpu()) && lseg.device().same(&gpu()),
            "{name}: left the device"
        );
        assert_close(
            &format!("{name} out"),
            &og.to_device(&Device::Cpu).unwrap(),
            &o,
            ACC.0,
            ACC.1,
        );
        assert_close(
            &format!("{name} lse"),
            &lseg.to_device(&Device::Cpu).unwrap(),
            &lse,
            ACC.0,
            ACC.1,
        );
        let got = sdpa_backward(
            &up(&q),
            &up(&k),
            &up(&v),
            &og,
            &lseg,
            &up(&go),
            scale,
            causal,
        )
        .unwrap();
        let atol = ACC.1 * (lk.max(dv) as f64).sqrt();
        for (what, g, w) in [
            ("dq", &got.0, &want.0),
            ("dk", &got.1, &want.1),
            ("dv", &got.2, &want.2),
        ] {
            assert_close(
                &format!("{name} {what}"),
                &g.to_device(&Device::Cpu).unwrap(),
                w,
                ACC.0,
                atol,
            );
        }
    }
}

#[test]
fn memory_efficient_attention_backward_matches_the_cpu_sdpa_backward() {
    use lgaa_tensor::{sdpa_backward, sdpa_fwd};
    // (B, H, Lq, Lk, D, Dv): ragged against the 16-row and 32-column tiles, Lq ≠ Lk both ways
    // (causal with Lk > Lq leaves keys no query sees), D ≠ Dv over several 32-wide chunks.
    let cases = [
        (2, 2, 37, 53, 40, 24),
        (1, 2, 50, 19, 8, 70),
        (1, 1, 1, 1, 3, 5),
    ];
    for (i, &(b, h, lq, lk, dh, dv)) in cases.iter().enumerate() {
        let s = 2000 + 10 * i as u64;
        let q = randn(s, &[b, h, lq, dh]);
        let k = randn(s + 1, &[b, h, lk, dh]);
        let v = randn(s + 2, &[b, h, lk, dv]);
        let go = randn(s + 3, &[b, h, lq, dv]);
        let scale = 1.0 / (dh as f64).sqrt();
        for causal in [false, true] {
            let name = format!("sdpa_backward {:?} causal {causal}", (b, h, lq, lk, dh, dv));
            let (o, lse) = sdpa_fwd(&q, &k, &v, scale, causal).unwrap();
            let want = sdpa_backward(&q, &k, &v, &o, &lse, &go, scale, causal).unwrap();
            // The device backward consumes the device forward's own output and lse.
            let (qg, kg, vg, gg) = (up(&q), up(&k), up(&v), up(&go));
            let (og, lseg) = sdpa_fwd(&qg, &kg, &vg, scale, causal).unwrap();
            let got = sdpa_backward(&qg, &kg, &vg, &og, &lseg, &gg, scale, causal).unwrap();
            assert_close(&format!("{name} dq"), &got.0, &want.0, ACC.0, ACC.1);
            assert_close(&format!("{name} dk"), &got.1, &want.1, ACC.0, ACC.1);
            assert_close(&format!("{name} dv"), &got.2, &want.2, ACC.0, ACC.1);
        }
    }
    // [B, L, H, D] tensors permuted to [B, H, L, D], k and v shared over heads (broadcast), a
    // transposed output gradient: all read in place.
    let q = randn(2100, &[2, 21, 3, 16]).permute(&[0, 2, 1, 3]).unwrap();
    let k = randn(2101, &[2, 1, 35, 16])
        .broadcast_to(&[2, 3, 35, 16])
        .unwrap();
    let v = randn(2102, &[2, 1, 35, 12])
        .broadcast_to(&[2, 3, 35, 12])
        .unwrap();
    let go = randn(2103, &[2, 3, 12, 21]).transpose(2, 3).unwrap();
    let (o, lse) = sdpa_fwd(&q, &k, &v, 0.5, true).unwrap();
    let want = sdpa_backward(&q, &k, &v, &o, &lse, &go, 0.5, true).unwrap();
    let (og, lseg) = sdpa_fwd(&up(&q), &up(&k), &up(&v), 0.5, true).unwrap();
    let got = sdpa_backward(&up(&q), &up(&k), &up(&v), &og, &lseg, &up(&go), 0.5, true).unwrap();
    assert_close("strided sdpa_backward dq", &got.0, &want.0, ACC.0, ACC.1);
    assert_close("strided sdpa_backward dk", &got.1, &want.1, ACC.0, ACC.1);
    assert_close("strided sdpa_backward dv", &got.2, &want.2, ACC.0, ACC.1);
    // No atomics: a second run is bit-identical.
    let again = sdpa_backward(&up(&q), &up(&k), &up(&v), &og, &lseg, &up(&go), 0.5, true).unwrap();
    for (a, b) in [(&got.0, &again.0), (&got.1, &again.1), (&got.2, &again.2)] {
        let bits = |t: &Tensor| {
            t.to_vec::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(a), bits(b), "sdpa_backward is deterministic");
    }
    // bf16 storage computes in f32 and rounds once: 2 ulp of bf16.
    let h = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
    let (hq, hk, hv, hg) = (h(&q), h(&k), h(&v), h(&go));
    let (ho, hl) = sdpa_fwd(&hq, &hk, &hv, 0.5, false).unwrap();
    let want = sdpa_backward(&hq, &hk, &hv, &ho, &hl, &hg, 0.5, false).unwrap();
    let got = sdpa_backward(
        &up(&hq),
        &up(&hk),
        &up(&hv),
        &up(&ho),
        &up(&hl),
        &up(&hg),
        0.5,
        false,
    )
    .unwrap();
    for (name, g, w) in [
        ("dq", &got.0, &want.0),
        ("dk", &got.1, &want.1),
        ("dv", &got.2, &want.2),
    ] {
        assert_eq!(g.dtype(), DType::BF16, "bf16 sdpa_backward {name} dtype");
        assert_close(
            &format!("bf16 sdpa_backward {name}"),
            g,
            w,
            2.0 * 2f64.powi(-7),
            1e-3,
        );
    }
    // A query/key head dim past the fused kernels' 256 with a narrow value head: the composed
    // path (see attention_with_heads_past_the_kernels_width_matches_the_cpu), against the CPU.
    let big = randn(2104, &[1, 1, 4, 300]);
    let small = big.narrow(3, 0, 8).unwrap().contiguous().unwrap();
    let (o, l) = sdpa_fwd(&big, &big, &small, 1.0, false).unwrap();
    let want = sdpa_backward(&big, &big, &small, &o, &l, &o, 1.0, false).unwrap();
    let (bo, bl) = sdpa_fwd(&up(&big), &up(&big), &up(&small), 1.0, false).unwrap();
    let got = sdpa_backward(&up(&big), &up(&big), &up(&small), &bo, &bl, &bo, 1.0, false).unwrap();
    for (what, g, w) in [
        ("dq", &got.0, &want.0),
        ("dk", &got.1, &want.1),
        ("dv", &got.2, &want.2),
    ] {
        let g = g.to_device(&Device::Cpu).unwrap();
        assert_close(
            &format!("sdpa_backward head dim 300 {what}"),
            &g,
            w,
            ACC.0,
            10.0 * ACC.1,
        );
    }
}

#[test]
fn conv_transpose2d_forward_and_backward_match_the_cpu() {
    use lgaa_tensor::ops::conv::conv_transpose2d_backward;
    use lgaa_tensor::ConvTranspose2dParams;
    // (N, C_in, H, W), (C_out/groups, kh, kw), stride, padding, output padding, dilation, groups.
    let cases = [
        ([2, 4, 5, 6], (3, 3, 3), (2, 2), (1, 1), (1, 1), (1, 1), 1),
        ([1, 6, 4, 3], (2, 3, 2), (2, 3), (0, 1), (0, 2), (1, 1), 3),
        ([2, 2, 3, 4], (3, 2, 3), (1, 1), (1, 0), (0, 1), (2, 2), 2),
        ([1, 3, 7, 5], (2, 1, 1), (1, 1), (0, 0), (0, 0), (1, 1), 1),
    ];
    for (i, &(xs, (cog, kh, kw), stride, padding, output_padding, dilation, groups)) in
        cases.iter().enumerate()
    {
        let p = ConvTranspose2dParams {
            stride,
            padding,
            output_padding,
            dilation,
            groups,
        };
        let s = 2200 + 10 * i as u64;
        let x = randn(s, &xs);
        let w = randn(s + 1, &[xs[1], cog, kh, kw]);
        let b = randn(s + 2, &[cog * groups]);
        let name = format!("conv_transpose2d {xs:?} {p:?}");
        let want = x.conv_transpose2d(&w, Some(&b), p).unwrap();
        let got = up(&x).conv_transpose2d(&up(&w), Some(&up(&b)), p).unwrap();
        // Each output sums at most C_in/groups·kh·kw products.
        assert_close(&name, &got, &want, ACC.0, ACC.1);
        let nob = up(&x).conv_transpose2d(&up(&w), None, p).unwrap();
        let want_nob = x.conv_transpose2d(&w, None, p).unwrap();
        assert_close(
            &format!("{name} without bias"),
            &nob,
            &want_nob,
            ACC.0,
            ACC.1,
        );
        let go = randn(s + 3, want.shape());
        let all = (true, true, true);
        let (dx, dw, db) = conv_transpose2d_backward(&x, &w, &go, p, all).unwrap();
        let (gx, gw, gb) = conv_transpose2d_backward(&up(&x), &up(&w), &up(&go), p, all).unwrap();
        assert_close(
            &format!("{name} grad_x"),
            &gx.unwrap(),
            &dx.unwrap(),
            ACC.0,
            ACC.1,
        );
        // The weight and bias gradients sum over every sample and pixel.
        let terms = (xs[0] * xs[2] * xs[3]) as f64;
        let atol = ACC.1 * terms.sqrt();
        assert_close(
            &format!("{name} grad_w"),
            &gw.unwrap(),
            &dw.unwrap(),
            ACC.0,
            atol,
        );
        let ob = (want.shape()[0] * want.shape()[2] * want.shape()[3]) as f64;
        assert_close(
            &format!("{name} grad_b"),
            &gb.unwrap(),
            &db.unwrap(),
            ACC.0,
            ACC.1 * ob.sqrt(),
        );
        let (nx, nw, nb) =
            conv_transpose2d_backward(&up(&x), &up(&w), &up(&go), p, (false, true, false)).unwrap();
        assert!(
            nx.is_none() && nw.is_some() && nb.is_none(),
            "{name}: only the asked gradients"
        );
    }
    // A strided (permuted) input, bf16 storage rounded once, and the CPU's shape errors.
    let p = ConvTranspose2dParams {
        stride: (2, 2),
        padding: (1, 0),
        ..Default::default()
    };
    let x = randn(2300, &[2, 5, 6, 4]).permute(&[0, 3, 1, 2]).unwrap();
    let w = randn(2301, &[4, 3, 3, 2]);
    assert_close(
        "conv_transpose2d of a permuted input",
        &up(&x).conv_transpose2d(&up(&w), None, p).unwrap(),
        &x.conv_transpose2d(&w, None, p).unwrap(),
        ACC.0,
        ACC.1,
    );
    let h = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
    assert_close(
        "bf16 conv_transpose2d",
        &up(&h(&x)).conv_transpose2d(&up(&h(&w)), None, p).unwrap(),
        &h(&x).conv_transpose2d(&h(&w), None, p).unwrap(),
        2.0 * 2f64.powi(-7),
        1e-3,
    );
    let e = up(&x)
        .conv_transpose2d(&up(&randn(2302, &[3, 3, 3, 2])), None, p)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("conv_transpose2d") && e.contains("[3, 3, 3, 2]"),
        "{e}"
    );
    let e = conv_transpose2d_backward(&up(&x), &up(&w), &up(&x), p, (true, true, true))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("conv_transpose2d_backward") && e.contains("grad_out"),
        "{e}"
    );
}

/// Values with ties, ±0, NaN and ±inf, so every comparison branch is taken.
fn special(seed: u64, shape: &[usize]) -> Tensor {
    let v: Vec<f32> = randn(seed, shape)
        .to_vec::<f32>()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, &x)| match i % 11 {
            0 => f32::NAN,
            1 => 0.0,
            2 => -0.0,
            3 => f32::INFINITY,
            4 => f32::NEG_INFINITY,
            5 | 6 => 1.0,
            _ => (x * 2.0).round() / 2.0,
        })
        .collect();
    Tensor::from_vec(v, shape).unwrap()
}

#[test]
fn comparisons_where_and_masked_fill_match_the_cpu_exactly() {
    use lgaa_tensor::CmpOp;
    let ops = [
        CmpOp::Eq,
        CmpOp::Ne,
        CmpOp::Lt,
        CmpOp::Le,
        CmpOp::Gt,
        CmpOp::Ge,
    ];
    // Broadcast [3, 1, 5] against a transposed [4, 5] view.
    let a = special(2400, &[3, 1, 5]);
    let b = special(2401, &[5, 4]).transpose(0, 1).unwrap();
    let u32s = |seed: u64, shape: &[usize]| {
        // Integers past 2^24 (where f32 would merge neighbours), and ties.
        let v: Vec<u32> = randn(seed, shape)
            .to_vec::<f32>()
            .unwrap()
            .iter()
            .map(|&x| 16_777_216 + (x * 2.0).round() as i32 as u32)
            .collect();
        Tensor::from_vec(v, shape).unwrap()
    };
    let (ua, ub) = (u32s(2402, &[6, 7]), u32s(2403, &[1, 7]));
    let h = |t: &Tensor| t.to_dtype(DType::BF16).unwrap();
    for op in ops {
        let pairs = [("f32", &a, &b), ("u32", &ua, &ub), ("bf16", &h(&a), &h(&b))];
        for (name, x, y) in pairs {
            let want = x.cmp(y, op).unwrap();
            let got = up(x).cmp(&up(y), op).unwrap();
            assert_eq!(got.dtype(), DType::U32, "{op:?} {name}");
            assert_eq!(
                got.to_vec::<u32>().unwrap(),
                want.to_vec::<u32>().unwrap(),
                "{op:?} {name}"
            );
        }
    }
    // where: f32 condition with ±0 and NaN and u32 masks, every value dtype, broadcast; a mask left
    // on the CPU is an error (never moved behind the caller's back).
    let cond_f = special(2404, &[4, 1]);
    let cond_u = a.cmp(&b, CmpOp::Lt).unwrap();
    let cond_64 = cond_f.to_dtype(DType::F64).unwrap();
    let (x, y) = (randn(2405, &[4, 5]), randn(2406, &[1, 5]));
    for dt in [DType::F32, DType::F16, DType::BF16, DType::U32] {
        let cast = |t: &Tensor| t.scale(100.0).unwrap().abs().unwrap().to_dtype(dt).unwrap();
        let (x, y) = (cast(&x), cast(&y));
        for (cname, c, gc) in [("f32", &cond_f, up(&cond_f)), ("u32", &cond_u, up(&cond_u))] {
            let want = Tensor::where_cond(c, &x, &y).unwrap();
            let got = Tensor::where_cond(&gc, &up(&x), &up(&y)).unwrap();
            assert_eq!(got.dtype(), dt);
            assert_eq!(got.shape(), want.shape());
            assert_eq!(
                got.to_vec_f64().unwrap(),
                want.to_vec_f64().unwrap(),
                "where {dt} with a {cname} condition"
            );
        }
    }
    let e = Tensor::where_cond(&cond_64, &up(&x), &up(&y))
        .unwrap_err()
        .to_string();
    assert!(e.contains("where") && e.contains("to_device"), "{e}");
    let mask = cond_f
        .cmp(
            &Tensor::zeros(&[], DType::F32, &Device::Cpu).unwrap(),
            CmpOp::Gt,
        )
        .unwrap();
    let want = x.masked_fill(&mask, -1e9).unwrap();
    let got = up(&x).masked_fill(&up(&mask), -1e9).unwrap();
    assert!(got.device().same(&gpu()), "masked_fill stays on the device");
    assert_eq!(
        got.to_vec::<f32>().unwrap(),
        want.to_vec::<f32>().unwrap(),
        "masked_fill"
    );
    let e = up(&x)
        .masked_fill(&up(&randn(2407, &[4, 6])), 0.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("where") || e.contains("masked_fill"), "{e}");
}

#[test]
fn buffer_pool_reuses_allocations_across_identical_steps_and_accounts_honestly() {
    use lgaa_tensor::wgpu::WgpuDevice;
    use lgaa_tensor::{sdpa_backward, sdpa_fwd, CmpOp};
    // A device of its own: the other tests of this binary run in parallel on the default one.
    let wd = WgpuDevice::new().unwrap();
    let dev = Device::Wgpu(wd.clone());
    let to = |t: Tensor| t.to_device(&dev).unwrap();
    let (x, w) = (
        to(randn(2500, &[2, 3, 9, 8])),
        to(randn(2501, &[4, 3, 3, 3])),
    );
    let (q, k, v) = (
        to(randn(2502, &[1, 2, 20, 8])),
        to(randn(2503, &[1, 2, 24, 8])),
        to(randn(2504, &[1, 2, 24, 8])),
    );
    let base = wd.memory_stats();
    // One "training step": forward, backward, a host constant, a scalar read back.
    let step = || -> f32 {
        let y = x
            .conv2d(&w, None, Default::default())
            .unwrap()
            .relu()
            .unwrap();
        let mask = y
            .cmp(&Tensor::zeros(&[], DType::F32, &dev).unwrap(), CmpOp::Gt)
            .unwrap();
        let y = y.masked_fill(&mask, 0.5).unwrap();
        let (o, lse) = sdpa_fwd(&q, &k, &v, 0.3, true).unwrap();
        let (dq, dk, dv) = sdpa_backward(&q, &k, &v, &o, &lse, &o, 0.3, true).unwrap();
        let total = y.sum_all().unwrap().add(&dq.sum_all().unwrap()).unwrap();
        let total = total
            .add(&dk.sum_all().unwrap())
            .unwrap()
            .add(&dv.sum_all().unwrap())
            .unwrap();
        total.to_vec::<f32>().unwrap()[0]
    };
    let first = step();
    let warm = wd.memory_stats();
    assert!(warm.created > base.created, "{warm:?}");
    for i in 0..3 {
        // Reused buffers read as zeroed: the step's result is bit-identical.
        assert_eq!(
            step().to_bits(),
            first.to_bits(),
            "step {i} on reused buffers"
        );
    }
    let after = wd.memory_stats();
    assert_eq!(
        after.created, warm.created,
        "identical steps created buffers: {warm:?} → {after:?}"
    );
    assert!(after.reused >= warm.reused + 3 * 10, "{warm:?} → {after:?}");
    // Everything a step allocated is back in the pool; the live bytes are the inputs again.
    assert_eq!(after.live_bytes, base.live_bytes, "{base:?} → {after:?}");
    assert!(after.cached_bytes > 0 && after.peak_bytes >= after.live_bytes + after.cached_bytes);
    // A new tensor holds its size class: at least its bytes, at most 25% more.
    let t = to(randn(2505, &[1000]));
    let held = wd.memory_stats().live_bytes - after.live_bytes;
    assert!(
        (4000..=5000).contains(&held),
        "a 4000-byte tensor holds {held} bytes"
    );
    drop(t);
    assert_eq!(wd.memory_stats().live_bytes, after.live_bytes);
    wd.release_cached();
    let released = wd.memory_stats();
    assert_eq!(released.cached_bytes, 0);
    assert_eq!(
        step().to_bits(),
        first.to_bits(),
        "step after releasing the cache"
    );
    assert!(wd.memory_stats().created > released.created);
}

#[test]
fn tensors_past_the_adapters_binding_limit_split_and_past_its_buffer_size_are_a_clear_error() {
    let d = gpu();
    let Device::Wgpu(wd) = &d else { unreachable!() };
    let (limit, max) = (wd.binding_limit(), wd.limits().max_buffer_size);
    // An adapter whose limits are past 32-bit indexing or past what a test should allocate (a big
    // GPU) runs both checks on a device opened with lavapipe's limits (128 MiB per binding, 2 GiB
    // per buffer), so neither is skipped.
    let fits = |l: u64, m: u64| l / 4 < u32::MAX as u64 && l <= 1 << 30 && m / 4 < u32::MAX as u64;
    let d = if fits(limit, max) {
        d.clone()
    } else {
        Device::Wgpu(
            WgpuDevice::with_buffer_limits(128 << 20, 2 << 30)
                .unwrap_or_else(|e| panic!("a device with lavapipe's limits: {e}")),
        )
    };
    let Device::Wgpu(wd) = &d else { unreachable!() };
    let (limit, max) = (wd.binding_limit(), wd.limits().max_buffer_size);
    assert!(fits(limit, max), "limits {limit} / {max} bytes");
    let on = |t: &Tensor| t.to_device(&d).unwrap();
    // The binding limit: the relu of a broadcast view, whose output is one element past it, runs
    // in chunks; max and min (split too) see every element.
    let n = (limit / 4 + 1) as usize;
    let x = on(&Tensor::from_vec(vec![2.5f32], &[1]).unwrap())
        .broadcast_to(&[n])
        .unwrap();
    let y = x.relu().unwrap();
    assert_eq!(y.shape(), [n]);
    for r in [y.max(&[0], false).unwrap(), y.min(&[0], false).unwrap()] {
        assert_eq!(
            r.to_vec::<f32>().unwrap(),
            [2.5],
            "relu past the binding limit"
        );
    }
    drop(y);
    // A buffer past max_buffer_size cannot exist: the error names the op and the limit.
    let n = max / 4 + 1;
    let x = on(&randn(2600, &[1])).broadcast_to(&[n as usize]).unwrap();
    let e = x.relu().unwrap_err().to_string();
    assert!(
        e.contains("relu")
            && e.contains("max_buffer_size")
            && e.contains(&format!("of {max} bytes")),
        "{e}"
    );
}

#[test]
fn argmax_matches_the_cpu_with_ties_and_nan_as_u32() {
    // Ties (first index wins), NaN (counts as maximal), ±inf; every axis of a permuted view.
    let x = special(2700, &[4, 7, 5]).permute(&[2, 0, 1]).unwrap();
    for axis in 0..3 {
        for keepdim in [false, true] {
            let want = x.argmax(axis, keepdim).unwrap();
            let got = up(&x).argmax(axis, keepdim).unwrap();
            assert_eq!(got.dtype(), DType::U32);
            assert_eq!(
                got.shape(),
                want.shape(),
                "argmax axis {axis} keepdim {keepdim}"
            );
            let want: Vec<u32> = want
                .to_vec::<i64>()
                .unwrap()
                .iter()
                .map(|&i| i as u32)
                .collect();
            assert_eq!(
                got.to_vec::<u32>().unwrap(),
                want,
                "argmax axis {axis} keepdim {keepdim}"
            );
        }
    }
    let bf = randn(2701, &[3, 9]).to_dtype(DType::BF16).unwrap();
    let want: Vec<u32> = bf
        .argmax(1, false)
        .unwrap()
        .to_vec::<i64>()
        .unwrap()
        .iter()
        .map(|&i| i as u32)
        .collect();
    assert_eq!(
        up(&bf).argmax(1, false).unwrap().to_vec::<u32>().unwrap(),
        want,
        "bf16 argmax"
    );
    let e = up(&x).argmax(3, false).unwrap_err().to_string();
    assert!(e.contains("argmax") && e.contains("axis 3"), "{e}");
}

/// Frozen weights held in bf16/f16 on the device: matmul (through a transposed view), conv2d and
/// a broadcast add widen them next to f32 activations, as on the CPU (f32 results).
#[test]
fn half_weights_widen_next_to_f32_operands_on_the_device() {
    for half in [DType::BF16, DType::F16] {
        let x = randn(1, &[6, 40]);
        let w = randn(2, &[9, 40]).to_dtype(half).unwrap();
        let want = x.matmul(&w.t().unwrap()).unwrap();
        let got = up(&x).matmul(&up(&w).t().unwrap()).unwrap();
        assert_close(
            "matmul",
            &got.to_device(&Device::Cpu).unwrap(),
            &want,
            1e-4,
            4e-4,
        );
        let img = randn(3, &[1, 3, 9, 9]);
        let k = randn(4, &[4, 3, 3, 3]).to_dtype(half).unwrap();
        let p = lgaa_tensor::Conv2dParams::default();
        let want = img.conv2d(&k, None, p).unwrap();
        let got = up(&img).conv2d(&up(&k), None, p).unwrap();
        assert_close(
            "conv2d",
            &got.to_device(&Device::Cpu).unwrap(),
            &want,
            1e-4,
            3e-4,
        );
        let want = x.broadcast_add(&w.narrow(0, 0, 1).unwrap()).unwrap();
        let got = up(&x)
            .broadcast_add(&up(&w).narrow(0, 0, 1).unwrap())
            .unwrap();
        assert_close(
            "add",
            &got.to_device(&Device::Cpu).unwrap(),
            &want,
            0.0,
            0.0,
        );
    }
}

/// ReLU, clamp and sign backward select as torch does (threshold/where backward): a masked-off
/// element gets gradient 0 even when the upstream gradient there is NaN or infinite (a product
/// `g · 0` would give NaN), and a passing element gets `g` unchanged (ReLU masks `x ≤ 0`, so a
/// NaN input passes, as in torch) — on the CPU and on wgpu.
/// Expected values from that definition.
#[test]
fn masking_derivatives_stop_nan_and_infinite_gradients_like_torch() {
    use lgaa_tensor::UnaryOp;
    let x = Tensor::from_vec(vec![-2.0f32, -0.5, 0.0, 0.5, 2.0, -3.0, f32::NAN], &[7]).unwrap();
    let g = Tensor::from_vec(
        vec![
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            3.0,
            f32::NAN,
            1.5,
            2.5,
        ],
        &[7],
    )
    .unwrap();
    let cases: [(UnaryOp, [f32; 7]); 3] = [
        // masks x ≤ 0 (torch's threshold_backward: a NaN input passes g)
        (UnaryOp::Relu, [0.0, 0.0, 0.0, 3.0, f32::NAN, 0.0, 2.5]),
        // passes inside [−1, 1] (a NaN input is outside)
        (
            UnaryOp::Clamp { lo: -1.0, hi: 1.0 },
            [0.0, f32::INFINITY, f32::NEG_INFINITY, 3.0, 0.0, 0.0, 0.0],
        ),
        // never passes
        (UnaryOp::Sign, [0.0; 7]),
    ];
    for dev in [Device::Cpu, gpu()] {
        for (op, want) in &cases {
            let got = x
                .to_device(&dev)
                .unwrap()
                .unary_backward(*op, &g.to_device(&dev).unwrap())
                .unwrap()
                .to_device(&Device::Cpu)
                .unwrap()
                .to_vec::<f32>()
                .unwrap();
            for (i, (a, b)) in got.iter().zip(want).enumerate() {
                assert!(
                    a == b || (a.is_nan() && b.is_nan()),
                    "{op:?} on {dev:?}, element {i}: got {a}, want {b}"
                );
            }
        }
    }
}

#[test]
fn profiling_times_every_kernel_without_changing_results() {
    let wd = lgaa_tensor::wgpu::WgpuDevice::with_profiling().unwrap();
    let d = Device::Wgpu(wd.clone());
    let (a, b) = (randn(2800, &[64, 48]), randn(2801, &[48, 32]));
    let (ga, gb) = (a.to_device(&d).unwrap(), b.to_device(&d).unwrap());
    let y = ga.matmul(&gb).unwrap().relu().unwrap();
    let want = a.matmul(&b).unwrap().relu().unwrap();
    let got = y.to_device(&Device::Cpu).unwrap();
    for (g, w) in got
        .to_vec::<f32>()
        .unwrap()
        .iter()
        .zip(want.to_vec::<f32>().unwrap())
    {
        assert!((g - w).abs() <= 1e-4 * (1.0 + w.abs()), "{g} vs {w}");
    }
    let prof = wd.profile().expect("a profiled device reports its kernels");
    let calls = |k: &str| {
        prof.iter()
            .find(|t| t.kernel == k)
            .map(|t| (t.calls, t.seconds))
    };
    for k in ["matmul.wgsl::matmul", "unary.wgsl::unary"] {
        let (n, s) = calls(k).unwrap_or_else(|| panic!("{k} not in {prof:?}"));
        assert!(n == 1 && s > 0.0, "{k}: {n} calls, {s} s");
    }
    assert!(
        prof.windows(2).all(|w| w[0].seconds >= w[1].seconds),
        "{prof:?}"
    );
    wd.reset_profile();
    assert_eq!(wd.profile(), Some(vec![]));
    // Without profiling nothing is timed.
    let Device::Wgpu(plain) = gpu() else {
        unreachable!()
    };
    assert_eq!(plain.profile(), None);
}
