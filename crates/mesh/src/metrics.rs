//! Geometry accuracy of a mesh against a known surface: area-weighted surface samples, exact
//! point-to-mesh distances, and the Chamfer distance and F-score built from them.
//!
//! With mesh samples `M` and ground-truth surface samples `G`:
//! - accuracy `acc = mean_{m∈M} d(m, surface)` (the caller gives `d`, e.g. `|sdf|`);
//! - completeness `comp = mean_{g∈G} d(g, mesh)` (exact point–triangle distances);
//! - Chamfer `= (acc + comp)/2`;
//! - at a threshold τ, precision = fraction of `M` within τ of the surface, recall = fraction of `G`
//!   within τ of the mesh, F = 2PR/(P + R).

use crate::TriMesh;
use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

/// `n` points on `mesh`, area-weighted, from the counter-based generator seeded with `seed`.
pub fn sample_surface(mesh: &TriMesh, n: usize, seed: u64) -> Vec<DVec3> {
    let tri = |f: &[u32; 3]| f.map(|i| mesh.vertices[i as usize]);
    let mut cdf = Vec::with_capacity(mesh.faces.len());
    let mut total = 0.0;
    for f in &mesh.faces {
        let [a, b, c] = tri(f);
        total += 0.5 * (b - a).cross(c - a).length();
        cdf.push(total);
    }
    if mesh.faces.is_empty() || total <= 0.0 {
        return vec![];
    }
    (0..n)
        .map(|k| {
            let u = lgaa_tensor::rng::uniform(seed, 3 * k as u64) * total;
            let fi = cdf.partition_point(|c| *c < u).min(mesh.faces.len() - 1);
            let [a, b, c] = tri(&mesh.faces[fi]);
            let (mut r1, mut r2) = (
                lgaa_tensor::rng::uniform(seed, 3 * k as u64 + 1),
                lgaa_tensor::rng::uniform(seed, 3 * k as u64 + 2),
            );
            if r1 + r2 > 1.0 {
                (r1, r2) = (1.0 - r1, 1.0 - r2);
            }
            a + (b - a) * r1 + (c - a) * r2
        })
        .collect()
}

/// The distance from `p` to the triangle `abc` (closest point by Voronoi region of the triangle's
/// vertices, edges and face).
pub fn point_triangle_distance(p: DVec3, a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (p - a).length();
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (p - b).length();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (p - (a + ab * v)).length();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (p - c).length();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (p - (a + ac * w)).length();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (p - (b + (c - b) * w)).length();
    }
    let denom = 1.0 / (va + vb + vc);
    let (v, w) = (vb * denom, vc * denom);
    (p - (a + ab * v + ac * w)).length()
}

/// The distance from every point to the nearest face of `mesh` (brute force over the faces,
/// parallel over the points: meant for evaluation-sized meshes).
pub fn point_mesh_distances(points: &[DVec3], mesh: &TriMesh) -> Vec<f64> {
    let tris: Vec<[DVec3; 3]> = mesh
        .faces
        .iter()
        .map(|f| f.map(|i| mesh.vertices[i as usize]))
        .collect();
    points
        .par_iter()
        .map(|p| {
            tris.iter()
                .map(|[a, b, c]| point_triangle_distance(*p, *a, *b, *c))
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

/// Chamfer distance and F-score of a mesh against a known surface.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct SurfaceScore {
    pub accuracy: f64,
    pub completeness: f64,
    pub chamfer: f64,
    pub tau: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
}

/// Scores `mesh` against a surface given by its unsigned distance `dist` and samples `truth` on it;
/// `n` mesh samples (seeded).
pub fn score(
    mesh: &TriMesh,
    dist: impl Fn(DVec3) -> f64 + Sync,
    truth: &[DVec3],
    n: usize,
    tau: f64,
    seed: u64,
) -> SurfaceScore {
    let m = sample_surface(mesh, n, seed);
    let d_m: Vec<f64> = m.par_iter().map(|p| dist(*p)).collect();
    let d_g = point_mesh_distances(truth, mesh);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let frac = |v: &[f64]| v.iter().filter(|d| **d <= tau).count() as f64 / v.len().max(1) as f64;
    let (accuracy, completeness) = (mean(&d_m), mean(&d_g));
    let (precision, recall) = (frac(&d_m), frac(&d_g));
    SurfaceScore {
        accuracy,
        completeness,
        chamfer: 0.5 * (accuracy + completeness),
        tau,
        precision,
        recall,
        fscore: if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_triangle_distance_in_every_region() {
        let (a, b, c) = (DVec3::ZERO, DVec3::X, DVec3::Y);
        // Above the face, beyond each vertex, beyond each edge (exact by construction).
        let cases = [
            (DVec3::new(0.2, 0.2, 0.5), 0.5),
            (DVec3::new(-1.0, -1.0, 0.0), 2f64.sqrt()),
            (DVec3::new(2.0, 0.0, 0.0), 1.0),
            (DVec3::new(0.0, 3.0, 0.0), 2.0),
            (DVec3::new(0.5, -2.0, 0.0), 2.0),
            (DVec3::new(-0.5, 0.5, 0.0), 0.5),
            (DVec3::new(1.0, 1.0, 0.0), 0.5f64.sqrt()),
        ];
        for (p, want) in cases {
            let d = point_triangle_distance(p, a, b, c);
            assert!((d - want).abs() < 1e-12, "{p}: {d} vs {want}");
        }
    }

    #[test]
    fn a_tetrahedron_scores_perfectly_against_itself() {
        let m = TriMesh::new(
            vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        );
        let truth = sample_surface(&m, 200, 1);
        let s = score(
            &m,
            |p| point_mesh_distances(&[p], &m)[0],
            &truth,
            200,
            1e-9,
            2,
        );
        assert!(s.chamfer < 1e-12 && s.fscore == 1.0, "{s:?}");
    }
}
