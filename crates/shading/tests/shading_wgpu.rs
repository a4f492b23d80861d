//! The deferred-shading lookups on wgpu (lavapipe in CI) against the CPU ops, which
//! `tests/shading_parity.rs` pins to the PyTorch reference and finite differences: the fused cube
//! sampler (values and the gradients of directions, level coordinate and every level's texels,
//! with both texel-gradient scatters), the BRDF lookup, the elementwise maps (sRGB transfer, mip
//! schedule); plus the naga validation of both shader compositions (no GPU needed). The whole
//! stage-2 loss on wgpu is `crates/losses/tests/deferred_shading_wgpu.rs`.
//!
//! Tolerances. Both sides read the same f32 inputs; the CPU computes in f64, the GPU in f32, so
//! each value carries a few f32 roundings (relative 2^-24 ≈ 6e-8 each) of quantities of order one:
//! values within 1e-5 absolute + 1e-5 relative. Gradients go through differences of texels scaled
//! by S/2 and divided by |d_major| (and the texel sums through atomics in any order): within
//! 1e-4 · max |cpu| per tensor (measured on lavapipe: ≤ 7e-7 · max |cpu|; see the printed lines). The random inputs keep
//! every discrete decision (face, texel, level, LUT cell, branch of a map) away from its
//! threshold by far more than rounding, so no element can legitimately jump.
//!
//! The GPU tests fail where no wgpu adapter exists (CI installs lavapipe).

#![cfg(feature = "wgpu")]

use lgaa_autodiff::Var;
use lgaa_shading::gpu::{families, set_grad_scatter, uses_float_atomics, GradScatter};
use lgaa_shading::{
    cube_sample, lut_lookup, mip_level, srgb_decode, srgb_encode, BrdfLut, Frame, LUT_SIZE,
};
use lgaa_tensor::{DType, Device, Tensor};
use std::sync::{Arc, Mutex, MutexGuard};

/// The wgpu device and a lock held for the test. The GPU tests run one at a time: they count the
/// process-wide device reads and one sets the process-wide texel-gradient scatter.
fn gpu() -> (Device, MutexGuard<'static, ()>) {
    static SERIAL: Mutex<()> = Mutex::new(());
    let d = Device::wgpu().unwrap_or_else(|e| {
        panic!(
            "no wgpu adapter ({e}). The wgpu tests need a Vulkan driver: on Debian/Ubuntu \
             `apt-get install mesa-vulkan-drivers` (lavapipe, as CI), or a GPU driver."
        )
    });
    (d, SERIAL.lock().unwrap_or_else(|e| e.into_inner()))
}

fn rand(seed: u64, lo: f64, hi: f64, shape: &[usize]) -> Tensor {
    Tensor::rand(seed, lo, hi, shape, DType::F32, &Device::Cpu).unwrap()
}

fn host(t: &Tensor) -> Vec<f64> {
    t.to_device(&Device::Cpu).unwrap().to_vec_f64().unwrap()
}

/// The worst element of `got` against `want` as (|Δ|, index, want, got).
fn worst(want: &[f64], got: &[f64]) -> (f64, usize, f64, f64) {
    assert_eq!(want.len(), got.len());
    want.iter()
        .zip(got)
        .enumerate()
        .map(|(i, (&a, &b))| ((a - b).abs(), i, a, b))
        .fold((0.0, 0, 0.0, 0.0), |w, x| {
            if x.0 > w.0 || x.0.is_nan() {
                x
            } else {
                w
            }
        })
}

/// Values: |Δ| ≤ 1e-5 + 1e-5·|cpu| for every element.
fn check_values(name: &str, want: &[f64], got: &[f64], failures: &mut Vec<String>) {
    let bad = want
        .iter()
        .zip(got)
        .enumerate()
        .find(|(_, (&a, &b))| !((a - b).abs() <= 1e-5 + 1e-5 * a.abs()));
    let (e, ..) = worst(want, got);
    println!("{name}: max |Δ| {e:.2e}");
    if let Some((i, (a, b))) = bad {
        failures.push(format!("{name}: element {i}: cpu {a}, wgpu {b}"));
    }
}

/// Gradients: max |Δ| ≤ 1e-4 · max |cpu| (and a gradient that reached the CPU input is not 0).
fn check_grad(name: &str, want: &[f64], got: &[f64], failures: &mut Vec<String>) {
    let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let (e, i, a, b) = worst(want, got);
    println!("{name}: max |Δ| {e:.2e} (max |g| {scale:.2e})");
    if !(e <= 1e-4 * scale) {
        failures.push(format!(
            "{name}: worst element {i}: cpu {a}, wgpu {b} (|Δ| {e:e} > 1e-4 · {scale:e})"
        ));
    }
}

#[test]
fn shading_shaders_validate_with_naga() {
    let mut failures = vec![];
    for (name, source) in families() {
        failures.extend(lgaa_tensor::wgpu::validate_wgsl(
            name,
            &source,
            &[
                "cube_forward",
                "cube_backward",
                "lut_forward",
                "lut_backward",
                "pointwise",
            ],
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

/// Value and every input gradient of `Σ cube_sample(levels, dirs, lod) · up` on `device`.
fn cube_run(
    device: &Device,
    levels: &[Tensor],
    dirs: &Tensor,
    lod: &Tensor,
    up: &Tensor,
    frame: Frame,
) -> Vec<Vec<f64>> {
    let on = |t: &Tensor| Var::param(t.to_device(device).unwrap());
    let lv: Vec<Var> = levels.iter().map(on).collect();
    let (d, l) = (on(dirs), on(lod));
    let before = Device::readbacks();
    let out = cube_sample(&lv, &d, Some(&l), frame.world_to_env()).unwrap();
    let g = out
        .mul(&Var::constant(up.to_device(device).unwrap()))
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    if !device.is_cpu() {
        assert_eq!(
            Device::readbacks(),
            before,
            "the sampler read from the device"
        );
        assert!(
            out.value().device().same(device),
            "the value left the device"
        );
    }
    let mut res = vec![host(out.value()), host(g.get(&d).unwrap())];
    if levels.len() > 1 {
        res.push(host(g.get(&l).unwrap()));
    }
    res.extend(lv.iter().map(|v| host(g.get(v).unwrap())));
    res
}

/// Three levels (8², 4², 2²: most footprints of the small levels cross a seam or a corner) and
/// a single level (the irradiance lookup), random directions of both signs (faces all hit) and
/// level coordinates in [−0.5, 2.5] (both clamps), rotated z-up → y-up; with both scatters.
#[test]
fn cube_sampling_on_wgpu_matches_the_cpu_op() {
    let (dev, _serial) = gpu();
    let (b, h, w, ch) = (2, 6, 7, 3);
    let dirs = rand(1, -1.0, 1.0, &[b, 3, h, w]);
    let lod = rand(2, -0.5, 2.5, &[b, 1, h, w]);
    let up = rand(3, -1.0, 1.0, &[b, ch, h, w]);
    let levels: Vec<Tensor> = [8, 4, 2]
        .iter()
        .enumerate()
        .map(|(i, &s)| rand(10 + i as u64, 0.0, 2.0, &[6, s, s, ch]))
        .collect();
    let mut scatters = vec![GradScatter::CompareSwap];
    if let Device::Wgpu(d) = &dev {
        if uses_float_atomics(d) {
            scatters.push(GradScatter::Auto);
        } else {
            println!("the adapter has no float atomics: only the compare-and-swap scatter runs");
        }
    }
    let mut failures = vec![];
    for (what, lv) in [("3 levels", &levels[..]), ("1 level", &levels[1..2])] {
        let cpu = cube_run(&Device::Cpu, lv, &dirs, &lod, &up, Frame::ZUp);
        for &mode in &scatters {
            set_grad_scatter(mode);
            let got = cube_run(&dev, lv, &dirs, &lod, &up, Frame::ZUp);
            let tag = format!("{what}, {mode:?}");
            check_values(&format!("{tag}: value"), &cpu[0], &got[0], &mut failures);
            check_grad(
                &format!("{tag}: grad dirs"),
                &cpu[1],
                &got[1],
                &mut failures,
            );
            let first = if lv.len() > 1 {
                check_grad(&format!("{tag}: grad lod"), &cpu[2], &got[2], &mut failures);
                3
            } else {
                2
            };
            for l in 0..lv.len() {
                check_grad(
                    &format!("{tag}: grad level {l}"),
                    &cpu[first + l],
                    &got[first + l],
                    &mut failures,
                );
            }
        }
    }
    set_grad_scatter(GradScatter::Auto);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// A synthetic table (the lookup does not care what it holds), n·v and roughness in [−0.1, 1.1]
/// (both edge clamps).
#[test]
fn brdf_lookup_on_wgpu_matches_the_cpu_op() {
    let (dev, _serial) = gpu();
    let lut = Arc::new(BrdfLut::new(
        rand(20, 0.0, 1.0, &[LUT_SIZE, LUT_SIZE, 2])
            .to_vec_f64()
            .unwrap(),
    ));
    let (nv, r) = (
        rand(21, -0.1, 1.1, &[2, 1, 9, 11]),
        rand(22, -0.1, 1.1, &[2, 1, 9, 11]),
    );
    let up = rand(23, -1.0, 1.0, &[2, 2, 9, 11]);
    let run = |d: &Device| {
        let (a, b) = (
            Var::param(nv.to_device(d).unwrap()),
            Var::param(r.to_device(d).unwrap()),
        );
        let out = lut_lookup(&lut, &a, &b).unwrap();
        let g = out
            .mul(&Var::constant(up.to_device(d).unwrap()))
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        [out.value(), g.get(&a).unwrap(), g.get(&b).unwrap()].map(host)
    };
    let (cpu, got) = (run(&Device::Cpu), run(&dev));
    let mut failures = vec![];
    check_values("lut value", &cpu[0], &got[0], &mut failures);
    check_grad("lut grad n·v", &cpu[1], &got[1], &mut failures);
    check_grad("lut grad roughness", &cpu[2], &got[2], &mut failures);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// sRGB encode/decode and the mip schedule (4 levels) on [−0.1, 1.1] plus the exact ends 0 and 1
/// (zero derivative there, as on the CPU).
#[test]
fn pointwise_maps_on_wgpu_match_the_cpu() {
    let (dev, _serial) = gpu();
    let mut x = rand(30, -0.1, 1.1, &[1, 1, 20, 10]).to_vec_f64().unwrap();
    x[..4].copy_from_slice(&[0.0, 1.0, 0.5, 0.02]);
    let x = Tensor::from_vec(x, &[1, 1, 20, 10])
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    type Map = fn(&Var) -> lgaa_tensor::Result<Var>;
    let maps: [(&str, Map); 3] = [
        ("srgb_encode", srgb_encode),
        ("srgb_decode", srgb_decode),
        ("mip_level", |v| mip_level(v, 4)),
    ];
    let mut failures = vec![];
    for (name, f) in maps {
        let run = |d: &Device| {
            let v = Var::param(x.to_device(d).unwrap());
            let y = f(&v).unwrap();
            let g = y.sum_all().unwrap().backward().unwrap();
            [y.value(), g.get(&v).unwrap()].map(host)
        };
        let (cpu, got) = (run(&Device::Cpu), run(&dev));
        check_values(&format!("{name} value"), &cpu[0], &got[0], &mut failures);
        check_grad(
            &format!("{name} derivative"),
            &cpu[1],
            &got[1],
            &mut failures,
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
