//! `lgaa data check DIR` on a synthetic G-Objaverse set: a clean set passes with every view
//! readable; deliberately broken files are each found and counted by kind, named in the summary,
//! and make the exit status 1.

use std::path::Path;
use std::process::Command;

fn check(dir: &Path) -> (Option<i32>, serde_json::Value, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(["data", "check", dir.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    let v = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("no JSON summary ({e}):\n{err}"));
    (o.status.code(), v, err)
}

fn view(dir: &Path, id: &str, v: usize, suffix: &str) -> std::path::PathBuf {
    dir.join(id)
        .join(format!("campos_512_v4/{v:05}/{v:05}{suffix}"))
}

#[test]
fn data_check_counts_broken_files_by_kind() {
    let dir = std::env::temp_dir().join(format!("lgaa-data-check-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let o = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args([
            "synth",
            "--out",
            dir.to_str().unwrap(),
            "--objects",
            "4",
            "--res",
            "16",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (code, v, err) = check(&dir);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(v["instances"], 4);
    assert_eq!(v["instances_ok"], 4);
    assert_eq!(v["views"], 160);
    assert_eq!(v["views_ok"], 160);
    assert_eq!(v["broken_files"], 0);

    let index: Vec<String> =
        serde_json::from_slice(&std::fs::read(dir.join("index.json")).unwrap()).unwrap();
    assert_eq!(index.len(), 4);
    // A truncated RGBA PNG.
    let p = view(&dir, &index[0], 3, ".png");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    // Garbage for a normal-depth EXR and a missing camera JSON in one view each.
    std::fs::write(view(&dir, &index[1], 5, "_nd.exr"), b"not an exr").unwrap();
    std::fs::remove_file(view(&dir, &index[1], 7, ".json")).unwrap();
    // A valid albedo PNG of the wrong size: every file decodes, the view does not.
    image::RgbImage::new(3, 3)
        .save(view(&dir, &index[2], 0, "_albedo.png"))
        .unwrap();
    // An instance of the index that is gone.
    std::fs::remove_dir_all(dir.join(&index[3])).unwrap();

    let (code, v, err) = check(&dir);
    assert_eq!(code, Some(1), "broken data is a failing exit: {err}");
    let kinds = &v["broken_by_kind"];
    let want = [
        ("rgba_png", 1),
        ("nd_exr", 1),
        ("camera_json", 1),
        ("view", 1),
        ("object", 1),
        ("albedo_png", 0),
        ("mr_png", 0),
    ];
    for (k, n) in want {
        assert_eq!(kinds[k], n, "{k}: {kinds}");
    }
    assert_eq!(v["instances_ok"], 0);
    assert_eq!(v["views_ok"], 160 - 40 - 1 - 2 - 1);
    let broken = v["broken"].as_array().unwrap();
    assert_eq!(broken.len(), 5);
    let find = |kind: &str| {
        broken
            .iter()
            .find(|b| b["kind"] == kind)
            .unwrap_or_else(|| panic!("no {kind} entry: {broken:?}"))
    };
    for (kind, id, file) in [
        ("rgba_png", &index[0], "00003.png"),
        ("nd_exr", &index[1], "00005_nd.exr"),
        ("camera_json", &index[1], "00007.json"),
        ("view", &index[2], "00000_albedo.png"),
        ("object", &index[3], index[3].as_str()),
    ] {
        let b = find(kind);
        assert_eq!(b["instance"], id.as_str());
        let e = b["error"].as_str().unwrap();
        assert!(e.contains(file), "{kind}: the error names {file}: {e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
