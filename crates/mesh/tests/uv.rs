//! Smart UV Project: the charts of shapes whose answer is known exactly (a cube, an octahedron),
//! and on curved and non-convex meshes the properties a texture atlas must have — every UV in
//! [0, 1]², no two faces on one texel (rasterized here with a rule of the test's own), the 66°
//! limit held by every face, seams that split vertices and nothing else, packing efficiency and
//! stretch within stated bounds.

mod common;

use glam::{DVec2, DVec3};
use lgaa_mesh::uv::{self, smart, UvSettings};
use lgaa_mesh::TriMesh;

fn cube_mesh() -> TriMesh {
    // 8 corners of [−0.5, 0.5]³, two outward triangles per side.
    let v: Vec<DVec3> = (0..8)
        .map(|i| {
            DVec3::new(
                (i & 1) as f64 - 0.5,
                ((i >> 1) & 1) as f64 - 0.5,
                ((i >> 2) & 1) as f64 - 0.5,
            )
        })
        .collect();
    let quads = [
        [0, 2, 3, 1], // z−
        [4, 5, 7, 6], // z+
        [0, 1, 5, 4], // y−
        [2, 6, 7, 3], // y+
        [0, 4, 6, 2], // x−
        [1, 3, 7, 5], // x+
    ];
    let f = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    let m = TriMesh::new(v, f);
    assert!(m.topology().is_watertight() && m.signed_volume() > 0.0);
    m
}

/// A non-convex closed mesh: a sphere with a capsule through it, by marching cubes of its SDF.
fn sphere_capsule_mesh() -> TriMesh {
    let n = 48;
    let h = 1.2 / (n - 1) as f64;
    let origin = DVec3::splat(-0.6);
    let mut values = vec![0f32; n * n * n];
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                let p = origin + DVec3::new(i as f64, j as f64, k as f64) * h;
                values[(i * n + j) * n + k] =
                    lgaa_render::scenes::sphere_capsule_sdf(p.to_array(), 0.3, 0.9, 0.1) as f32;
            }
        }
    }
    lgaa_mesh::mc::dense(&values, [n, n, n], [h; 3], origin, 0.0).unwrap()
}

/// Texels of an `n × n` grid whose centres lie strictly inside each UV triangle; no texel may be
/// claimed twice. Returns the number of covered texels, or the first doubly covered one.
fn single_coverage(corner_uv: &[[DVec2; 3]], n: usize) -> Result<usize, String> {
    let mut owner = vec![u32::MAX; n * n];
    let mut covered = 0;
    for (f, tri) in corner_uv.iter().enumerate() {
        let p = tri.map(|q| q * n as f64);
        let lo = p[0].min(p[1]).min(p[2]);
        let hi = p[0].max(p[1]).max(p[2]);
        let area = (p[1] - p[0]).perp_dot(p[2] - p[0]);
        if area == 0.0 {
            continue;
        }
        let (x0, x1) = ((lo.x - 0.5).ceil() as i64, (hi.x - 0.5).floor() as i64);
        let (y0, y1) = ((lo.y - 0.5).ceil() as i64, (hi.y - 0.5).floor() as i64);
        for y in y0.max(0)..=y1.min(n as i64 - 1) {
            for x in x0.max(0)..=x1.min(n as i64 - 1) {
                let c = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                let e =
                    [0, 1, 2].map(|k| (p[(k + 1) % 3] - p[k]).perp_dot(c - p[k]) * area.signum());
                if e.iter().all(|&v| v > 0.0) {
                    let t = &mut owner[y as usize * n + x as usize];
                    if *t != u32::MAX {
                        return Err(format!("texel ({x}, {y}) is inside faces {} and {f}", *t));
                    }
                    *t = f as u32;
                    covered += 1;
                }
            }
        }
    }
    Ok(covered)
}

#[test]
fn a_cube_gets_its_six_sides_as_six_square_charts() {
    let m = cube_mesh();
    let c = smart::charts(&m.vertices, &m.faces, 66f64.to_radians());
    assert_eq!(c.axes.len(), 6, "{:?}", c.axes);
    for a in &c.axes {
        // Each axis is a coordinate axis, exactly (the mean of two equal normals).
        assert_eq!(a.abs().max_element(), 1.0, "{a}");
    }
    assert_eq!(c.charts.len(), 6);
    for ch in &c.charts {
        assert_eq!(ch.faces.len(), 2);
        let n = (ch.faces[0] / 2, ch.faces[1] / 2);
        assert_eq!(n.0, n.1, "a chart mixes two sides: {:?}", ch.faces);
    }
    let atlas = uv::unwrap(&m, &UvSettings::default()).unwrap();
    // Six equal squares of side 1 at one scale, each no larger than a third of the square.
    let s = atlas.scale;
    assert!(s > 0.25 && s < 1.0 / 3.0, "scale {s}");
    assert!(
        (atlas.report.stretch_l2 - 1.0).abs() < 1e-12,
        "{:?}",
        atlas.report
    );
    assert!((atlas.uv_area() - 6.0 * s * s).abs() < 1e-12);
    // Seams split every corner into the three charts that meet there.
    assert_eq!(atlas.report.vertices, 24);
}

#[test]
fn an_octahedron_gets_one_axis_per_face() {
    // The face normals are (±1, ±1, ±1)/√3, 70.5° apart: above the 66° limit, so each its own axis.
    let v = vec![
        DVec3::X,
        DVec3::NEG_X,
        DVec3::Y,
        DVec3::NEG_Y,
        DVec3::Z,
        DVec3::NEG_Z,
    ];
    let mut f = vec![];
    for &(a, b) in &[(0, 2), (2, 1), (1, 3), (3, 0)] {
        f.push([a, b, 4]);
        f.push([b, a, 5]);
    }
    let m = TriMesh::new(v, f);
    assert!(m.topology().is_watertight() && m.signed_volume() > 0.0);
    let c = smart::charts(&m.vertices, &m.faces, 66f64.to_radians());
    assert_eq!((c.axes.len(), c.charts.len()), (8, 8));
    // At 75° two neighbours (70.5° apart) share the half-angle cone of neither, but the second
    // search step finds no face farther than 75° from the axes: fewer than 8 axes.
    let wide = smart::charts(&m.vertices, &m.faces, 75f64.to_radians());
    assert!(wide.axes.len() < 8, "{}", wide.axes.len());
}

fn check_atlas(name: &str, m: &TriMesh, settings: &UvSettings) -> uv::UvAtlas {
    let atlas = uv::unwrap(m, settings).unwrap();
    let r = &atlas.report;
    eprintln!("{name}: {} faces, {r:?}", m.faces.len());
    for (f, tri) in atlas.corner_uv.iter().enumerate() {
        for q in tri {
            assert!(
                (0.0..=1.0).contains(&q.x) && (0.0..=1.0).contains(&q.y),
                "{name}: face {f} has uv {q} outside [0, 1]²"
            );
        }
    }
    let covered = single_coverage(&atlas.corner_uv, 2048).unwrap_or_else(|e| panic!("{name}: {e}"));
    // The covered texel count is the UV area to within the rasterization of the edges.
    let area_texels = atlas.uv_area() * 2048.0 * 2048.0;
    assert!(
        (covered as f64 - area_texels).abs() < 0.05 * area_texels,
        "{name}: {covered} texels vs area {area_texels}"
    );

    // Every face within the angle limit of its chart's axis.
    let c = smart::charts(&m.vertices, &m.faces, settings.angle_limit_deg.to_radians());
    let (normals, areas) = smart::face_normals_areas(&m.vertices, &m.faces);
    let cos = settings.angle_limit_deg.to_radians().cos();
    for ch in &c.charts {
        for &f in &ch.faces {
            if areas[f as usize] > smart::AREA_IGNORE {
                let d = normals[f as usize].dot(c.axes[ch.axis]);
                assert!(
                    d >= cos - 1e-12,
                    "{name}: face {f} is {:.1}° from its axis",
                    d.acos().to_degrees()
                );
            }
        }
    }

    // Seams: the split mesh has the input's faces, each split vertex at its source's position,
    // and a source vertex has one uv per chart.
    let split = atlas.split_seams(m);
    assert_eq!(split.faces.len(), m.faces.len());
    for (f, (a, b)) in split.faces.iter().zip(&m.faces).enumerate() {
        for k in 0..3 {
            assert_eq!(split.source[a[k] as usize], b[k], "face {f}");
            assert_eq!(split.positions[a[k] as usize], m.vertices[b[k] as usize]);
            assert_eq!(split.uvs[a[k] as usize], atlas.corner_uv[f][k]);
        }
    }
    let mut per_chart = std::collections::HashSet::new();
    for (f, face) in m.faces.iter().enumerate() {
        for &v in face {
            per_chart.insert((v, atlas.chart_of_face[f]));
        }
    }
    assert_eq!(split.positions.len(), per_chart.len());
    atlas
}

#[test]
fn a_sphere_atlas_is_inside_the_square_without_overlap_within_the_angle_limit() {
    let m = common::icosphere_mesh(4, 0.4);
    let atlas = check_atlas("icosphere", &m, &UvSettings::default());
    // Orthographic projection within 66°: stretch at most (1 + 1/cos²66°)/2 per face, far less on
    // average; and the measured packing of blob-shaped charts (stated in docs/mesh.md).
    assert!(atlas.report.stretch_l2 < 1.25, "{:?}", atlas.report);
    assert!(atlas.report.packing_efficiency > 0.5, "{:?}", atlas.report);
}

#[test]
fn a_non_convex_marching_cubes_mesh_unwraps_without_overlap() {
    let m = sphere_capsule_mesh();
    let settings = UvSettings {
        texture_size: 1024,
        ..UvSettings::default()
    };
    let atlas = check_atlas("sphere+capsule", &m, &settings);
    assert!(atlas.report.stretch_l2 < 1.25, "{:?}", atlas.report);
    assert!(atlas.report.packing_efficiency > 0.5, "{:?}", atlas.report);
}

#[test]
fn bad_settings_and_meshes_are_named() {
    let m = cube_mesh();
    for (s, key) in [
        (
            UvSettings {
                texture_size: 1000,
                ..UvSettings::default()
            },
            "uv.texture_size",
        ),
        (
            UvSettings {
                angle_limit_deg: 0.0,
                ..UvSettings::default()
            },
            "uv.angle_limit_deg",
        ),
        (
            UvSettings {
                margin_texels: -1.0,
                ..UvSettings::default()
            },
            "uv.margin_texels",
        ),
    ] {
        let e = uv::unwrap(&m, &s).unwrap_err().to_string();
        assert!(e.contains(key), "{e}");
    }
    let mut nan = m.clone();
    nan.vertices[3].x = f64::NAN;
    let e = uv::unwrap(&nan, &UvSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("vertex 3"), "{e}");
    let e = uv::unwrap(&TriMesh::default(), &UvSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("no faces"), "{e}");
}
