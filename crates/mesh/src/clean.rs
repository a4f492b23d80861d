//! Clean-up of the fused mesh before its convex hull: floaters (small disconnected pieces that
//! the TSDF leaves around the object) would otherwise inflate the hull.
//!
//! In order:
//!
//! 1. Degenerate faces are dropped: a face that repeats a vertex index, or whose area is zero to
//!    rounding (twice its area at most `1e-12·(longest edge)²`, so a sliver whose height is a
//!    trillionth of its length counts; this is scale-free).
//! 2. Duplicate faces are dropped: a face with the same vertex set as an earlier one (either
//!    orientation); the first one is kept.
//! 3. The remaining faces are split into edge-connected components (two faces are connected when
//!    they share an edge, as in [`crate::Topology`]), and every component whose area is below
//!    `min_component_area_fraction` times the total area is dropped (the pipeline uses 1 %;
//!    2DGS's own mesh post-processing keeps clusters of at least 50 triangles instead).
//! 4. Vertices no kept face uses are removed; the others keep their order (and their colours), and
//!    the kept faces keep theirs.
//!
//! [`CleanReport`] counts what each step removed (the pipeline writes it to its report).

use crate::TriMesh;
use lgaa_tensor::{Error, Result};
use std::collections::HashSet;

const STAGE: &str = "clean";
/// A face is degenerate when `|(b − a) × (c − a)| ≤ DEGENERATE·(longest edge)²`.
const DEGENERATE: f64 = 1e-12;

/// What [`clean`] removed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CleanReport {
    /// Faces dropped for a repeated index or a zero area.
    pub degenerate_faces: usize,
    /// Faces dropped because an earlier face has the same three vertices.
    pub duplicate_faces: usize,
    /// Edge-connected components after steps 1–2.
    pub components: usize,
    /// Components dropped for their small area.
    pub removed_components: usize,
    /// Faces of the dropped components.
    pub removed_faces: usize,
    /// Input vertices that no kept face uses (removed from the output).
    pub unreferenced_vertices: usize,
}

/// The cleaned mesh and what was removed (see the module doc). An error when the input is not a
/// valid mesh (non-finite positions, indices out of range), when the fraction is not in [0, 1], or
/// when no face survives.
pub fn clean(mesh: &TriMesh, min_component_area_fraction: f64) -> Result<(TriMesh, CleanReport)> {
    if !(0.0..=1.0).contains(&min_component_area_fraction) {
        return Err(Error::arg(
            STAGE,
            format!("min_component_area_fraction = {min_component_area_fraction}, expected a value in [0, 1]"),
        ));
    }
    let n = mesh.vertices.len();
    if let Some(i) = mesh.vertices.iter().position(|v| !v.is_finite()) {
        return Err(Error::arg(
            STAGE,
            format!("vertex {i} is not finite: {:?}", mesh.vertices[i]),
        ));
    }
    if let Some((f, face)) = mesh
        .faces
        .iter()
        .enumerate()
        .find(|(_, face)| face.iter().any(|&i| i as usize >= n))
    {
        return Err(Error::arg(
            STAGE,
            format!("face {f} ({face:?}) uses a vertex out of range ({n} vertices)"),
        ));
    }
    if let Some(c) = &mesh.colors {
        if c.len() != n {
            return Err(Error::arg(
                STAGE,
                format!("{} colours for {n} vertices", c.len()),
            ));
        }
    }
    let mut report = CleanReport::default();

    // 1–2: degenerate and duplicate faces.
    let mut seen = HashSet::with_capacity(mesh.faces.len());
    let mut faces: Vec<[u32; 3]> = Vec::with_capacity(mesh.faces.len());
    let mut areas: Vec<f64> = Vec::with_capacity(mesh.faces.len());
    for &face in &mesh.faces {
        let [a, b, c] = face.map(|i| mesh.vertices[i as usize]);
        let cross = (b - a).cross(c - a).length();
        let longest = (b - a)
            .length_squared()
            .max((c - b).length_squared())
            .max((a - c).length_squared());
        let repeats = face[0] == face[1] || face[1] == face[2] || face[0] == face[2];
        if repeats || cross <= DEGENERATE * longest {
            report.degenerate_faces += 1;
            continue;
        }
        let mut key = face;
        key.sort_unstable();
        if !seen.insert(key) {
            report.duplicate_faces += 1;
            continue;
        }
        faces.push(face);
        areas.push(0.5 * cross);
    }

    // 3: edge-connected components (union–find over faces, joined through a shared edge).
    let mut parent: Vec<usize> = (0..faces.len()).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    let mut edge_face = std::collections::HashMap::with_capacity(faces.len() * 2);
    for (f, face) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (face[k], face[(k + 1) % 3]);
            let g = *edge_face.entry((a.min(b), a.max(b))).or_insert(f);
            let (rf, rg) = (find(&mut parent, f), find(&mut parent, g));
            if rf != rg {
                parent[rf] = rg;
            }
        }
    }
    let mut comp_area = vec![0.0; faces.len()];
    for f in 0..faces.len() {
        let r = find(&mut parent, f);
        comp_area[r] += areas[f];
    }
    // The total as the sum over components (the same additions as the per-face sum, regrouped).
    let total: f64 = (0..faces.len())
        .filter(|&f| parent[f] == f)
        .map(|f| comp_area[f])
        .sum();
    let threshold = min_component_area_fraction * total;
    let mut kept_faces = Vec::with_capacity(faces.len());
    for f in 0..faces.len() {
        let r = find(&mut parent, f);
        if r == f {
            report.components += 1;
            if comp_area[r] < threshold {
                report.removed_components += 1;
            }
        }
        if comp_area[r] < threshold {
            report.removed_faces += 1;
        } else {
            kept_faces.push(faces[f]);
        }
    }
    if kept_faces.is_empty() {
        return Err(Error::arg(
            STAGE,
            format!(
                "no face left of {} ({} degenerate, {} duplicate, {} in small components)",
                mesh.faces.len(),
                report.degenerate_faces,
                report.duplicate_faces,
                report.removed_faces
            ),
        ));
    }

    // 4: compact the vertices, in their order.
    let mut remap = vec![u32::MAX; n];
    for face in &kept_faces {
        for &i in face {
            remap[i as usize] = 0;
        }
    }
    let mut next = 0u32;
    for r in remap.iter_mut().filter(|r| **r == 0) {
        *r = next;
        next += 1;
    }
    report.unreferenced_vertices = n - next as usize;
    let keep = |i: usize| remap[i] != u32::MAX;
    let out = TriMesh {
        vertices: (0..n)
            .filter(|&i| keep(i))
            .map(|i| mesh.vertices[i])
            .collect(),
        // Every index of a kept face was given a slot above.
        faces: kept_faces
            .iter()
            .map(|f| f.map(|i| remap[i as usize]))
            .collect(),
        colors: mesh
            .colors
            .as_ref()
            .map(|c| (0..n).filter(|&i| keep(i)).map(|i| c[i]).collect()),
    };
    Ok((out, report))
}
