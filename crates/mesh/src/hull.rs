//! The convex hull of a point set (f64 quickhull), the closed surface that the pipeline's
//! remeshing starts from: it has no holes whatever the cleaned mesh looked like.
//!
//! Semantics, matching Qhull (`scipy.spatial.ConvexHull`) on the vertex set:
//!
//! - Only *extreme* points become vertices. A point on a facet or on an edge of the hull (inside
//!   the hull of the others) is not a vertex, and neither is a point that is closer than the
//!   tolerance to the hull of the others (a near-duplicate of a vertex, a point a hair outside a
//!   flat facet).
//! - The tolerance is `1e-9·extent`, `extent` being the diagonal of the points' bounding box: a
//!   point counts as outside a face only when its distance to the face's plane exceeds it.
//! - Flat facets (several coplanar points) come out as some triangulation of the facet; every
//!   triangle is counter-clockwise seen from outside, so the surface is closed, consistently
//!   oriented (watertight, Euler characteristic 2) and its signed volume is positive.
//! - The output keeps only the hull vertices, in the order of their index in the input
//!   ([`convex_hull_indexed`] also returns those indices).
//! - Fewer than four non-coplanar points (all on one plane within the tolerance), or a non-finite
//!   coordinate, is an error naming the stage.
//!
//! Method: the quickhull of Barber, Dobkin and Huhdanpaa (1996). Start from a tetrahedron of four
//! far-apart points; give every remaining point to one face it lies outside of; repeatedly take
//! the point farthest outside one face (the "eye"), remove the faces it sees, and cone the horizon
//! to it; a point outside no new face is inside and dropped. Among points equally far outside (a
//! row of points on one cube edge, say) the eye is the one farthest from the face's centroid,
//! which is an end of the row and so a true vertex. Rounding can still leave a vertex that is not
//! extreme (all faces around it flat, or folded along one line only): such vertices are detected
//! from their faces' normals (those then lie on one plane, within 1e-9 rad; faces thinner than the
//! tolerance, whose normals rounding decides, are not consulted) and the hull is rebuilt from the
//! extreme points alone.

use crate::TriMesh;
use glam::DVec3;
use lgaa_tensor::{Error, Result};
use std::collections::HashMap;

const STAGE: &str = "convex hull";
/// Relative tolerance: distances below `REL_TOL·extent` count as zero.
const REL_TOL: f64 = 1e-9;
/// The rebuild from extreme points converges in one round in practice; a cap keeps it bounded.
const MAX_ROUNDS: usize = 4;

/// The convex hull of `points` as a closed triangle mesh with outward (counter-clockwise) faces;
/// only the hull's vertices are kept (see the module doc for the tolerance and the errors).
pub fn convex_hull(points: &[DVec3]) -> Result<TriMesh> {
    convex_hull_indexed(points).map(|(m, _)| m)
}

/// [`convex_hull`], and for each vertex of the result its index in `points` (increasing).
pub fn convex_hull_indexed(points: &[DVec3]) -> Result<(TriMesh, Vec<usize>)> {
    if let Some(i) = points.iter().position(|p| !p.is_finite()) {
        return Err(Error::arg(
            STAGE,
            format!("point {i} is not finite: {:?}", points[i]),
        ));
    }
    if points.len() < 4 {
        return Err(Error::arg(
            STAGE,
            format!(
                "{} points: a hull needs at least 4 non-coplanar points",
                points.len()
            ),
        ));
    }
    if points.len() > u32::MAX as usize {
        return Err(Error::arg(
            STAGE,
            format!("{} points: too many", points.len()),
        ));
    }
    let (lo, hi) = points.iter().fold((points[0], points[0]), |(lo, hi), p| {
        (lo.min(*p), hi.max(*p))
    });
    let eps = REL_TOL * (hi - lo).length();
    let mut ids: Vec<u32> = (0..points.len() as u32).collect();
    for _ in 0..MAX_ROUNDS {
        let faces = quickhull(points, &ids, eps)?;
        let keep = extreme_vertices(points, &faces, eps);
        let used = used_vertices(&faces);
        if keep.len() == used.len() {
            return Ok(compact(points, &faces, used));
        }
        ids = keep;
    }
    Err(Error::arg(
        STAGE,
        format!(
            "the hull did not settle after {MAX_ROUNDS} rebuilds (numerically degenerate input?)"
        ),
    ))
}

struct Face {
    v: [u32; 3],
    /// Unit outward normal (zero for a face of zero area, which then sees nothing).
    n: DVec3,
    /// A point of the plane (the first vertex).
    origin: DVec3,
    /// `adj[k]`: the face across the edge `v[k] → v[k+1]`.
    adj: [usize; 3],
    outside: Vec<u32>,
    alive: bool,
    visited: u32,
}

impl Face {
    fn new(points: &[DVec3], v: [u32; 3]) -> Face {
        let [a, b, c] = v.map(|i| points[i as usize]);
        let n = (b - a).cross(c - a);
        let len = n.length();
        Face {
            v,
            n: if len > 0.0 { n / len } else { DVec3::ZERO },
            origin: a,
            adj: [usize::MAX; 3],
            outside: Vec::new(),
            alive: true,
            visited: 0,
        }
    }

    fn dist(&self, p: DVec3) -> f64 {
        self.n.dot(p - self.origin)
    }

    fn centroid(&self, points: &[DVec3]) -> DVec3 {
        self.v
            .iter()
            .map(|&i| points[i as usize])
            .fold(DVec3::ZERO, |s, p| s + p)
            / 3.0
    }
}

fn degenerate(what: &str) -> Error {
    Error::arg(
        STAGE,
        format!("{what}: a hull needs at least 4 non-coplanar points (tolerance 1e-9·extent)"),
    )
}

/// Four far-apart points `[a, b, c, d]` with `d` above the plane of `a, b, c` (positive
/// orientation), or the error for a collinear or coplanar set.
fn initial_simplex(points: &[DVec3], ids: &[u32], eps: f64) -> Result<[u32; 4]> {
    let p = |i: u32| points[i as usize];
    // The two farthest apart of the six axis extremes.
    let mut ext = [ids[0]; 6];
    for &i in ids {
        for k in 0..3 {
            if p(i)[k] < p(ext[2 * k])[k] {
                ext[2 * k] = i;
            }
            if p(i)[k] > p(ext[2 * k + 1])[k] {
                ext[2 * k + 1] = i;
            }
        }
    }
    let (mut a, mut b, mut best) = (ext[0], ext[1], -1.0);
    for &i in &ext {
        for &j in &ext {
            let d = p(i).distance_squared(p(j));
            if d > best {
                (a, b, best) = (i, j, d);
            }
        }
    }
    if best.sqrt() <= eps {
        return Err(degenerate("all points coincide"));
    }
    let dir = (p(b) - p(a)).normalize();
    let (mut c, mut best) = (a, -1.0);
    for &i in ids {
        let d = (p(i) - p(a)).cross(dir).length();
        if d > best {
            (c, best) = (i, d);
        }
    }
    if best <= eps {
        return Err(degenerate("all points are collinear"));
    }
    let n = (p(b) - p(a)).cross(p(c) - p(a)).normalize();
    let (mut d, mut best) = (a, -1.0);
    for &i in ids {
        let h = n.dot(p(i) - p(a)).abs();
        if h > best {
            (d, best) = (i, h);
        }
    }
    if best <= eps {
        return Err(degenerate("all points are coplanar"));
    }
    Ok(if n.dot(p(d) - p(a)) > 0.0 {
        [a, b, c, d]
    } else {
        [a, c, b, d]
    })
}

/// Quickhull over `points[ids]`: the faces of the hull (vertex indices into `points`).
fn quickhull(points: &[DVec3], ids: &[u32], eps: f64) -> Result<Vec<[u32; 3]>> {
    let [a, b, c, d] = initial_simplex(points, ids, eps)?;
    let mut faces: Vec<Face> = [[a, c, b], [a, b, d], [b, c, d], [c, a, d]]
        .into_iter()
        .map(|v| Face::new(points, v))
        .collect();
    link_all(&mut faces);
    for &i in ids {
        if [a, b, c, d].contains(&i) {
            continue;
        }
        let q = points[i as usize];
        if let Some(f) = faces.iter_mut().find(|f| f.dist(q) > eps) {
            f.outside.push(i);
        }
    }
    let mut pending: Vec<usize> = (0..4).collect();
    let mut stamp = 0u32;
    let mut visible = Vec::new();
    let mut stack = Vec::new();
    let mut horizon: Vec<(u32, u32, usize)> = Vec::new();
    let mut orphans: Vec<u32> = Vec::new();
    while let Some(f0) = pending.pop() {
        if !faces[f0].alive || faces[f0].outside.is_empty() {
            continue;
        }
        let eye = pick_eye(points, &faces[f0], eps);
        let e = points[eye as usize];
        // The faces the eye sees: a connected patch around f0.
        stamp += 1;
        visible.clear();
        stack.clear();
        stack.push(f0);
        faces[f0].visited = stamp;
        while let Some(f) = stack.pop() {
            visible.push(f);
            for k in 0..3 {
                let g = faces[f].adj[k];
                if faces[g].visited != stamp && faces[g].dist(e) > eps {
                    faces[g].visited = stamp;
                    stack.push(g);
                }
            }
        }
        // Horizon edges, oriented as in the visible faces, with the hidden face across each.
        horizon.clear();
        for &f in &visible {
            for k in 0..3 {
                let g = faces[f].adj[k];
                if faces[g].visited != stamp {
                    horizon.push((faces[f].v[k], faces[f].v[(k + 1) % 3], g));
                }
            }
        }
        orphans.clear();
        for &f in &visible {
            faces[f].alive = false;
            orphans.extend(faces[f].outside.drain(..).filter(|&i| i != eye));
        }
        // Cone the horizon to the eye: face (u, w, eye) for each horizon edge u → w.
        let first_new = faces.len();
        let mut by_start: HashMap<u32, usize> = HashMap::with_capacity(horizon.len());
        for &(u, w, g) in &horizon {
            let nf = faces.len();
            let mut face = Face::new(points, [u, w, eye]);
            face.adj[0] = g;
            let kg = (0..3)
                .find(|&k| faces[g].v[k] == w && faces[g].v[(k + 1) % 3] == u)
                .ok_or_else(|| numerical("a horizon edge has no twin"))?;
            faces[g].adj[kg] = nf;
            faces.push(face);
            if by_start.insert(u, nf).is_some() {
                return Err(numerical("the horizon is not a simple loop"));
            }
        }
        for nf in first_new..faces.len() {
            let w = faces[nf].v[1];
            // Edge w → eye of face (u, w, eye) is edge eye → w, the third, of the face (w, x, eye).
            let next = *by_start
                .get(&w)
                .ok_or_else(|| numerical("the horizon is not closed"))?;
            faces[nf].adj[1] = next;
            faces[next].adj[2] = nf;
        }
        for &i in &orphans {
            let q = points[i as usize];
            if let Some(f) = (first_new..faces.len()).find(|&f| faces[f].dist(q) > eps) {
                faces[f].outside.push(i);
            }
        }
        pending.extend((first_new..faces.len()).filter(|&f| !faces[f].outside.is_empty()));
    }
    Ok(faces.iter().filter(|f| f.alive).map(|f| f.v).collect())
}

fn numerical(what: &str) -> Error {
    Error::arg(
        STAGE,
        format!("numerical failure: {what} (nearly degenerate input)"),
    )
}

/// The farthest point outside `f`; among those within `eps` of the farthest, the one farthest
/// from the face's centroid (an end of a row of tied points, not its middle).
fn pick_eye(points: &[DVec3], f: &Face, eps: f64) -> u32 {
    let far = f
        .outside
        .iter()
        .map(|&i| f.dist(points[i as usize]))
        .fold(f64::NEG_INFINITY, f64::max);
    let c = f.centroid(points);
    let mut best = (f64::NEG_INFINITY, f.outside[0]);
    for &i in &f.outside {
        let q = points[i as usize];
        if f.dist(q) >= far - eps {
            let r = q.distance_squared(c);
            if r > best.0 {
                best = (r, i);
            }
        }
    }
    best.1
}

/// Sets the adjacency of a closed set of faces from their shared edges.
fn link_all(faces: &mut [Face]) {
    let mut edge: HashMap<(u32, u32), usize> = HashMap::new();
    for (f, face) in faces.iter().enumerate() {
        for k in 0..3 {
            edge.insert((face.v[k], face.v[(k + 1) % 3]), f);
        }
    }
    for face in faces.iter_mut() {
        for k in 0..3 {
            let (u, w) = (face.v[k], face.v[(k + 1) % 3]);
            // Invariant: the initial tetrahedron is closed, every edge has its twin.
            face.adj[k] = edge[&(w, u)];
        }
    }
}

fn used_vertices(faces: &[[u32; 3]]) -> Vec<u32> {
    let mut used: Vec<u32> = faces.iter().flatten().copied().collect();
    used.sort_unstable();
    used.dedup();
    used
}

/// The hull vertices whose faces' normals span all three directions: the others lie on a flat
/// facet or on an edge, inside the hull of the rest.
///
/// With `n1` any face normal and `n2` the one most different from it, the vertex is extreme when
/// `|n1 × n2| > REL_TOL` and some normal leaves the plane of `n1, n2` by more than `REL_TOL` (as a
/// sine). Faces thinner than `eps` (twice the area over the longest edge) are left out: three
/// nearly collinear points on a flat facet have a plane that rounding alone decides.
fn extreme_vertices(points: &[DVec3], faces: &[[u32; 3]], eps: f64) -> Vec<u32> {
    let mut normals: HashMap<u32, Vec<DVec3>> = HashMap::new();
    for v in faces {
        let [a, b, c] = v.map(|i| points[i as usize]);
        let n = (b - a).cross(c - a);
        let longest = (b - a).length().max((c - b).length()).max((a - c).length());
        let len = n.length();
        if len <= eps * longest {
            continue;
        }
        for &i in v {
            normals.entry(i).or_default().push(n / len);
        }
    }
    let mut keep: Vec<u32> = normals
        .into_iter()
        .filter(|(_, ns)| spans_three_directions(ns))
        .map(|(i, _)| i)
        .collect();
    keep.sort_unstable();
    keep
}

fn spans_three_directions(ns: &[DVec3]) -> bool {
    let n1 = ns[0];
    let Some(c) = ns
        .iter()
        .map(|n| n1.cross(*n))
        .max_by(|a, b| a.length_squared().total_cmp(&b.length_squared()))
    else {
        return false;
    };
    if c.length() <= REL_TOL {
        return false;
    }
    let u = c.normalize();
    ns.iter().any(|n| n.dot(u).abs() > REL_TOL)
}

fn compact(points: &[DVec3], faces: &[[u32; 3]], used: Vec<u32>) -> (TriMesh, Vec<usize>) {
    let mut map = HashMap::with_capacity(used.len());
    for (k, &i) in used.iter().enumerate() {
        map.insert(i, k as u32);
    }
    let mesh = TriMesh::new(
        used.iter().map(|&i| points[i as usize]).collect(),
        // Invariant: `used` holds every index of `faces`.
        faces.iter().map(|f| f.map(|i| map[&i])).collect(),
    );
    (mesh, used.into_iter().map(|i| i as usize).collect())
}
