//! `lgaa render` end to end through the binary: a `.ply` of the splat sphere (radius 0.5) rendered
//! from an orbit and from a G-Objaverse camera file writes every image, the alpha is opaque on the
//! object and zero off it, the depth EXR holds the sphere's front depth; bad inputs fail with an
//! error naming the problem.

use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lgaa-render-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sphere_ply(dir: &Path) -> PathBuf {
    let p = dir.join("sphere.ply");
    lgaa_render::scenes::sphere(8192, 0.5)
        .write_ply(&p)
        .unwrap();
    p
}

fn lgaa(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(args)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("run lgaa")
}

const IMAGES: [&str; 8] = [
    "colour.png",
    "albedo.png",
    "metallic.png",
    "roughness.png",
    "alpha.png",
    "normal.png",
    "depth.exr",
    "normal.exr",
];

#[test]
fn render_orbit_writes_every_image_with_alpha_on_the_object() {
    let dir = tmp("orbit");
    let ply = sphere_ply(&dir);
    let out = dir.join("out");
    let o = lgaa(&[
        "render",
        "--splats",
        ply.to_str().unwrap(),
        "--orbit",
        "4",
        "--size",
        "48",
        "--radius",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        o.status.success(),
        "lgaa render failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("4/4 views") && stderr.contains("views/s") && stderr.contains("ETA"),
        "progress bar: {stderr}"
    );
    for v in 0..4 {
        for name in IMAGES {
            let p = out.join(format!("{v:03}_{name}"));
            assert!(p.is_file(), "{} missing", p.display());
        }
        let alpha = image::open(out.join(format!("{v:03}_alpha.png")))
            .unwrap()
            .to_luma8();
        assert_eq!(alpha.dimensions(), (48, 48));
        // The sphere (radius 0.5 at distance 2, FoV 39.6°: ~18 px radius) covers the centre.
        assert!(
            alpha.get_pixel(24, 24)[0] >= 250,
            "view {v}: alpha at the centre {}",
            alpha.get_pixel(24, 24)[0]
        );
        assert_eq!(alpha.get_pixel(1, 1)[0], 0, "view {v}: alpha in the corner");
        let colour = image::open(out.join(format!("{v:03}_colour.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(
            colour.get_pixel(1, 1).0,
            [255, 255, 255],
            "white background in the corner"
        );
        let depth = image::open(out.join(format!("{v:03}_depth.exr")))
            .unwrap()
            .to_rgba32f();
        let d = depth.get_pixel(24, 24)[0];
        assert!(
            (d - 1.5).abs() < 0.05,
            "view {v}: centre depth {d}, the sphere's front is at 1.5"
        );
        assert_eq!(depth.get_pixel(1, 1)[3], 0.0);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn render_gobjaverse_camera_file() {
    let dir = tmp("camera");
    let ply = sphere_ply(&dir);
    // A camera at (0, −2, 0) looking along +y, z up (OpenCV axes: x right, y down = −z).
    let cam = r#"[{"x":[1,0,0],"y":[0,0,-1],"z":[0,1,0],"origin":[0,-2,0],"x_fov":0.6911,"y_fov":0.6911}]"#;
    let cam_path = dir.join("cam.json");
    std::fs::write(&cam_path, cam).unwrap();
    let out = dir.join("out");
    let o = lgaa(&[
        "render",
        "--splats",
        ply.to_str().unwrap(),
        "--camera",
        cam_path.to_str().unwrap(),
        "--size",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let alpha = image::open(out.join("000_alpha.png")).unwrap().to_luma8();
    assert!(alpha.get_pixel(16, 16)[0] >= 250);
    // Facing the camera the world normal is −y: (n + 1)/2 ≈ (0.5, 0, 0.5).
    let n = image::open(out.join("000_normal.png")).unwrap().to_rgb8();
    let p = n.get_pixel(16, 16).0;
    assert!(
        p[1] < 20 && (p[0] as i32 - 128).abs() < 20 && (p[2] as i32 - 128).abs() < 20,
        "normal colour {p:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn render_reports_bad_files_and_arguments() {
    let dir = tmp("errors");
    let ply = sphere_ply(&dir);
    let ply = ply.to_str().unwrap();
    let out = dir.join("out");
    let out = out.to_str().unwrap();
    let missing = dir.join("missing.ply");
    let not_ply = dir.join("not.ply");
    std::fs::write(&not_ply, "hello").unwrap();
    let bad_json = dir.join("bad.json");
    std::fs::write(&bad_json, r#"{"x":[1,0,0]}"#).unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "--splats",
                missing.to_str().unwrap(),
                "--orbit",
                "2",
                "--out",
                out,
            ],
            "missing.ply",
        ),
        (
            vec![
                "--splats",
                not_ply.to_str().unwrap(),
                "--orbit",
                "2",
                "--out",
                out,
            ],
            "not a PLY",
        ),
        (
            vec![
                "--splats",
                ply,
                "--camera",
                bad_json.to_str().unwrap(),
                "--out",
                out,
            ],
            "missing field `y`",
        ),
        (
            vec![
                "--splats",
                ply,
                "--orbit",
                "2",
                "--camera",
                bad_json.to_str().unwrap(),
                "--out",
                out,
            ],
            "not both",
        ),
        (vec!["--splats", ply, "--out", out], "--camera or --orbit"),
        (
            vec!["--splats", ply, "--orbit", "0", "--out", out],
            "at least 1",
        ),
        (
            vec!["--splats", ply, "--orbit", "x", "--out", out],
            "not a valid number",
        ),
        (
            vec!["--splats", ply, "--orbit", "2", "--size", "0", "--out", out],
            "--size",
        ),
        (
            vec![
                "--splats", ply, "--orbit", "2", "--fov", "200", "--out", out,
            ],
            "--fov",
        ),
        (
            vec![
                "--splats",
                ply,
                "--orbit",
                "2",
                "--background",
                "red",
                "--out",
                out,
            ],
            "--background",
        ),
        (vec!["--splats", ply, "--orbit", "2"], "--out is required"),
        (
            vec!["--splats", ply, "--orbit", "2", "--out", out, "--bogus"],
            "unknown option `--bogus`",
        ),
    ];
    for (args, needle) in cases {
        let mut full = vec!["render"];
        full.extend(&args);
        let o = lgaa(&full);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(
            stderr.contains(needle),
            "{args:?}: expected {needle:?} in: {stderr}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
