//! `lgaa synth` end to end: it writes a G-Objaverse-layout dataset that `lgaa-data` reads back.

use std::process::Command;

use lgaa_data::{Dataset, DatasetConfig};

#[test]
fn synth_writes_a_dataset_the_reader_loads() {
    let out = std::env::temp_dir().join(format!("lgaa-cli-synth-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let run = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args([
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--objects",
            "2",
            "--res",
            "16",
            "--seed",
            "5",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert_eq!(
        stderr.lines().filter(|l| l.contains("object ")).count(),
        2,
        "one progress line per object: {stderr}"
    );
    let mut cfg = DatasetConfig::new(&out);
    cfg.index = Some(out.join("index.json"));
    cfg.captions = Some(out.join("captions.json"));
    cfg.view.resolution = 8;
    let ds = Dataset::open(cfg).unwrap();
    assert_eq!(ds.len(), 2);
    let s = ds.sample(0, 1).unwrap();
    assert_eq!(s.views.len(), 8);
    assert!(s.caption.is_some());
    let bad = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(["synth", "--objects", "1"])
        .output()
        .unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--out"));
    let _ = std::fs::remove_dir_all(&out);
}

/// The sRGB transfer function (IEC 61966-2-1), written out here as the independent reference.
fn srgb(x: f32) -> f32 {
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

/// Every view carries G-Objaverse's whole file set: `_hdr.exr` holds the linear colour the PNG is
/// the sRGB quantisation of, `_ng.exr` the geometry normals in `_nd`'s encoding, and the camera
/// JSON the shap-e format's keys and values.
#[test]
fn synth_writes_the_full_gobjaverse_view_set() {
    let out = std::env::temp_dir().join(format!("lgaa-cli-synth-full-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    lgaa_data::synth::write_dataset(&out, 1, 24, 3).unwrap();
    let views = out.join("0/obj_00000/campos_512_v4");
    let mut covered = 0;
    for v in 0..40 {
        let d = views.join(format!("{v:05}"));
        let f = |s: &str| d.join(format!("{v:05}{s}"));
        let png = image::open(f(".png")).unwrap().to_rgba8();
        let hdr = image::open(f("_hdr.exr")).unwrap().to_rgba32f();
        let nd = image::open(f("_nd.exr")).unwrap().to_rgba32f();
        let ng = image::open(f("_ng.exr")).unwrap().to_rgba32f();
        assert_eq!(
            ng.as_raw(),
            nd.as_raw(),
            "view {v}: no normal maps, so _ng equals _nd"
        );
        for (p, h) in png.pixels().zip(hdr.pixels()) {
            assert!(
                (p.0[3] as f32 / 255.0 - h.0[3]).abs() <= 0.5 / 255.0 + 1e-6,
                "view {v} alpha"
            );
            if p.0[3] == 0 {
                assert_eq!(&h.0[..3], &[0.0; 3], "view {v}: background");
                continue;
            }
            covered += 1;
            for k in 0..3 {
                let want = (srgb(h.0[k].clamp(0.0, 1.0)) * 255.0).round();
                assert!(
                    (p.0[k] as f32 - want).abs() <= 1.0,
                    "view {v}: png {} vs sRGB(hdr) {want} (hdr {})",
                    p.0[k],
                    h.0[k]
                );
            }
        }
        let cam: serde_json::Value =
            serde_json::from_slice(&std::fs::read(f(".json")).unwrap()).unwrap();
        assert_eq!(cam["format_version"], 6, "view {v}");
        assert_eq!(cam["max_depth"], 5.0, "view {v}");
        assert_eq!(cam["scale"], 1.0, "view {v}");
        assert_eq!(
            cam["bbox"],
            serde_json::json!([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])
        );
    }
    assert!(covered > 1000, "the object covers pixels: {covered}");
    let _ = std::fs::remove_dir_all(&out);
}

/// Spawns `lgaa synth` writing `objects` objects into `out` and returns it once the first
/// object's progress line is out (stderr is drained on a thread).
fn synth_started(out: &std::path::Path, objects: usize) -> std::process::Child {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(["synth", "--out", out.to_str().unwrap(), "--objects"])
        .arg(objects.to_string())
        .args(["--res", "16"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(|l| l.ok())
        {
            let _ = tx.send(line);
        }
    });
    loop {
        let line = rx
            .recv_timeout(std::time::Duration::from_secs(120))
            .expect("a progress line");
        if line.contains("object 1/") {
            break;
        }
    }
    child
}

fn kill(child: &std::process::Child, signal: &str) {
    let ok = Command::new("kill")
        .args([signal, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
}

/// An interrupted `lgaa synth` never leaves a dataset that can be trained on: Ctrl-C stops it
/// cleanly (an error exit, nothing left behind), a killed one leaves only its hidden partial
/// folder, which the next write replaces; and a non-empty folder is never written into.
#[test]
fn an_interrupted_synth_leaves_nothing_to_train_on() {
    let base = std::env::temp_dir().join(format!("lgaa-cli-synth-stop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let out = base.join("set");
    let partial = lgaa_data::synth::partial_dir(&out);
    let mut child = synth_started(&out, 500);
    kill(&child, "-INT");
    let status = child.wait().unwrap();
    assert!(!status.success(), "Ctrl-C is an error exit");
    assert!(!out.exists() && !partial.exists(), "nothing left behind");

    let mut child = synth_started(&out, 500);
    kill(&child, "-KILL");
    child.wait().unwrap();
    assert!(!out.exists(), "a killed write never appears as the dataset");
    assert!(partial.exists(), "only its hidden partial folder remains");
    let run = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args([
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--objects",
            "1",
            "--res",
            "16",
        ])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(out.join("index.json").exists() && !partial.exists());
    let again = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args([
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--objects",
            "1",
            "--res",
            "16",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        !again.status.success() && err.contains("not empty"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&base);
}
