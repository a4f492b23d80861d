//! `lgaa-train` end to end on a small synthetic dataset with the tiny model: it writes what it
//! says, the photometric loss falls, and stopping + `--resume auto` reproduces the uninterrupted
//! run's losses bit for bit.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn run(dir: &Path, data: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "--config".to_string(),
        root().join("configs/tiny.toml").display().to_string(),
        "--set".into(),
        format!("run.out_dir=\"{}\"", dir.display()),
        "--set".into(),
        format!("data.root=\"{}\"", data.display()),
        "--set".into(),
        "model.prior_checkpoint=\"random\"".into(),
        "--set".into(),
        "model.text_encoder=\"none\"".into(),
        "--set".into(),
        "data.captions=\"\"".into(),
        "--set".into(),
        "data.synth_objects=4".into(),
        "--set".into(),
        "data.synth_resolution=32".into(),
        "--set".into(),
        "data.resolution=16".into(),
        "--set".into(),
        "run.validate_every=0".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(&args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "lgaa-train failed:\n{err}");
    err
}

/// (step, raw JSON text of the loss, loss) per line of metrics.jsonl.
fn metrics(dir: &Path) -> Vec<(u64, String, f64)> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["step"].as_u64().unwrap(),
                v["loss"].to_string(),
                v["loss"].as_f64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn lgaa_train_learns_and_writes_its_outputs() {
    let base = std::env::temp_dir().join(format!("lgaa-train-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    // 3 training objects × 12 epochs = 36 steps; distortion at its late weight throughout.
    let common = [
        "--set",
        "run.epochs=12",
        "--set",
        "loss.distortion_epochs=0",
        "--set",
        "run.checkpoint_every=9",
    ];
    let full = base.join("full");
    let log = run(&full, &data, &common);
    assert!(log.contains("writing a synthetic dataset"), "{log}");
    let m = metrics(&full);
    assert_eq!(m.len(), 36);
    let mean = |s: &[(u64, String, f64)]| s.iter().map(|x| x.2).sum::<f64>() / s.len() as f64;
    let (first, last) = (mean(&m[..6]), mean(&m[30..]));
    println!("training loss: first 6 steps {first:.4}, last 6 steps {last:.4}");
    assert!(
        last < 0.8 * first,
        "the loss did not fall by 20%: {first} → {last}"
    );
    for f in [
        "loss.png",
        "metrics.jsonl",
        "checkpoints/step-00000036/params.safetensors",
        "checkpoints/step-00000036/state.json",
    ] {
        assert!(full.join(f).exists(), "{f} missing");
    }
    std::fs::remove_dir_all(&base).ok();
}

/// Every line of metrics.jsonl, parsed (every logged number of every step).
fn records(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Bit-exact resume on the real task: stopped mid-epoch with two loader threads and grid
/// distortion on, `--resume auto` reproduces every logged number of the uninterrupted run and its
/// final parameters bit for bit.
#[test]
fn a_mid_epoch_resume_with_workers_and_distortion_is_bit_identical() {
    let base = std::env::temp_dir().join(format!("lgaa-train-midepoch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    // 3 training objects × 4 epochs = 12 steps; stopped after 7 (epoch 2, position 1).
    let common = [
        "--set",
        "run.epochs=4",
        "--set",
        "data.workers=2",
        "--set",
        "data.grid_distortion=0.3",
        "--set",
        "run.checkpoint_every=0",
    ];
    let full = base.join("full");
    run(&full, &data, &common);
    let split = base.join("split");
    let mut first: Vec<&str> = common.to_vec();
    first.extend(["--set", "run.max_steps=7"]);
    run(&split, &data, &first);
    let state: serde_json::Value = serde_json::from_slice(
        &std::fs::read(split.join("checkpoints/step-00000007/state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (state["epoch"].as_u64(), state["cursor"].as_u64()),
        (Some(2), Some(1)),
        "mid-epoch"
    );
    let mut second: Vec<&str> = common.to_vec();
    second.extend(["--resume", "auto"]);
    run(&split, &data, &second);
    let (a, b) = (records(&full), records(&split));
    assert_eq!(a.len(), 12);
    assert_eq!(a, b, "every logged number of every step");
    let params =
        |d: &Path| std::fs::read(d.join("checkpoints/step-00000012/params.safetensors")).unwrap();
    assert!(
        params(&full) == params(&split),
        "final parameters differ after resume"
    );
    std::fs::remove_dir_all(&base).ok();
}

/// The CPU kernels' results do not depend on the thread count: a tiny training run at
/// `RAYON_NUM_THREADS=1` and `=2` logs the same losses and ends at the same parameters, bit for bit.
#[test]
fn training_is_bit_identical_at_one_and_two_threads() {
    let base = std::env::temp_dir().join(format!("lgaa-train-threads-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    lgaa_data::synth::write_dataset(&data, 4, 32, 0).unwrap();
    let mut outs = vec![];
    for threads in ["1", "2"] {
        let dir = base.join(format!("t{threads}"));
        let mut args = vec![
            "--config".to_string(),
            root().join("configs/tiny.toml").display().to_string(),
        ];
        for s in [
            format!("run.out_dir=\"{}\"", dir.display()),
            format!("data.root=\"{}\"", data.display()),
            "data.resolution=16".into(),
            "model.prior_checkpoint=\"random\"".into(),
            "model.text_encoder=\"none\"".into(),
            "data.captions=\"\"".into(),
            "run.validate_every=0".into(),
            "run.max_steps=3".into(),
        ] {
            args.extend(["--set".to_string(), s]);
        }
        let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
            .args(&args)
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        outs.push(dir);
    }
    assert_eq!(records(&outs[0]).len(), 3);
    assert_eq!(records(&outs[0]), records(&outs[1]));
    let params =
        |d: &Path| std::fs::read(d.join("checkpoints/step-00000003/params.safetensors")).unwrap();
    assert!(
        params(&outs[0]) == params(&outs[1]),
        "parameters differ between 1 and 2 threads"
    );
    std::fs::remove_dir_all(&base).ok();
}

/// Through the command line: a fresh run in a directory that holds a run is refused with the
/// directory and both ways on; `--overwrite` moves the old run aside and trains.
#[test]
fn lgaa_train_refuses_to_overwrite_a_run_unless_told() {
    let base = std::env::temp_dir().join(format!("lgaa-train-overwrite-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let dir = base.join("run");
    let two = ["--set", "run.max_steps=2"];
    run(&dir, &data, &two);
    let (ok, err) = try_run(&dir, &data, &two);
    assert!(!ok, "{err}");
    assert!(
        err.contains(&dir.display().to_string())
            && err.contains("--resume auto")
            && err.contains("--overwrite"),
        "{err}"
    );
    let mut over: Vec<&str> = two.to_vec();
    over.push("--overwrite");
    let (ok, err) = try_run(&dir, &data, &over);
    assert!(ok, "{err}");
    let moved: Vec<_> = std::fs::read_dir(dir.join("previous"))
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(moved.len(), 1);
    assert!(moved[0]
        .path()
        .join("checkpoints/step-00000002/params.safetensors")
        .exists());
    assert_eq!(records(&dir).len(), 2);
    std::fs::remove_dir_all(&base).ok();
}

#[test]
fn lgaa_train_rejects_bad_configs_by_name() {
    let bad = |extra: &[&str], needle: &str| {
        let mut args = vec![
            "--config".to_string(),
            root().join("configs/tiny.toml").display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(
            !out.status.success() && err.contains(needle),
            "expected `{needle}` in:\n{err}"
        );
    };
    bad(&["--set", "optim.learning_rate=1"], "optim.learning_rate");
    bad(&["--set", "optim.lr=fast"], "optim.lr");
    bad(&["--set", "model.config=\"huge\""], "model.config");
    bad(&["--set", "run.device=\"cuda\""], "run.device");
    bad(
        &["--set", "model.geometry_prior=\"dreamview\""],
        "model.geometry_prior = `dreamview`",
    );
    bad(
        &["--set", "model.appearance_kind=\"IDArb\""],
        "model.appearance_kind = `IDArb`",
    );
    bad(
        &["--set", "model.image_encoder=\"vit\""],
        "model.image_encoder = `vit`",
    );
    bad(
        &["--set", "model.prior_dtype=\"f8\""],
        "model.prior_dtype = `f8`",
    );
    bad(
        &["--resume"],
        "a value is required for '--resume <auto|DIR>'",
    );
    // Values are validated, never clamped.
    bad(
        &["--set", "loss.t_min=500", "--set", "loss.t_max=500"],
        "loss.t_min / loss.t_max",
    );
    bad(&["--set", "loss.t_max=1001"], "t_max ≤ 1000");
    bad(&["--set", "run.keep_checkpoints=0"], "run.keep_checkpoints");
    bad(&["--set", "data.workers=0"], "data.workers");
    bad(
        &["--set", "data.max_skip_fraction=1.5"],
        "data.max_skip_fraction",
    );
    // The full-size model refuses random priors unless they are asked for by name.
    let paper = root().join("configs/paper.toml").display().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(["--config", &paper])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !out.status.success()
            && err.contains("model.prior_checkpoint")
            && err.contains("\"random\""),
        "{err}"
    );
    let dir = std::env::temp_dir().join(format!("lgaa-train-badcfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("x.toml");
    std::fs::write(&p, "[run]\nout_dir = 3\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(["--config", p.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success() && err.contains("x.toml"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `run` without the success assertion: (success, stderr).
fn try_run(dir: &Path, data: &Path, extra: &[&str]) -> (bool, String) {
    let mut args = vec![
        "--config".to_string(),
        root().join("configs/tiny.toml").display().to_string(),
    ];
    for s in [
        format!("run.out_dir=\"{}\"", dir.display()),
        format!("data.root=\"{}\"", data.display()),
        "data.synth_objects=4".into(),
        "model.prior_checkpoint=\"random\"".into(),
        "model.text_encoder=\"none\"".into(),
        "data.captions=\"\"".into(),
        "data.synth_resolution=32".into(),
        "data.resolution=16".into(),
        "run.validate_every=0".into(),
    ] {
        args.extend(["--set".to_string(), s]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa-train"))
        .args(&args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn broken_training_objects_are_skipped_counted_and_bounded() {
    let base = std::env::temp_dir().join(format!("lgaa-train-broken-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    lgaa_data::synth::write_dataset(&data, 4, 32, 0).unwrap();
    // Truncate every RGBA image of training object 0: each of its samples fails to build.
    let views = data.join("0/obj_00000/campos_512_v4");
    for v in std::fs::read_dir(&views).unwrap() {
        let v = v.unwrap().path();
        let name = v.file_name().unwrap().to_string_lossy().to_string();
        let png = v.join(format!("{name}.png"));
        let bytes = std::fs::read(&png).unwrap();
        std::fs::write(&png, &bytes[..bytes.len() / 3]).unwrap();
    }
    // 1 of 3 training objects broken: over the default 5 %, the run stops and names the file.
    let (ok, err) = try_run(&base.join("strict"), &data, &["--set", "run.epochs=2"]);
    assert!(!ok, "{err}");
    assert!(
        err.contains("more than the allowed fraction") && err.contains("obj_00000"),
        "{err}"
    );
    // Allowed: the run goes on, warns with the file and reports the count at each epoch's end.
    let (ok, err) = try_run(
        &base.join("lenient"),
        &data,
        &[
            "--set",
            "run.epochs=2",
            "--set",
            "data.max_skip_fraction=0.5",
        ],
    );
    assert!(ok, "{err}");
    assert!(
        err.contains("skipping sample") && err.contains("obj_00000") && err.contains(".png"),
        "{err}"
    );
    assert!(
        err.contains("epoch 0: skipped 1 of") && err.contains("epoch 1: skipped 1 of"),
        "{err}"
    );
    let steps = std::fs::read_to_string(base.join("lenient/metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(
        steps, 6,
        "3 training samples per epoch, the broken one replaced"
    );
    std::fs::remove_dir_all(&base).ok();
}

#[test]
fn caption_embeddings_are_computed_once_and_condition_the_priors() {
    let base = std::env::temp_dir().join(format!("lgaa-train-captions-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let two = ["--set", "run.max_steps=2"];
    let clip = [
        "--set",
        "model.text_encoder=\"clip\"",
        "--set",
        "run.max_steps=2",
    ];
    let (ok, none_log) = try_run(&base.join("none"), &data, &two);
    assert!(ok, "{none_log}");
    let (ok, first) = try_run(&base.join("clip1"), &data, &clip);
    assert!(ok, "{first}");
    // 4 synthetic objects with captions, plus the empty prompt; every one computed the first time.
    let computed = |log: &str| {
        log.lines()
            .find(|l| l.contains("caption embeddings:"))
            .unwrap_or_else(|| panic!("no caption line in {log}"))
            .to_string()
    };
    let line = computed(&first);
    assert!(line.contains(" computed"), "{line}");
    assert!(!line.contains(" 0 computed"), "{line}");
    assert!(data.join("index.clip-embeddings.safetensors").is_file());
    let (ok, second) = try_run(&base.join("clip2"), &data, &clip);
    assert!(ok, "{second}");
    let line = computed(&second);
    assert!(
        line.contains(" 0 computed"),
        "the second run reads the cache: {line}"
    );
    // The same run with the text context differs from the zero context, and the cached run equals
    // the first one.
    let first_loss = |dir: &str| {
        std::fs::read_to_string(base.join(dir).join("metrics.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap()
            .to_string()
    };
    let loss = |l: String| serde_json::from_str::<serde_json::Value>(&l).unwrap()["loss"].clone();
    assert_ne!(loss(first_loss("none")), loss(first_loss("clip1")));
    assert_eq!(loss(first_loss("clip1")), loss(first_loss("clip2")));
    std::fs::remove_dir_all(&base).ok();
}

/// The first logged loss of a run.
fn first_loss(dir: &Path) -> serde_json::Value {
    let l = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    serde_json::from_str::<serde_json::Value>(l.lines().next().unwrap()).unwrap()["loss"].clone()
}

#[test]
fn every_prior_pair_trains_and_imagedream_reads_the_reference_view() {
    let base = std::env::temp_dir().join(format!("lgaa-train-priors-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let mut losses = vec![];
    for (g, a) in [
        ("mvdream", "idarb"),
        ("imagedream", "idarb"),
        ("mvdream", "mvdream"),
        ("imagedream", "mvdream"),
    ] {
        let dir = base.join(format!("{g}-{a}"));
        let gs = format!("model.geometry_prior=\"{g}\"");
        let as_ = format!("model.appearance_kind=\"{a}\"");
        let (ok, log) = try_run(
            &dir,
            &data,
            &["--set", &gs, "--set", &as_, "--set", "run.max_steps=2"],
        );
        assert!(ok, "{g} + {a}:\n{log}");
        assert!(
            dir.join("checkpoints/step-00000002/params.safetensors")
                .is_file(),
            "{g} + {a}: no checkpoint"
        );
        let l = first_loss(&dir);
        assert!(
            l.as_f64().is_some_and(f64::is_finite),
            "{g} + {a}: loss {l}"
        );
        losses.push(l);
    }
    // Different priors, different losses on the same data and seed.
    assert_ne!(losses[0], losses[1]);
    assert_ne!(losses[0], losses[2]);
    // ImageDream's image features come from the reference view through the CLIP image tower:
    // zero features (`image_encoder = none`) give another loss.
    let dir = base.join("imagedream-none");
    let (ok, log) = try_run(
        &dir,
        &data,
        &[
            "--set",
            "model.geometry_prior=\"imagedream\"",
            "--set",
            "model.image_encoder=\"none\"",
            "--set",
            "run.max_steps=1",
        ],
    );
    assert!(ok, "{log}");
    assert_ne!(first_loss(&dir), losses[1]);
    std::fs::remove_dir_all(&base).ok();
}

/// Truncates every RGBA image of object `id`, so none of its samples builds.
fn break_object(data: &Path, id: &str) {
    let views = data.join(id).join("campos_512_v4");
    for v in std::fs::read_dir(&views).unwrap() {
        let v = v.unwrap().path();
        let name = v.file_name().unwrap().to_string_lossy().to_string();
        let png = v.join(format!("{name}.png"));
        let bytes = std::fs::read(&png).unwrap();
        std::fs::write(&png, &bytes[..bytes.len() / 3]).unwrap();
    }
}

/// The skip budget is a fraction of the whole epoch and counts the skips before a resumed
/// position: resumed after the epoch's first (broken) sample, a run stops at the same broken
/// sample as the uninterrupted run, or trains on identically when the budget allows both; an
/// epoch whose tail is broken is an error, not a silent re-run of its first sample; a validation
/// count the dataset cannot hold is refused by name.
#[test]
fn the_skip_budget_is_the_same_on_resume_and_a_broken_tail_is_an_error() {
    let base = std::env::temp_dir().join(format!("lgaa-train-budget-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let data = base.join("data");
    let summary = lgaa_data::synth::write_dataset(&data, 5, 32, 0).unwrap();
    // 4 training objects (the 5th is held out); break those at epoch 0's positions 0 and 2.
    let order = lgaa_data::dataset::epoch_order(4, 0, 0);
    break_object(&data, &summary.ids[order[0]]);
    break_object(&data, &summary.ids[order[2]]);
    let epoch = ["--set", "run.epochs=1", "--set", "data.synth_objects=0"];
    for (fraction, stops) in [("0.4", true), ("0.5", false)] {
        let mut args: Vec<&str> = epoch.to_vec();
        let f = format!("data.max_skip_fraction={fraction}");
        args.extend(["--set", f.as_str()]);
        let full = base.join(format!("full-{fraction}"));
        let (ok_full, err_full) = try_run(&full, &data, &args);
        let split = base.join(format!("split-{fraction}"));
        let mut first = args.clone();
        first.extend(["--set", "run.max_steps=1"]);
        let (ok, err) = try_run(&split, &data, &first);
        assert!(ok, "{err}");
        let mut second = args.clone();
        second.extend(["--resume", "auto"]);
        let (ok_resumed, err_resumed) = try_run(&split, &data, &second);
        assert_eq!(ok_full, !stops, "uninterrupted at {fraction}: {err_full}");
        assert_eq!(ok_resumed, !stops, "resumed at {fraction}: {err_resumed}");
        if stops {
            for e in [&err_full, &err_resumed] {
                assert!(e.contains("2 of the epoch's 4 samples skipped"), "{e}");
            }
        }
        assert_eq!(records(&full), records(&split), "at {fraction}");
    }
    // A broken last position of the epoch order: an error naming the position, whatever the budget.
    let tail = base.join("tail");
    let ids: Vec<&String> = summary.ids.iter().collect();
    let data2 = base.join("data2");
    lgaa_data::synth::write_dataset(&data2, 5, 32, 0).unwrap();
    break_object(&data2, ids[order[3]]);
    let (ok, err) = try_run(
        &tail,
        &data2,
        &[
            "--set",
            "run.epochs=1",
            "--set",
            "data.max_skip_fraction=0.5",
        ],
    );
    assert!(!ok, "{err}");
    assert!(
        err.contains("from position 3 to the end of epoch 0"),
        "{err}"
    );
    let (ok, err) = try_run(&base.join("val"), &data2, &["--set", "data.val_objects=5"]);
    assert!(!ok && err.contains("data.val_objects = 5"), "{err}");
    std::fs::remove_dir_all(&base).ok();
}
