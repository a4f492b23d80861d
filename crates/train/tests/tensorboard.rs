//! `lgaa-train`'s TensorBoard event files read back by tensorboard's own readers
//! (`tests/reference/read_tensorboard.py`, run with the reference venv's Python): every scalar of
//! `metrics.jsonl` under its key at its step with its value (as float32), the validation images,
//! and a resumed run appending a new file whose steps replace what the interrupted run logged
//! after its last checkpoint.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The reference venv's Python (`LGAA_VENV`, default `~/.cache/lgaa/venv`, as `.ci/run`).
fn python() -> PathBuf {
    let venv = std::env::var_os("LGAA_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/lgaa/venv")
        });
    let py = venv.join("bin/python");
    assert!(
        py.is_file(),
        "{} missing: create the reference venv (`bash .ci/run`, or `python3 -m venv` + \
         `pip install -r tests/reference/requirements.txt`)",
        py.display()
    );
    py
}

fn train(dir: &Path, data: &Path, extra: &[&str]) {
    let mut args: Vec<String> = vec![
        "--config".into(),
        root().join("configs/tiny.toml").display().to_string(),
    ];
    for s in [
        format!("run.out_dir=\"{}\"", dir.display()),
        format!("data.root=\"{}\"", data.display()),
        "model.prior_checkpoint=\"random\"".into(),
        "model.text_encoder=\"none\"".into(),
        "data.captions=\"\"".into(),
        "data.synth_objects=4".into(),
        "data.synth_resolution=32".into(),
        "data.resolution=16".into(),
        "run.epochs=2".into(),
        "run.validate_every=2".into(),
        "run.checkpoint_every=2".into(),
    ] {
        args.push("--set".into());
        args.push(s);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(&args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "lgaa-train failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn read_tb(dir: &Path) -> serde_json::Value {
    let out = Command::new(python())
        .arg(root().join("tests/reference/read_tensorboard.py"))
        .arg(dir.join("tb"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "read_tensorboard.py failed (is `tensorboard` in the venv? see requirements.txt):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// tag → [(step, value)] of every number metrics.jsonl records (its step aside).
fn metrics(dir: &Path) -> BTreeMap<String, Vec<(u64, f64)>> {
    let mut m: BTreeMap<String, Vec<(u64, f64)>> = BTreeMap::new();
    for l in std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
    {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        let step = v["step"].as_u64().unwrap();
        for (k, x) in v.as_object().unwrap() {
            if k != "step" {
                if let Some(x) = x.as_f64() {
                    m.entry(k.clone()).or_default().push((step, x));
                }
            }
        }
    }
    m
}

fn check_against_metrics(dir: &Path, tb: &serde_json::Value) {
    let want = metrics(dir);
    let got: BTreeMap<String, Vec<(u64, f64)>> = tb["scalars"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let pts = v
                .as_array()
                .unwrap()
                .iter()
                .map(|p| (p[0].as_u64().unwrap(), p[1].as_f64().unwrap()))
                .collect();
            (k.clone(), pts)
        })
        .collect();
    assert_eq!(
        got.keys().collect::<BTreeSet<_>>(),
        want.keys().collect::<BTreeSet<_>>(),
        "TensorBoard's scalar tags are metrics.jsonl's keys"
    );
    for (tag, w) in &want {
        let g = &got[tag];
        let steps = |v: &[(u64, f64)]| v.iter().map(|p| p.0).collect::<Vec<_>>();
        assert_eq!(steps(g), steps(w), "{tag}: steps");
        // Equal as float32, the type of `simple_value` (Python's protobuf hands a float field
        // back as the double of its shortest decimal form, not the float32's exact double).
        for (a, b) in g.iter().zip(w) {
            assert_eq!(
                a.1 as f32, b.1 as f32,
                "{tag} at step {}: float32 value",
                a.0
            );
        }
    }
    for t in [
        "loss",
        "lr",
        "grad_norm",
        "epoch",
        "rgb_mse",
        "val_psnr_rgb",
    ] {
        assert!(want.contains_key(t), "metrics.jsonl lacks {t}: {want:?}");
    }
    // The validation images: every PNG of val/step-N under val/<name> at step N, its size.
    let images = tb["images"].as_object().unwrap();
    let mut seen = 0;
    for step in [2u64, 4, 6] {
        let vdir = dir.join("val").join(format!("step-{step:08}"));
        for e in std::fs::read_dir(&vdir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_none_or(|x| x != "png") {
                continue;
            }
            let tag = format!("val/{}", p.file_stem().unwrap().to_string_lossy());
            let (w, h) = image::image_dimensions(&p).unwrap();
            let ev = images[&tag]
                .as_array()
                .unwrap_or_else(|| panic!("no image {tag}: {images:?}"))
                .iter()
                .find(|e| e["step"] == step)
                .unwrap_or_else(|| panic!("{tag}: no image at step {step}"));
            assert_eq!(
                (ev["width"].as_u64(), ev["height"].as_u64()),
                (Some(w as u64), Some(h as u64))
            );
            assert_eq!(
                ev["png_bytes"].as_u64(),
                Some(std::fs::metadata(&p).unwrap().len())
            );
            assert_eq!(ev["png_signature"], "89504e470d0a1a0a");
            seen += 1;
        }
    }
    assert!(seen >= 3, "validation images seen: {seen}");
}

#[test]
fn tensorboard_reads_every_logged_scalar_and_image_and_a_resume_appends() {
    let base = std::env::temp_dir().join(format!("lgaa-train-tb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (data, run) = (base.join("data"), base.join("run"));
    // 3 training objects × 2 epochs = 6 steps; the first invocation stops after 4.
    train(&run, &data, &["--set", "run.max_steps=4"]);
    let tb = read_tb(&run);
    let files = tb["files"].as_array().unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    assert_eq!(files[0]["file_version"], "brain.Event:2");
    assert!(files[0]["name"]
        .as_str()
        .unwrap()
        .starts_with("events.out.tfevents."));
    // The interrupted run logged steps 3 and 4 after the checkpoint it resumes from (step 2).
    std::fs::remove_dir_all(run.join("checkpoints/step-00000004")).unwrap();
    train(&run, &data, &["--resume", "auto"]);
    let tb = read_tb(&run);
    let files = tb["files"].as_array().unwrap();
    assert_eq!(files.len(), 2, "a resumed run appends a file: {files:?}");
    assert_eq!(files[1]["file_version"], "brain.Event:2");
    let steps = |f: &serde_json::Value| {
        let mut s: Vec<u64> = f["steps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s.as_u64().unwrap())
            .collect();
        s.dedup();
        s
    };
    assert_eq!(steps(&files[0]), [1, 2, 3, 4]);
    assert_eq!(files[1]["session_starts"], serde_json::json!([3]));
    assert_eq!(steps(&files[1]), [3, 4, 5, 6]);
    // After TensorBoard's purge every step is there once, with the resumed run's values.
    check_against_metrics(&run, &tb);
    std::fs::remove_dir_all(&base).ok();
}
