//! `lgaa metrics` end to end: values against an independent computation, and its input errors.

mod common;
use common::fixtures_dir;
use std::process::Command;

fn lgaa(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn metrics_prints_psnr_ssim_and_lpips_as_json() {
    let (a, b) = (
        fixtures_dir().join("lpips/ex_ref.png"),
        fixtures_dir().join("lpips/ex_p1.png"),
    );
    let (ok, stdout, stderr) = lgaa(&["metrics", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    // PSNR by hand from the 8-bit pixels.
    let (ia, ib) = (
        image::open(&a).unwrap().to_rgb8(),
        image::open(&b).unwrap().to_rgb8(),
    );
    let mse: f64 = ia
        .as_raw()
        .iter()
        .zip(ib.as_raw())
        .map(|(&x, &y)| ((x as f64 - y as f64) / 255.0).powi(2))
        .sum::<f64>()
        / ia.as_raw().len() as f64;
    let psnr = -10.0 * mse.log10();
    assert!(
        (v["psnr"].as_f64().unwrap() - psnr).abs() < 1e-4,
        "{v} vs {psnr}"
    );
    assert_eq!(format!("{:.3}", v["lpips_alex"].as_f64().unwrap()), "0.138");
    for k in ["ssim_3dgs", "ssim_kornia", "lpips_vgg"] {
        let x = v[k].as_f64().unwrap();
        assert!(x.is_finite() && (0.0..=1.0).contains(&x), "{k} = {x}");
    }
}

#[test]
fn metrics_rejects_mismatched_images() {
    let dir = std::env::temp_dir().join(format!("lgaa-metrics-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rgb = dir.join("rgb.png");
    let rgba = dir.join("rgba.png");
    let small = dir.join("small.png");
    image::RgbImage::new(40, 40).save(&rgb).unwrap();
    image::RgbaImage::new(40, 40).save(&rgba).unwrap();
    image::RgbImage::new(40, 32).save(&small).unwrap();
    let p = |x: &std::path::Path| x.to_str().unwrap().to_string();
    let (ok, _, e) = lgaa(&["metrics", &p(&rgb), &p(&small)]);
    assert!(!ok && e.contains("40×40") && e.contains("40×32"), "{e}");
    let (ok, _, e) = lgaa(&["metrics", &p(&rgb), &p(&rgba)]);
    assert!(!ok && e.contains("3 channels") && e.contains("4"), "{e}");
    std::fs::write(dir.join("bad.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let (ok, _, e) = lgaa(&["metrics", &p(&rgb), &p(&dir.join("bad.png"))]);
    assert!(!ok && e.contains("bad.png"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `--mask` against tests/reference/metrics_reference.py: PSNR over the masked pixels (numpy),
/// both SSIM maps averaged over them (kornia, the 3DGS formula in torch) and LPIPS with the outside
/// set to white (the `lpips` package); identical images report PSNR as the JSON string "inf".
#[test]
fn masked_metrics_match_the_reference_and_identical_images_are_inf() {
    let f =
        lgaa_tensor::safetensors::load(fixtures_dir().join("metrics_mask.safetensors")).unwrap();
    let mask = f.get("mask").unwrap();
    let (h, w) = (mask.shape()[0], mask.shape()[1]);
    let m = mask.to_vec::<f32>().unwrap();
    let dir = std::env::temp_dir().join(format!("lgaa-metrics-mask-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mpath = dir.join("mask.png");
    image::GrayImage::from_fn(w as u32, h as u32, |x, y| {
        image::Luma([if m[y as usize * w + x as usize] > 0.5 {
            255
        } else {
            0
        }])
    })
    .save(&mpath)
    .unwrap();
    let (a, b) = (
        fixtures_dir().join("lpips/ex_ref.png"),
        fixtures_dir().join("lpips/ex_p1.png"),
    );
    let (ok, stdout, stderr) = lgaa(&[
        "metrics",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--mask",
        mpath.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    for (k, tol) in [
        ("psnr", 1e-6),
        ("ssim_kornia", 1e-5),
        ("ssim_3dgs", 1e-5),
        ("lpips_vgg", 1e-4),
        ("lpips_alex", 1e-4),
    ] {
        let want = f.get(k).unwrap().to_scalar_f64().unwrap();
        let got = v[k].as_f64().unwrap();
        assert!(
            (got - want).abs() <= tol * want.abs().max(1.0),
            "{k}: ours {got}, reference {want}"
        );
    }
    let (ok, stdout, stderr) = lgaa(&["metrics", a.to_str().unwrap(), a.to_str().unwrap()]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["psnr"], "inf", "{v}");
    assert_eq!(v["mse"], 0.0, "{v}");
    std::fs::remove_dir_all(&dir).ok();
}
