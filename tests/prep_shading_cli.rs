//! `lgaa prep-shading` end to end on a synthetic dataset, whose RGB was split-sum shaded under a
//! known environment: the recovered lighting reproduces the images (PSNR threshold), the outputs are
//! written and read back, finished instances are skipped on a rerun, and a broken instance is
//! reported without stopping the others.

use std::path::Path;
use std::process::Command;

use lgaa_train::prep_shading::{read_result, read_shading, shading_dir};

fn lgaa(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

const VIEWS: &str = "0,6,12,18,25,27,30,33";

fn prep(data: &Path) -> (bool, String) {
    lgaa(&[
        "prep-shading",
        "--data",
        data.to_str().unwrap(),
        "--res",
        "32",
        "--env-res",
        "32",
        "--env-min",
        "8",
        "--steps",
        "120",
        "--views",
        VIEWS,
        "--threshold",
        "35",
    ])
}

#[test]
fn recovered_lighting_reproduces_the_synthetic_images() {
    let data = std::env::temp_dir().join(format!("lgaa-prep-shading-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    let d = data.to_str().unwrap();
    let (ok, err) = lgaa(&["synth", "--out", d, "--objects", "3", "--res", "48"]);
    assert!(ok, "{err}");
    // Break object 2: one of the chosen views loses its RGBA image.
    let broken = data.join("0/obj_00002/campos_512_v4/00012/00012.png");
    std::fs::remove_file(&broken).unwrap();

    let (ok, err) = prep(&data);
    assert!(!ok, "a failed instance gives a failing exit status: {err}");
    assert!(
        err.contains("0/obj_00002: failed") && err.contains("00012.png"),
        "the failure names the instance and the file: {err}"
    );
    let good = ["0/obj_00000", "0/obj_00001"];
    for id in good {
        let r = read_result(&data, id)
            .unwrap()
            .expect("result.json written");
        // Initial lighting (uniform 0.5) is far off; the recovered one reproduces the images.
        assert!(r.psnr >= 35.0, "{id}: {r:?}");
        assert!(r.psnr >= r.psnr_initial + 10.0, "{id}: {r:?}");
        // Rendered without occlusion, so the environment alone must explain the images.
        assert!(r.psnr_env_only >= 33.0, "{id}: {r:?}");
        let s = read_shading(&data, id).unwrap();
        assert_eq!(s.base.shape(), &[6, 32, 32, 3]);
        assert!(s.base.to_vec_f64().unwrap().iter().all(|&v| v > 0.0));
        assert_eq!(s.views.len(), VIEWS.split(',').count());
        for (_, occ, ind) in &s.views {
            assert_eq!((occ.width, occ.height, occ.channels), (32, 32, 1));
            assert_eq!((ind.width, ind.height, ind.channels), (32, 32, 3));
        }
    }
    assert!(read_result(&data, "0/obj_00002").unwrap().is_none());
    assert!(!shading_dir(&data, "0/obj_00002")
        .join("result.json")
        .exists());
    let selected = std::fs::read_to_string(data.join("shading_selected.txt")).unwrap();
    assert_eq!(selected.split_whitespace().collect::<Vec<_>>(), good);
    let report = std::fs::read_to_string(data.join("shading_report.jsonl")).unwrap();
    assert_eq!(report.lines().count(), 2);

    // Rerun: the finished instances are skipped, the broken one is tried (and fails) again.
    let (ok, err) = prep(&data);
    assert!(!ok);
    assert!(err.contains("0 done, 2 already done, 1 failed"), "{err}");
    assert_eq!(
        std::fs::read_to_string(data.join("shading_report.jsonl"))
            .unwrap()
            .lines()
            .count(),
        2
    );
    // Bad settings are refused by name.
    let (ok, err) = lgaa(&["prep-shading", "--data", d, "--env-res", "24"]);
    assert!(!ok && err.contains("cube size 24"), "{err}");
    let _ = std::fs::remove_dir_all(&data);
}
