//! Prior training end to end (`lgaa-train` with a `[prior]` section) on a small synthetic set:
//! the autoencoder, then the multi-view diffusion prior over it, each writing a prior set that
//! the next run and LGAA training load; the exported set is exactly the trained and the frozen
//! weights; a stopped and resumed prior run reproduces the uninterrupted one bit for bit; the
//! autoencoder's unit-latent rescaling is exact; a prior trained on one object samples it.

use lgaa_autodiff::Var;
use lgaa_models::ParamStore;
use lgaa_tensor::{safetensors, Tensor};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn vocab_available() -> bool {
    lgaa_clip::vocab::find_vocab(&lgaa_weights::default_weights_dir()).is_some()
}

/// `lgaa-train` with `config` on the small set at `data`, writing into `out`.
fn train(config: &str, out: &Path, data: &Path, extra: &[String]) -> String {
    train_or_resume(config, out, data, extra, false)
}

/// [`train`], with `--resume auto` when `resume`.
fn train_or_resume(
    config: &str,
    out: &Path,
    data: &Path,
    extra: &[String],
    resume: bool,
) -> String {
    let mut args = vec![
        "--config".to_string(),
        root().join(config).display().to_string(),
    ];
    if resume {
        args.extend(["--resume".to_string(), "auto".to_string()]);
    }
    let sets = [
        format!("run.out_dir=\"{}\"", out.display()),
        format!("data.root=\"{}\"", data.display()),
        format!("data.captions=\"{}\"", data.join("captions.json").display()),
        "data.synth_objects=4".into(),
        "data.synth_resolution=32".into(),
        "data.resolution=16".into(),
        "data.val_objects=1".into(),
        "data.batch_size=1".into(),
        "run.epochs=2".into(),
        "run.validate_every=6".into(),
        "run.checkpoint_every=3".into(),
        "run.log_every=1".into(),
        "optim.warmup_steps=1".into(),
    ];
    for s in sets.iter().chain(extra) {
        args.push("--set".into());
        args.push(s.clone());
    }
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(&args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "lgaa-train {config} failed:\n{err}");
    err
}

/// A synthetic set of `n` objects at 32² in `dir`.
fn synth_set(dir: &Path, n: usize) {
    let sc = lgaa_data::synth::SynthConfig::new(n, 32, 0);
    lgaa_data::synth::write_dataset_with(dir, &sc, &mut |_, _| {}).unwrap();
}

/// `config` with the small-set settings on `data` (16², one held-out object, batches of 1, no
/// captions file) and `extra` overrides, and its dataset.
fn config_and_data(
    config: &str,
    data: &Path,
    extra: &[String],
) -> (lgaa_train::config_prior::PriorConfig, lgaa_data::Dataset) {
    let text = std::fs::read_to_string(root().join(config)).unwrap();
    let mut sets = vec![
        format!("data.root=\"{}\"", data.display()),
        "data.captions=\"\"".into(),
        "data.resolution=16".into(),
        "data.val_objects=1".into(),
        "data.batch_size=1".into(),
    ];
    sets.extend(extra.iter().cloned());
    let (cfg, _) = lgaa_train::config::from_toml::<lgaa_train::config_prior::PriorConfig>(
        &text, config, &sets,
    )
    .unwrap();
    let dataset = lgaa_train::lgaa_task::open_data(&cfg.data, 0, 1, None).unwrap();
    (cfg, dataset)
}

fn losses(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].to_string())
        .collect()
}

fn tensors(path: &Path) -> std::collections::BTreeMap<String, Tensor> {
    safetensors::load(path).unwrap().tensors
}

fn same(a: &Tensor, b: &Tensor) -> bool {
    a.shape() == b.shape() && a.to_vec::<f32>().unwrap() == b.to_vec::<f32>().unwrap()
}

#[test]
fn vae_then_multiview_prior_then_lgaa_on_the_trained_set() {
    if !vocab_available() {
        eprintln!("skipped: no CLIP vocabulary (run `lgaa weights clip-vocab`)");
        return;
    }
    let base = std::env::temp_dir().join(format!("lgaa-prior-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");

    // 1. The autoencoder: 3 training objects × 2 epochs = 6 steps, then the unit-latent rescale.
    let vae = base.join("vae");
    let log = train("configs/prior-vae-tiny.toml", &vae, &data, &[]);
    assert!(log.contains("prior training (vae)"), "{log}");
    assert!(log.contains("rescaled by"), "{log}");
    let vae_set = vae.join("prior.safetensors");
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(vae.join("prior.json")).unwrap()).unwrap();
    assert_eq!(record["trained"], "vae");
    assert_eq!(record["step"], 6);
    assert!(record["latent_rescale"]["factor"].as_f64().unwrap() > 0.0);
    assert!(record["config"]
        .as_str()
        .unwrap()
        .contains("kind = \"vae\""));
    let val = vae.join("val/step-00000006");
    assert!(
        std::fs::read_dir(&val).unwrap().count() >= 1,
        "no reconstruction grid in {}",
        val.display()
    );
    let m: Vec<serde_json::Value> = std::fs::read_to_string(vae.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(m[5]["val_psnr_rgb"].as_f64().unwrap().is_finite());
    assert!(m
        .iter()
        .all(|r| r["l1"].as_f64().is_some() && r["kl"].as_f64().is_some()));

    // 2. The multi-view prior over it; stopped after 3 steps and resumed, it equals the
    // uninterrupted run.
    let mv = base.join("mv");
    let prior = [format!("model.prior_checkpoint=\"{}\"", vae_set.display())];
    let log = train("configs/prior-tiny.toml", &mv, &data, &prior);
    assert!(log.contains("prior training (mvdream)"), "{log}");
    let mv_set = mv.join("prior.safetensors");
    let samples = mv.join("val/step-00000006");
    assert!(samples.join("samples.png").is_file());
    let rows: serde_json::Value =
        serde_json::from_slice(&std::fs::read(samples.join("samples.json")).unwrap()).unwrap();
    // The held-out object (its views and its sample) and the config's 4 prompts.
    assert_eq!(rows["rows"].as_array().unwrap().len(), 2 + 4, "{rows}");
    let metrics = std::fs::read_to_string(mv.join("metrics.jsonl")).unwrap();
    assert!(metrics.contains("\"val_mse\"") && metrics.contains("\"val_psnr_sample\""));
    assert!(metrics.contains("\"val_mse_uncond\""));
    assert!(metrics.contains("\"dropped\""));

    let split = base.join("mv-split");
    let mut first = prior.to_vec();
    first.push("run.max_steps=3".into());
    train("configs/prior-tiny.toml", &split, &data, &first);
    train_or_resume("configs/prior-tiny.toml", &split, &data, &prior, true);
    assert_eq!(
        losses(&split),
        losses(&mv),
        "resumed prior run ≠ uninterrupted run"
    );
    assert!(same(
        &tensors(&split.join("prior.safetensors"))["model.diffusion_model.out.2.weight"],
        &tensors(&mv_set)["model.diffusion_model.out.2.weight"]
    ));

    // 3. The exported set: the trained UNet is the last checkpoint's, every frozen network is the
    // starting set's, bit for bit.
    let set = tensors(&mv_set);
    let start = tensors(&vae_set);
    let ck = mv.join("checkpoints/step-00000006");
    let trained = lgaa_train::CheckpointStore::load(&ck).unwrap().params;
    assert!(!trained.is_empty());
    // configs/prior-tiny.toml trains the text tower with the UNet (`prior.train_text_tower`).
    let with_prior =
        |k: &str| k.starts_with("model.diffusion_model.") || k.starts_with("cond_stage_model.");
    for (k, t) in &trained {
        assert!(with_prior(k), "{k} trained");
        assert!(same(&set[k], t), "{k}: exported ≠ checkpoint");
    }
    let tower = "cond_stage_model.model.token_embedding.weight";
    assert!(
        trained.contains_key(tower),
        "the text tower was not trained"
    );
    assert!(
        !same(&set[tower], &start[tower]),
        "the text tower did not change"
    );
    for (k, t) in &start {
        if !with_prior(k) {
            assert!(same(&set[k], t), "{k}: the frozen weight changed");
        }
    }
    assert_eq!(set.len(), start.len());

    // 4. The appearance prior over that set: its domains sampled from the held-out object's RGB.
    let ap = base.join("idarb");
    let from_mv = [format!("model.prior_checkpoint=\"{}\"", mv_set.display())];
    let log = train("configs/prior-idarb-tiny.toml", &ap, &data, &from_mv);
    assert!(log.contains("prior training (idarb)"), "{log}");
    let metrics = std::fs::read_to_string(ap.join("metrics.jsonl")).unwrap();
    for key in [
        "\"val_mse\"",
        "\"val_psnr_albedo\"",
        "\"val_psnr_normal\"",
        "\"val_psnr_mr\"",
        "\"loss_weighted\"",
    ] {
        assert!(
            metrics.contains(key),
            "no {key} in the appearance run's metrics"
        );
    }
    assert!(
        std::fs::read_dir(ap.join("val/step-00000006"))
            .unwrap()
            .count()
            >= 1
    );
    // The last step of the chain writes the set in f16 (`prior.export_dtype`): the frozen
    // networks are the starting set's, rounded to f16.
    let full = tensors(&ap.join("prior.safetensors"));
    let (mut trained_n, mut changed) = (0, 0);
    for (k, t) in &set {
        assert_eq!(full[k].dtype(), lgaa_tensor::DType::F16, "{k}");
        let t16 = t.to_dtype(lgaa_tensor::DType::F16).unwrap();
        let bits = |x: &Tensor| x.to_vec_f64().unwrap();
        if k.starts_with("appearance_prior.model.diffusion_model.") {
            trained_n += 1;
            changed += (bits(&full[k]) != bits(&t16)) as usize;
        } else {
            assert!(
                bits(&full[k]) == bits(&t16),
                "{k}: frozen in the appearance run, yet changed"
            );
        }
    }
    assert!(
        changed * 10 >= trained_n * 9,
        "{changed} of {trained_n} appearance tensors trained"
    );
    let ap_set = ap.join("prior.safetensors");
    // Each written set is what its recorded config declares, and records the command that ran it.
    for dir in [&vae, &mv, &ap] {
        let record = lgaa_train::prior_task::check_prior_set(dir).unwrap();
        let command: Vec<&str> = record["command"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a.as_str().unwrap())
            .collect();
        let out_set = format!("run.out_dir=\"{}\"", dir.display());
        assert!(
            command[..2] == ["lgaa-train", "--config"]
                && command.windows(2).any(|w| w == ["--set", out_set.as_str()]),
            "{}: command {command:?}",
            dir.display()
        );
    }
    let record = lgaa_train::prior_task::check_prior_set(&ap).unwrap();
    assert_eq!(record["dtype"], "f16");
    // The record holds the chain that made the set: appearance prior ← multi-view prior ← VAE.
    let mv_record = &record["started_from"]["record"];
    assert_eq!(mv_record["trained"], "mvdream", "{record}");
    assert_eq!(mv_record["started_from"]["record"]["trained"], "vae");
    assert!(mv_record["started_from"]["record"]["started_from"].is_null());
    // A set that lost a tensor, or gained one, no longer matches its record: named in the error.
    let tampered = base.join("tampered");
    std::fs::create_dir_all(&tampered).unwrap();
    std::fs::copy(mv.join("prior.json"), tampered.join("prior.json")).unwrap();
    let lost = "model.diffusion_model.out.2.bias";
    let mut kept: Vec<(&str, &Tensor)> = set
        .iter()
        .filter(|(k, _)| k.as_str() != lost)
        .map(|(k, t)| (k.as_str(), t))
        .collect();
    let write = |t: &[(&str, &Tensor)]| {
        safetensors::save(tampered.join("prior.safetensors"), t, &Default::default()).unwrap()
    };
    write(&kept);
    let e = lgaa_train::prior_task::check_prior_set(&tampered)
        .unwrap_err()
        .to_string();
    assert!(e.contains(lost) && e.contains("missing"), "{e}");
    let extra = Tensor::zeros(&[2], lgaa_tensor::DType::F32, &lgaa_tensor::Device::Cpu).unwrap();
    kept.push(("model.diffusion_model.stray", &extra));
    write(&kept);
    let e = lgaa_train::prior_task::check_prior_set(&tampered)
        .unwrap_err()
        .to_string();
    assert!(e.contains("stray") && e.contains("not declared"), "{e}");

    // 5. LGAA trains on it (every prior weight present, the text tower included).
    let lgaa = base.join("lgaa");
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args([
            "--config",
            &root().join("configs/tiny.toml").display().to_string(),
        ])
        .args(
            [
                format!("run.out_dir=\"{}\"", lgaa.display()),
                format!("data.root=\"{}\"", data.display()),
                format!("data.captions=\"{}\"", data.join("captions.json").display()),
                "data.resolution=16".into(),
                "run.max_steps=1".into(),
                "run.validate_every=0".into(),
                "model.text_encoder=\"clip\"".into(),
                format!("model.prior_checkpoint=\"{}\"", ap_set.display()),
            ]
            .iter()
            .flat_map(|s| ["--set".to_string(), s.clone()]),
        )
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "LGAA on the trained prior set:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// The unit-latent rescaling is an exact reparameterisation: decoding an encoded image is
/// unchanged (to f32 round-off), the latents are the factor times larger.
#[test]
fn latent_rescaling_keeps_the_autoencoder_and_scales_its_latents() {
    let base = std::env::temp_dir().join(format!("lgaa-prior-rescale-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    synth_set(&data, 3);
    let (cfg, dataset) = config_and_data("configs/prior-vae-tiny.toml", &data, &[]);
    let sample = dataset.sample(0, 0).unwrap();
    let mut task = lgaa_train::prior_task::PriorTask::new(cfg, dataset, &mut |_| {}).unwrap();
    let img = sample.tensor(lgaa_data::Buffer::Input).unwrap();
    let x = Var::constant(img.affine(2.0, -1.0).unwrap());
    let enc = |t: &lgaa_train::prior_task::PriorTask| -> (Tensor, Tensor) {
        let n = t.nets();
        let z = lgaa_autodiff::no_grad(|| n.encoder.encode_latents(&x))
            .unwrap()
            .into_value();
        let y = lgaa_autodiff::no_grad(|| n.decoder.decode_latents(&Var::constant(z.clone())))
            .unwrap()
            .into_value();
        (z, y)
    };
    let (z0, y0) = enc(&task);
    let std0 = task.latent_std().unwrap();
    let s = 1.0 / std0;
    task.rescale_latents(s).unwrap();
    let (z1, y1) = enc(&task);
    let (a, b) = (z0.to_vec_f64().unwrap(), z1.to_vec_f64().unwrap());
    let zmax = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (p, q) in a.iter().zip(&b) {
        assert!(
            (q - s * p).abs() <= 1e-5 * s * zmax,
            "latent {p} × {s} ≠ {q}"
        );
    }
    let (c, d) = (y0.to_vec_f64().unwrap(), y1.to_vec_f64().unwrap());
    let worst = c
        .iter()
        .zip(&d)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f64::max);
    assert!(worst <= 1e-4, "decode(encode(x)) moved by {worst}");
    let std1 = task.latent_std().unwrap();
    assert!(
        (std1 - 1.0).abs() < 1e-4,
        "latent std after rescaling: {std1}"
    );
    // The store the export writes holds the rescaled networks.
    let store: &ParamStore = task.store();
    let qc = store.get("first_stage_model.quant_conv.bias").unwrap();
    assert!(qc
        .value()
        .to_vec_f64()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    let _ = std::fs::remove_dir_all(&base);
}

/// A prior trained on a one-object set samples that object: DDIM from pure noise at the object's
/// cameras lands near the object's own latents (relative squared error), far closer than the
/// untrained prior's samples, and its decoded samples match the autoencoder's rendition of the
/// views (the best a latent prior can give) better. v prediction, as the tiny prior set uses
/// (docs/priors.md: with epsilon prediction the tiny UNet's clean-view estimate at high noise is
/// several times worse after the same steps). The autoencoder is the random one after one
/// step and the unit-latent rescale (at SD's scale factor a random encoder's latents are so small
/// that every timestep is almost pure noise).
#[test]
fn a_prior_trained_on_one_object_samples_that_object() {
    let base = std::env::temp_dir().join(format!("lgaa-prior-one-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let run = base.join("run");
    let sets: Vec<String> = [
        format!("data.root=\"{}\"", data.display()),
        "data.captions=\"\"".into(),
        "data.synth_objects=2".into(),
        "data.synth_resolution=32".into(),
        "data.resolution=16".into(),
        "data.val_objects=1".into(),
        "data.batch_size=1".into(),
        "model.text_encoder=\"none\"".into(),
        "prior.train_text_tower=false".into(),
        "prior.cfg_dropout=0.0".into(),
        "prior.val_guidance=1.0".into(),
        "prior.prediction=\"v\"".into(),
    ]
    .to_vec();
    let cli = |config: &str, extra: &[String]| {
        let mut args = vec![
            "--config".to_string(),
            root().join(config).display().to_string(),
        ];
        for s in sets.iter().chain(extra) {
            args.push("--set".into());
            args.push(s.clone());
        }
        let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
            .args(&args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let vae = base.join("vae");
    cli(
        "configs/prior-vae-tiny.toml",
        &[
            format!("run.out_dir=\"{}\"", vae.display()),
            "run.epochs=1".into(),
            "run.validate_every=0".into(),
        ],
    );
    cli(
        "configs/prior-tiny.toml",
        &[
            format!("run.out_dir=\"{}\"", run.display()),
            format!(
                "model.prior_checkpoint=\"{}\"",
                vae.join("prior.safetensors").display()
            ),
            "run.epochs=600".into(),
            "run.validate_every=0".into(),
            "run.checkpoint_every=600".into(),
            "optim.warmup_steps=20".into(),
            "optim.lr=2e-3".into(),
        ],
    );
    // (relative squared error of the sampled latents, PSNR of the decoded samples) over 3 seeds.
    let errors_of = |prior: &str, init: &str| -> (f64, f64) {
        let mut s = sets.clone();
        s.push(format!("model.prior_checkpoint=\"{prior}\""));
        s.push(format!("prior.init=\"{init}\""));
        let (cfg, dataset) = config_and_data("configs/prior-tiny.toml", &data, &s);
        let object = dataset.sample(0, 0).unwrap();
        let mut task = lgaa_train::prior_task::PriorTask::new(cfg, dataset, &mut |_| {}).unwrap();
        let z0 = task.latents_of(&object).unwrap();
        let target = task.decode(&z0).unwrap();
        let pc: Vec<f32> = object.views[..4]
            .iter()
            .flat_map(|v| lgaa_pipeline::cameras::prior_camera(&v.camera))
            .collect();
        let cams = Tensor::from_vec(pc, &[4, 16]).unwrap();
        let (mut err, mut psnr) = (0.0, 0.0);
        let a = z0.to_vec_f64().unwrap();
        let norm: f64 = a.iter().map(|v| v * v).sum();
        for seed in 0..3 {
            let z = task.sample_latents("", &cams, 100 + seed).unwrap();
            let b = z.to_vec_f64().unwrap();
            err += a.iter().zip(&b).map(|(p, q)| (p - q).powi(2)).sum::<f64>() / norm / 3.0;
            let sample = task.decode(&z).unwrap();
            psnr += lgaa_losses::psnr(&sample, &target, 1.0)
                .unwrap()
                .mean_all()
                .unwrap()
                .to_scalar_f64()
                .unwrap()
                / 3.0;
        }
        (err, psnr)
    };
    let set = run.join("prior.safetensors").display().to_string();
    let trained = errors_of(&set, "checkpoint");
    // The same set with the UNet re-initialised: the untrained prior.
    let untrained = errors_of(&set, "fresh");
    println!(
        "samples vs the object: latent relative error trained {:.4}, untrained {:.4}; PSNR trained {:.2} dB, untrained {:.2} dB",
        trained.0, untrained.0, trained.1, untrained.1
    );
    // Measured (600 steps, v prediction, 8 GroupNorm groups): latent error 0.16 trained, 2.0
    // untrained; PSNR 17.1 vs 13.6 dB through the near-random decoder.
    assert!(
        trained.0 < 0.5,
        "trained prior: latent relative error {:.4}",
        trained.0
    );
    assert!(
        trained.0 < 0.25 * untrained.0,
        "trained {:.4} vs untrained {:.4}",
        trained.0,
        untrained.0
    );
    assert!(
        trained.1 > untrained.1 + 1.0,
        "PSNR trained {:.2} vs untrained {:.2}",
        trained.1,
        untrained.1
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// The appearance prior's normal target is the camera-space normal: on every fully covered pixel
/// it decodes to a unit vector facing the camera (z towards the viewer in IDArb's axes), and it
/// is the world normal turned by the view's rotation; the metallic-roughness target packs
/// `[m, r, 0]`.
#[test]
fn appearance_targets_are_camera_space_normals_and_packed_metallic_roughness() {
    let base = std::env::temp_dir().join(format!("lgaa-prior-targets-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    synth_set(&data, 3);
    let (_, dataset) = config_and_data("configs/prior-idarb-tiny.toml", &data, &[]);
    let (mut covered, mut facing) = (0, 0);
    for i in 0..3 {
        let s = dataset.sample(0, i).unwrap();
        let t = lgaa_train::prior_task::PriorTask::appearance_images(&s).unwrap();
        assert_eq!(t.shape(), [12, 3, 16, 16]);
        let d = t.to_vec::<f32>().unwrap();
        let px = 16 * 16;
        for (k, view) in s.views[..4].iter().enumerate() {
            let r = view.camera.world_to_camera();
            for p in 0..px {
                if view.alpha.data[p] < 0.999 {
                    continue;
                }
                covered += 1;
                let at = |domain: usize, c: usize| d[((k * 3 + domain) * 3 + c) * px + p] as f64;
                let n = [0, 1, 2].map(|c| 2.0 * at(1, c) - 1.0);
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                assert!((len - 1.0).abs() < 0.05, "normal of length {len}");
                facing += (n[2] > -0.05) as usize;
                let w = &view.normal.data[3 * p..3 * p + 3];
                let c =
                    r.transform_vector3(glam::DVec3::new(w[0] as f64, w[1] as f64, w[2] as f64));
                for (a, b) in n.iter().zip([-c.x, -c.y, -c.z]) {
                    assert!((a - b).abs() < 1e-5);
                }
                assert!((at(2, 0) - view.metallic.data[p] as f64).abs() < 1e-6);
                assert!((at(2, 1) - view.roughness.data[p] as f64).abs() < 1e-6);
                assert!(at(2, 2).abs() < 1e-6);
            }
        }
    }
    assert!(covered > 100, "{covered} covered pixels");
    // Visible surfaces face the camera (a few grazing pixels average across an edge).
    assert!(
        facing as f64 >= 0.98 * covered as f64,
        "{facing} of {covered} normals face the camera"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// Fine-tuning (`prior.init = checkpoint`) a network the starting file does not hold is refused,
/// naming the file and the network, instead of silently starting from random weights.
#[test]
fn fine_tuning_a_network_the_file_lacks_is_an_error() {
    let base = std::env::temp_dir().join(format!("lgaa-prior-finetune-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    synth_set(&data, 2);
    // A file with only an autoencoder in it.
    let store = ParamStore::random(3);
    let cfg = lgaa_models::VaeConfig::tiny();
    let vb = store.root().pp("first_stage_model");
    lgaa_models::VaeEncoder::new(&cfg, &vb).unwrap();
    let file = base.join("vae-only.safetensors");
    store.save(&file, lgaa_models::Selection::All).unwrap();
    let extra = [
        "model.text_encoder=\"none\"".to_string(),
        format!("model.prior_checkpoint=\"{}\"", file.display()),
        "prior.init=\"checkpoint\"".into(),
    ];
    let (cfg, dataset) = config_and_data("configs/prior-idarb-tiny.toml", &data, &extra);
    let err = match lgaa_train::prior_task::PriorTask::new(cfg, dataset, &mut |_| {}) {
        Ok(_) => panic!("fine-tuning a missing network was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(
        err.contains("vae-only.safetensors")
            && err.contains("appearance_prior.model.diffusion_model."),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&base);
}
