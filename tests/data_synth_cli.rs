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
