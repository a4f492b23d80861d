//! Dense marching cubes against scikit-image's `measure.marching_cubes(level=0)` on analytic
//! signed-distance grids (fixture: tests/reference/mesh_mc_reference.py), plus the properties a
//! closed level set must give: a watertight, outward-oriented mesh.

mod vertex_match;

use glam::DVec3;
use lgaa_mesh::mc;
use std::collections::HashSet;
use vertex_match::*;

/// The grid the reference builds, in the same float64 operation order, rounded to float32.
fn grid(name: &str, dims: [usize; 3], spacing: [f64; 3], origin: [f64; 3], p: &[f64]) -> Vec<f32> {
    let mut out = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                let x = origin[0] + i as f64 * spacing[0];
                let y = origin[1] + j as f64 * spacing[1];
                let z = origin[2] + k as f64 * spacing[2];
                let f = match name {
                    "sphere" => {
                        let (dx, dy, dz) = (x - p[0], y - p[1], z - p[2]);
                        (dx * dx + dy * dy + dz * dz).sqrt() - p[3]
                    }
                    _ => {
                        let q = (x * x + y * y).sqrt() - p[0];
                        (q * q + z * z).sqrt() - p[1]
                    }
                };
                out.push(f as f32);
            }
        }
    }
    out
}

/// Our mesh of grid `name` of the fixture, after checking that our grid is the reference's.
fn ours(
    st: &lgaa_tensor::safetensors::SafeTensors,
    name: &str,
    lattice_offset: f64,
) -> lgaa_mesh::TriMesh {
    let key = |k: &str| format!("{name}/{k}");
    let d = i64s(st, &key("dims"));
    let dims = [d[0] as usize, d[1] as usize, d[2] as usize];
    let s = f64s(st, &key("spacing"));
    let spacing = [s[0], s[1], s[2]];
    let o = f64s(st, &key("origin"));
    let origin = [o[0], o[1], o[2]];
    let shape = name.trim_end_matches("_o3d");
    let values = grid(shape, dims, spacing, origin, &f64s(st, &key("params")));
    if let Ok(idx) = st.get(&key("sample_index")) {
        let idx = idx.to_vec::<i64>().unwrap();
        for (&i, &v) in idx.iter().zip(&f32s(st, &key("sample_value"))) {
            assert_eq!(
                values[i as usize].to_bits(),
                v.to_bits(),
                "{name}: grid value {i} is {}, the reference's {v}",
                values[i as usize]
            );
        }
    }
    let at = DVec3::from_array(origin) + lattice_offset * DVec3::from_array(spacing);
    let mesh = mc::dense(&values, dims, spacing, at, 0.0).unwrap();
    mesh.validate("test").unwrap();
    mesh
}

fn closed(name: &str, mesh: &lgaa_mesh::TriMesh, genus: i64) {
    let v = mesh.signed_volume();
    assert!(
        v > 0.0,
        "{name}: signed volume {v} must be positive (outward faces)"
    );
    let topo = mesh.topology();
    assert!(topo.is_watertight(), "{name}: not watertight: {topo:?}");
    assert_eq!(topo.euler(), 2 - 2 * genus, "{name}: {topo:?}");
    assert_eq!(topo.components, 1, "{name}: {topo:?}");
}

/// Against scikit-image: the same vertex set (its float32 interpolation: 1e-6 absolute is a few of
/// its ulps at coordinates below 1). Its Lewiner triangulation splits many cubes along the other
/// diagonal, so area and volume agree only to that choice (measured on the coarse torus: area
/// 1.4e-6, volume 1.3e-5 relative): bounded at 1e-4.
fn against_skimage(name: &str, genus: i64) {
    let st = fixture("mesh_mc.safetensors");
    let mesh = ours(&st, name, 0.0);
    let theirs = points(&f64s(&st, &format!("{name}/vertices")));
    match_vertices(&mesh.vertices, &theirs, 1e-6, name);
    let area = f64s(&st, &format!("{name}/area"))[0];
    let volume = f64s(&st, &format!("{name}/volume"))[0];
    let (a, v) = (mesh.area(), mesh.signed_volume());
    assert!(
        ((a - area) / area).abs() < 1e-4,
        "{name}: area {a} vs skimage {area}"
    );
    assert!(
        ((v - volume) / volume).abs() < 1e-4,
        "{name}: volume {v} vs skimage {volume}"
    );
    closed(name, &mesh, genus);
}

/// Against Open3D's marching cubes (Bourke's tables, its winding) on the same grid injected into
/// a `UniformTSDFVolume`, which puts lattice points at voxel centres (half a voxel in): the same
/// vertices to rounding, the same oriented triangles.
fn against_open3d(name: &str, genus: i64) {
    let st = fixture("mesh_mc.safetensors");
    let mesh = ours(&st, name, 0.5);
    let theirs_v = points(&f64s(&st, &format!("{name}/vertices")));
    let theirs_f = faces(&u32s(&st, &format!("{name}/faces")));
    let map = match_vertices(&mesh.vertices, &theirs_v, 1e-12, name);
    let ours_f: HashSet<[u32; 3]> = mesh
        .faces
        .iter()
        .map(|f| canonical_face(f.map(|i| map[i as usize] as u32)))
        .collect();
    let theirs_set: HashSet<[u32; 3]> = theirs_f.iter().map(|f| canonical_face(*f)).collect();
    assert_eq!(mesh.faces.len(), theirs_f.len(), "{name}: face counts");
    assert_eq!(ours_f.len(), mesh.faces.len(), "{name}: duplicate faces");
    let missing = theirs_set.difference(&ours_f).count();
    assert_eq!(
        missing, 0,
        "{name}: {missing} of Open3D's oriented faces are not ours"
    );
    let area = f64s(&st, &format!("{name}/area"))[0];
    assert!(
        ((mesh.area() - area) / area).abs() < 1e-12,
        "{name}: area {} vs {area}",
        mesh.area()
    );
    closed(name, &mesh, genus);
}

#[test]
fn sphere_vertices_match_skimage_and_the_mesh_is_closed_and_outward() {
    against_skimage("sphere", 0);
}

#[test]
fn torus_vertices_match_skimage_and_the_mesh_has_genus_one() {
    against_skimage("torus", 1);
}

#[test]
fn sphere_triangles_match_open3d_bourke_tables_and_winding() {
    against_open3d("sphere_o3d", 0);
}

#[test]
fn torus_triangles_match_open3d_bourke_tables_and_winding() {
    against_open3d("torus_o3d", 1);
}

#[test]
fn a_single_cube_places_the_vertex_by_bourke_interpolation() {
    // Exact case: corner 0 at −1, the others at +3 (level 0) in a 2×2×2 grid with spacing
    // (0.5, 2, 4): one triangle cutting the three edges from corner 0 at t = 1/4.
    let mut v = vec![3.0f32; 8];
    v[0] = -1.0;
    let m = mc::dense(
        &v,
        [2, 2, 2],
        [0.5, 2.0, 4.0],
        DVec3::new(1.0, 2.0, 3.0),
        0.0,
    )
    .unwrap();
    assert_eq!(m.faces.len(), 1);
    let mut got = m.vertices.clone();
    got.sort_by(|a, b| a.to_array().partial_cmp(&b.to_array()).unwrap());
    let want = [
        DVec3::new(1.0, 2.0, 4.0),
        DVec3::new(1.0, 2.5, 3.0),
        DVec3::new(1.125, 2.0, 3.0),
    ];
    assert_eq!(got, want);
    // The normal points away from the inside corner (towards F > 0).
    let n = m.face_normal_unnormalised(0);
    assert!(n.dot(DVec3::ONE) > 0.0, "normal {n:?}");
}

#[test]
fn dense_rejects_bad_input_naming_it() {
    let v = vec![0.5f32; 8];
    let o = DVec3::ZERO;
    let err = |r: lgaa_tensor::Result<lgaa_mesh::TriMesh>| r.unwrap_err().to_string();
    let e = err(mc::dense(&v[..7], [2, 2, 2], [1.0; 3], o, 0.0));
    assert!(e.contains("mc::dense") && e.contains("7 elements"), "{e}");
    let e = err(mc::dense(&v, [2, 2, 2], [1.0, 0.0, 1.0], o, 0.0));
    assert!(e.contains("spacing[1]"), "{e}");
    let mut nan = v.clone();
    nan[5] = f32::NAN;
    let e = err(mc::dense(&nan, [2, 2, 2], [1.0; 3], o, 0.0));
    assert!(e.contains("(1, 0, 1)"), "{e}");
    let e = err(mc::dense(
        &v,
        [2, 2, 2],
        [1.0; 3],
        DVec3::new(f64::NAN, 0.0, 0.0),
        0.0,
    ));
    assert!(e.contains("origin"), "{e}");
}
