//! The optimizer step, the remesh pass and each remesh operation against the float64 PyTorch
//! transcription of the authors' code (`tests/reference/mesh_remesh_reference.py`, which keeps the
//! reference's dummy-vertex layout and `scatter` formulation): 10 steps per case, every position
//! and state value to 1e-6, the faces exactly (the reference's order of new vertices and faces is
//! deterministic once its sorts are stable).

use glam::DVec3;
use lgaa_mesh::remesh::{self, MeshOptimizer, RemeshSettings};
use lgaa_mesh::TriMesh;
use lgaa_tensor::safetensors::{self, SafeTensors};

const TOL: f64 = 1e-6;

fn fixture() -> SafeTensors {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/mesh_remesh.safetensors");
    safetensors::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn f64s(st: &SafeTensors, name: &str) -> Vec<f64> {
    st.get(name).unwrap().to_vec::<f64>().unwrap()
}

fn vec3s(st: &SafeTensors, name: &str) -> Vec<DVec3> {
    f64s(st, name)
        .chunks(3)
        .map(|c| DVec3::new(c[0], c[1], c[2]))
        .collect()
}

fn faces(st: &SafeTensors, name: &str) -> Vec<[u32; 3]> {
    st.get(name)
        .unwrap()
        .to_vec::<i64>()
        .unwrap()
        .chunks(3)
        .map(|c| [c[0] as u32, c[1] as u32, c[2] as u32])
        .collect()
}

/// Fails with the worst element and both values.
fn assert_close(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let (mut worst, mut at) = (0.0f64, 0);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let e = (g - w).abs();
        if e > worst || e.is_nan() {
            (worst, at) = (e, i);
        }
    }
    assert!(
        worst <= TOL,
        "{what}: element {at}: got {} want {} (|diff| {worst:e})",
        got[at],
        want[at]
    );
}

fn flat(v: &[DVec3]) -> Vec<f64> {
    v.iter().flat_map(|p| p.to_array()).collect()
}

fn run_case(name: &str) {
    let st = fixture();
    let settings: RemeshSettings = serde_json::from_str(&st.metadata[name]).unwrap();
    let mesh = TriMesh::new(
        vec3s(&st, &format!("{name}/vertices0")),
        faces(&st, &format!("{name}/faces0")),
    );
    let mut opt = MeshOptimizer::new(&mesh, settings).unwrap();
    for t in 1..=10 {
        let grad = vec3s(&st, &format!("{name}/grad{t}"));
        opt.step(&grad).unwrap();
        let at = |what: &str| format!("{name} step {t}: {what}");
        assert_eq!(
            opt.faces(),
            &faces(&st, &format!("{name}/faces{t}"))[..],
            "{}",
            at("faces")
        );
        assert_close(
            &at("vertices"),
            &flat(opt.vertices()),
            &f64s(&st, &format!("{name}/vertices{t}")),
        );
        let s = opt.state();
        let m1: Vec<DVec3> = s.iter().map(|v| v.m1).collect();
        assert_close(&at("m1"), &flat(&m1), &f64s(&st, &format!("{name}/m1{t}")));
        let col = |f: fn(&remesh::VertexState) -> f64| s.iter().map(f).collect::<Vec<f64>>();
        assert_close(
            &at("m2"),
            &col(|v| v.m2),
            &f64s(&st, &format!("{name}/m2{t}")),
        );
        assert_close(
            &at("nu"),
            &col(|v| v.nu),
            &f64s(&st, &format!("{name}/nu{t}")),
        );
        let ref_len = f64s(&st, &format!("{name}/ref_len{t}"));
        assert_close(&at("ref_len"), &col(|v| v.ref_len), &ref_len);
        let mean = ref_len.iter().sum::<f64>() / ref_len.len() as f64;
        assert!((opt.ref_len() - mean).abs() <= TOL, "{}", at("ref_len()"));
        assert!(
            opt.mesh().topology().is_watertight(),
            "{}",
            at("watertight")
        );
    }
}

#[test]
fn steps_without_remesh_match_torch_transcription() {
    run_case("plain");
}

#[test]
fn steps_with_global_edge_length_remesh_match_torch_transcription() {
    run_case("global");
}

#[test]
fn steps_with_local_edge_length_and_smoothing_match_torch_transcription() {
    run_case("local");
}

fn ops_mesh(st: &SafeTensors) -> (Vec<DVec3>, Vec<[u32; 3]>) {
    (vec3s(st, "ops/vertices"), faces(st, "ops/faces"))
}

#[test]
fn collapse_with_given_priorities_matches_reference() {
    let st = fixture();
    let (mut v, mut f) = ops_mesh(&st);
    let edges = remesh::calc_edges(&f);
    let pri = f64s(&st, "ops/collapse_priorities");
    let done = remesh::collapse_edges(&mut v, &mut f, &edges.edges, &pri);
    assert!(!done.is_empty());
    remesh::pack(&mut v, &mut f);
    assert_eq!(f, faces(&st, "ops/collapse_faces"));
    assert_close(
        "collapse vertices",
        &flat(&v),
        &f64s(&st, "ops/collapse_vertices"),
    );
}

#[test]
fn split_and_flip_match_reference() {
    let st = fixture();
    let (mut v, mut f) = ops_mesh(&st);
    let edges = remesh::calc_edges(&f);
    let mask: Vec<bool> = st
        .get("ops/split_mask")
        .unwrap()
        .to_vec::<i64>()
        .unwrap()
        .iter()
        .map(|&m| m != 0)
        .collect();
    let n = remesh::split_edges(&mut v, &mut f, &edges, &mask);
    assert_eq!(n, mask.iter().filter(|m| **m).count());
    remesh::pack(&mut v, &mut f);
    assert_eq!(f, faces(&st, "ops/split_faces"));
    assert_close(
        "split vertices",
        &flat(&v),
        &f64s(&st, "ops/split_vertices"),
    );
    let flipped = remesh::flip_edges(&v, &mut f, true);
    assert!(flipped > 0);
    assert_eq!(f, faces(&st, "ops/flip_faces"));
}
