//! `lgaa-train` with `run.device = "wgpu"` (lavapipe in CI) against the same run on the CPU: the
//! same tiny model, data and seed, a few steps. Both compute in f32; the wgpu kernels sum in other
//! orders (tiled matmul and convolution, tree reductions, float-atomic gradient scatter in the
//! rasterizer), so the runs agree to rounding, not bit for bit. Checked: every step's loss and
//! logged loss parts, the gradient norm, the updates of the trainable parameters, and
//! the step's device-to-host reads (only the logged scalars and the rasterizer's intersection
//! count).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Steps per run (the first wgpu step also compiles the kernels: the wgpu run takes about a
/// minute on lavapipe).
const STEPS: usize = 2;

fn lgaa_train(args: &[String]) -> (bool, String) {
    lgaa_train_env(args, &[])
}

fn lgaa_train_env(args: &[String], env: &[(&str, &str)]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

fn args(dir: &Path, data: &Path, device: &str, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "--config".into(),
        root().join("configs/tiny.toml").display().to_string(),
    ];
    for s in [
        format!("run.out_dir=\"{}\"", dir.display()),
        format!("data.root=\"{}\"", data.display()),
        "model.prior_checkpoint=\"random\"".into(),
        "model.text_encoder=\"none\"".into(),
        "data.captions=\"\"".into(),
        format!("run.device=\"{device}\""),
        "data.synth_objects=3".into(),
        "data.synth_resolution=32".into(),
        "data.resolution=16".into(),
        "run.validate_every=0".into(),
        format!("run.max_steps={STEPS}"),
    ] {
        a.push("--set".into());
        a.push(s);
    }
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn metrics(dir: &Path) -> Vec<serde_json::Map<String, serde_json::Value>> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .map(|v| v.as_object().unwrap().clone())
        .collect()
}

fn params(dir: &Path, step: usize) -> BTreeMap<String, Vec<f64>> {
    let ck = dir.join(format!("checkpoints/step-{step:08}/params.safetensors"));
    lgaa_tensor::safetensors::load(&ck)
        .unwrap()
        .tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.to_vec::<f64>().unwrap()))
        .collect()
}

fn norm(v: impl Iterator<Item = f64>) -> f64 {
    v.map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn wgpu_training_matches_cpu_training() {
    let base = std::env::temp_dir().join(format!("lgaa-wgpu-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let (cpu_dir, gpu_dir) = (base.join("cpu"), base.join("wgpu"));
    let (ok, log) = lgaa_train(&args(&cpu_dir, &data, "cpu", &[]));
    assert!(ok, "the cpu run failed:\n{log}");
    let (ok, log) = lgaa_train(&args(&gpu_dir, &data, "wgpu", &[]));
    assert!(
        ok,
        "the wgpu run failed (the wgpu tests need a Vulkan driver, e.g. Mesa's lavapipe: \
         `apt-get install mesa-vulkan-drivers`):\n{log}"
    );
    assert!(log.contains("training on wgpu:"), "{log}");
    let (mc, mg) = (metrics(&cpu_dir), metrics(&gpu_dir));
    assert_eq!((mc.len(), mg.len()), (STEPS, STEPS));
    let mut worst: f64 = 0.0;
    for (c, g) in mc.iter().zip(&mg) {
        let step = c["step"].as_u64().unwrap();
        assert_eq!(g["step"].as_u64(), Some(step));
        // The step's reads on the device: one, its logged scalars (the loss, its parts and the
        // gradient norm, gathered into one transfer), which also checks the rasterizer's guessed
        // pair capacity; the first step, with no guess yet, also reads the pair count. A step
        // recomputed after a short guess (`retries`) reads once more per try. None on the CPU.
        let retries = g.get("retries").and_then(|r| r.as_u64()).unwrap_or(0);
        let want = if step == 1 { 2 } else { 1 } + retries;
        assert_eq!(g["device_reads"].as_u64(), Some(want), "step {step}: {g:?}");
        assert!(c.get("device_reads").is_none(), "{c:?}");
        for (k, v) in c {
            let Some(a) = v.as_f64() else { continue };
            if k == "step" || k == "epoch" {
                continue;
            }
            let b = g
                .get(k)
                .and_then(|x| x.as_f64())
                .unwrap_or_else(|| panic!("step {step}: `{k}` not logged on wgpu"));
            // The first step compares one forward and backward pass: relative 2e-4 (measured:
            // ≤ 2e-5 on the loss, ≤ 1.1e-4 · |x| + 1e-9 on the parts). Later steps also carry
            // AdamW's update, which moves a parameter by about the learning rate whatever its
            // gradient's size, so a near-zero gradient that f32 round-off gives another sign on
            // the two devices moves it apart by up to 2·lr: relative 1e-3 there (measured: 3.9e-4
            // on `normal_consistency` at step 2 on the synthetic set's objects).
            let err = (a - b).abs();
            let rel = if step == 1 { 2e-4 } else { 1e-3 };
            let tol = rel * a.abs() + 1e-7;
            assert!(
                err <= tol,
                "step {step} `{k}`: cpu {a}, wgpu {b} (|Δ| {err:e} > {tol:e})"
            );
            if k == "loss" {
                worst = worst.max(err / a.abs());
            }
        }
    }
    // The initial parameters: one CPU step at learning rate 0 leaves them as they were.
    let init_dir = base.join("init");
    let zero_lr = [
        "--set",
        "optim.lr=0",
        "--set",
        "optim.min_lr=0",
        "--set",
        "run.max_steps=1",
    ];
    let (ok, log) = lgaa_train(&args(&init_dir, &data, "cpu", &zero_lr));
    assert!(ok, "the lr-0 run failed:\n{log}");
    let (p0, pc, pg) = (
        params(&init_dir, 1),
        params(&cpu_dir, STEPS),
        params(&gpu_dir, STEPS),
    );
    assert_eq!(pc.keys().collect::<Vec<_>>(), pg.keys().collect::<Vec<_>>());
    // The training updates Δ = p − p0 of both runs. AdamW's first steps move every parameter by
    // about ±lr whatever its gradient's size, so an element whose gradient is near 0 can move the
    // other way on the other device: compare the updates in L2 (per tensor and overall), not per
    // element. Measured on lavapipe: 0.7 % overall; per tensor ≤ 11 % (the middle block's
    // Switcher bias, 64 elements; with run.seed = 3 instead: 0.45 % overall, ≤ 2.7 % per tensor).
    let (mut num, mut den, mut worst_tensor) = (0.0f64, 0.0f64, (0.0f64, String::new()));
    for (k, a) in &pc {
        let (b, z) = (&pg[k], &p0[k]);
        assert_eq!((a.len(), b.len()), (z.len(), z.len()), "`{k}`");
        let diff = norm(a.iter().zip(b).map(|(x, y)| x - y));
        let upd = norm(a.iter().zip(z).map(|(x, y)| x - y));
        assert!(upd > 0.0, "`{k}` did not train on the cpu");
        let rel = diff / upd;
        assert!(
            rel <= 0.15,
            "`{k}`: the wgpu update differs from the cpu update by {:.2} % (L2)",
            100.0 * rel
        );
        if rel > worst_tensor.0 {
            worst_tensor = (rel, k.clone());
        }
        (num, den) = (num + diff * diff, den + upd * upd);
    }
    let overall = (num / den).sqrt();
    println!(
        "cpu vs wgpu over {STEPS} steps: loss relative difference ≤ {worst:.2e}; parameter \
         updates differ by {:.2} % overall (L2), at most {:.2} % (`{}`)",
        100.0 * overall,
        100.0 * worst_tensor.0,
        worst_tensor.1
    );
    assert!(
        overall <= 0.02,
        "the wgpu updates differ from the cpu updates by {:.2} % overall (L2)",
        100.0 * overall
    );
    std::fs::remove_dir_all(&base).ok();
}

/// The same tiny run in batches of 2 (`data.batch_size`: both training objects through the
/// model at once, rendered by the batched rasterizer) on a wgpu device whose per-binding limit is
/// lowered to 1 MiB (`LGAA_WGPU_MAX_BINDING`): the step's larger tensors (the frozen priors'
/// activations and weights, the losses' feature maps) are past it and their ops run in chunks
/// (`split_ops` in `metrics.jsonl`), with the CPU run's losses and gradient norms.
#[test]
fn wgpu_training_past_the_binding_limit_matches_cpu_training() {
    let base = std::env::temp_dir().join(format!("lgaa-wgpu-split-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let (cpu_dir, gpu_dir) = (base.join("cpu"), base.join("wgpu"));
    let batch = ["--set", "data.batch_size=2"];
    let (ok, log) = lgaa_train(&args(&cpu_dir, &data, "cpu", &batch));
    assert!(ok, "the cpu run failed:\n{log}");
    assert!(log.contains("in batches of 2"), "{log}");
    let env = [("LGAA_WGPU_MAX_BINDING", "1048576")];
    let (ok, log) = lgaa_train_env(&args(&gpu_dir, &data, "wgpu", &batch), &env);
    assert!(ok, "the wgpu run with 1 MiB bindings failed:\n{log}");
    let (mc, mg) = (metrics(&cpu_dir), metrics(&gpu_dir));
    assert_eq!((mc.len(), mg.len()), (STEPS, STEPS));
    for (c, g) in mc.iter().zip(&mg) {
        let step = c["step"].as_u64().unwrap();
        let splits = g.get("split_ops").and_then(|v| v.as_u64()).unwrap_or(0);
        assert!(splits > 0, "step {step}: no op ran in chunks: {g:?}");
        for k in ["loss", "grad_norm", "rgb_mse", "alpha_bce", "albedo_ssim"] {
            let (a, b) = (c[k].as_f64().unwrap(), g[k].as_f64().unwrap());
            // As in the test above: one pass at step 1, AdamW's ±lr moves of near-zero-gradient
            // parameters after it (measured: 2.0e-4 on `grad_norm` at step 2).
            let rel = if step == 1 { 2e-4 } else { 1e-3 };
            let tol = rel * a.abs() + 1e-7;
            assert!(
                (a - b).abs() <= tol,
                "step {step} `{k}`: cpu {a}, wgpu (1 MiB bindings) {b}"
            );
        }
    }
    std::fs::remove_dir_all(&base).ok();
}

#[test]
fn unknown_devices_are_rejected_by_name() {
    let dir = std::env::temp_dir().join(format!("lgaa-wgpu-bad-{}", std::process::id()));
    let data = dir.join("data-never-written");
    for (device, needle) in [
        ("cuda", "run.device = `cuda`: expected `cpu` or `wgpu`"),
        ("Wgpu", "run.device = `Wgpu`"),
    ] {
        let (ok, log) = lgaa_train(&args(&dir.join("out"), &data, device, &[]));
        assert!(
            !ok && log.contains(needle),
            "expected `{needle}` in:\n{log}"
        );
    }
    // Refused before anything was written (the synthetic dataset is made after the check).
    assert!(!data.exists());
    std::fs::remove_dir_all(&dir).ok();
}

fn gpu() -> lgaa_tensor::Device {
    lgaa_tensor::Device::wgpu().unwrap_or_else(|e| {
        panic!("no wgpu adapter ({e}): install a Vulkan driver, e.g. `apt-get install mesa-vulkan-drivers`")
    })
}

fn max_abs_diff(a: &lgaa_tensor::Tensor, b: &lgaa_tensor::Tensor) -> f64 {
    let (a, b) = (a.to_vec_f64().unwrap(), b.to_vec_f64().unwrap());
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The engine-op SSIM that device tensors take against the CPU's fused f64 kernel, loss and both
/// input gradients, for both variants (zero and reflect-101 borders).
#[test]
fn ssim_on_wgpu_matches_the_cpu_kernel() {
    use lgaa_autodiff::Var;
    use lgaa_losses::{ssim_loss, SsimVariant};
    use lgaa_tensor::{DType, Device, Tensor};
    let dev = gpu();
    let x = Tensor::rand(1, 0.0, 1.0, &[2, 3, 16, 12], DType::F32, &Device::Cpu).unwrap();
    // y correlated with x, so that the map is not near 0 everywhere.
    let n = Tensor::rand(2, -0.2, 0.2, &[2, 3, 16, 12], DType::F32, &Device::Cpu).unwrap();
    let y = x.add(&n).unwrap().clamp(0.0, 1.0).unwrap();
    for variant in [SsimVariant::Kornia, SsimVariant::Gs3d] {
        let run = |d: &Device| {
            let (xv, yv) = (
                Var::param(x.to_device(d).unwrap()),
                Var::param(y.to_device(d).unwrap()),
            );
            let l = ssim_loss(&xv, &yv, variant).unwrap();
            let g = l.backward().unwrap();
            (
                l.value().to_scalar_f64().unwrap(),
                g.get(&xv).unwrap().to_device(&Device::Cpu).unwrap(),
                g.get(&yv).unwrap().to_device(&Device::Cpu).unwrap(),
            )
        };
        let (lc, gxc, gyc) = run(&Device::Cpu);
        let (lg, gxg, gyg) = run(&dev);
        let scale = gxc
            .abs()
            .unwrap()
            .max(&[0, 1, 2, 3], false)
            .unwrap()
            .to_scalar_f64()
            .unwrap();
        let (ex, ey) = (max_abs_diff(&gxc, &gxg), max_abs_diff(&gyc, &gyg));
        println!("ssim {variant:?}: loss cpu {lc} wgpu {lg}; grad max |Δ| {ex:.2e} {ey:.2e} (max |g| {scale:.2e})");
        assert!((lc - lg).abs() <= 1e-6, "{variant:?}: loss {lc} vs {lg}");
        assert!(
            ex <= 1e-5 * scale && ey <= 1e-5 * scale,
            "{variant:?}: gradients differ by {ex:e}, {ey:e} (max |g| {scale:e})"
        );
    }
}

/// AdamW and clipping on the device (engine ops) against the CPU loop, step for step: 3 steps,
/// clipping active, weight decay on.
#[test]
fn adamw_and_clipping_on_wgpu_match_the_cpu_loop() {
    use lgaa_autodiff::{Gradients, Var};
    use lgaa_tensor::{DType, Device, Tensor};
    use lgaa_train::{clip_grad_norm, AdamW, AdamWConfig};
    let dev = gpu();
    let c = AdamWConfig {
        beta1: 0.9,
        beta2: 0.95,
        eps: 1e-8,
        weight_decay: 0.05,
    };
    let shapes: [&[usize]; 2] = [&[7, 5], &[300]];
    let init: Vec<Tensor> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| Tensor::randn(10 + i as u64, 0.0, 1.0, s, DType::F32, &Device::Cpu).unwrap())
        .collect();
    // Per device: the named parameters, their optimizer and the device.
    type Run = (Vec<(String, Var)>, AdamW, Device);
    let mut runs: Vec<Run> = [Device::Cpu, dev.clone()]
        .into_iter()
        .map(|d| {
            let p = init
                .iter()
                .enumerate()
                .map(|(i, t)| (format!("p{i}"), Var::param(t.to_device(&d).unwrap())))
                .collect();
            (p, AdamW::new(c), d)
        })
        .collect();
    for step in 0..3u64 {
        let mut norms = vec![];
        for (params, opt, d) in runs.iter_mut() {
            let mut grads = Gradients::default();
            for (i, (_, p)) in params.iter().enumerate() {
                let g = Tensor::randn(
                    100 * step + i as u64,
                    0.0,
                    0.3,
                    p.shape(),
                    DType::F32,
                    &Device::Cpu,
                )
                .unwrap();
                grads.insert(p, g.to_device(d).unwrap()).unwrap();
            }
            norms.push(clip_grad_norm(params, &mut grads, 1.0).unwrap());
            opt.step(params, &grads, 1e-2).unwrap();
            assert_eq!(params[0].1.value().device().is_cpu(), d.is_cpu());
        }
        assert!(norms[0] > 1.0, "clipping is active: norm {}", norms[0]);
        assert!(
            (norms[0] - norms[1]).abs() <= 1e-5 * norms[0],
            "step {step}: norm {norms:?}"
        );
        for i in 0..shapes.len() {
            let e = max_abs_diff(runs[0].0[i].1.value(), runs[1].0[i].1.value());
            let mv = max_abs_diff(
                &runs[0].1.m[&format!("p{i}")],
                &runs[1].1.m[&format!("p{i}")],
            );
            assert!(
                e <= 2e-6 && mv <= 1e-6,
                "step {step} p{i}: parameter |Δ| {e:e}, m |Δ| {mv:e}"
            );
        }
    }
}

/// The optimizer never moves a gradient between devices: a CPU gradient for a wgpu parameter (or
/// the reverse) is an error naming the op and the parameter, in AdamW and in the clipping.
#[test]
fn optimizer_refuses_gradients_on_another_device() {
    use lgaa_autodiff::{Gradients, Var};
    use lgaa_tensor::{DType, Device, Tensor};
    use lgaa_train::{clip_grad_norm_deferred, AdamW, AdamWConfig};
    let dev = Device::wgpu().expect("a wgpu adapter (CI installs lavapipe)");
    let host = Tensor::rand(1, -1.0, 1.0, &[3, 4], DType::F32, &Device::Cpu).unwrap();
    for (p_dev, g_dev) in [(&dev, &Device::Cpu), (&Device::Cpu, &dev)] {
        let p = Var::param(host.to_device(p_dev).unwrap());
        let mut grads = Gradients::default();
        grads.insert(&p, host.to_device(g_dev).unwrap()).unwrap();
        let mut named = vec![("w.weight".to_string(), p.clone())];
        let e = AdamW::new(AdamWConfig::default())
            .step(&mut named, &grads, 1e-3)
            .unwrap_err()
            .to_string();
        assert!(e.contains("AdamW") && e.contains("`w.weight`"), "{e}");
        let e = clip_grad_norm_deferred(&named, &mut grads, 1.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("w.weight"), "{e}");
    }
}
