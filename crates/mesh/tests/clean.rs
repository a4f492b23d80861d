//! Clean-up on exact analytic cases: two cubes of different sizes, a tiny floater triangle,
//! duplicate and degenerate faces and stray vertices; the counts, the kept geometry (vertices,
//! faces, colours, in order) and the area are checked exactly.

use glam::DVec3;
use lgaa_mesh::clean::{clean, CleanReport};
use lgaa_mesh::TriMesh;

/// An axis-aligned cube's 8 corners and 12 outward triangles, indices from `base`.
fn cube(lo: DVec3, side: f64, base: u32) -> (Vec<DVec3>, Vec<[u32; 3]>) {
    let v = (0..8)
        .map(|i| lo + side * DVec3::new((i & 1) as f64, ((i >> 1) & 1) as f64, (i >> 2) as f64))
        .collect();
    // Quads (counter-clockwise from outside) of the faces x=0, x=1, y=0, y=1, z=0, z=1.
    let quads = [
        [0, 4, 6, 2],
        [1, 3, 7, 5],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 2, 3, 1],
        [4, 5, 7, 6],
    ];
    let f = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .map(|t: [u32; 3]| t.map(|i| i + base))
        .collect();
    (v, f)
}

fn colour(i: usize) -> [f32; 3] {
    [i as f32, 0.5, -(i as f32)]
}

/// Input layout: a stray vertex, cube A (side 2), the floater's 3 vertices, cube B (side 1), an
/// edge midpoint of A; faces: A's, a repeated-index face, B's, the floater, a copy of an A face, a
/// reversed copy of a B face, a zero-area face along A's edge.
fn messy() -> TriMesh {
    let mut vertices = vec![DVec3::new(9.0, 9.0, 9.0)];
    let (va, fa) = cube(DVec3::ZERO, 2.0, 1);
    vertices.extend(va);
    // Floater: a right triangle of legs 0.1, area 0.005.
    vertices.extend([
        DVec3::new(5.0, 0.0, 0.0),
        DVec3::new(5.1, 0.0, 0.0),
        DVec3::new(5.0, 0.1, 0.0),
    ]);
    let (vb, fb) = cube(DVec3::new(3.0, 3.0, 3.0), 1.0, 12);
    vertices.extend(vb);
    vertices.push(DVec3::new(1.0, 0.0, 0.0)); // midpoint of A's edge from 1 (origin) to 2 ((2,0,0))
    let mut faces = fa.clone();
    faces.push([3, 3, 5]);
    faces.extend(&fb);
    faces.push([9, 10, 11]);
    faces.push(fa[4]);
    faces.push([fb[7][2], fb[7][1], fb[7][0]]);
    faces.push([1, 20, 2]);
    let colors = Some((0..vertices.len()).map(colour).collect());
    TriMesh {
        vertices,
        faces,
        colors,
    }
}

/// The two cubes alone, built directly.
fn two_cubes(with_b: bool) -> TriMesh {
    let (mut v, mut f) = cube(DVec3::ZERO, 2.0, 0);
    let mut colors: Vec<[f32; 3]> = (1..9).map(colour).collect();
    if with_b {
        let (vb, fb) = cube(DVec3::new(3.0, 3.0, 3.0), 1.0, 8);
        v.extend(vb);
        f.extend(fb);
        colors.extend((12..20).map(colour));
    }
    TriMesh {
        vertices: v,
        faces: f,
        colors: Some(colors),
    }
}

#[test]
fn floater_duplicates_and_degenerates_are_removed_and_the_cubes_kept_exactly() {
    let (out, report) = clean(&messy(), 0.01).unwrap();
    assert_eq!(out, two_cubes(true));
    assert_eq!(
        report,
        CleanReport {
            degenerate_faces: 2,
            duplicate_faces: 2,
            components: 3,
            removed_components: 1,
            removed_faces: 1,
            // The stray vertex, the floater's three, the edge midpoint.
            unreferenced_vertices: 5,
        }
    );
    assert_eq!(out.area(), 30.0);
    let t = out.topology();
    assert!(t.is_watertight() && t.components == 2, "{t:?}");
    let json = serde_json::to_value(report).unwrap();
    assert_eq!(json["removed_components"], 1);
    assert_eq!(json["unreferenced_vertices"], 5);
}

#[test]
fn the_area_fraction_decides_which_components_stay() {
    // Total 24 + 6 + 0.005: at 20 % (6.001) cube B goes too; at 0 nothing goes.
    let (out, report) = clean(&messy(), 0.2).unwrap();
    assert_eq!(out, two_cubes(false));
    assert_eq!((report.removed_components, report.removed_faces), (2, 13));
    let (out, report) = clean(&messy(), 0.0).unwrap();
    assert_eq!(out.faces.len(), 25);
    assert_eq!(
        (report.removed_components, report.unreferenced_vertices),
        (0, 2)
    );
}

#[test]
fn faces_sharing_only_a_vertex_are_separate_components() {
    let m = TriMesh::new(
        vec![
            DVec3::ZERO,
            DVec3::X,
            DVec3::Y,
            DVec3::NEG_X,
            DVec3::NEG_Y * 3.0,
        ],
        vec![[0, 1, 2], [0, 3, 4]],
    );
    // Areas 0.5 and 1.5: at 30 % of 2.0 the first goes.
    let (out, report) = clean(&m, 0.3).unwrap();
    assert_eq!(report.components, 2);
    assert_eq!(
        out.vertices,
        vec![DVec3::ZERO, DVec3::NEG_X, DVec3::NEG_Y * 3.0]
    );
    assert_eq!(out.faces, vec![[0, 1, 2]]);
    assert_eq!(out.colors, None);
}

#[test]
fn bad_inputs_are_errors_naming_the_stage() {
    let mut m = two_cubes(false);
    for (what, frac, needle) in [
        ("fraction", 1.5, "min_component_area_fraction"),
        ("NaN fraction", f64::NAN, "min_component_area_fraction"),
    ] {
        let e = clean(&m, frac).unwrap_err().to_string();
        assert!(e.starts_with("clean") && e.contains(needle), "{what}: {e}");
    }
    m.faces[5][2] = 99;
    let e = clean(&m, 0.01).unwrap_err().to_string();
    assert!(e.contains("face 5") && e.contains("8 vertices"), "{e}");
    let mut m = two_cubes(false);
    m.vertices[2].x = f64::INFINITY;
    let e = clean(&m, 0.01).unwrap_err().to_string();
    assert!(e.contains("vertex 2"), "{e}");
    let flat = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::X * 2.0], vec![[0, 1, 2]]);
    let e = clean(&flat, 0.01).unwrap_err().to_string();
    assert!(
        e.contains("no face left") && e.contains("1 degenerate"),
        "{e}"
    );
}
