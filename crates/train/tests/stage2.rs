//! Stage 2 (the deferred-shading fine-tuning) on a small synthetic dataset: the training loss and
//! `lgaa prep-shading` share their conventions (ground-truth G-buffers, fed through the stage-2 loss
//! as if rendered, reproduce the recovery's error; a wrong albedo does not), and `lgaa-train` runs
//! stage 2 from a stage-1 checkpoint on the selected instances, logging the shading term, and the
//! same run on the wgpu device logs the same losses.

use std::path::{Path, PathBuf};
use std::process::Command;

use lgaa_autodiff::Var;
use lgaa_data::{Buffer, Dataset, DatasetConfig, ViewConfig};
use lgaa_train::config::from_toml;
use lgaa_train::config_lgaa::TrainConfig;
use lgaa_train::lgaa_task::{LgaaTask, RenderedGBuffers};
use lgaa_train::prep_shading::{prep_dataset, PrepShadingConfig};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

const RES: usize = 16;

fn sets(out: &Path, data: &Path) -> Vec<String> {
    vec![
        format!("run.out_dir=\"{}\"", out.display()),
        format!("data.root=\"{}\"", data.display()),
        "data.synth_objects=4".into(),
        "model.prior_checkpoint=\"random\"".into(),
        "model.text_encoder=\"none\"".into(),
        "data.captions=\"\"".into(),
        "data.synth_resolution=32".into(),
        format!("data.resolution={RES}"),
        "run.validate_every=0".into(),
        "data.val_objects=0".into(),
    ]
}

fn lgaa_train(args: &[String]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn cli(config_sets: &[String], extra: &[&str]) -> Vec<String> {
    let mut a = vec![
        "--config".to_string(),
        root().join("configs/tiny.toml").display().to_string(),
    ];
    for s in config_sets {
        a.extend(["--set".to_string(), s.clone()]);
    }
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

#[test]
fn stage_two_shares_the_recovery_conventions_and_trains() {
    let base = std::env::temp_dir().join(format!("lgaa-stage2-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    lgaa_data::synth::write_dataset(&data, 4, 32, 0).unwrap();
    let ids: Vec<String> = (0..4).map(lgaa_data::synth::object_id).collect();
    let pcfg = PrepShadingConfig {
        resolution: RES,
        env_resolution: 32,
        env_min_resolution: 8,
        steps: 150,
        threshold_db: 30.0,
        ..Default::default()
    };
    let summary = prep_dataset(
        &data,
        &ids,
        &pcfg,
        &mut |m| eprintln!("{m}"),
        &mut |_, _, _| {},
    )
    .unwrap();
    assert_eq!(summary.done.len(), 4);
    // Leave one instance out of stage 2.
    std::fs::write(data.join("shading_selected.txt"), ids[..3].join("\n")).unwrap();

    // Conventions: the ground truth as "rendered" buffers through the stage-2 loss.
    let stage1 = base.join("stage1");
    let mut s2 = sets(&base.join("unused"), &data);
    s2.push("run.stage=2".into());
    let text = std::fs::read_to_string(root().join("configs/tiny.toml")).unwrap();
    let (cfg, _): (TrainConfig, _) = from_toml(&text, "tiny.toml", &s2).unwrap();
    let mut dc = DatasetConfig::new(&data);
    dc.view = ViewConfig {
        resolution: RES,
        mr_srgb: false,
    };
    let ds = Dataset::open(dc).unwrap();
    let task = LgaaTask::new(cfg, ds, &mut |m| eprintln!("{m}")).unwrap();
    let sample = Dataset::open({
        let mut dc = DatasetConfig::new(&data);
        dc.view.resolution = RES;
        dc
    })
    .unwrap()
    .sample(0, 1)
    .unwrap();
    let t = |b| sample.tensor(b).unwrap();
    let alpha = t(Buffer::Alpha);
    let bg = lgaa_tensor::Tensor::from_vec(sample.background.to_vec(), &[1, 3, 1, 1]).unwrap();
    // Composited albedo = a·α + bg·(1 − α), so Σ w·a = composited − bg·(1 − α).
    let inv = alpha.affine(-1.0, 1.0).unwrap();
    let premult = |albedo_scale: f64| {
        let a = t(Buffer::Albedo)
            .sub(
                &bg.broadcast_mul(&inv)
                    .unwrap()
                    .broadcast_to(t(Buffer::Albedo).shape())
                    .unwrap(),
            )
            .unwrap();
        Var::constant(a.affine(albedo_scale, 0.0).unwrap())
    };
    let gbuffers = |albedo_scale| RenderedGBuffers {
        albedo: premult(albedo_scale),
        metallic: Var::constant(t(Buffer::Metallic)),
        roughness: Var::constant(t(Buffer::Roughness)),
        normal_world: Var::constant(t(Buffer::Normal)),
        alpha: Var::constant(alpha.clone()),
    };
    let loss = |g: &RenderedGBuffers| {
        task.shading_loss(&sample, g)
            .unwrap()
            .value()
            .to_scalar_f64()
            .unwrap()
    };
    let exact = loss(&gbuffers(1.0));
    let r = summary.done.iter().find(|r| r.id == sample.id).unwrap();
    let recovery_mse = 10f64.powf(-r.psnr / 10.0);
    println!("stage-2 loss on ground truth {exact:.3e}, recovery MSE {recovery_mse:.3e}");
    // The loss averages over all pixels (the background matches exactly), the recovery over the
    // object, so the ground truth's loss is the recovery's error scaled by the object's share of
    // the pixels (plus 8-bit occlusion rounding). Measured: 5.63e-6 against a recovery MSE of
    // 2.74e-5, a ratio of 0.21; the bounds allow a factor of 2 either way, so a loss that ignores
    // the recovered lighting (far above) or the object (far below) fails.
    let ratio = exact / recovery_mse;
    assert!(
        (0.1..=0.42).contains(&ratio),
        "stage-2 loss on ground truth {exact:.3e} is {ratio:.3} of the recovery MSE {recovery_mse:.3e} (measured 0.21)"
    );
    let wrong = loss(&gbuffers(0.7));
    assert!(
        wrong > 10.0 * exact.max(1e-6),
        "darker albedo: {wrong} vs {exact}"
    );

    // lgaa-train: stage 1 for a few steps, then stage 2 from its checkpoint.
    let mut a1 = sets(&stage1, &data);
    a1.extend(["run.max_steps=2".into(), "run.checkpoint_every=2".into()]);
    let (ok, err) = lgaa_train(&cli(&a1, &[]));
    assert!(ok, "{err}");
    let stage2 = base.join("stage2");
    let mut a2 = sets(&stage2, &data);
    a2.extend([
        "run.stage=2".into(),
        "run.max_steps=2".into(),
        format!(
            "model.init_checkpoint=\"{}\"",
            stage1.join("checkpoints/step-00000002").display()
        ),
    ]);
    let (ok, err) = lgaa_train(&cli(&a2, &[]));
    assert!(ok, "{err}");
    assert!(
        err.contains("initialised the trainable parameters"),
        "{err}"
    );
    assert!(
        err.contains("3 training objects"),
        "stage 2 keeps the selected instances: {err}"
    );
    let metrics = |dir: &Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let cpu = metrics(&stage2);
    for v in &cpu {
        let s = v["shading"].as_f64().expect("a shading term in every step");
        assert!(s.is_finite() && s > 0.0, "{v}");
    }

    // The same stage-2 run on the wgpu device (cube sampling, BRDF lookup and sRGB maps in
    // shading.wgsl) logs the same losses: relative 2e-4 (the kernels sum in another order;
    // measured on lavapipe: ≤ 1e-5 on the losses, 1.4e-4 on the second step's gradient norm).
    let stage2_gpu = base.join("stage2-wgpu");
    let mut a4 = sets(&stage2_gpu, &data);
    a4.extend_from_slice(&a2[sets(&stage2, &data).len()..]);
    a4.push("run.device=\"wgpu\"".into());
    let (ok, err) = lgaa_train(&cli(&a4, &[]));
    assert!(
        ok,
        "stage 2 on wgpu failed (it needs a Vulkan driver, e.g. Mesa's lavapipe): {err}"
    );
    assert!(err.contains("training on wgpu:"), "{err}");
    let gpu = metrics(&stage2_gpu);
    assert_eq!(cpu.len(), gpu.len());
    for (c, g) in cpu.iter().zip(&gpu) {
        for k in ["loss", "shading", "grad_norm"] {
            let (a, b) = (c[k].as_f64().unwrap(), g[k].as_f64().unwrap());
            let tol = 2e-4 * a.abs() + 1e-7;
            println!("stage 2 step {} `{k}`: cpu {a:.6e} wgpu {b:.6e}", c["step"]);
            assert!(
                (a - b).abs() <= tol,
                "step {} `{k}`: cpu {a}, wgpu {b}",
                c["step"]
            );
        }
    }
    // Without the selection list, stage 2 says what is missing.
    let mut a3 = sets(&base.join("stage2b"), &data);
    a3.extend([
        "run.stage=2".into(),
        "data.shading_selected=\"/nonexistent/selected.txt\"".into(),
    ]);
    let (ok, err) = lgaa_train(&cli(&a3, &[]));
    assert!(
        !ok && err.contains("/nonexistent/selected.txt") && err.contains("prep-shading"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&base);
}
