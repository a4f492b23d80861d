//! `lgaa mesh` through the binary: the whole geometry half on a splat sphere (files, report,
//! watertight output near the analytic sphere), each stage's sub-command on files other tools
//! write (`lgaa render` folders, a NumPy volume, a PLY point set), and bad inputs failing with an
//! error that names the file, key or stage.

use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lgaa-mesh-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn lgaa(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lgaa"))
        .args(args)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("run lgaa")
}

fn ok(o: &std::process::Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn fails_with(o: &std::process::Output, needles: &[&str]) {
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "expected a failure, got success: {e}");
    for n in needles {
        assert!(e.contains(n), "error should mention `{n}`: {e}");
    }
    assert!(!e.contains("panicked"), "a panic: {e}");
}

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn sphere_ply(dir: &Path, radius: f64) -> PathBuf {
    let p = dir.join("sphere.ply");
    lgaa_render::scenes::sphere(20_000, radius)
        .write_ply(&p)
        .unwrap();
    p
}

fn radii(mesh: &lgaa_mesh::TriMesh) -> (f64, f64) {
    mesh.vertices
        .iter()
        .map(|v| v.length())
        .fold((f64::INFINITY, 0.0), |(lo, hi), r| (lo.min(r), hi.max(r)))
}

#[test]
fn mesh_writes_a_watertight_sphere_and_its_report() {
    let dir = tmp("full");
    let ply = sphere_ply(&dir, 0.35);
    let out = dir.join("out");
    let cfg = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/mesh-tiny.toml");
    let o = lgaa(&[
        "mesh",
        "--splats",
        ply.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--set",
        "rig.size=128",
        "--set",
        "remesh.size=128",
        "--set",
        "remesh.iters=20",
        "--keep-stages",
    ]);
    ok(&o, "lgaa mesh");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("ETA") || stderr.contains("steps"),
        "progress: {stderr}"
    );
    let m = lgaa_mesh::ply::read_mesh(out.join("mesh.ply")).unwrap();
    assert!(m.topology().is_watertight());
    // At the 128² remeshing targets a pixel covers 0.0093 at the object: the mean radius within
    // two pixels, every vertex within five (20 iterations leave the surface a little rough).
    let (lo, hi) = radii(&m);
    let mean = m.vertices.iter().map(|v| v.length()).sum::<f64>() / m.vertices.len() as f64;
    assert!(
        (mean - 0.35).abs() < 0.0186 && lo > 0.3035 && hi < 0.3965,
        "radii {lo}..{hi}, mean {mean}, of a 0.35 sphere"
    );
    for s in ["tsdf", "clean", "hull", "remeshed"] {
        assert!(out.join(format!("stages/{s}.ply")).is_file(), "stage {s}");
    }
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("mesh.json")).unwrap()).unwrap();
    assert_eq!(j["settings"]["remesh"]["iters"], 20);
    assert_eq!(j["settings"]["rig"]["azimuths"], 8);
    assert_eq!(j["render"]["views"], 26);
    assert_eq!(j["remesh"]["loss"].as_array().unwrap().len(), 20);
    assert_eq!(j["output"]["watertight"], true);
    assert_eq!(j["output"]["F"], m.faces.len());
    // The texture half, without --mv: an atlas, baked textures at the tiny config's 512², no
    // refinement, and mesh.json says why.
    assert!(
        j["textures"]["refine_skipped"]
            .as_str()
            .unwrap()
            .contains("--mv"),
        "{j}"
    );
    assert!(j["textures"]["uv"]["charts"].as_u64().unwrap() > 0);
    for f in ["albedo.png", "mr.png", "valid_mask.png"] {
        let img = image::open(out.join(f)).unwrap();
        assert_eq!((img.width(), img.height()), (512, 512), "{f}");
    }
    // The asset: mesh.glb holds the remeshed surface (seams split its vertices) with the textures,
    // and the Khronos validator finds nothing wrong with it.
    let glb = lgaa_mesh::glb::load_glb(out.join("mesh.glb")).unwrap();
    assert_eq!(glb.faces.len(), m.faces.len());
    assert_eq!(
        glb.positions.len() as u64,
        j["textures"]["uv"]["vertices"].as_u64().unwrap()
    );
    assert_eq!(
        glb.albedo,
        image::open(out.join("albedo.png")).unwrap().to_rgb8()
    );
    // three.js is installed (CI does it), so the viewer page is written beside the asset.
    let page = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(
        page.contains("importmap"),
        "index.html is not the viewer page"
    );
    let report = khronos_validator(&out.join("mesh.glb"));
    assert_eq!(
        (
            report["issues"]["numErrors"].as_u64(),
            report["issues"]["numWarnings"].as_u64()
        ),
        (Some(0), Some(0)),
        "{report}"
    );

    // --geometry tsdf: the cleaned TSDF mesh, no hull, no remeshing.
    let out2 = dir.join("out-tsdf");
    let o = lgaa(&[
        "mesh",
        "--splats",
        ply.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--set",
        "rig.size=128",
        "--geometry",
        "tsdf",
    ]);
    ok(&o, "lgaa mesh --geometry tsdf");
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out2.join("mesh.json")).unwrap()).unwrap();
    assert_eq!(j["settings"]["geometry"], "tsdf");
    assert!(j["hull"].is_null() && j["remesh"].is_null(), "{j}");
    assert_eq!(j["output"]["F"], j["clean"]["F"]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn mesh_stages_run_on_files() {
    let dir = tmp("stages");
    // tsdf on what `lgaa render` writes: the visible cap of a 0.5 sphere.
    let ply = sphere_ply(&dir, 0.5);
    let views = dir.join("views");
    ok(
        &lgaa(&[
            "render",
            "--splats",
            ply.to_str().unwrap(),
            "--orbit",
            "8",
            "--size",
            "96",
            "--out",
            views.to_str().unwrap(),
        ]),
        "lgaa render",
    );
    let tsdf = dir.join("tsdf.ply");
    ok(
        &lgaa(&[
            "mesh",
            "tsdf",
            "--views",
            views.to_str().unwrap(),
            "--out",
            tsdf.to_str().unwrap(),
        ]),
        "lgaa mesh tsdf",
    );
    let m = lgaa_mesh::ply::read_mesh(&tsdf).unwrap();
    assert!(m.faces.len() > 1000, "{} faces", m.faces.len());
    // The median depth: the fused surface lies within 0.02 (2.5 voxels) of the sphere.
    let near = m
        .vertices
        .iter()
        .filter(|v| (v.length() - 0.5).abs() < 0.02)
        .count() as f64
        / m.vertices.len() as f64;
    let (lo, hi) = radii(&m);
    assert!(
        near > 0.95,
        "{near} of the vertices near the 0.5 sphere (radii {lo}..{hi})"
    );

    // mc on a NumPy volume: the signed distance to a sphere of radius 0.3 (spacing 0.1), centred
    // at the origin once `--origin` shifts the grid.
    let mc = dir.join("mc.ply");
    ok(
        &lgaa(&[
            "mesh",
            "mc",
            "--volume",
            fixtures().join("mesh_npy_sphere.npy").to_str().unwrap(),
            "--spacing",
            "0.1",
            "--origin",
            "-0.55,-0.45,-0.35",
            "--out",
            mc.to_str().unwrap(),
        ]),
        "lgaa mesh mc",
    );
    let m = lgaa_mesh::ply::read_mesh(&mc).unwrap();
    assert!(m.topology().is_watertight());
    let (lo, hi) = radii(&m);
    assert!(lo > 0.28 && hi < 0.301, "radii {lo}..{hi} of a 0.3 sphere");

    // hull of the cube's corners plus points inside it: the 8 corners, volume 0.6³.
    let pts: Vec<glam::DVec3> = (0..8)
        .map(|k| {
            glam::DVec3::new(
                if k & 1 == 0 { -0.3 } else { 0.3 },
                if k & 2 == 0 { -0.3 } else { 0.3 },
                if k & 4 == 0 { -0.3 } else { 0.3 },
            )
        })
        .chain((0..50).map(|k| glam::DVec3::splat(0.01 * k as f64 - 0.25)))
        .collect();
    let cloud = dir.join("cloud.ply");
    lgaa_mesh::ply::write_mesh(&cloud, &lgaa_mesh::TriMesh::new(pts, vec![])).unwrap();
    let hull = dir.join("hull.ply");
    ok(
        &lgaa(&[
            "mesh",
            "hull",
            cloud.to_str().unwrap(),
            hull.to_str().unwrap(),
        ]),
        "lgaa mesh hull",
    );
    let h = lgaa_mesh::ply::read_mesh(&hull).unwrap();
    assert_eq!(h.vertices.len(), 8);
    assert!(
        (h.signed_volume() - 0.216).abs() < 1e-12,
        "{}",
        h.signed_volume()
    );

    // remesh the hull against the render folder's normal and alpha maps: still watertight, and
    // its vertices move towards the 0.5 sphere the views show (the hull of 8 corners is a cube).
    let out = dir.join("remeshed.ply");
    let big: Vec<glam::DVec3> = h.vertices.iter().map(|v| *v * 1.5).collect();
    let cube = dir.join("cube.ply");
    lgaa_mesh::ply::write_mesh(&cube, &lgaa_mesh::TriMesh::new(big, h.faces.clone())).unwrap();
    ok(
        &lgaa(&[
            "mesh",
            "remesh",
            "--mesh",
            cube.to_str().unwrap(),
            "--targets",
            views.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--iters",
            "30",
            "--views-per-step",
            "4",
        ]),
        "lgaa mesh remesh",
    );
    let r = lgaa_mesh::ply::read_mesh(&out).unwrap();
    assert!(r.topology().is_watertight());
    assert!(r.vertices.len() > 8, "remeshing refines the cube");
    std::fs::remove_dir_all(&dir).ok();
}

/// `mesh uv` then `mesh export` on files: the hull of a sphere's points, unwrapped into an OBJ
/// whose faces are the mesh's (same positions, every uv in [0, 1]²), exported with textures into
/// a GLB the Khronos validator accepts.
#[test]
fn mesh_uv_and_export_make_a_valid_glb_from_a_ply() {
    let dir = tmp("uv");
    let pts: Vec<glam::DVec3> = (0..400)
        .map(|i| {
            let z = 1.0 - (2 * i + 1) as f64 / 400.0;
            let r = (1.0 - z * z).sqrt();
            let a = i as f64 * 2.399_963_229_728_653;
            glam::DVec3::new(r * a.cos(), r * a.sin(), z) * 0.4
        })
        .collect();
    let hull = lgaa_mesh::hull::convex_hull(&pts).unwrap();
    let ply = dir.join("hull.ply");
    lgaa_mesh::ply::write_mesh(&ply, &hull).unwrap();
    let obj = dir.join("hull.obj");
    ok(
        &lgaa(&[
            "mesh",
            "uv",
            ply.to_str().unwrap(),
            obj.to_str().unwrap(),
            "--size",
            "256",
        ]),
        "lgaa mesh uv",
    );
    let uv = lgaa_mesh::obj::load_obj(&obj).unwrap();
    assert_eq!(uv.faces.len(), hull.faces.len());
    for (a, b) in uv.faces.iter().zip(&hull.faces) {
        for k in 0..3 {
            let (p, q) = (uv.positions[a[k] as usize], hull.vertices[b[k] as usize]);
            assert!(
                (0..3).all(|c| (p[c] as f64 - q[c]).abs() < 1e-6),
                "{p:?} vs {q}"
            );
        }
    }
    assert!(uv.uvs.iter().flatten().all(|t| (0.0..=1.0).contains(t)));
    let (albedo, mr) = (dir.join("a.png"), dir.join("mr.png"));
    image::RgbImage::from_pixel(256, 256, image::Rgb([200, 120, 40]))
        .save(&albedo)
        .unwrap();
    image::RgbImage::from_pixel(256, 256, image::Rgb([255, 128, 0]))
        .save(&mr)
        .unwrap();
    let glb = dir.join("hull.glb");
    ok(
        &lgaa(&[
            "mesh",
            "export",
            "--mesh",
            obj.to_str().unwrap(),
            "--albedo",
            albedo.to_str().unwrap(),
            "--mr",
            mr.to_str().unwrap(),
            "--out",
            glb.to_str().unwrap(),
        ]),
        "lgaa mesh export",
    );
    let report = khronos_validator(&glb);
    assert_eq!(
        (
            report["issues"]["numErrors"].as_u64(),
            report["issues"]["numWarnings"].as_u64()
        ),
        (Some(0), Some(0)),
        "{report}"
    );
    // A bad texture size for the margin is named.
    fails_with(
        &lgaa(&[
            "mesh",
            "uv",
            ply.to_str().unwrap(),
            obj.to_str().unwrap(),
            "--size",
            "100",
        ]),
        &["uv.texture_size", "100"],
    );
}

#[test]
fn mesh_reports_bad_inputs() {
    let dir = tmp("bad");
    let ply = sphere_ply(&dir, 0.35);
    let out = dir.join("out");
    let (p, o) = (ply.to_str().unwrap(), out.to_str().unwrap());
    fails_with(
        &lgaa(&["mesh", "--splats", p, "--out", o, "--set", "remesh.itres=3"]),
        &["unknown config key", "remesh.itres"],
    );
    let cfg = dir.join("bad.toml");
    let text = std::fs::read_to_string(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/mesh-tiny.toml"),
    )
    .unwrap()
    .replace("[clean]", "[clean]\nkeep_biggest = true");
    std::fs::write(&cfg, text).unwrap();
    fails_with(
        &lgaa(&[
            "mesh",
            "--splats",
            p,
            "--out",
            o,
            "--config",
            cfg.to_str().unwrap(),
        ]),
        &["bad.toml", "keep_biggest"],
    );
    // --mv folders: no generate.json; one without mv_cameras; a missing MV image; MV images of
    // different sizes; --mv with the texture half off.
    let gen = dir.join("gen");
    std::fs::create_dir_all(&gen).unwrap();
    let g = gen.to_str().unwrap();
    let mesh_mv = |extra: &[&str]| {
        let mut a = vec!["mesh", "--splats", p, "--out", o, "--mv", g];
        a.extend_from_slice(extra);
        lgaa(&a)
    };
    fails_with(&mesh_mv(&[]), &["generate.json", "cannot read"]);
    std::fs::write(gen.join("generate.json"), "{\"prompt\": \"x\"}").unwrap();
    fails_with(&mesh_mv(&[]), &["generate.json", "mv_cameras"]);
    let cam = lgaa_render::Camera::orbit(0.26, 0.0, 2.0, 0.6911, 32, 32).unwrap();
    let cams =
        serde_json::json!({"mv_cameras": [cam.to_gobjaverse_value(), cam.to_gobjaverse_value()]});
    std::fs::write(gen.join("generate.json"), cams.to_string()).unwrap();
    image::RgbImage::new(32, 32)
        .save(gen.join("mv_0.png"))
        .unwrap();
    fails_with(&mesh_mv(&[]), &["mv_1.png", "MV image 1"]);
    image::RgbImage::new(48, 48)
        .save(gen.join("mv_1.png"))
        .unwrap();
    fails_with(
        &mesh_mv(&[
            "--config",
            "configs/mesh-tiny.toml",
            "--set",
            "rig.size=64",
            "--set",
            "remesh.size=64",
            "--set",
            "remesh.iters=2",
        ]),
        &["MV images are 32×32 and 48×48"],
    );
    fails_with(
        &mesh_mv(&["--stages", "geometry"]),
        &["--mv", "texture half is off"],
    );
    fails_with(
        &lgaa(&["mesh", "--splats", p, "--out", o, "--set", "tsdf.voxel=-1"]),
        &["voxel"],
    );
    fails_with(
        &lgaa(&["mesh", "--splats", p, "--out", o, "--geometry", "poisson"]),
        &["poisson", "hull"],
    );
    let png = dir.join("image.png");
    image::RgbImage::new(4, 4).save(&png).unwrap();
    fails_with(
        &lgaa(&["mesh", "--splats", png.to_str().unwrap(), "--out", o]),
        &["image.png"],
    );
    // A render folder without depth maps.
    let views = dir.join("views");
    std::fs::create_dir_all(&views).unwrap();
    let cam = lgaa_render::Camera::orbit(0.3, 0.0, 2.0, 0.69, 16, 16).unwrap();
    std::fs::write(
        views.join("000.json"),
        cam.to_gobjaverse_value().to_string(),
    )
    .unwrap();
    fails_with(
        &lgaa(&[
            "mesh",
            "tsdf",
            "--views",
            views.to_str().unwrap(),
            "--out",
            o,
        ]),
        &["000_median_depth.exr"],
    );
    // remesh needs a closed mesh: one triangle is not.
    let tri = dir.join("tri.ply");
    lgaa_mesh::ply::write_mesh(
        &tri,
        &lgaa_mesh::TriMesh::new(
            vec![glam::DVec3::ZERO, glam::DVec3::X, glam::DVec3::Y],
            vec![[0, 1, 2]],
        ),
    )
    .unwrap();
    fails_with(
        &lgaa(&[
            "mesh",
            "remesh",
            "--mesh",
            tri.to_str().unwrap(),
            "--targets",
            views.to_str().unwrap(),
            "--out",
            o,
        ]),
        &["tri.ply", "watertight", "3 boundary"],
    );
    // hull of a flat point set.
    let flat = dir.join("flat.ply");
    lgaa_mesh::ply::write_mesh(
        &flat,
        &lgaa_mesh::TriMesh::new(
            (0..10)
                .map(|k| glam::DVec3::new(k as f64, (k * k) as f64, 0.0))
                .collect(),
            vec![],
        ),
    )
    .unwrap();
    fails_with(
        &lgaa(&["mesh", "hull", flat.to_str().unwrap(), o]),
        &["flat.ply", "convex hull"],
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_dump_is_an_option_of_the_mesh_suite() {
    let dir = tmp("dump");
    for suite in ["ops", "render", "step", "io"] {
        fails_with(
            &lgaa(&["bench", suite, "--dump", dir.to_str().unwrap()]),
            &["--dump", "lgaa bench mesh"],
        );
    }
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "nothing written"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The Khronos glTF validator's report on `glb` (`tests/js/validate_glb.mjs`; `.ci/run` installs
/// the validator).
fn khronos_validator(glb: &std::path::Path) -> serde_json::Value {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/js/validate_glb.mjs");
    let o = std::process::Command::new("node")
        .arg(&script)
        .arg(glb)
        .output()
        .expect("running node (install it, or run .ci/run)");
    assert!(
        o.status.success(),
        "validate_glb.mjs on {}: {}",
        glb.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}
