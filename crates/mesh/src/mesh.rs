//! The indexed triangle mesh the stages pass on, and the topology and measure queries their tests
//! and their checks need (watertightness, manifoldness, Euler characteristic, area, volume).
//!
//! Conventions: faces are counter-clockwise seen from outside, so `(v1 − v0) × (v2 − v0)` points
//! outward and a closed mesh's signed volume is positive. Positions are f64 in the project's z-up
//! world; colours, where a stage has them, are linear values in [0, 1].

use glam::DVec3;
use lgaa_tensor::{Error, Result};
use std::collections::HashMap;

/// An indexed triangle mesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub vertices: Vec<DVec3>,
    pub faces: Vec<[u32; 3]>,
    /// Per-vertex RGB in [0, 1] (the TSDF's albedo), when the stage has colours.
    pub colors: Option<Vec<[f32; 3]>>,
}

/// What [`TriMesh::topology`] finds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Topology {
    pub vertices: usize,
    pub faces: usize,
    /// Undirected edges.
    pub edges: usize,
    /// Edges with one adjacent face.
    pub boundary_edges: usize,
    /// Edges with three or more adjacent faces.
    pub nonmanifold_edges: usize,
    /// Interior edges whose two faces traverse them in the same direction (flipped orientation).
    pub misoriented_edges: usize,
    /// Vertices used by no face.
    pub unreferenced_vertices: usize,
    /// Edge-connected components of the faces.
    pub components: usize,
}

impl Topology {
    /// `V − E + F` over the referenced vertices (2 for a closed genus-0 surface).
    pub fn euler(&self) -> i64 {
        (self.vertices - self.unreferenced_vertices) as i64 - self.edges as i64 + self.faces as i64
    }

    /// Closed, edge-manifold and consistently oriented: every edge has exactly two faces that
    /// traverse it in opposite directions.
    pub fn is_watertight(&self) -> bool {
        self.faces > 0
            && self.boundary_edges == 0
            && self.nonmanifold_edges == 0
            && self.misoriented_edges == 0
    }
}

/// Every face's indices below `n` and three distinct ones; `stage` names the caller in the error.
pub(crate) fn check_faces(stage: &'static str, faces: &[[u32; 3]], n: usize) -> Result<()> {
    for (f, face) in faces.iter().enumerate() {
        if let Some(&i) = face.iter().find(|&&i| i as usize >= n) {
            return Err(Error::arg(
                stage,
                format!("face {f} uses vertex {i}, but the mesh has {n} vertices"),
            ));
        }
        if face[0] == face[1] || face[1] == face[2] || face[0] == face[2] {
            return Err(Error::arg(
                stage,
                format!("face {f} repeats a vertex: {face:?}"),
            ));
        }
    }
    Ok(())
}

impl TriMesh {
    pub fn new(vertices: Vec<DVec3>, faces: Vec<[u32; 3]>) -> TriMesh {
        TriMesh {
            vertices,
            faces,
            colors: None,
        }
    }

    /// Checks what every stage relies on: finite positions, face indices in range, three distinct
    /// indices per face, colours (if any) one per vertex. `stage` names the caller in the error.
    pub fn validate(&self, stage: &'static str) -> Result<()> {
        let n = self.vertices.len();
        if let Some(i) = self.vertices.iter().position(|v| !v.is_finite()) {
            return Err(Error::arg(
                stage,
                format!("vertex {i} is not finite: {:?}", self.vertices[i]),
            ));
        }
        check_faces(stage, &self.faces, n)?;
        if let Some(c) = &self.colors {
            if c.len() != n {
                return Err(Error::arg(
                    stage,
                    format!("{} colours for {n} vertices", c.len()),
                ));
            }
        }
        Ok(())
    }

    /// `(v1 − v0) × (v2 − v0)` of face `f`: outward, with twice the face's area as its length.
    pub fn face_normal_unnormalised(&self, f: usize) -> DVec3 {
        let [a, b, c] = self.faces[f].map(|i| self.vertices[i as usize]);
        (b - a).cross(c - a)
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.faces.len())
            .map(|f| 0.5 * self.face_normal_unnormalised(f).length())
            .sum()
    }

    /// Signed enclosed volume (divergence theorem, tetrahedra to the origin): positive for a closed
    /// mesh with outward faces.
    pub fn signed_volume(&self) -> f64 {
        self.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| self.vertices[i as usize]);
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    /// Axis-aligned bounds `(min, max)` of the vertices (`None` for an empty mesh).
    pub fn bounds(&self) -> Option<(DVec3, DVec3)> {
        let first = *self.vertices.first()?;
        Some(
            self.vertices
                .iter()
                .fold((first, first), |(lo, hi), v| (lo.min(*v), hi.max(*v))),
        )
    }

    /// Counts edges by their adjacency and components by edge-connectivity (union–find over faces).
    pub fn topology(&self) -> Topology {
        // Per undirected edge: number of faces, and the net direction (+1 for a→b with a < b, −1 for
        // b→a). An interior edge of an oriented surface has two faces and net direction 0.
        let mut edges: HashMap<(u32, u32), (u32, i32, u32)> = HashMap::new();
        let mut parent: Vec<u32> = (0..self.faces.len() as u32).collect();
        fn find(parent: &mut [u32], mut x: u32) -> u32 {
            while parent[x as usize] != x {
                parent[x as usize] = parent[parent[x as usize] as usize];
                x = parent[x as usize];
            }
            x
        }
        let mut used = vec![false; self.vertices.len()];
        for (f, face) in self.faces.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (face[k], face[(k + 1) % 3]);
                used[a as usize] = true;
                let key = (a.min(b), a.max(b));
                let dir = if a < b { 1 } else { -1 };
                let e = edges.entry(key).or_insert((0, 0, f as u32));
                e.0 += 1;
                e.1 += dir;
                let (ra, rb) = (find(&mut parent, e.2), find(&mut parent, f as u32));
                if ra != rb {
                    parent[ra as usize] = rb;
                }
            }
        }
        let mut t = Topology {
            vertices: self.vertices.len(),
            faces: self.faces.len(),
            edges: edges.len(),
            unreferenced_vertices: used.iter().filter(|u| !**u).count(),
            ..Topology::default()
        };
        for &(count, net, _) in edges.values() {
            match count {
                1 => t.boundary_edges += 1,
                2 if net != 0 => t.misoriented_edges += 1,
                2 => {}
                _ => t.nonmanifold_edges += 1,
            }
        }
        t.components = (0..self.faces.len() as u32)
            .filter(|&f| find(&mut parent, f) == f)
            .count();
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetrahedron() -> TriMesh {
        TriMesh::new(
            vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z],
            // Outward: the face opposite the origin corner first.
            vec![[1, 2, 3], [0, 2, 1], [0, 1, 3], [0, 3, 2]],
        )
    }

    #[test]
    fn tetrahedron_is_watertight_with_euler_two_and_volume_one_sixth() {
        let m = tetrahedron();
        let t = m.topology();
        assert!(t.is_watertight(), "{t:?}");
        assert_eq!(t.euler(), 2);
        assert_eq!(t.components, 1);
        assert!((m.signed_volume() - 1.0 / 6.0).abs() < 1e-15);
        let area = 1.5 + 0.5 * 3f64.sqrt();
        assert!((m.area() - area).abs() < 1e-15);
    }

    #[test]
    fn one_flipped_face_is_three_misoriented_edges_and_a_missing_one_is_a_boundary() {
        let mut m = tetrahedron();
        m.faces[0] = [1, 3, 2];
        let t = m.topology();
        assert_eq!(t.misoriented_edges, 3);
        assert!(!t.is_watertight());
        m.faces.pop();
        let t = m.topology();
        assert_eq!(t.boundary_edges, 3);
    }

    #[test]
    fn validate_names_the_bad_face() {
        let mut m = tetrahedron();
        m.faces[2] = [0, 1, 7];
        let e = m.validate("test").unwrap_err().to_string();
        assert!(e.contains("face 2") && e.contains("vertex 7"), "{e}");
    }
}
