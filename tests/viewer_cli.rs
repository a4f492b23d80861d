//! `lgaa view` end to end: the page it writes, opened from disk (file://) in headless Chromium
//! (`tests/js/view_glb.mjs`, playwright-core driving Debian's `chromium`), against `lgaa
//! render-mesh` — our own rasterizer, which shares no code with three.js — at the same
//! G-Objaverse cameras.
//!
//! The object: two textured boxes (one large, one small stuck to a corner: no mirror symmetry, so a
//! wrong axis in the z-up → y-up or OpenCV → three.js camera conversion changes the silhouette);
//! each face maps the whole 16 × 16 texture of 4 × 4 constant blocks. The cameras: an orbit pose, a
//! view from below, and a closer camera rolled about its axis (which a look-at with an up vector
//! would not reproduce).
//!
//! - three.js made a `MeshStandardMaterial` with an sRGB base-colour map and one texture as both
//!   metalness and roughness map (`view_glb.mjs`);
//! - coverage: the page's alpha (> ½) against render-mesh's `NNN_alpha.png`, IoU ≥ 0.97 per view;
//! - colour: unlit (the base-colour map alone), inside albedo blocks, against render-mesh's
//!   `NNN_albedo.png` (the texture's bytes there);
//! - the page links the turntable frames of `../turntable` with their cameras;
//! - bad inputs fail naming the file (these need no browser).

use lgaa_mesh::TexturedMesh;
use lgaa_render::Camera;
use std::path::{Path, PathBuf};
use std::process::Command;

const SIZE: usize = 128;
/// The mr texture: R 255, G roughness, B metallic.
const MR: [u8; 3] = [255, 150, 40];

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lgaa-viewer-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn lgaa(args: &[&str], envs: &[(&str, &Path)]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lgaa"));
    c.args(args).env("RAYON_NUM_THREADS", "2");
    for (k, v) in envs {
        c.env(k, v);
    }
    c.output().expect("run lgaa")
}

fn block_colour(bx: usize, by: usize) -> [u8; 3] {
    [
        (30 + 55 * bx) as u8,
        (20 + 60 * by) as u8,
        (220 - 25 * (bx + by)) as u8,
    ]
}

/// Adds the axis-aligned box `lo..hi` to `m`: per face 4 vertices with the face normal and uvs
/// spanning the whole texture.
fn add_box(m: &mut TexturedMesh, lo: [f64; 3], hi: [f64; 3]) {
    for axis in 0..3 {
        for sign in [-1.0f64, 1.0] {
            let mut n = [0.0; 3];
            n[axis] = sign;
            let mut t1 = [0.0; 3];
            t1[(axis + 1) % 3] = 1.0;
            let t2 = [
                n[1] * t1[2] - n[2] * t1[1],
                n[2] * t1[0] - n[0] * t1[2],
                n[0] * t1[1] - n[1] * t1[0],
            ];
            let base = m.positions.len() as u32;
            for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let p: [f64; 3] = std::array::from_fn(|k| {
                    let (c, h) = ((lo[k] + hi[k]) / 2.0, (hi[k] - lo[k]) / 2.0);
                    c + (n[k] + a * t1[k] + b * t2[k]) * h
                });
                m.positions.push(p.map(|x| x as f32));
                m.normals.push(n.map(|x| x as f32));
                m.uvs
                    .push([(a + 1.0) / 2.0, (1.0 - b) / 2.0].map(|x| x as f32));
            }
            m.faces.push([base, base + 1, base + 2]);
            m.faces.push([base, base + 2, base + 3]);
        }
    }
}

fn two_boxes() -> TexturedMesh {
    let mut m = TexturedMesh {
        positions: vec![],
        normals: vec![],
        uvs: vec![],
        faces: vec![],
        albedo: image::RgbImage::from_fn(16, 16, |x, y| {
            image::Rgb(block_colour(x as usize / 4, y as usize / 4))
        }),
        mr: image::RgbImage::from_pixel(4, 4, image::Rgb(MR)),
    };
    add_box(&mut m, [-0.4, -0.3, -0.3], [0.3, 0.35, 0.2]);
    add_box(&mut m, [0.1, 0.2, 0.1], [0.45, 0.5, 0.45]);
    m
}

fn cameras() -> Vec<Camera> {
    let fov = 39.6f64.to_radians();
    let a = Camera::orbit(25f64.to_radians(), 35f64.to_radians(), 2.0, fov, SIZE, SIZE).unwrap();
    let below = Camera::orbit(
        -30f64.to_radians(),
        200f64.to_radians(),
        2.0,
        fov,
        SIZE,
        SIZE,
    )
    .unwrap();
    // Rolled by 25° about the view axis, and closer.
    let o = Camera::orbit(
        10f64.to_radians(),
        -70f64.to_radians(),
        1.7,
        fov,
        SIZE,
        SIZE,
    )
    .unwrap();
    let c2w = o.r_cw.transpose();
    let (s, c) = 25f64.to_radians().sin_cos();
    let x = c * c2w.x_axis + s * c2w.y_axis;
    let y = -s * c2w.x_axis + c * c2w.y_axis;
    let rolled = Camera::from_pose(
        glam::DMat3::from_cols(x, y, c2w.z_axis),
        o.centre(),
        fov,
        fov,
        SIZE,
        SIZE,
    )
    .unwrap();
    vec![a, below, rolled]
}

/// The node_modules folder holding the test's packages (three, playwright-core), as
/// `tests/js/view_glb.mjs` finds it.
fn node_modules() -> PathBuf {
    let mut places = vec![];
    if let Some(m) = std::env::var_os("LGAA_NODE_MODULES") {
        places.push(PathBuf::from(m));
    }
    if let Some(h) = std::env::var_os("HOME") {
        places.push(PathBuf::from(h).join(".cache/lgaa/node/node_modules"));
    }
    places.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/js/node_modules"));
    places
        .iter()
        .find(|d| d.join("three").is_dir() && d.join("playwright-core").is_dir())
        .cloned()
        .unwrap_or_else(|| {
            panic!(
                "three and playwright-core not found in {places:?}: run .ci/run, or \
                 `npm ci --prefix ~/.cache/lgaa/node` with tests/js/package*.json copied there"
            )
        })
}

fn chromium() -> PathBuf {
    let p = std::env::var_os("LGAA_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    assert!(
        p.exists(),
        "{} not found: the viewer test needs Debian's Chromium, `apt-get install chromium` \
         (.ci/run installs it), or LGAA_CHROMIUM pointing at a Chromium",
        p.display()
    );
    p
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

fn gray(img: &image::DynamicImage) -> image::GrayImage {
    img.to_luma8()
}

#[test]
fn page_renders_the_glb_as_render_mesh_does() {
    let chromium = chromium();
    let modules = node_modules();
    let root = tmp("page");
    let mesh_dir = root.join("mesh");
    std::fs::create_dir_all(&mesh_dir).unwrap();
    let mesh = two_boxes();
    lgaa_mesh::glb::save_glb(mesh_dir.join("mesh.glb"), &mesh).unwrap();
    let glb = mesh_dir.join("mesh.glb");

    // The reference: render-mesh at the cameras.
    let cams: Vec<serde_json::Value> = cameras().iter().map(|c| c.to_gobjaverse_value()).collect();
    let cams_file = root.join("cameras.json");
    std::fs::write(&cams_file, serde_json::to_vec(&cams).unwrap()).unwrap();
    // An environment that changes with longitude: one bright quarter, a brighter sky than ground.
    let env = root.join("quarter.hdr");
    image::DynamicImage::from(image::Rgb32FImage::from_fn(64, 32, |x, y| {
        let sky = if y < 16 { 1.0 } else { 0.5 };
        if x < 16 {
            image::Rgb([4.0 * sky, 3.0 * sky, 1.5 * sky])
        } else {
            image::Rgb([0.1 * sky, 0.12 * sky, 0.2 * sky])
        }
    }))
    .save_with_format(&env, image::ImageFormat::Hdr)
    .unwrap();
    // The references: render-mesh at the cameras, relit under that environment as it is and
    // turned by 90°, 180° and 270° about z.
    let rotations = [0, 90, 180, 270];
    for rot in rotations {
        let out = root.join(format!("reference-{rot}"));
        let o = lgaa(
            &[
                "render-mesh",
                "--mesh",
                glb.to_str().unwrap(),
                "--camera",
                cams_file.to_str().unwrap(),
                "--size",
                &SIZE.to_string(),
                "--env",
                env.to_str().unwrap(),
                "--env-res",
                "64",
                "--rotate-env",
                &rot.to_string(),
                "--out",
                out.to_str().unwrap(),
            ],
            &[],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let reference = root.join("reference-0");
    // A turntable where `lgaa generate --mesh` puts it: OUT/turntable next to OUT/mesh.
    let o = lgaa(
        &[
            "render-mesh",
            "--mesh",
            glb.to_str().unwrap(),
            "--orbit",
            "3",
            "--size",
            "32",
            "--out",
            root.join("turntable").to_str().unwrap(),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let o = lgaa(
        &["view", mesh_dir.to_str().unwrap()],
        &[("LGAA_THREE", &modules.join("three"))],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let page = mesh_dir.join("index.html");
    // The same mesh under the environment, from another folder (--glb).
    let env_dir = root.join("env");
    std::fs::create_dir_all(&env_dir).unwrap();
    let o = lgaa(
        &[
            "view",
            env_dir.to_str().unwrap(),
            "--glb",
            glb.to_str().unwrap(),
            "--env",
            env.to_str().unwrap(),
        ],
        &[("LGAA_THREE", &modules.join("three"))],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let html = std::fs::read_to_string(&page).unwrap();
    for k in 0..3 {
        assert!(
            html.contains(&format!("\"src\":\"../turntable/{k:03}_colour.png\"")),
            "turntable frame {k} not linked"
        );
    }

    let (shots, env_shots) = (root.join("shots"), root.join("env-shots"));
    let o = Command::new("node")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/js/view_glb.mjs"))
        .arg(&cams_file)
        .arg(SIZE.to_string())
        .args([&page, &shots, &env_dir.join("index.html"), &env_shots])
        .env("LGAA_NODE_MODULES", &modules)
        .env("LGAA_CHROMIUM", &chromium)
        .output()
        .expect("run node (apt-get install nodejs)");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "view_glb.mjs failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    eprintln!("{report:#}");
    for page in report["pages"].as_array().unwrap() {
        assert_eq!(page["material"], "MeshStandardMaterial");
        assert_eq!(page["srgb_colour_space"], true);
        assert_eq!(page["metalness_map_is_roughness_map"], true);
        assert_eq!(page["environment"], true);
        assert_eq!(page["vertices"], mesh.positions.len());
        // The page asks for nothing but itself (and the linked turntable images).
        let messages = page["messages"].as_array().unwrap();
        assert!(
            messages
                .iter()
                .all(|m| !m.as_str().unwrap().starts_with("request:")
                    && !m.as_str().unwrap().starts_with("pageerror")),
            "{messages:?}"
        );
    }

    for (v, _) in cams.iter().enumerate() {
        let lit = image::open(shots.join(format!("{v:03}_lit.png")))
            .unwrap()
            .to_rgba8();
        let unlit = image::open(shots.join(format!("{v:03}_unlit.png")))
            .unwrap()
            .to_rgba8();
        let alpha = gray(&image::open(reference.join(format!("{v:03}_alpha.png"))).unwrap());
        let albedo = image::open(reference.join(format!("{v:03}_albedo.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(lit.dimensions(), (SIZE as u32, SIZE as u32));
        let (mut inter, mut union, mut ours, mut theirs) = (0usize, 0usize, 0usize, 0usize);
        // Pixels the page's multisampling covers mostly (≥ 5/8) or barely (≤ 3/8) where
        // render-mesh's pixel centre says the opposite: a shift or scale would make many.
        let mut clear_misses = 0usize;
        for (x, y, p) in lit.enumerate_pixels() {
            let a = p[3] > 127;
            let b = alpha.get_pixel(x, y)[0] > 127;
            inter += (a && b) as usize;
            union += (a || b) as usize;
            ours += a as usize;
            theirs += b as usize;
            clear_misses += ((p[3] >= 160 && !b) || (p[3] <= 96 && b)) as usize;
        }
        let iou = inter as f64 / union as f64;
        eprintln!(
            "view {v}: coverage IoU {iou:.4} ({ours} page pixels, {theirs} render-mesh pixels, \
             {clear_misses} disagreeing away from half-covered pixels)"
        );
        assert!(theirs > 1500, "view {v}: the object covers {theirs} pixels");
        assert!(iou >= 0.97, "view {v}: coverage IoU {iou:.4} < 0.97");
        assert!(
            clear_misses * 200 <= union,
            "view {v}: {clear_misses} pixels disagree clearly"
        );

        // Colour, unlit: where render-mesh's albedo is one block's colour over a 5 × 5
        // neighbourhood (so filtering and a sub-pixel shift cannot mix blocks), the page's pixel
        // is that colour.
        let (w, h) = (SIZE as i64, SIZE as i64);
        let (mut n, mut close, mut worst) = (0usize, 0usize, 0u8);
        for y in 2..h - 2 {
            for x in 2..w - 2 {
                let c = albedo.get_pixel(x as u32, y as u32).0;
                let flat = (-2..=2).all(|dy| {
                    (-2..=2).all(|dx| {
                        let (xx, yy) = ((x + dx) as u32, (y + dy) as u32);
                        alpha.get_pixel(xx, yy)[0] == 255 && albedo.get_pixel(xx, yy).0 == c
                    })
                });
                if !flat {
                    continue;
                }
                let p = unlit.get_pixel(x as u32, y as u32).0;
                let d = (0..3).map(|k| p[k].abs_diff(c[k])).max().unwrap();
                n += 1;
                close += (d <= 3) as usize;
                worst = worst.max(d);
            }
        }
        eprintln!("view {v}: {n} flat albedo pixels, {close} within 3/255, worst {worst}/255");
        assert!(n > 200, "view {v}: only {n} flat albedo pixels");
        assert!(
            close as f64 >= 0.98 * n as f64,
            "view {v}: only {close} of {n} unlit pixels within 3/255 of the texture (worst {worst})"
        );

        // Lighting under --env: three.js's PMREM and BRDF are not our split-sum, so no per-pixel
        // bound, but a mean one (luminance, 8-bit) over the pixels both cover; and the page's
        // shading must follow render-mesh's under the environment as given better than under
        // it turned by 90°, 180° or 270° (which faces the bright quarter lights depends on the
        // turn), which checks the page's lat-long orientation.
        let env_lit = image::open(env_shots.join(format!("{v:03}_lit.png")))
            .unwrap()
            .to_rgba8();
        let (mut corr, mut mean_diff) = (vec![], 0.0);
        for rot in rotations {
            let shaded = image::open(root.join(format!("reference-{rot}/{v:03}_shaded.png")))
                .unwrap()
                .to_rgb8();
            let (mut a, mut b) = (vec![], vec![]);
            for (x, y, p) in env_lit.enumerate_pixels() {
                if p[3] == 255 && alpha.get_pixel(x, y)[0] == 255 {
                    let q = shaded.get_pixel(x, y);
                    a.push((p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0);
                    b.push((q[0] as f64 + q[1] as f64 + q[2] as f64) / 3.0);
                }
            }
            if rot == 0 {
                mean_diff =
                    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len() as f64;
            }
            corr.push(pearson(&a, &b));
        }
        eprintln!(
            "view {v}: under --env, mean |page − render-mesh| {mean_diff:.2}/255; shading \
             correlation with render-mesh --rotate-env 0/90/180/270: {corr:.3?}"
        );
        assert!(
            mean_diff <= 6.0,
            "view {v}: mean shading difference {mean_diff:.2}/255"
        );
        let best_other = corr[1..].iter().cloned().fold(f64::MIN, f64::max);
        assert!(
            corr[0] > 0.8 && corr[0] > best_other + 0.1,
            "view {v}: correlations {corr:?}"
        );
    }
    if std::env::var_os("LGAA_KEEP").is_none() {
        std::fs::remove_dir_all(&root).ok();
    }
}

#[test]
fn view_reports_bad_inputs_by_name() {
    let dir = tmp("bad");
    let run = |args: &[&str], envs: &[(&str, &Path)]| {
        let o = lgaa(args, envs);
        assert!(!o.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let d = dir.to_str().unwrap();
    // No mesh.glb in the folder.
    let e = run(&["view", d], &[]);
    assert!(e.contains("mesh.glb") && e.contains("no such file"), "{e}");
    // Not a GLB, and a truncated one.
    let obj = dir.join("mesh.glb");
    std::fs::write(&obj, "v 0 0 0\n").unwrap();
    let e = run(&["view", d], &[]);
    assert!(e.contains("mesh.glb") && e.contains("not a GLB"), "{e}");
    let good = lgaa_mesh::glb::write_glb(&two_boxes()).unwrap();
    std::fs::write(&obj, &good[..good.len() - 8]).unwrap();
    let e = run(&["view", d], &[]);
    assert!(e.contains("mesh.glb") && e.contains("truncated"), "{e}");
    std::fs::write(&obj, &good).unwrap();
    // An --env that is not a Radiance HDR.
    let exr = dir.join("env.exr");
    std::fs::write(&exr, b"v/1\x01junk").unwrap();
    let e = run(&["view", d, "--env", exr.to_str().unwrap()], &[]);
    assert!(e.contains("env.exr") && e.contains("Radiance"), "{e}");
    // $LGAA_THREE naming a folder without three.js.
    let e = run(&["view", d], &[("LGAA_THREE", &dir)]);
    assert!(
        e.contains("LGAA_THREE") && e.contains("npm install --prefix ~/.cache/lgaa/node three@"),
        "{e}"
    );
    // Not a folder.
    let e = run(&["view", obj.to_str().unwrap()], &[]);
    assert!(e.contains("not a folder"), "{e}");
    assert!(!dir.join("index.html").exists());
    std::fs::remove_dir_all(&dir).ok();
}
