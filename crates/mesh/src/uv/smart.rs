//! Blender's "Smart UV Project", the charting half: projection axes from the face normals, each
//! face to its nearest axis, each axis group split into edge-connected islands, each island
//! projected orthographically onto its axis plane. [`super::pack`] arranges the islands.
//!
//! The axis search, as Blender's `smart_project` runs it (area weight 0):
//! 1. faces sorted by area, largest first (ties by index); faces of area ≤ [`AREA_IGNORE`] take no
//!    part (they join a neighbour's island afterwards, see [`charts`]);
//! 2. the seed normal is the largest face's; every face not yet taken whose normal is within
//!    *half* the angle limit of the seed joins the seed's set, and the set's normalised mean normal
//!    becomes an axis;
//! 3. among the faces not yet taken, the one whose best cosine to every axis so far is lowest is
//!    the next seed (its set starts with it alone), as long as that angle exceeds the limit;
//!    otherwise the search ends.
//!
//! Faces then go to the axis of largest cosine (the first on ties).

use glam::{DVec2, DVec3};

/// Faces with at most this area (world units²) are left out of the axis search, as Blender's
/// `smart_uv_project_area_ignore`.
pub const AREA_IGNORE: f64 = 1e-12;

/// One chart: the faces of one island of one axis group, projected on the axis plane.
#[derive(Clone, Debug, PartialEq)]
pub struct Chart {
    /// Index into the axis list.
    pub axis: usize,
    pub faces: Vec<u32>,
    /// Per face of `faces`, its three corners' projected coordinates (world units, not packed).
    pub uv: Vec<[DVec2; 3]>,
}

/// The result of the charting half.
#[derive(Clone, Debug, PartialEq)]
pub struct Charting {
    pub axes: Vec<DVec3>,
    pub charts: Vec<Chart>,
}

/// Unit face normals and areas (a degenerate face gets the zero normal).
pub fn face_normals_areas(vertices: &[DVec3], faces: &[[u32; 3]]) -> (Vec<DVec3>, Vec<f64>) {
    faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| vertices[i as usize]);
            let n = (b - a).cross(c - a);
            let len = n.length();
            let unit = if len > 0.0 && len.is_finite() {
                n / len
            } else {
                DVec3::ZERO
            };
            (unit, 0.5 * len)
        })
        .unzip()
}

/// The projection axes for faces with these unit normals and areas, at `angle_limit` radians.
pub fn projection_axes(normals: &[DVec3], areas: &[f64], angle_limit: f64) -> Vec<DVec3> {
    let mut order: Vec<usize> = (0..normals.len())
        .filter(|&f| areas[f] > AREA_IGNORE)
        .collect();
    // Largest first; the index breaks ties so the result does not depend on the sort algorithm.
    order.sort_by(|&a, &b| areas[b].total_cmp(&areas[a]).then(a.cmp(&b)));
    let Some(&first) = order.first() else {
        return vec![];
    };
    let (cos_limit, cos_half) = (angle_limit.cos(), (0.5 * angle_limit).cos());
    let mut taken = vec![false; normals.len()];
    let mut axes: Vec<DVec3> = vec![];
    let mut seed = normals[first];
    let mut set: Vec<usize> = vec![];
    loop {
        for &f in &order {
            if !taken[f] && normals[f].dot(seed) > cos_half {
                taken[f] = true;
                set.push(f);
            }
        }
        let sum: DVec3 = set.iter().map(|&f| normals[f]).sum();
        let len = sum.length();
        if len > 0.0 {
            axes.push(sum / len);
        }
        // The face farthest from every axis so far.
        let mut best: Option<(f64, usize)> = None;
        for &f in &order {
            if taken[f] {
                continue;
            }
            let closest = axes
                .iter()
                .map(|a| a.dot(normals[f]))
                .fold(-1.0f64, f64::max);
            if best.is_none_or(|(c, _)| closest < c) {
                best = Some((closest, f));
            }
        }
        match best {
            Some((c, f)) if c < cos_limit => {
                seed = normals[f];
                taken[f] = true;
                set = vec![f];
            }
            _ if !axes.is_empty() => break,
            // Only reachable when the first set's normals cancel out exactly: start again from
            // the next face, so that a mesh with faces always gets an axis.
            _ => match order.iter().find(|&&f| !taken[f]) {
                Some(&f) => {
                    seed = normals[f];
                    taken[f] = true;
                    set = vec![f];
                }
                None => return vec![DVec3::Z],
            },
        }
    }
    axes
}

/// An orthonormal `(t, b)` with `t × b = n` for unit `n`: coordinates `(t·p, b·p)` show a face
/// facing `n` counter-clockwise.
pub fn plane_basis(n: DVec3) -> (DVec3, DVec3) {
    let helper = if n.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
    let t = helper.cross(n).normalize();
    let b = n.cross(t);
    (t, b)
}

/// Groups, islands and projections (see the module doc). Degenerate faces (area ≤
/// [`AREA_IGNORE`]) take the group of an edge neighbour (axis 0 if they have none), so every face
/// gets coordinates.
pub fn charts(vertices: &[DVec3], faces: &[[u32; 3]], angle_limit: f64) -> Charting {
    let (normals, areas) = face_normals_areas(vertices, faces);
    let mut axes = projection_axes(&normals, &areas, angle_limit);
    if axes.is_empty() {
        axes.push(DVec3::Z);
    }
    let nf = faces.len();
    let mut group: Vec<Option<usize>> = (0..nf)
        .map(|f| {
            (areas[f] > AREA_IGNORE).then(|| {
                let mut best = (axes[0].dot(normals[f]), 0);
                for (k, a) in axes.iter().enumerate().skip(1) {
                    let c = a.dot(normals[f]);
                    if c > best.0 {
                        best = (c, k);
                    }
                }
                best.1
            })
        })
        .collect();

    let neighbours = edge_neighbours(faces);
    // Degenerate faces: repeatedly take a grouped neighbour's group (lowest face index first).
    loop {
        let mut changed = false;
        for f in 0..nf {
            if group[f].is_none() {
                if let Some(g) = neighbours[f].iter().find_map(|&o| group[o as usize]) {
                    group[f] = Some(g);
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    let group: Vec<usize> = group.into_iter().map(|g| g.unwrap_or(0)).collect();

    // Islands: union–find over edges whose two faces share a group.
    let mut parent: Vec<u32> = (0..nf as u32).collect();
    fn find(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            parent[x as usize] = parent[parent[x as usize] as usize];
            x = parent[x as usize];
        }
        x
    }
    for f in 0..nf {
        for &o in &neighbours[f] {
            if group[o as usize] == group[f] {
                let (a, b) = (find(&mut parent, f as u32), find(&mut parent, o));
                if a != b {
                    parent[a.max(b) as usize] = a.min(b);
                }
            }
        }
    }
    // Charts in order of their lowest face, faces in index order within a chart.
    let mut chart_of_root = std::collections::HashMap::new();
    let mut charts: Vec<Chart> = vec![];
    let bases: Vec<(DVec3, DVec3)> = axes.iter().map(|&a| plane_basis(a)).collect();
    for f in 0..nf {
        let root = find(&mut parent, f as u32);
        let c = *chart_of_root.entry(root).or_insert_with(|| {
            charts.push(Chart {
                axis: group[f],
                faces: vec![],
                uv: vec![],
            });
            charts.len() - 1
        });
        let (t, b) = bases[group[f]];
        let uv = faces[f].map(|i| {
            let p = vertices[i as usize];
            DVec2::new(t.dot(p), b.dot(p))
        });
        charts[c].faces.push(f as u32);
        charts[c].uv.push(uv);
    }
    Charting { axes, charts }
}

/// Per face, the faces that share an edge with it (each once, ascending).
pub fn edge_neighbours(faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut by_edge: std::collections::HashMap<(u32, u32), Vec<u32>> =
        std::collections::HashMap::new();
    for (f, face) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (face[k], face[(k + 1) % 3]);
            by_edge
                .entry((a.min(b), a.max(b)))
                .or_default()
                .push(f as u32);
        }
    }
    let mut out = vec![vec![]; faces.len()];
    for fs in by_edge.values() {
        for &a in fs {
            for &b in fs {
                if a != b {
                    out[a as usize].push(b);
                }
            }
        }
    }
    for n in &mut out {
        n.sort_unstable();
        n.dedup();
    }
    out
}
