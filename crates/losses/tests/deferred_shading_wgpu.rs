//! The stage-2 deferred-shading loss on wgpu (lavapipe in CI) against the CPU, as training calls
//! it: the loss and the gradient of every G-buffer input, and no device read before the loss is
//! read. The shading lookups alone are `crates/shading/tests/shading_wgpu.rs` (its tolerances
//! apply: the CPU computes the shading in f64, the GPU in f32; gradients within
//! 1e-4 · max |cpu| per tensor).
//!
//! The GPU tests fail where no wgpu adapter exists (CI installs lavapipe).

#![cfg(feature = "wgpu")]

use lgaa_autodiff::Var;
use lgaa_losses::deferred_shading_loss;
use lgaa_shading::{BrdfLut, CubeMap, EnvLight, EnvOptions, GBuffer};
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

/// The stage-2 loss as training calls it (alpha, occlusion and indirect images, a z-up world,
/// sRGB output composited on a background) on a small environment: the loss and the gradient of
/// every G-buffer input, and no device read before the loss is read.
#[test]
fn deferred_shading_loss_on_wgpu_matches_the_cpu() {
    let (dev, _serial) = gpu();
    let base = CubeMap {
        size: 8,
        channels: 3,
        data: rand(40, 0.0, 3.0, &[6 * 8 * 8 * 3]).to_vec_f64().unwrap(),
    };
    let opts = EnvOptions {
        resolution: 8,
        min_resolution: 2,
        ..Default::default()
    };
    let env = EnvLight::from_cube(&base, &opts).unwrap();
    // A coarse but real table (the lookup is exercised above; here the values should be plausible).
    let lut = Arc::new(BrdfLut::generate(16));
    let (b, h, w) = (2, 5, 6);
    let s3 = [b, 3, h, w];
    let s1 = [b, 1, h, w];
    let inputs = [
        rand(41, 0.0, 1.0, &s3),  // albedo
        rand(42, 0.0, 1.0, &s1),  // metallic
        rand(43, 0.0, 1.0, &s1),  // roughness
        rand(44, -1.0, 1.0, &s3), // normal
        rand(45, -1.0, 1.0, &s3), // view_dir
        rand(46, 0.05, 1.0, &s1), // alpha
        rand(47, 0.0, 1.0, &s1),  // occlusion
        rand(48, 0.0, 2.0, &s3),  // indirect
    ];
    let target = rand(49, 0.0, 1.0, &s3);
    let bg = [0.2, 0.5, 0.9];
    let run = |d: &Device| {
        let env = env.to_device(d).unwrap();
        let v: Vec<Var> = inputs
            .iter()
            .map(|t| Var::param(t.to_device(d).unwrap()))
            .collect();
        let g = GBuffer {
            albedo: v[0].clone(),
            metallic: v[1].clone(),
            roughness: v[2].clone(),
            normal: v[3].clone(),
            view_dir: v[4].clone(),
            alpha: Some(v[5].clone()),
            occlusion: Some(v[6].clone()),
            indirect: Some(v[7].clone()),
        };
        let tgt = Var::constant(target.to_device(d).unwrap());
        let before = Device::readbacks();
        let loss = deferred_shading_loss(&g, &env, &lut, bg, &tgt, None).unwrap();
        let grads = loss.backward().unwrap();
        if !d.is_cpu() {
            assert_eq!(
                Device::readbacks(),
                before,
                "the shading loss read from the device"
            );
            assert!(loss.value().device().same(d), "the loss left the device");
        }
        let mut out = vec![host(loss.value())];
        out.extend(v.iter().map(|x| host(grads.get(x).unwrap())));
        out
    };
    let (cpu, got) = (run(&Device::Cpu), run(&dev));
    let mut failures = vec![];
    let (lc, lg) = (cpu[0][0], got[0][0]);
    println!("loss: cpu {lc}, wgpu {lg}");
    if !((lc - lg).abs() <= 1e-5 * lc.abs()) {
        failures.push(format!("loss: cpu {lc}, wgpu {lg}"));
    }
    let names = [
        "albedo",
        "metallic",
        "roughness",
        "normal",
        "view_dir",
        "alpha",
        "occlusion",
        "indirect",
    ];
    for (k, name) in names.iter().enumerate() {
        check_grad(
            &format!("grad {name}"),
            &cpu[k + 1],
            &got[k + 1],
            &mut failures,
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
