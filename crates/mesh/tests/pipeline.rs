//! The geometry half end to end on splats of analytic shapes — a sphere, a cube and a sphere joined
//! with a capsule — scored against the exact surfaces: the output is watertight and of genus 0,
//! its Chamfer distance to the analytic surface below two pixel footprints of the renders (τ) and
//! its F-score at τ above 0.75 (the cube's rounded edges cost the most). Also: the TSDF stage alone against the analytic sphere, and bad splat sets.

use glam::DVec3;
use lgaa_mesh::metrics::score;
use lgaa_mesh::pipeline::{self, Geometry, MeshConfig};
use lgaa_render::{scenes, SplatAsset};

/// The tiny settings at test sizes: 26 views at 128², remeshing 60 steps on 4 views at 128² with
/// edges of at least 0.02 (in the unit-sphere frame).
fn config() -> MeshConfig {
    let mut c = MeshConfig::default();
    c.rig.azimuths = 8;
    c.rig.size = 128;
    c.remesh.size = 128;
    c.remesh.views_per_step = 4;
    c.remesh.iters = 60;
    c.remesh.optimizer.edge_len_lims[0] = 0.02;
    // The geometry cases here; the texture half has its own case below.
    c.textures = false;
    c
}

/// Two pixel footprints at the object (distance ~1.65, 128² over 0.6911 rad): the splats'
/// silhouette, which the alpha target follows, is about one to two pixels wider than the surface
/// they sample (the renderer's screen-space low-pass filter and the discs' own extent), so this is
/// the accuracy to expect.
const TAU: f64 = 0.018;

fn truth(asset: &SplatAsset) -> Vec<DVec3> {
    // The splat centres lie exactly on the analytic surfaces; every 7th is plenty.
    asset
        .positions
        .iter()
        .step_by(7)
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect()
}

fn check(name: &str, asset: SplatAsset, sdf: impl Fn(DVec3) -> f64 + Sync, chamfer_max: f64) {
    let r = pipeline::run(&asset, name, &config()).unwrap();
    let topo = r.mesh.topology();
    assert!(topo.is_watertight(), "{name}: {topo:?}");
    assert_eq!(topo.euler(), 2, "{name}: genus 0");
    assert!(r.mesh.signed_volume() > 0.0, "{name}: outward faces");
    let s = score(&r.mesh, |p| sdf(p).abs(), &truth(&asset), 20_000, TAU, 5);
    eprintln!(
        "{name}: {s:?}, V {} F {}",
        r.mesh.vertices.len(),
        r.mesh.faces.len()
    );
    assert!(s.chamfer < chamfer_max, "{name}: {s:?}");
    assert!(s.fscore > 0.75, "{name}: {s:?}");
    let loss = &r.report.remesh.as_ref().unwrap().loss;
    assert!(
        loss.last().unwrap() < &(0.9 * loss[0]),
        "{name}: remeshing loss {} → {}",
        loss[0],
        loss.last().unwrap()
    );
}

#[test]
fn sphere_becomes_a_watertight_sphere() {
    check(
        "sphere",
        scenes::sphere(30_000, 0.35),
        |p| p.length() - 0.35,
        TAU,
    );
}

#[test]
fn cube_becomes_a_watertight_cube() {
    let sdf = |p: DVec3| scenes::cube_sdf(p.into(), 0.3);
    check("cube", scenes::cube(70, 0.3), sdf, TAU);
}

#[test]
fn sphere_with_a_capsule_keeps_its_concave_crease() {
    let sdf = |p: DVec3| scenes::sphere_capsule_sdf(p.into(), 0.3, 0.4, 0.12);
    check(
        "capsule",
        scenes::sphere_capsule(30_000, 0.3, 0.4, 0.12),
        sdf,
        TAU,
    );
}

#[test]
fn sphere_becomes_a_textured_mesh_whose_albedo_is_the_splats() {
    // The texture half on the remeshed sphere: every face inside the atlas, and the base colour
    // read back through the GLB's uvs at the mesh's vertices is the splats' (n + 1)/2.
    let mut c = config();
    c.textures = true;
    c.uv.texture_size = 256;
    let asset = scenes::sphere(30_000, 0.35);
    let r = pipeline::run(&asset, "sphere", &c).unwrap();
    let (tm, valid) = r
        .textured
        .as_ref()
        .expect("textures = true gives a textured mesh");
    tm.validate("test").unwrap();
    // Read back through the GLB: what a viewer gets.
    let bytes = lgaa_mesh::glb::write_glb(tm).unwrap();
    let tm = &lgaa_mesh::glb::read_glb(&bytes, "sphere.glb").unwrap();
    let t = r.report.textures.as_ref().unwrap();
    assert!(t.refine.is_none() && t.refine_skipped.is_some());
    assert!(t.bake.seen_fraction > 0.98, "{:?}", t.bake);
    assert_eq!(valid.width(), 256);
    let (mut err, mut k) = (0.0, 0);
    for (p, uv) in tm.positions.iter().zip(&tm.uvs) {
        let n = DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64).normalize();
        // Nearest texel: vertices lie on texel-scale charts, not on their borders.
        let x = ((uv[0] * 256.0) as u32).min(255);
        let y = ((uv[1] * 256.0) as u32).min(255);
        if valid.get_pixel(x, y).0[0] == 0 {
            continue;
        }
        let a = tm.albedo.get_pixel(x, y).0;
        err += (0..3)
            .map(|ch| (a[ch] as f64 / 255.0 - 0.5 * (n[ch] + 1.0)).abs())
            .sum::<f64>()
            / 3.0;
        k += 1;
    }
    let mean = err / k as f64;
    eprintln!(
        "textured sphere: {:?}; albedo mean abs error {:.2}/255 over {k} vertices",
        t.uv,
        mean * 255.0
    );
    assert!(
        k > tm.positions.len() / 2 && mean < 6.0 / 255.0,
        "{mean} over {k}"
    );
}

#[test]
fn tsdf_geometry_skips_hull_and_remeshing() {
    let mut c = config();
    c.geometry = Geometry::Tsdf;
    let asset = scenes::sphere(30_000, 0.35);
    let r = pipeline::run(&asset, "sphere", &c).unwrap();
    assert!(r.report.hull.is_none() && r.report.remesh.is_none());
    let s = score(
        &r.mesh,
        |p| (p.length() - 0.35).abs(),
        &truth(&asset),
        20_000,
        TAU,
        5,
    );
    assert!(s.chamfer < 0.5 * TAU && s.fscore > 0.95, "{s:?}");
}

#[test]
fn bad_splat_sets_are_errors_naming_the_input() {
    let c = config();
    let e = pipeline::run(&SplatAsset::default(), "empty.ply", &c)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("empty.ply") && e.contains("empty"), "{e}");
    let mut clear = scenes::sphere(1000, 0.35);
    clear.opacity.iter_mut().for_each(|o| *o = 0.0);
    let e = pipeline::run(&clear, "clear.ply", &c)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("clear.ply") && e.contains("transparent"), "{e}");
    let mut faint = scenes::sphere(1000, 0.35);
    faint.opacity.iter_mut().for_each(|o| *o = 0.01);
    let e = pipeline::run(&faint, "faint.ply", &c)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("faint.ply") && e.contains("alpha"), "{e}");
    let mut nan = scenes::sphere(1000, 0.35);
    nan.positions[17][1] = f32::NAN;
    let e = pipeline::run(&nan, "nan.ply", &c)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nan.ply") && e.contains("splat 17"), "{e}");
    let mut bad = config();
    bad.remesh.views_per_step = 0;
    let e = pipeline::run(&scenes::sphere(1000, 0.35), "x.ply", &bad)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("remesh.views_per_step"), "{e}");
}
