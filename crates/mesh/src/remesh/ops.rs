//! The four local operations of a remesh pass (collapse, split, pack, flip) and the pass itself, on
//! plain index arrays. Faces are `[u32; 3]`, counter-clockwise seen from outside; per-vertex data is
//! any [`VertexData`] (a bare position, or the optimizer's state), so the state travels with the
//! vertex through every operation.
//!
//! Every selection here is a deterministic function of the mesh: where the reference sorts with an
//! unstable sort, ties go to the lower index (a stable sort), and its random choice of the edge a
//! flagged face collapses is replaced by a hash of (pass number, face index) with the same odds
//! ([`face_edge_pick`]).

use glam::DVec3;
use std::cmp::Ordering;

/// Per-vertex data the remesh operations carry along: a position, and the vertex that replaces
/// two (the midpoint of a split edge, the survivor of a collapse).
pub trait VertexData: Clone {
    fn position(&self) -> DVec3;
    /// The average of both vertices' data, field by field.
    fn midpoint(&self, other: &Self) -> Self;
}

impl VertexData for DVec3 {
    fn position(&self) -> DVec3 {
        *self
    }
    fn midpoint(&self, other: &Self) -> Self {
        (*self + *other) * 0.5
    }
}

/// The undirected edges of a face list and each face's three edges.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Edges {
    /// `[a, b]` with `a < b`, sorted lexicographically, each once.
    pub edges: Vec<[u32; 2]>,
    /// Per face, the edge of side `k` (from corner `k` to corner `k + 1`).
    pub face_to_edge: Vec<[u32; 3]>,
}

/// One side of a face: the face and its side index `k` (corner `k` to corner `k + 1`).
pub type FaceSide = (u32, u8);

/// Builds [`Edges`] from a face list.
pub fn calc_edges(faces: &[[u32; 3]]) -> Edges {
    let mut sides: Vec<([u32; 2], u32)> = Vec::with_capacity(faces.len() * 3);
    for (f, face) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (face[k], face[(k + 1) % 3]);
            sides.push(([a.min(b), a.max(b)], (f * 3 + k) as u32));
        }
    }
    sides.sort_unstable();
    let mut edges: Vec<[u32; 2]> = Vec::new();
    let mut face_to_edge = vec![[0u32; 3]; faces.len()];
    for (key, side) in sides {
        if edges.last() != Some(&key) {
            edges.push(key);
        }
        face_to_edge[side as usize / 3][side as usize % 3] = (edges.len() - 1) as u32;
    }
    Edges {
        edges,
        face_to_edge,
    }
}

/// Per edge `[a, b]` (`a < b`): the face side that runs `a → b` (the "left" face) and the one that
/// runs `b → a` (the "right" face); `None` where the mesh has no such face (a boundary). On a
/// non-manifold edge the last face in order wins a slot.
pub fn edge_to_face(faces: &[[u32; 3]], edges: &Edges) -> Vec<[Option<FaceSide>; 2]> {
    let mut out = vec![[None; 2]; edges.edges.len()];
    for (f, face) in faces.iter().enumerate() {
        for k in 0..3 {
            let e = edges.face_to_edge[f][k] as usize;
            let right = face[k] > face[(k + 1) % 3];
            out[e][right as usize] = Some((f as u32, k as u8));
        }
    }
    out
}

/// Euclidean length of each edge.
pub fn edge_lengths<V: VertexData>(verts: &[V], edges: &[[u32; 2]]) -> Vec<f64> {
    edges
        .iter()
        .map(|&[a, b]| {
            verts[a as usize]
                .position()
                .distance(verts[b as usize].position())
        })
        .collect()
}

/// Which edge a face flagged for collapse hands its flag to, by rank in decreasing length: 2 is the
/// shortest, 1 the middle, 0 the longest. The reference draws `randint(0, 10)` clamped to 2 (the
/// shortest with probability 0.8, the others 0.1 each); we take the same odds from the SplitMix64
/// finaliser of `pass << 32 | face`, so that a run is reproducible.
pub fn face_edge_pick(pass: u64, face: usize) -> usize {
    let mut z = (pass << 32 | face as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    ((z % 10) as usize).min(2)
}

/// `n / max(|n|, 1e-6)`, the reference's normalisation of normals.
fn normalize_eps(n: DVec3) -> DVec3 {
    n / n.length().max(1e-6)
}

/// Per edge, whether a face hands it a collapse flag. A face is flagged when it is flipped against
/// its corners' vertex normals (`n_f · Σ n_v < 0`, with `n_v` the normalised sum of the unnormalised
/// normals of the faces around the vertex) or when its area is below `area_ratio · l²`, with `l` the
/// mean of its corners' `min_edgelen`. The flag goes to the edge `pick(face)` names (see
/// [`face_edge_pick`]; ties in length keep the side order).
pub fn face_collapses<V: VertexData>(
    verts: &[V],
    faces: &[[u32; 3]],
    edges: &Edges,
    edge_len: &[f64],
    min_edgelen: &[f64],
    area_ratio: f64,
    pick: &dyn Fn(usize) -> usize,
) -> Vec<bool> {
    let pos = |i: u32| verts[i as usize].position();
    let face_n: Vec<DVec3> = faces
        .iter()
        .map(|&[a, b, c]| (pos(b) - pos(a)).cross(pos(c) - pos(a)))
        .collect();
    let mut vert_n = vec![DVec3::ZERO; verts.len()];
    for (face, n) in faces.iter().zip(&face_n) {
        for &i in face {
            vert_n[i as usize] += *n;
        }
    }
    for n in &mut vert_n {
        *n = normalize_eps(*n);
    }
    let mut out = vec![false; edges.edges.len()];
    for (f, face) in faces.iter().enumerate() {
        let reference: DVec3 = face.iter().map(|&i| vert_n[i as usize]).sum();
        let flipped = face_n[f].dot(reference) < 0.0;
        let l = face.iter().map(|&i| min_edgelen[i as usize]).sum::<f64>() / 3.0;
        // |n_f| is twice the area.
        let small = face_n[f].length() < l * l * area_ratio * 2.0;
        if !(flipped || small) {
            continue;
        }
        let fe = edges.face_to_edge[f];
        let mut by_length = [0usize, 1, 2];
        // Decreasing length; a stable sort keeps ties in side order.
        by_length.sort_by(|&i, &j| {
            edge_len[fe[j] as usize]
                .partial_cmp(&edge_len[fe[i] as usize])
                .unwrap_or(Ordering::Equal)
        });
        out[fe[by_length[pick(f)]] as usize] = true;
    }
    out
}

/// Collapse priority per edge: `flag + max(0, 1 − l / mean(min_edgelen[a], min_edgelen[b]))`, the
/// flag from [`face_collapses`] with the reference's area ratio 0.5.
pub fn collapse_priorities<V: VertexData>(
    verts: &[V],
    faces: &[[u32; 3]],
    edges: &Edges,
    min_edgelen: &[f64],
    pick: &dyn Fn(usize) -> usize,
) -> Vec<f64> {
    let len = edge_lengths(verts, &edges.edges);
    let flags = face_collapses(verts, faces, edges, &len, min_edgelen, 0.5, pick);
    edges
        .edges
        .iter()
        .enumerate()
        .map(|(e, &[a, b])| {
            let m = 0.5 * (min_edgelen[a as usize] + min_edgelen[b as usize]);
            let shortness = (1.0 - len[e] / m).max(0.0);
            f64::from(u8::from(flags[e])) + shortness
        })
        .collect()
}

/// Rank of each value in a stable sort (ascending, or descending), NaN above every number.
fn stable_ranks(values: &[f64], descending: bool) -> Vec<usize> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    let cmp = |a: f64, b: f64| {
        a.partial_cmp(&b)
            .unwrap_or_else(|| a.is_nan().cmp(&b.is_nan()))
    };
    if descending {
        order.sort_by(|&i, &j| cmp(values[j], values[i]));
    } else {
        order.sort_by(|&i, &j| cmp(values[i], values[j]));
    }
    let mut rank = vec![0; values.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r;
    }
    rank
}

/// Collapses a set of mutually distant edges, chosen by priority, and returns them as
/// `[survivor, removed]` (the lower index survives).
///
/// Selection, as the reference makes it: edges are ranked by increasing priority (ties: lower edge
/// index lower); an edge with priority > 0 is a candidate when its rank is the largest within
/// three rounds of "vertex takes the max of its edges, edge takes the max of its two vertices".
/// A candidate `(s, e)` is collapsed when at most two paths `e – w – s'` lead from its end `e`
/// through a vertex `w` that is no candidate's endpoint to any candidate's start `s'` (normally
/// the two vertices opposite the edge; more would pinch the surface).
///
/// The survivor takes the midpoint of both vertices' data; faces that lose a corner are removed
/// (keeping the order of the others); the removed vertex stays in `verts`, unreferenced, until
/// [`pack`].
pub fn collapse_edges<V: VertexData>(
    verts: &mut [V],
    faces: &mut Vec<[u32; 3]>,
    edges: &[[u32; 2]],
    priorities: &[f64],
) -> Vec<[u32; 2]> {
    let nv = verts.len();
    let rank = stable_ranks(priorities, false);
    let mut edge_rank = rank.clone();
    let mut vert_rank = vec![0usize; nv];
    for _ in 0..3 {
        for (e, &[a, b]) in edges.iter().enumerate() {
            for v in [a, b] {
                vert_rank[v as usize] = vert_rank[v as usize].max(edge_rank[e]);
            }
        }
        for (e, &[a, b]) in edges.iter().enumerate() {
            edge_rank[e] = vert_rank[a as usize].max(vert_rank[b as usize]);
        }
    }
    let candidates: Vec<[u32; 2]> = (0..edges.len())
        .filter(|&e| edge_rank[e] == rank[e] && priorities[e] > 0.0)
        .map(|e| edges[e])
        .collect();

    // Count the paths end – w – start (w not a candidate endpoint).
    let mut conn = vec![0u64; nv];
    for &[s, _] in &candidates {
        conn[s as usize] = 1;
    }
    let spread = |conn: &mut Vec<u64>| {
        let edge_sum: Vec<u64> = edges
            .iter()
            .map(|&[a, b]| conn[a as usize] + conn[b as usize])
            .collect();
        for (&[a, b], s) in edges.iter().zip(edge_sum) {
            conn[a as usize] += s;
            conn[b as usize] += s;
        }
    };
    spread(&mut conn);
    for &[s, e] in &candidates {
        conn[s as usize] = 0;
        conn[e as usize] = 0;
    }
    spread(&mut conn);
    let collapses: Vec<[u32; 2]> = candidates
        .into_iter()
        .filter(|&[_, e]| conn[e as usize] <= 2)
        .collect();

    let mut dest: Vec<u32> = (0..nv as u32).collect();
    for &[s, e] in &collapses {
        let (s, e) = (s as usize, e as usize);
        verts[s] = verts[s].midpoint(&verts[e]);
        dest[e] = s as u32;
    }
    faces.retain_mut(|face| {
        *face = face.map(|i| dest[i as usize]);
        face[0] != face[1] && face[1] != face[2] && face[0] != face[2]
    });
    collapses
}

/// Splits the edges marked in `splits` at their midpoints (new vertices appended in edge order,
/// carrying the midpoint of the two endpoints' data) and returns how many. `edges` must be
/// [`calc_edges`] of `faces`.
///
/// Each face `c0 c1 c2` with split vertex `s_k` on side `k` becomes the shrunk face
/// `[s0|c0, s1|c1, s2|c2]` (the split vertex where side k is split, else the corner), kept in
/// place, plus one new face `[c_k, s_k, s_{k−1}|c_{k−1}]` per split side, appended after all shrunk
/// faces in (face, side) order.
pub fn split_edges<V: VertexData>(
    verts: &mut Vec<V>,
    faces: &mut Vec<[u32; 3]>,
    edges: &Edges,
    splits: &[bool],
) -> usize {
    let mut edge_vert = vec![u32::MAX; edges.edges.len()];
    let mut count = 0;
    for (e, &[a, b]) in edges.edges.iter().enumerate() {
        if splits[e] {
            edge_vert[e] = verts.len() as u32;
            let mid = verts[a as usize].midpoint(&verts[b as usize]);
            verts.push(mid);
            count += 1;
        }
    }
    if count == 0 {
        return 0;
    }
    let mut added = Vec::new();
    for (f, face) in faces.iter_mut().enumerate() {
        let side = edges.face_to_edge[f].map(|e| edge_vert[e as usize]);
        let corners = *face;
        let shrunk: [u32; 3] = std::array::from_fn(|k| {
            if side[k] != u32::MAX {
                side[k]
            } else {
                corners[k]
            }
        });
        for k in 0..3 {
            if side[k] != u32::MAX {
                added.push([corners[k], side[k], shrunk[(k + 2) % 3]]);
            }
        }
        *face = shrunk;
    }
    faces.extend(added);
    count
}

/// Removes the vertices no face uses (keeping the order of the others, data included) and
/// renumbers the faces; returns how many went.
pub fn pack<V>(verts: &mut Vec<V>, faces: &mut [[u32; 3]]) -> usize {
    let mut used = vec![false; verts.len()];
    for face in faces.iter() {
        for &i in face {
            used[i as usize] = true;
        }
    }
    let mut new_index = vec![u32::MAX; verts.len()];
    let mut next = 0u32;
    for (i, u) in used.iter().enumerate() {
        if *u {
            new_index[i] = next;
            next += 1;
        }
    }
    let before = verts.len();
    let mut i = 0;
    verts.retain(|_| {
        i += 1;
        used[i - 1]
    });
    for face in faces.iter_mut() {
        *face = face.map(|v| new_index[v as usize]);
    }
    before - verts.len()
}

/// Flips interior edges toward valence 6 and returns how many flipped.
///
/// Edge `[a, b]` with opposite corners `l` (of the face running a → b) and `r` becomes `[l, r]`
/// when that lowers `Σ (degree − 6)²` over the four vertices, i.e. when
/// `2 + deg l + deg r − deg a − deg b < 0`. Among candidates sharing a vertex only the one with
/// the most negative change flips (a stable ranking by decreasing change, the highest rank over its
/// four vertices wins; ties go to the higher edge index). With `normal_check`, a flip is refused
/// when either new face's normal points against the sum of the two old ones. The left face becomes
/// `[a, r, l]`, the right one `[b, l, r]`. Boundary edges never flip.
pub fn flip_edges(positions: &[DVec3], faces: &mut [[u32; 3]], normal_check: bool) -> usize {
    let edges = calc_edges(faces);
    let e2f = edge_to_face(faces, &edges);
    let mut degree = vec![0i64; positions.len()];
    for &[a, b] in &edges.edges {
        degree[a as usize] += 1;
        degree[b as usize] += 1;
    }
    // Candidates: (edge, [a, b, l, r], [left face, right face], loss change).
    let mut cands: Vec<([u32; 4], [u32; 2], f64)> = Vec::new();
    for (e, &[a, b]) in edges.edges.iter().enumerate() {
        let [Some((fl, sl)), Some((fr, sr))] = e2f[e] else {
            continue;
        };
        let l = faces[fl as usize][(sl as usize + 2) % 3];
        let r = faces[fr as usize][(sr as usize + 2) % 3];
        let d = |v: u32| degree[v as usize];
        let change = 2 + d(l) + d(r) - d(a) - d(b);
        if change < 0 {
            cands.push(([a, b, l, r], [fl, fr], change as f64));
        }
    }
    if cands.is_empty() {
        return 0;
    }
    let changes: Vec<f64> = cands.iter().map(|c| c.2).collect();
    let rank = stable_ranks(&changes, true);
    let mut vert_rank = vec![0usize; positions.len()];
    for (c, (quad, _, _)) in cands.iter().enumerate() {
        for &v in quad {
            vert_rank[v as usize] = vert_rank[v as usize].max(rank[c]);
        }
    }
    let mut flipped = 0;
    for (c, &(quad, [fl, fr], _)) in cands.iter().enumerate() {
        let best = quad.iter().map(|&v| vert_rank[v as usize]).max();
        if best != Some(rank[c]) {
            continue;
        }
        let [a, b, l, r] = quad;
        if normal_check {
            let p = |v: u32| positions[v as usize] - positions[a as usize];
            let (pb, pl, pr) = (p(b), p(l), p(r));
            let n = pb.cross(pl) + pr.cross(pb);
            if n.dot(pr.cross(pl)) <= 0.0 || n.dot((pl - pb).cross(pr - pb)) <= 0.0 {
                continue;
            }
        }
        faces[fl as usize] = [a, r, l];
        faces[fr as usize] = [b, l, r];
        flipped += 1;
    }
    flipped
}

/// What one [`remesh`] pass did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RemeshCounts {
    pub collapsed: usize,
    pub split: usize,
    pub removed_vertices: usize,
    pub flipped: usize,
}

/// The reference stops splitting once the mesh (with its one placeholder vertex) has this many
/// vertices.
pub const MAX_VERTICES: usize = 1_000_000;

/// One remesh pass: collapse (priority from [`collapse_priorities`] with `min_edgelen`), split
/// the edges longer than the mean of their endpoints' `max_edgelen` (unless the mesh has
/// [`MAX_VERTICES`]), pack, and (with `flip`) flip with the normal check. `min_edgelen` and
/// `max_edgelen` are per vertex of the input and keep their vertices' values through the collapse
/// (as the reference evaluates them before it). `pick` is the collapse edge choice per face.
pub fn remesh<V: VertexData>(
    verts: &mut Vec<V>,
    faces: &mut Vec<[u32; 3]>,
    min_edgelen: &[f64],
    max_edgelen: &[f64],
    flip: bool,
    pick: &dyn Fn(usize) -> usize,
) -> RemeshCounts {
    let mut counts = RemeshCounts::default();
    let nv = verts.len();
    let edges = calc_edges(faces);
    let priorities = collapse_priorities(verts, faces, &edges, min_edgelen, pick);
    counts.collapsed = collapse_edges(verts, faces, &edges.edges, &priorities).len();

    // The reference counts its dummy vertex too.
    if nv + 1 < MAX_VERTICES {
        let edges = calc_edges(faces);
        let len = edge_lengths(verts, &edges.edges);
        let splits: Vec<bool> = edges
            .edges
            .iter()
            .zip(&len)
            .map(|(&[a, b], &l)| l > 0.5 * (max_edgelen[a as usize] + max_edgelen[b as usize]))
            .collect();
        counts.split = split_edges(verts, faces, &edges, &splits);
    }
    counts.removed_vertices = pack(verts, faces);
    if flip {
        let pos: Vec<DVec3> = verts.iter().map(|v| v.position()).collect();
        counts.flipped = flip_edges(&pos, faces, true);
    }
    counts
}
