//! The rasterizer on wgpu (lavapipe in CI) against the CPU rasterizer, which the other tests pin to
//! the dense oracle, finite differences and the PyTorch reference: the seven images and the
//! gradients of all six inputs for `Σ_k sum(out_k · up_k)` with random upstream gradients, batched
//! (B objects × V views, partial edge tiles) and single-object, with both gradient scatters (float
//! atomics where the adapter has them, and the compare-and-swap loop); plus bad input.
//!
//! Tolerances: the GPU computes in f32 and the CPU in f64. Images: |Δ| ≤ 2e-4 + 2e-4·|cpu|.
//! Gradients: max |Δ| ≤ 2e-3 · max |cpu| per input (f32 rounding through the T reconstruction
//! and the atomic sums' order). The scenes are checked to be stable under that rounding: a random
//! scene whose discrete decisions sit within rounding of a threshold would show up as an outlier
//! pixel, and the assertion names it.

#![cfg(feature = "wgpu")]

mod common;

use common::*;
use lgaa_autodiff::Var;
use lgaa_render::gpu::{
    chunked_renders, pairs_seen, set_capacity_mode, set_grad_scatter, uses_float_atomics,
    GradScatter,
};
use lgaa_render::{render_splats, render_splats_batch, Camera};
use lgaa_tensor::{DType, Device, Tensor};

/// The wgpu device and a lock held for the test: the tests run one at a time, as they set the
/// process-wide gradient scatter and read the rasterizer's process-wide pair count.
fn gpu() -> (Device, std::sync::MutexGuard<'static, ()>) {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let d = Device::wgpu().unwrap_or_else(|e| {
        panic!(
            "no wgpu adapter ({e}).\nThe wgpu tests need a Vulkan driver: on Debian/Ubuntu install Mesa's software \
             driver lavapipe with `apt-get install mesa-vulkan-drivers` (CI does), or a GPU driver."
        )
    });
    (d, SERIAL.lock().unwrap_or_else(|e| e.into_inner()))
}

const CHANNELS: usize = 4;
/// `[B, …]` (batched) or `[…]` tensors of the scenes' parameters, in input order.
fn inputs(p: &[Params], batched: bool) -> Vec<Tensor> {
    let (b, n) = (p.len(), p[0].opacity.len());
    let cat = |f: &dyn Fn(&Params) -> &Vec<f64>, k: usize| {
        let data: Vec<f64> = p.iter().flat_map(|x| f(x).iter().copied()).collect();
        let shape = if batched { vec![b, n, k] } else { vec![n, k] };
        Tensor::from_vec(data, &shape).unwrap()
    };
    let bg: Vec<f64> = p.iter().flat_map(|x| x.background.clone()).collect();
    let c_bg = p[0].background.len();
    vec![
        cat(&|x| &x.positions, 3),
        cat(&|x| &x.quaternions, 4),
        cat(&|x| &x.scales, 2),
        cat(&|x| &x.opacity, 1),
        cat(&|x| &x.features, p[0].channels),
        Tensor::from_vec(bg, &if batched { vec![b, c_bg] } else { vec![c_bg] }).unwrap(),
    ]
}

/// The error of the first read after a batched render of `xs` (capacity mode defers its checks
/// to that read); `what` says why one is expected.
fn first_read_error(xs: &[Var], cams: &[Vec<Camera>], what: &str) -> lgaa_tensor::Error {
    let o = render_splats_batch(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], cams).unwrap();
    o.alpha.value().to_vec_f64().expect_err(what)
}

/// The scenes' parameters as f32 parameters on `device`.
fn upload(p: &[Params], batched: bool, device: &Device) -> Vec<Var> {
    inputs(p, batched)
        .into_iter()
        .map(|t| Var::param(t.to_dtype(DType::F32).unwrap().to_device(device).unwrap()))
        .collect()
}

/// Images and input gradients (flattened, f64) of `Σ_k sum(out_k · up_k)` on `device`.
fn run(
    p: &[Params],
    cams: &[Vec<Camera>],
    batched: bool,
    device: &Device,
    dtype: DType,
    seed: u64,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let xs: Vec<Var> = inputs(p, batched)
        .into_iter()
        .map(|t| Var::param(t.to_dtype(dtype).unwrap().to_device(device).unwrap()))
        .collect();
    let o = if batched {
        render_splats_batch(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], cams).unwrap()
    } else {
        render_splats(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], &cams[0]).unwrap()
    };
    let mut r = Rng::new(seed);
    let mut loss: Option<Var> = None;
    let mut images = vec![];
    for out in outputs(&o) {
        assert!(
            out.value().device().same(device),
            "an image left the device"
        );
        images.push(out.value().to_vec_f64().unwrap());
        let n = out.value().numel();
        let up: Vec<f64> = (0..n).map(|_| r.uniform(-1.0, 1.0)).collect();
        let u = Tensor::from_vec(up, out.shape())
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
            .to_device(device)
            .unwrap();
        let term = out.mul(&Var::constant(u)).unwrap().sum_all().unwrap();
        loss = Some(match loss {
            Some(l) => l.add(&term).unwrap(),
            None => term,
        });
    }
    let g = loss.unwrap().backward().unwrap();
    let grads = xs
        .iter()
        .map(|x| {
            let t = g.get(x).unwrap();
            assert!(t.device().same(device), "a gradient left the device");
            t.to_vec_f64().unwrap()
        })
        .collect();
    (images, grads)
}

fn compare(
    label: &str,
    gpu: &(Vec<Vec<f64>>, Vec<Vec<f64>>),
    cpu: &(Vec<Vec<f64>>, Vec<Vec<f64>>),
) {
    for (k, name) in OUT_NAMES.iter().enumerate() {
        assert_close(
            &format!("{label}: image {name}"),
            &gpu.0[k],
            &cpu.0[k],
            2e-4,
            2e-4,
        );
    }
    for (k, name) in IN_NAMES.iter().enumerate() {
        let scale = cpu.1[k].iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(
            scale > 0.0,
            "{label}: gradient {name} is all zero on the CPU"
        );
        assert_close(
            &format!("{label}: gradient {name} (max |cpu| {scale:.3e})"),
            &gpu.1[k],
            &cpu.1[k],
            2e-3 * scale,
            0.0,
        );
    }
}

fn scenes(b: usize, n: usize) -> Vec<Params> {
    (0..b)
        .map(|i| random_scene(300 + i as u64, n, CHANNELS, (0.03, 0.25), (0.2, 1.1)))
        .collect()
}

fn cameras(b: usize, v: usize, w: usize, h: usize) -> Vec<Vec<Camera>> {
    (0..b)
        .map(|i| {
            (0..v)
                .map(|k| orbit(0.4 * k as f64 - 0.3, 1.3 * i as f64 + 2.1 * k as f64, w, h))
                .collect()
        })
        .collect()
}

#[test]
fn batched_render_matches_the_cpu_with_both_gradient_scatters() {
    let (dev, _serial) = gpu();
    let (p, cams) = (scenes(2, 80), cameras(2, 2, 40, 28));
    let cpu = run(&p, &cams, true, &Device::Cpu, DType::F64, 5);
    let Device::Wgpu(d) = &dev else {
        unreachable!()
    };
    set_grad_scatter(GradScatter::CompareSwap);
    let cas = run(&p, &cams, true, &dev, DType::F32, 5);
    compare("wgpu, compare-and-swap scatter", &cas, &cpu);
    set_grad_scatter(GradScatter::Auto);
    if uses_float_atomics(d) {
        let float = run(&p, &cams, true, &dev, DType::F32, 5);
        compare("wgpu, float-atomic scatter", &float, &cpu);
    } else {
        eprintln!(
            "note: adapter {} has no SHADER_FLOAT32_ATOMIC; only the compare-and-swap path ran",
            d.name()
        );
    }
}

/// On devices whose binding limit the call's buffers pass (the images of 2 objects × 3 views are
/// 376 KB, of one object 188 KB, of one view 63 KB), the render runs in chunks of whole objects
/// (200 KiB limit) or of one object's views (100 KiB), batched and single-object, and still
/// matches the CPU: images joined in order, gradients of an object's view chunks summed.
#[test]
fn renders_past_the_binding_limit_run_in_chunks_and_match_the_cpu() {
    let (_dev, _serial) = gpu();
    let (p, cams) = (scenes(2, 80), cameras(2, 3, 40, 28));
    let cpu = run(&p, &cams, true, &Device::Cpu, DType::F64, 5);
    let cpu1 = run(&p[..1], &cams[..1], false, &Device::Cpu, DType::F64, 7);
    for limit in [200 << 10, 100 << 10] {
        let small = Device::Wgpu(lgaa_tensor::wgpu::WgpuDevice::with_binding_limit(limit).unwrap());
        let before = chunked_renders();
        let gpu = run(&p, &cams, true, &small, DType::F32, 5);
        compare(&format!("wgpu, {limit}-byte bindings"), &gpu, &cpu);
        let one = run(&p[..1], &cams[..1], false, &small, DType::F32, 7);
        compare(
            &format!("wgpu single object, {limit}-byte bindings"),
            &one,
            &cpu1,
        );
        // The batched call, and the single object where one object's views do not fit.
        let want = if limit < 188_160 { 2 } else { 1 };
        assert_eq!(
            chunked_renders() - before,
            want,
            "{limit}-byte bindings: chunked calls"
        );
    }
}

#[test]
fn single_object_render_matches_the_cpu() {
    let (dev, _serial) = gpu();
    let (p, cams) = (scenes(1, 120), cameras(1, 3, 33, 47));
    let cpu = run(&p, &cams, false, &Device::Cpu, DType::F64, 9);
    let gpu = run(&p, &cams, false, &dev, DType::F32, 9);
    compare("wgpu single object", &gpu, &cpu);
}

#[test]
fn non_finite_input_is_reported_with_its_object_splat_and_field() {
    let (dev, _serial) = gpu();
    let mut p = scenes(2, 10);
    p[1].scales[2 * 7 + 1] = f64::NAN;
    let cams = cameras(2, 1, 16, 16);
    let xs = upload(&p, true, &dev);
    let err = render_splats_batch(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], &cams)
        .expect_err("a NaN scale must be rejected")
        .to_string();
    assert!(
        err.contains("object 1, splat 7") && err.contains("scale"),
        "{err}"
    );
}

#[test]
fn empty_scenes_and_off_screen_splats_render_the_background() {
    let (dev, _serial) = gpu();
    // All splats behind the camera: every pixel is the background, alpha 0.
    let mut p = scenes(1, 5);
    for v in p[0].positions.iter_mut() {
        *v += 50.0;
    }
    let cams = cameras(1, 1, 20, 18);
    let xs = upload(&p, false, &dev);
    let o = render_splats(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], &xs[5], &cams[0]).unwrap();
    let cpu_xs: Vec<Var> = inputs(&p, false).into_iter().map(Var::param).collect();
    let c = render_splats(
        &cpu_xs[0], &cpu_xs[1], &cpu_xs[2], &cpu_xs[3], &cpu_xs[4], &cpu_xs[5], &cams[0],
    )
    .unwrap();
    for (k, (g, c)) in outputs(&o).iter().zip(outputs(&c)).enumerate() {
        assert_close(
            OUT_NAMES[k],
            &g.value().to_vec_f64().unwrap(),
            &c.value().to_vec_f64().unwrap(),
            1e-6,
            1e-6,
        );
    }
}

/// Capacity mode (the training loop's: pair buffers sized from the pairs seen before, checked at
/// the next read instead of read back mid-forward): with a large enough guess the images and
/// every gradient are bit-identical to the exactly sized call; with a guess too small (seeded by
/// a one-splat scene) the first read after the call fails with `Error::Retry`, the guess is
/// corrected, and the recomputed call is bit-identical again.
#[test]
fn capacity_mode_is_bit_identical_and_a_short_guess_asks_for_a_recompute() {
    let (dev, _serial) = gpu();
    let (p, cams) = (scenes(2, 200), cameras(2, 2, 40, 28));
    let exact = run(&p, &cams, true, &dev, DType::F32, 5);
    let big = pairs_seen();
    set_capacity_mode(true);
    let guessed = run(&p, &cams, true, &dev, DType::F32, 5);
    set_capacity_mode(false);
    assert!(
        exact == guessed,
        "capacity mode changed the render or its gradients"
    );

    let (one, one_cams) = (scenes(1, 1), cameras(1, 1, 16, 16));
    run(&one, &one_cams, false, &dev, DType::F32, 1);
    let small = pairs_seen();
    assert!(
        small > 0 && big > small + small / 4 + 256,
        "the test needs a guess that is too small: {small} pairs seeded, {big} needed"
    );
    set_capacity_mode(true);
    let xs = upload(&p, true, &dev);
    let err = first_read_error(&xs, &cams, "a short guess must be caught");
    assert!(err.is_retry(), "{err}");
    assert!(
        err.to_string().contains(&format!("{big} splat–tile pairs")),
        "{err}"
    );
    assert_eq!(pairs_seen(), big, "the check corrects the guess");
    let again = run(&p, &cams, true, &dev, DType::F32, 5);
    assert!(
        exact == again,
        "the recomputed call differs from the exact one"
    );

    // Bad input in capacity mode is reported by that read, naming object, splat and field.
    let mut bad = p.clone();
    bad[1].scales[2 * 7 + 1] = f64::NAN;
    let xs = upload(&bad, true, &dev);
    let err = first_read_error(&xs, &cams, "a NaN scale must be rejected");
    set_capacity_mode(false);
    let err = err.to_string();
    assert!(
        err.contains("object 1, splat 7") && err.contains("scale"),
        "{err}"
    );
}
