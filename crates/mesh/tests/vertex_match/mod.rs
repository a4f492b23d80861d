//! Shared by the marching-cubes and TSDF tests: fixture loading and matching two vertex sets
//! within a tolerance (a spatial hash, so near-ties in a lexicographic sort cannot misalign them).
#![allow(dead_code)]

use glam::DVec3;
use lgaa_tensor::safetensors::{self, SafeTensors};
use std::collections::HashMap;

pub fn fixture(name: &str) -> SafeTensors {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name);
    safetensors::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn f64s(st: &SafeTensors, name: &str) -> Vec<f64> {
    st.get(name).unwrap().to_vec::<f64>().unwrap()
}

pub fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
    st.get(name).unwrap().to_vec::<f32>().unwrap()
}

pub fn u32s(st: &SafeTensors, name: &str) -> Vec<u32> {
    st.get(name).unwrap().to_vec::<u32>().unwrap()
}

pub fn i64s(st: &SafeTensors, name: &str) -> Vec<i64> {
    st.get(name).unwrap().to_vec::<i64>().unwrap()
}

pub fn points(flat: &[f64]) -> Vec<DVec3> {
    flat.chunks_exact(3)
        .map(|c| DVec3::new(c[0], c[1], c[2]))
        .collect()
}

pub fn faces(flat: &[u32]) -> Vec<[u32; 3]> {
    flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// For every vertex of `ours`, the index of the vertex of `theirs` within `tol` (max-norm),
/// requiring a one-to-one correspondence; panics with the first offender.
pub fn match_vertices(ours: &[DVec3], theirs: &[DVec3], tol: f64, what: &str) -> Vec<usize> {
    assert_eq!(
        ours.len(),
        theirs.len(),
        "{what}: {} vertices, the reference has {}",
        ours.len(),
        theirs.len()
    );
    let cell = 4.0 * tol;
    let key = |p: DVec3| (p / cell).floor().as_i64vec3().to_array();
    let mut grid: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
    for (i, p) in theirs.iter().enumerate() {
        grid.entry(key(*p)).or_default().push(i);
    }
    let mut taken = vec![usize::MAX; theirs.len()];
    let mut out = Vec::with_capacity(ours.len());
    for (i, p) in ours.iter().enumerate() {
        let k = key(*p);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &j in grid
                        .get(&[k[0] + dx, k[1] + dy, k[2] + dz])
                        .into_iter()
                        .flatten()
                    {
                        let d = (*p - theirs[j]).abs().max_element();
                        if best.is_none_or(|(bd, _)| d < bd) {
                            best = Some((d, j));
                        }
                    }
                }
            }
        }
        let Some((d, j)) = best.filter(|(d, _)| *d <= tol) else {
            panic!("{what}: our vertex {i} at {p:?} has no reference vertex within {tol:e}");
        };
        assert!(
            taken[j] == usize::MAX,
            "{what}: our vertices {} and {i} both match reference vertex {j} ({:?}, distance {d:e})",
            taken[j],
            theirs[j]
        );
        taken[j] = i;
        out.push(j);
    }
    out
}

/// A face up to rotation (orientation kept): the smallest index first.
pub fn canonical_face(f: [u32; 3]) -> [u32; 3] {
    let r = (0..3).min_by_key(|&k| f[k]).unwrap(); // invariant: three candidates
    [f[r], f[(r + 1) % 3], f[(r + 2) % 3]]
}
