//! TSDF fusion against Open3D 0.20's TSDF integration and marching cubes on ray-cast images of an
//! analytic scene (fixture: tests/reference/mesh_tsdf_reference.py, which says why it drives
//! Open3D's per-unit volumes rather than its broken `ScalableTSDFVolume`), plus bad input and
//! thread-count determinism.

mod vertex_match;

use glam::{DMat3, DVec3};
use lgaa_mesh::tsdf::{ScalableTsdf, TsdfFrame, TsdfParams};
use lgaa_mesh::TriMesh;
use lgaa_render::Camera;
use std::collections::HashSet;
use vertex_match::*;

struct Fixture {
    params: TsdfParams,
    cameras: Vec<Camera>,
    depth: Vec<Vec<f32>>,
    color: Vec<Vec<u8>>,
    st: lgaa_tensor::safetensors::SafeTensors,
}

fn load() -> Fixture {
    let st = fixture("mesh_tsdf.safetensors");
    let p = f64s(&st, "params");
    let params = TsdfParams {
        voxel: p[0],
        trunc: p[1],
        unit_resolution: p[2] as usize,
        depth_stride: p[3] as usize,
        depth_max: p[4],
    };
    let shape = st.get("depth").unwrap().shape().to_vec();
    let (v, h, w) = (shape[0], shape[1], shape[2]);
    let r = f64s(&st, "r_cw");
    let t = f64s(&st, "t_cw");
    let k = f64s(&st, "intrinsics");
    let cameras = (0..v)
        .map(|i| {
            // Row-major 3×3 in the file.
            let r_cw = DMat3::from_cols_slice(&r[9 * i..9 * i + 9]).transpose();
            let t_cw = DVec3::from_slice(&t[3 * i..3 * i + 3]);
            let q = &k[4 * i..4 * i + 4];
            Camera::new(r_cw, t_cw, q[0], q[1], q[2], q[3], w, h).unwrap()
        })
        .collect();
    let d = f32s(&st, "depth");
    let c = u32s(&st, "color");
    let n = h * w;
    let depth = (0..v).map(|i| d[i * n..(i + 1) * n].to_vec()).collect();
    let color = (0..v)
        .map(|i| {
            c[i * n..(i + 1) * n]
                .iter()
                .flat_map(|&p| [(p >> 16) as u8, (p >> 8) as u8, p as u8])
                .collect()
        })
        .collect();
    Fixture {
        params,
        cameras,
        depth,
        color,
        st,
    }
}

fn fuse(fx: &Fixture, touched: Option<&[i64]>) -> (ScalableTsdf, TriMesh) {
    let mut vol = ScalableTsdf::new(fx.params).unwrap();
    for (i, cam) in fx.cameras.iter().enumerate() {
        let frame = TsdfFrame {
            camera: cam,
            depth: &fx.depth[i],
            color: &fx.color[i],
        };
        if let Some(t) = touched {
            let ours = vol.touched_units(&frame).unwrap().len();
            assert_eq!(ours as i64, t[i], "frame {i}: units touched");
        }
        vol.integrate(&frame).unwrap();
    }
    let mesh = vol.extract_mesh().unwrap();
    (vol, mesh)
}

#[test]
fn fused_mesh_matches_open3d_vertices_faces_and_colours() {
    let fx = load();
    let touched = i64s(&fx.st, "touched_count");
    let (vol, mesh) = fuse(&fx, Some(&touched));

    let keys: Vec<[i32; 3]> = i64s(&fx.st, "unit_keys")
        .chunks_exact(3)
        .map(|k| [k[0] as i32, k[1] as i32, k[2] as i32])
        .collect();
    assert_eq!(vol.unit_keys(), keys, "allocated units");

    let theirs_v = points(&f64s(&fx.st, "vertices"));
    let theirs_c = f32s(&fx.st, "colors");
    let theirs_f = faces(&u32s(&fx.st, "faces"));
    assert_eq!(mesh.faces.len(), theirs_f.len(), "face count");
    // The float32 voxel loop follows Open3D's evaluation order, so the voxels come out identical
    // and the vertices equal to float64 rounding (measured: 1.1e-16, colours exactly): bounded
    // at 1e-9 and 1e-6, far below the 1e-5 and 1/255 a looser reproduction would need.
    let map = match_vertices(&mesh.vertices, &theirs_v, 1e-9, "tsdf mesh");
    let (mut worst_p, mut worst_c) = (0.0f64, (0.0f32, 0usize));
    let colors = mesh.colors.as_ref().expect("the TSDF mesh has colours");
    for (i, &j) in map.iter().enumerate() {
        worst_p = worst_p.max((mesh.vertices[i] - theirs_v[j]).abs().max_element());
        for k in 0..3 {
            let d = (colors[i][k] - theirs_c[3 * j + k]).abs();
            if d > worst_c.0 {
                worst_c = (d, i);
            }
        }
    }
    eprintln!(
        "{} units, {} vertices, {} faces; worst position {worst_p:e}, worst colour {:e}",
        vol.units(),
        mesh.vertices.len(),
        mesh.faces.len(),
        worst_c.0
    );
    assert!(
        worst_c.0 <= 1e-6,
        "vertex {}: colour {:?} differs by {} from Open3D's",
        worst_c.1,
        colors[worst_c.1],
        worst_c.0
    );
    let ours_f: HashSet<[u32; 3]> = mesh
        .faces
        .iter()
        .map(|f| canonical_face(f.map(|i| map[i as usize] as u32)))
        .collect();
    let missing = theirs_f
        .iter()
        .filter(|f| !ours_f.contains(&canonical_face(**f)))
        .count();
    assert_eq!(
        missing, 0,
        "{missing} of Open3D's oriented faces are not ours"
    );
    mesh.validate("test").unwrap();
}

#[test]
fn fusion_is_independent_of_the_thread_count() {
    let fx = load();
    let run = |n: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| fuse(&fx, None).1)
    };
    let (one, two) = (run(1), run(2));
    assert!(one == two, "1 and 2 threads give different meshes");
}

#[test]
fn bad_input_is_an_error_naming_the_field() {
    let fx = load();
    let cam = &fx.cameras[0];
    let mut vol = ScalableTsdf::new(fx.params).unwrap();
    let msg = |r: lgaa_tensor::Result<()>| r.unwrap_err().to_string();
    let short = &fx.depth[0][1..];
    let e = msg(vol.integrate(&TsdfFrame {
        camera: cam,
        depth: short,
        color: &fx.color[0],
    }));
    assert!(e.contains("depth has") && e.contains("48×48"), "{e}");
    let e = msg(vol.integrate(&TsdfFrame {
        camera: cam,
        depth: &fx.depth[0],
        color: &fx.color[0][3..],
    }));
    assert!(e.contains("color has"), "{e}");
    let mut nan = fx.depth[0].clone();
    nan[48 * 5 + 7] = f32::NAN;
    let e = msg(vol.integrate(&TsdfFrame {
        camera: cam,
        depth: &nan,
        color: &fx.color[0],
    }));
    assert!(e.contains("(x 7, y 5)") && e.contains("NaN"), "{e}");
    assert_eq!(vol.units(), 0, "a rejected frame allocates nothing");
    for (field, p) in [
        (
            "voxel",
            TsdfParams {
                voxel: 0.0,
                ..TsdfParams::default()
            },
        ),
        (
            "trunc",
            TsdfParams {
                trunc: f64::NAN,
                ..TsdfParams::default()
            },
        ),
        (
            "unit_resolution",
            TsdfParams {
                unit_resolution: 0,
                ..TsdfParams::default()
            },
        ),
        (
            "depth_stride",
            TsdfParams {
                depth_stride: 0,
                ..TsdfParams::default()
            },
        ),
        (
            "depth_max",
            TsdfParams {
                depth_max: -1.0,
                ..TsdfParams::default()
            },
        ),
    ] {
        let e = ScalableTsdf::new(p).unwrap_err().to_string();
        assert!(e.contains(field), "{field}: {e}");
    }
}
