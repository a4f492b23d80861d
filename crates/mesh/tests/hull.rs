//! The convex hull against Qhull (`scipy.spatial.ConvexHull`, fixture written by
//! `tests/reference/mesh_hull_reference.py`): the same vertex set, volume and area, every input
//! point inside, a closed outward surface; degenerate inputs are errors naming the stage.

use glam::DVec3;
use lgaa_mesh::hull::{convex_hull, convex_hull_indexed};
use lgaa_mesh::TriMesh;
use lgaa_tensor::safetensors;

const CASES: [&str; 5] = ["ball", "box", "rotated_box", "sphere", "near_dup"];

fn fixture() -> safetensors::SafeTensors {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/mesh_hull.safetensors");
    safetensors::load(&path)
        .unwrap_or_else(|e| panic!("{e} (run tests/reference/mesh_hull_reference.py)"))
}

fn points(st: &safetensors::SafeTensors, case: &str) -> Vec<DVec3> {
    let v = st
        .get(&format!("hull/{case}/points"))
        .unwrap()
        .to_vec::<f64>()
        .unwrap();
    v.chunks_exact(3)
        .map(|c| DVec3::new(c[0], c[1], c[2]))
        .collect()
}

fn extent(p: &[DVec3]) -> f64 {
    let (lo, hi) = p
        .iter()
        .fold((p[0], p[0]), |(l, h), q| (l.min(*q), h.max(*q)));
    (hi - lo).length()
}

/// Properties every hull must have whatever the reference: closed, genus 0, outward, every input
/// point inside (to `1e-9·extent`), and each vertex one of the input points.
fn check_hull_properties(case: &str, pts: &[DVec3], hull: &TriMesh, index: &[usize]) {
    let t = hull.topology();
    assert!(t.is_watertight(), "{case}: not watertight: {t:?}");
    assert_eq!(t.euler(), 2, "{case}: Euler characteristic, {t:?}");
    assert_eq!(t.unreferenced_vertices, 0, "{case}: unreferenced vertices");
    assert!(
        hull.signed_volume() > 0.0,
        "{case}: signed volume {}",
        hull.signed_volume()
    );
    assert_eq!(index.len(), hull.vertices.len());
    for (k, &i) in index.iter().enumerate() {
        assert_eq!(
            hull.vertices[k], pts[i],
            "{case}: vertex {k} is not input point {i}"
        );
    }
    let tol = 1e-9 * extent(pts);
    let mut worst = (f64::NEG_INFINITY, 0, 0);
    for f in 0..hull.faces.len() {
        let n = hull.face_normal_unnormalised(f);
        let len = n.length();
        if len == 0.0 {
            continue;
        }
        let o = hull.vertices[hull.faces[f][0] as usize];
        for (i, p) in pts.iter().enumerate() {
            let d = n.dot(*p - o) / len;
            if d > worst.0 {
                worst = (d, i, f);
            }
        }
    }
    assert!(
        worst.0 <= tol,
        "{case}: point {} is {:e} outside face {} (tolerance {tol:e})",
        worst.1,
        worst.0,
        worst.2
    );
}

#[test]
fn hull_vertex_set_volume_and_area_equal_qhulls() {
    let st = fixture();
    for case in CASES {
        let pts = points(&st, case);
        let (hull, index) = convex_hull_indexed(&pts).unwrap_or_else(|e| panic!("{case}: {e}"));
        let want: Vec<usize> = st
            .get(&format!("hull/{case}/vertices"))
            .unwrap()
            .to_vec::<i64>()
            .unwrap()
            .into_iter()
            .map(|i| i as usize)
            .collect();
        if index != want {
            let extra: Vec<_> = index.iter().filter(|i| !want.contains(i)).collect();
            let missing: Vec<_> = want.iter().filter(|i| !index.contains(i)).collect();
            panic!(
                "{case}: {} hull vertices, Qhull has {}; ours only: {extra:?}; Qhull's only: {missing:?}",
                index.len(),
                want.len()
            );
        }
        let scalar = |k: &str| {
            st.get(&format!("hull/{case}/{k}"))
                .unwrap()
                .to_scalar_f64()
                .unwrap()
        };
        let (vol, area) = (scalar("volume"), scalar("area"));
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
        assert!(
            rel(hull.signed_volume(), vol) <= 1e-9,
            "{case}: volume {} vs Qhull's {vol}",
            hull.signed_volume()
        );
        assert!(
            rel(hull.area(), area) <= 1e-9,
            "{case}: area {} vs Qhull's {area}",
            hull.area()
        );
        check_hull_properties(case, &pts, &hull, &index);
    }
}

/// SplitMix64, so the large case needs no fixture and no RNG crate.
struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[test]
fn hull_of_many_points_in_a_ball_and_on_a_sphere_is_closed_and_contains_them() {
    let mut rng = Rng(5);
    let mut ball = Vec::new();
    while ball.len() < 50_000 {
        let p = DVec3::new(rng.uniform(), rng.uniform(), rng.uniform()) * 2.0 - 1.0;
        if p.length_squared() <= 1.0 {
            ball.push(p);
        }
    }
    let sphere: Vec<DVec3> = ball[..5_000].iter().map(|p| p.normalize()).collect();
    for (case, pts) in [("ball", &ball), ("sphere", &sphere)] {
        let (hull, index) = convex_hull_indexed(pts).unwrap();
        check_hull_properties(case, pts, &hull, &index);
        if case == "sphere" {
            // Every point of a sphere is extreme (no two coincide at this density).
            assert_eq!(hull.vertices.len(), pts.len());
        }
    }
}

#[test]
fn degenerate_inputs_are_errors_naming_the_stage() {
    let tri = vec![DVec3::ZERO, DVec3::X, DVec3::Y];
    let mut plane: Vec<DVec3> = (0..50)
        .map(|i| DVec3::new((i % 7) as f64, (i / 7) as f64, 0.0))
        .collect();
    let line: Vec<DVec3> = (0..10).map(|i| DVec3::splat(i as f64)).collect();
    let same = vec![DVec3::ONE; 6];
    let mut nan = vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z];
    nan[2].y = f64::NAN;
    for (what, pts, needle) in [
        ("3 points", &tri, "3 points"),
        ("coplanar", &plane, "coplanar"),
        ("collinear", &line, "collinear"),
        ("coincident", &same, "coincide"),
        ("NaN", &nan, "point 2 is not finite"),
    ] {
        let e = convex_hull(pts).unwrap_err().to_string();
        assert!(
            e.contains("convex hull") && e.contains(needle),
            "{what}: {e}"
        );
    }
    // Coplanar within the tolerance (1e-9·extent) is still coplanar; beyond it, a hull.
    plane[20].z = 1e-12;
    assert!(convex_hull(&plane).is_err());
    plane[20].z = 1e-6;
    let h = convex_hull(&plane).unwrap();
    assert!(h.topology().is_watertight());
}

#[test]
fn hull_of_a_lattice_is_its_eight_corners_also_rotated() {
    // Every point of a k³ lattice lies on a plane with many others: the worst case for coplanar
    // handling, and once rotated the coplanarity holds only to rounding. Exact analytic answer:
    // the 8 corners, volume (k−1)³·s³, area 6(k−1)²·s².
    for (k, angle) in [
        (2usize, 0.0),
        (3, 0.0),
        (6, 0.0),
        (9, 2.3),
        (12, 0.7),
        (20, 0.9),
    ] {
        let q = glam::DQuat::from_axis_angle(DVec3::new(1.0, angle, 0.3).normalize(), angle);
        let (mut pts, mut corners) = (Vec::new(), Vec::new());
        for i in 0..k * k * k {
            // A scrambled order, so the corners are not met first.
            let j = (i * 7919) % (k * k * k);
            let c = [j % k, (j / k) % k, j / (k * k)];
            if c.iter().all(|&x| x == 0 || x == k - 1) {
                corners.push(i);
            }
            pts.push(q * DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) * 0.37);
        }
        let (hull, index) = convex_hull_indexed(&pts).unwrap();
        check_hull_properties("lattice", &pts, &hull, &index);
        assert_eq!(index, corners, "k = {k}, angle {angle}");
        let s = (k - 1) as f64 * 0.37;
        assert!((hull.signed_volume() - s.powi(3)).abs() <= 1e-12 * s.powi(3));
        assert!((hull.area() - 6.0 * s * s).abs() <= 1e-12 * s * s);
    }
}
