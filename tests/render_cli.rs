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
        // NNN.json is the view's camera: it reads back as the orbit camera that rendered it.
        let text = std::fs::read_to_string(out.join(format!("{v:03}.json"))).unwrap();
        let cam = lgaa_render::Camera::from_gobjaverse_json(&text, 48, 48).unwrap();
        let az = 2.0 * std::f64::consts::PI * v as f64 / 4.0;
        let want =
            lgaa_render::Camera::orbit(20f64.to_radians(), az, 2.0, 39.6f64.to_radians(), 48, 48)
                .unwrap();
        let r = (cam.r_cw - want.r_cw).to_cols_array();
        let gap = r.iter().fold(0f64, |m, x| m.max(x.abs()))
            + (cam.t_cw - want.t_cw).abs().max_element()
            + (cam.fx - want.fx).abs()
            + (cam.cx - want.cx).abs();
        assert!(
            gap < 1e-9,
            "view {v}: camera JSON differs from the orbit camera by {gap}"
        );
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
            "invalid value 'x' for '--orbit <N>'",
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
        (
            vec!["--splats", ply, "--orbit", "2"],
            "required arguments were not provided:\n  --out <DIR>",
        ),
        (
            vec!["--splats", ply, "--orbit", "2", "--out", out, "--bogus"],
            "unexpected argument '--bogus'",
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

/// Under a uniform environment `L`, split-sum shading is `L·(a·(1 − m) + F0·A + B)` for every normal
/// and view (irradiance and prefiltered radiance are both `L`), with `(A, B)` the LUT at `(n·v, r)`:
/// `NNN_shaded.png` must equal it, computed here from the written G-buffer images.
#[test]
fn render_env_relights_under_a_uniform_environment() {
    use lgaa_autodiff::Var;
    use lgaa_shading::{lut_lookup, BrdfLut};
    use lgaa_tensor::Tensor;
    let dir = tmp("env");
    let ply = sphere_ply(&dir);
    let env = dir.join("uniform.exr");
    let l = 0.6f32;
    image::DynamicImage::from(image::Rgb32FImage::from_pixel(64, 32, image::Rgb([l; 3])))
        .save_with_format(&env, image::ImageFormat::OpenExr)
        .unwrap();
    let out = dir.join("out");
    let o = lgaa(&[
        "render",
        "--splats",
        ply.to_str().unwrap(),
        "--orbit",
        "1",
        "--size",
        "40",
        "--env",
        env.to_str().unwrap(),
        "--env-res",
        "64",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let png = |n: &str| image::open(out.join(format!("000_{n}"))).unwrap();
    let shaded = png("shaded.png").to_rgb8();
    let albedo = png("albedo.png").to_rgb8();
    let (metallic, rough, alpha) = (
        png("metallic.png").to_luma8(),
        png("roughness.png").to_luma8(),
        png("alpha.png").to_luma8(),
    );
    let normal = png("normal.exr").to_rgba32f();
    let cam =
        lgaa_render::Camera::orbit(20f64.to_radians(), 0.0, 2.0, 39.6f64.to_radians(), 40, 40)
            .unwrap();
    let lut = BrdfLut::global();
    let decode = |v: f32| {
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    };
    let encode = |v: f32| {
        let v = v.clamp(0.0, 1.0);
        if v <= 0.0031308 {
            12.92 * v
        } else {
            1.055 * v.powf(1.0 / 2.4) - 0.055
        }
    };
    let (mut checked, mut worst) = (0, 0.0f32);
    for y in 0..40u32 {
        for x in 0..40u32 {
            if alpha.get_pixel(x, y)[0] < 255 {
                continue;
            }
            let n = normal.get_pixel(x, y);
            let o = cam.centre();
            let d = (cam.unproject(x as f64 + 0.5, y as f64 + 0.5, 1.0) - o).normalize();
            let nv = -(n[0] as f64 * d.x + n[1] as f64 * d.y + n[2] as f64 * d.z);
            let m = metallic.get_pixel(x, y)[0] as f32 / 255.0;
            let r = rough.get_pixel(x, y)[0] as f64 / 255.0;
            let t = |v: f64| Var::constant(Tensor::from_vec(vec![v], &[1, 1, 1, 1]).unwrap());
            let ab = lut_lookup(&lut, &t(nv.max(1e-4)), &t(r))
                .unwrap()
                .value()
                .to_vec_f64()
                .unwrap();
            for c in 0..3 {
                let a = decode(albedo.get_pixel(x, y)[c] as f32 / 255.0);
                let f0 = 0.04 * (1.0 - m) + m * a;
                let want = encode(l * (a * (1.0 - m) + f0 * ab[0] as f32 + ab[1] as f32));
                let got = shaded.get_pixel(x, y)[c] as f32 / 255.0;
                worst = worst.max((got - want).abs());
            }
            checked += 1;
        }
    }
    assert!(checked > 200, "only {checked} opaque pixels");
    // 8-bit inputs (albedo, metallic, roughness) and output: a few levels of 1/255.
    assert!(worst <= 3.0 / 255.0, "worst error {worst}");
    // A bad environment is refused by name.
    let bad = dir.join("bad.exr");
    image::DynamicImage::from(image::Rgb32FImage::from_pixel(30, 30, image::Rgb([1.0; 3])))
        .save_with_format(&bad, image::ImageFormat::OpenExr)
        .unwrap();
    let o = lgaa(&[
        "render",
        "--splats",
        ply.to_str().unwrap(),
        "--orbit",
        "1",
        "--env",
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("2:1"), "{err}");
}
