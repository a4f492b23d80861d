//! The optimizer end to end without rendering (an analytic gradient toward a target surface),
//! normalisation, and the errors for bad settings and bad input.

mod common;
use common::icosphere_mesh as icosphere;
use glam::DVec3;
use lgaa_mesh::remesh::{normalize, MeshOptimizer, RemeshSettings};

/// The ellipsoid's radial level `sqrt(Σ (x_i/a_i)²)` (1 on the surface).
fn level(p: DVec3, axes: DVec3) -> f64 {
    (p / axes).length()
}

/// Optimises toward the ellipsoid with `grad = v − radial projection of v`, and returns the
/// optimizer. The smallest edge length is raised from 0.01 to 0.05: once the surface has
/// converged its speed drops, and the controller refines toward the lower limit (at 0.01 that is
/// some 10⁵ vertices, too many for a unit test).
fn fit(axes: DVec3, steps: usize) -> MeshOptimizer {
    let settings = RemeshSettings {
        edge_len_lims: [0.05, 0.15],
        ..RemeshSettings::default()
    };
    let mut opt = MeshOptimizer::new(&icosphere(2, 0.5), settings).unwrap();
    for _ in 0..steps {
        let grad: Vec<DVec3> = opt
            .vertices()
            .iter()
            .map(|&v| v - v / level(v, axes))
            .collect();
        opt.step(&grad).unwrap();
        let t = opt.mesh().topology();
        assert!(
            t.is_watertight() && t.euler() == 2,
            "step {}: {t:?}",
            opt.steps()
        );
    }
    opt
}

/// Largest distance of a vertex to the surface, bounded by `|level − 1| · max axis` for a point
/// on the ray (the radial distance is at least the true distance).
fn max_radial_distance(opt: &MeshOptimizer, axes: DVec3) -> f64 {
    opt.vertices()
        .iter()
        .map(|&v| v.distance(v / level(v, axes)))
        .fold(0.0, f64::max)
}

#[test]
fn sphere_grows_onto_a_larger_sphere_in_100_steps() {
    let axes = DVec3::splat(0.8);
    let opt = fit(axes, 100);
    let d = max_radial_distance(&opt, axes);
    assert!(d < 0.005, "max distance to the target sphere {d}");
    // The edge length controller settles between its limits, and the final edges respect the
    // split rule.
    let r = opt.ref_len();
    assert!((0.05..=0.15).contains(&r), "ref_len {r}");
    let m = opt.mesh();
    let longest = m
        .faces
        .iter()
        .flat_map(|f| (0..3).map(move |k| (f[k], f[(k + 1) % 3])))
        .map(|(a, b)| m.vertices[a as usize].distance(m.vertices[b as usize]))
        .fold(0.0, f64::max);
    assert!(longest <= 1.5 * 0.15 + 0.05, "longest edge {longest}");
}

#[test]
fn sphere_deforms_onto_an_ellipsoid_in_100_steps() {
    let axes = DVec3::new(0.9, 0.6, 0.45);
    let opt = fit(axes, 100);
    let d = max_radial_distance(&opt, axes);
    assert!(d < 0.006, "max radial distance to the ellipsoid {d}");
    let m = opt.mesh();
    let vol = m.signed_volume();
    let want = 4.0 / 3.0 * std::f64::consts::PI * axes.x * axes.y * axes.z;
    assert!((vol / want - 1.0).abs() < 0.05, "volume {vol} vs {want}");
}

#[test]
fn normalisation_centres_the_bbox_and_scales_into_the_unit_sphere_and_undoes() {
    let mut m = icosphere(1, 1.0);
    for v in &mut m.vertices {
        *v = *v * DVec3::new(2.0, 0.5, 1.0) + DVec3::new(3.0, -1.0, 7.0);
    }
    let (n, norm) = normalize(&m);
    assert!(norm.centre.distance(DVec3::new(3.0, -1.0, 7.0)) < 1e-12);
    assert!((norm.scale - 2.0).abs() < 1e-12, "{}", norm.scale);
    let (lo, hi) = n.bounds().unwrap();
    assert!((lo + hi).length() < 1e-12);
    let rmax = n.vertices.iter().map(|v| v.length()).fold(0.0, f64::max);
    assert!((rmax - 1.0).abs() < 1e-15);
    let back = norm.undo(&n);
    for (a, b) in back.vertices.iter().zip(&m.vertices) {
        assert!(a.distance(*b) < 1e-12);
    }
    assert_eq!(back.faces, m.faces);
}

#[test]
fn bad_settings_name_the_field() {
    type Edit = fn(&mut RemeshSettings);
    let cases: [(&str, Edit); 14] = [
        ("lr", |s| s.lr = 0.0),
        ("lr", |s| s.lr = f64::NAN),
        ("betas[0]", |s| s.betas[0] = 1.0),
        ("betas[2]", |s| s.betas[2] = -0.1),
        ("gammas[1]", |s| s.gammas[1] = 1.5),
        ("nu_ref", |s| s.nu_ref = -1.0),
        ("edge_len_lims", |s| s.edge_len_lims = [0.2, 0.1]),
        ("edge_len_lims", |s| s.edge_len_lims = [0.0, 0.1]),
        ("edge_len_tol", |s| s.edge_len_tol = 1.0),
        ("gain", |s| s.gain = f64::INFINITY),
        ("laplacian_weight", |s| s.laplacian_weight = -0.1),
        ("ramp", |s| s.ramp = 0.0),
        ("grad_lim", |s| s.grad_lim = -1.0),
        ("remesh_interval", |s| s.remesh_interval = 0),
    ];
    let mesh = icosphere(0, 1.0);
    for (field, edit) in cases {
        let mut s = RemeshSettings::default();
        edit(&mut s);
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
        let e = MeshOptimizer::new(&mesh, s).err().unwrap().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
    RemeshSettings::default().validate().unwrap();
}

#[test]
fn settings_read_from_toml_with_defaults_and_reject_unknown_keys() {
    let s: RemeshSettings = toml::from_str("lr = 0.1\nlocal_edgelen = true").unwrap();
    assert_eq!(s.lr, 0.1);
    assert!(s.local_edgelen);
    assert_eq!(s.betas, [0.8, 0.8, 0.0]);
    assert!(toml::from_str::<RemeshSettings>("learning_rate = 0.1").is_err());
}

#[test]
fn non_watertight_input_and_bad_gradients_are_errors() {
    let mut m = icosphere(1, 1.0);
    m.faces.pop();
    let e = MeshOptimizer::new(&m, RemeshSettings::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.starts_with("remesh") && e.contains("input mesh is not watertight/manifold:"),
        "{e}"
    );
    let mut m = icosphere(1, 1.0);
    m.faces[0].swap(1, 2);
    assert!(MeshOptimizer::new(&m, RemeshSettings::default()).is_err());
    let mut m = icosphere(1, 1.0);
    m.faces[0] = [0, 0, 1];
    let e = MeshOptimizer::new(&m, RemeshSettings::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("face 0"), "{e}");

    let m = icosphere(1, 1.0);
    let mut opt = MeshOptimizer::new(&m, RemeshSettings::default()).unwrap();
    let e = opt.step(&[DVec3::ZERO; 3]).unwrap_err().to_string();
    assert!(e.contains("3 gradients for 42 vertices"), "{e}");
    let mut g = vec![DVec3::ZERO; 42];
    g[5].y = f64::NAN;
    let e = opt.step(&g).unwrap_err().to_string();
    assert!(e.contains("vertex 5"), "{e}");
    assert_eq!(opt.steps(), 0);
}
