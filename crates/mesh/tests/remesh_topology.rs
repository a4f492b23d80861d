//! Topology of the remesh operations, checked against properties computed independently here:
//! watertightness and Euler characteristic (`TriMesh::topology`), vertex/face counts, edge lengths,
//! the valence energy, the collapse selection rule by brute force, and the data carried along.

mod common;
use common::icosphere;
use glam::DVec3;
use lgaa_mesh::remesh::{self, VertexData};
use lgaa_mesh::TriMesh;
use lgaa_tensor::fuzz::Rng;
use std::collections::{HashMap, HashSet};

fn uniform(rng: &mut Rng) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

fn jitter(v: &mut [DVec3], amount: f64, rng: &mut Rng) {
    for p in v {
        *p += DVec3::new(uniform(rng), uniform(rng), uniform(rng)) * (2.0 * amount) - amount;
    }
}

fn check_closed(v: &[DVec3], f: &[[u32; 3]], what: &str) {
    let m = TriMesh::new(v.to_vec(), f.to_vec());
    m.validate("test").unwrap();
    let t = m.topology();
    assert!(t.is_watertight(), "{what}: {t:?}");
    assert_eq!(t.euler(), 2, "{what}: {t:?}");
    assert_eq!(t.unreferenced_vertices, 0, "{what}: {t:?}");
}

fn edge_set(f: &[[u32; 3]]) -> HashSet<(u32, u32)> {
    f.iter()
        .flat_map(|face| (0..3).map(move |k| (face[k], face[(k + 1) % 3])))
        .map(|(a, b)| (a.min(b), a.max(b)))
        .collect()
}

fn max_edge(v: &[DVec3], f: &[[u32; 3]]) -> f64 {
    edge_set(f)
        .iter()
        .map(|&(a, b)| v[a as usize].distance(v[b as usize]))
        .fold(0.0, f64::max)
}

fn valence_energy(nv: usize, f: &[[u32; 3]]) -> i64 {
    let mut deg = vec![0i64; nv];
    for (a, b) in edge_set(f) {
        deg[a as usize] += 1;
        deg[b as usize] += 1;
    }
    deg.iter().map(|d| (d - 6) * (d - 6)).sum()
}

#[test]
fn split_keeps_watertight_and_euler_and_adds_two_faces_per_edge() {
    let mut rng = Rng::new(7);
    let (mut v, mut f) = icosphere(2, 0.5);
    jitter(&mut v, 0.01, &mut rng);
    let (nv, nf) = (v.len(), f.len());
    let edges = remesh::calc_edges(&f);
    let splits: Vec<bool> = (0..edges.edges.len()).map(|_| rng.below(3) == 0).collect();
    let s = splits.iter().filter(|x| **x).count();
    let n = remesh::split_edges(&mut v, &mut f, &edges, &splits);
    assert_eq!(n, s);
    assert_eq!(v.len(), nv + s);
    assert_eq!(f.len(), nf + 2 * s);
    check_closed(&v, &f, "after split");
    // The new vertices are the midpoints of their edges, in edge order.
    let split_edges: Vec<[u32; 2]> = edges
        .edges
        .iter()
        .zip(&splits)
        .filter(|(_, s)| **s)
        .map(|(e, _)| *e)
        .collect();
    for (k, [a, b]) in split_edges.iter().enumerate() {
        let want = (v[*a as usize] + v[*b as usize]) * 0.5;
        assert!(v[nv + k].distance(want) < 1e-15);
    }
}

#[test]
fn split_pass_leaves_no_edge_longer_than_max_when_every_edge_is_within_twice_max() {
    // A uniform 1-to-4 subdivision: every edge is split, so every new edge is a half edge or a
    // midline (half of the third side).
    let (mut v, mut f) = icosphere(1, 1.0);
    let lens: Vec<f64> = edge_set(&f)
        .iter()
        .map(|&(a, b)| v[a as usize].distance(v[b as usize]))
        .collect();
    let (lo, hi) = lens
        .iter()
        .fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
    // Half the longest edge (plus rounding room) is below the shortest one.
    let max = 0.5 * hi * (1.0 + 1e-9);
    assert!(max < lo, "{lo} {hi} {max}");
    let edges = remesh::calc_edges(&f);
    let splits: Vec<bool> = edges
        .edges
        .iter()
        .map(|&[a, b]| v[a as usize].distance(v[b as usize]) > max)
        .collect();
    remesh::split_edges(&mut v, &mut f, &edges, &splits);
    check_closed(&v, &f, "after split");
    let m = max_edge(&v, &f);
    assert!(m <= max, "longest edge {m} > max {max}");
}

#[test]
fn repeated_split_passes_bring_every_edge_below_max_and_stay_watertight() {
    let mut rng = Rng::new(11);
    let (mut v, mut f) = icosphere(1, 1.0);
    jitter(&mut v, 0.08, &mut rng);
    let max = 0.2;
    let mut passes = 0;
    while max_edge(&v, &f) > max {
        let longest = max_edge(&v, &f);
        let edges = remesh::calc_edges(&f);
        let splits: Vec<bool> = edges
            .edges
            .iter()
            .map(|&[a, b]| v[a as usize].distance(v[b as usize]) > max)
            .collect();
        remesh::split_edges(&mut v, &mut f, &edges, &splits);
        check_closed(&v, &f, "after a split pass");
        // No edge longer than max survives a pass: the long ones are gone (halved) and only new
        // interior edges may still be long, all shorter than the pass's longest input edge.
        let now = edge_set(&f);
        for (e, &[a, b]) in edges.edges.iter().enumerate() {
            if splits[e] {
                assert!(!now.contains(&(a, b)), "split edge {a}-{b} survived");
            }
        }
        assert!(max_edge(&v, &f) < longest);
        passes += 1;
        assert!(passes < 10, "split passes do not converge");
    }
    assert!(passes >= 2);
}

/// The ranks the reference gives (increasing priority, ties by index), its three max-propagation
/// rounds done by brute force over "shares a vertex" neighbourhoods.
fn brute_force_candidates(edges: &[[u32; 2]], pri: &[f64]) -> HashSet<usize> {
    let mut order: Vec<usize> = (0..edges.len()).collect();
    order.sort_by(|&i, &j| pri[i].partial_cmp(&pri[j]).unwrap().then(i.cmp(&j)));
    let mut rank = vec![0; edges.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r;
    }
    let mut at: HashMap<u32, Vec<usize>> = HashMap::new();
    for (e, &[a, b]) in edges.iter().enumerate() {
        at.entry(a).or_default().push(e);
        at.entry(b).or_default().push(e);
    }
    (0..edges.len())
        .filter(|&e| {
            let mut reach: HashSet<usize> = [e].into();
            for _ in 0..3 {
                let next: HashSet<usize> = reach
                    .iter()
                    .flat_map(|&x| edges[x].iter().flat_map(|v| at[v].iter().copied()))
                    .collect();
                reach.extend(next);
            }
            pri[e] > 0.0 && reach.iter().all(|&x| rank[x] <= rank[e])
        })
        .collect()
}

#[test]
fn collapse_keeps_watertight_and_follows_the_reference_priority_rule() {
    let mut rng = Rng::new(3);
    let (mut v, mut f) = icosphere(3, 1.0);
    jitter(&mut v, 0.03, &mut rng);
    let orig = v.clone();
    let edges = remesh::calc_edges(&f);
    let len: Vec<f64> = edges
        .edges
        .iter()
        .map(|&[a, b]| v[a as usize].distance(v[b as usize]))
        .collect();
    let mean = len.iter().sum::<f64>() / len.len() as f64;
    let pri: Vec<f64> = len.iter().map(|l| (1.0 - l / mean).max(0.0)).collect();
    let done = remesh::collapse_edges(&mut v, &mut f, &edges.edges, &pri);
    assert!(done.len() > 10, "{} collapses", done.len());
    let cands = brute_force_candidates(&edges.edges, &pri);
    let index: HashMap<[u32; 2], usize> = edges
        .edges
        .iter()
        .enumerate()
        .map(|(i, e)| (*e, i))
        .collect();
    let mut touched = HashSet::new();
    for c in &done {
        assert!(
            cands.contains(&index[c]),
            "collapsed {c:?} is no local maximum"
        );
        assert!(
            touched.insert(c[0]) && touched.insert(c[1]),
            "collapses share a vertex"
        );
        // The survivor (lower index) sits at the midpoint.
        let want = (orig[c[0] as usize] + orig[c[1] as usize]) * 0.5;
        assert!(v[c[0] as usize].distance(want) < 1e-15);
    }
    // Every collapse removes one vertex, three edges and two faces.
    assert_eq!(f.len(), 20 * 64 - 2 * done.len());
    let removed = remesh::pack(&mut v, &mut f);
    assert_eq!(removed, done.len());
    check_closed(&v, &f, "after collapse");
}

#[test]
fn of_two_adjacent_short_edges_the_higher_priority_collapses_and_ties_go_to_the_higher_index() {
    let (v0, f0) = icosphere(2, 1.0);
    let edges = remesh::calc_edges(&f0);
    // Two edges sharing vertex `s`.
    let e1 = 0;
    let [s, _] = edges.edges[e1];
    let e2 = (1..edges.edges.len())
        .find(|&e| edges.edges[e].contains(&s))
        .unwrap();
    for (p1, p2, winner) in [(0.3, 0.6, e2), (0.6, 0.3, e1), (0.5, 0.5, e2.max(e1))] {
        let mut pri = vec![0.0; edges.edges.len()];
        pri[e1] = p1;
        pri[e2] = p2;
        let (mut v, mut f) = (v0.clone(), f0.clone());
        let done = remesh::collapse_edges(&mut v, &mut f, &edges.edges, &pri);
        assert_eq!(done, vec![edges.edges[winner]], "priorities {p1}, {p2}");
        remesh::pack(&mut v, &mut f);
        check_closed(&v, &f, "after one collapse");
    }
}

#[test]
fn collapse_refuses_an_edge_whose_ends_share_more_than_two_neighbours() {
    // An octahedron's edge: its ends share exactly the two opposite vertices, so it collapses.
    // Octahedron: vertices ±x, ±y, ±z.
    let ov: Vec<DVec3> = [
        DVec3::X,
        -DVec3::X,
        DVec3::Y,
        -DVec3::Y,
        DVec3::Z,
        -DVec3::Z,
    ]
    .to_vec();
    let of: Vec<[u32; 3]> = vec![
        [0, 2, 4],
        [2, 1, 4],
        [1, 3, 4],
        [3, 0, 4],
        [2, 0, 5],
        [1, 2, 5],
        [3, 1, 5],
        [0, 3, 5],
    ];
    check_closed(&ov, &of, "octahedron");
    let e = remesh::calc_edges(&of);
    let mut pri = vec![0.0; e.edges.len()];
    pri[0] = 1.0;
    let (mut v, mut f) = (ov.clone(), of.clone());
    let done = remesh::collapse_edges(&mut v, &mut f, &e.edges, &pri);
    assert_eq!(done, vec![e.edges[0]]);
    remesh::pack(&mut v, &mut f);
    check_closed(&v, &f, "octahedron after a collapse");
    assert_eq!((v.len(), f.len()), (5, 6));
    // A vertex pair with three common neighbours: in a valence-3 vertex's fan the neighbours
    // share the apex; collapse the edge between two neighbours of a valence-3 vertex.
    let (mut v, mut f) = (ov.clone(), of.clone());
    // Insert a vertex at the centre of face 0 (a 1-to-3 split): its neighbours 0, 2, 4 now have
    // three common-neighbour paths between any two of them.
    v.push((ov[0] + ov[2] + ov[4]) / 3.0 * 1.1);
    f[0] = [0, 2, 6];
    f.push([2, 4, 6]);
    f.push([4, 0, 6]);
    check_closed(&v, &f, "octahedron with a valence-3 vertex");
    let e = remesh::calc_edges(&f);
    let target = e.edges.iter().position(|&x| x == [0, 2]).unwrap();
    let mut pri = vec![0.0; e.edges.len()];
    pri[target] = 1.0;
    let done = remesh::collapse_edges(&mut v, &mut f, &e.edges, &pri);
    assert!(done.is_empty(), "pinching collapse happened: {done:?}");
}

#[test]
fn flip_keeps_watertight_and_lowers_the_valence_energy() {
    let mut rng = Rng::new(5);
    let (mut v, mut f) = icosphere(2, 0.5);
    jitter(&mut v, 0.005, &mut rng);
    let edges = remesh::calc_edges(&f);
    let splits: Vec<bool> = (0..edges.edges.len()).map(|_| rng.below(4) == 0).collect();
    remesh::split_edges(&mut v, &mut f, &edges, &splits);
    let nf = f.len();
    let before = valence_energy(v.len(), &f);
    let old_edges = edge_set(&f);
    let flipped = remesh::flip_edges(&v, &mut f, true);
    assert!(flipped > 0);
    assert_eq!(f.len(), nf);
    check_closed(&v, &f, "after flip");
    let after = valence_energy(v.len(), &f);
    assert!(after < before, "valence energy {before} -> {after}");
    // Exactly `flipped` edges were replaced.
    let new_edges = edge_set(&f);
    assert_eq!(old_edges.difference(&new_edges).count(), flipped);
    // Every face still points outward (the sphere is star-shaped around the origin).
    for face in &f {
        let [a, b, c] = face.map(|i| v[i as usize]);
        assert!((b - a).cross(c - a).dot(a + b + c) > 0.0);
    }
}

#[derive(Clone, Debug, PartialEq)]
struct Tagged {
    p: DVec3,
    id: f64,
}

impl VertexData for Tagged {
    fn position(&self) -> DVec3 {
        self.p
    }
    fn midpoint(&self, o: &Self) -> Self {
        Tagged {
            p: (self.p + o.p) * 0.5,
            id: 0.5 * (self.id + o.id),
        }
    }
}

#[test]
fn pack_removes_unreferenced_vertices_and_keeps_data_aligned() {
    let (v0, f0) = icosphere(1, 1.0);
    // Interleave an unused vertex after every third one.
    let mut verts = Vec::new();
    let mut map = Vec::new();
    for (i, p) in v0.iter().enumerate() {
        map.push(verts.len() as u32);
        verts.push(Tagged {
            p: *p,
            id: i as f64,
        });
        if i % 3 == 0 {
            verts.push(Tagged {
                p: DVec3::splat(9.0),
                id: -1.0,
            });
        }
    }
    let mut f: Vec<[u32; 3]> = f0.iter().map(|t| t.map(|i| map[i as usize])).collect();
    let removed = remesh::pack(&mut verts, &mut f);
    assert_eq!(removed, v0.len().div_ceil(3));
    assert_eq!(verts.len(), v0.len());
    assert_eq!(f, f0);
    for (i, t) in verts.iter().enumerate() {
        assert_eq!((t.id, t.p), (i as f64, v0[i]));
    }
}

#[test]
fn a_full_remesh_pass_keeps_watertight_and_euler_and_carries_data() {
    let mut rng = Rng::new(9);
    let (v0, f0) = icosphere(2, 1.0);
    let mut verts: Vec<Tagged> = v0
        .iter()
        .enumerate()
        .map(|(i, p)| Tagged {
            p: *p,
            id: i as f64,
        })
        .collect();
    for t in &mut verts {
        t.p += DVec3::new(uniform(&mut rng), uniform(&mut rng), uniform(&mut rng)) * 0.04 - 0.02;
    }
    let mut f = f0;
    for pass in 1..=4u64 {
        let n = verts.len();
        let min = vec![0.1; n];
        let max = vec![0.2; n];
        let counts = remesh::ops::remesh(&mut verts, &mut f, &min, &max, true, &|face| {
            remesh::ops::face_edge_pick(pass, face)
        });
        let v: Vec<DVec3> = verts.iter().map(|t| t.p).collect();
        check_closed(&v, &f, &format!("after pass {pass}"));
        assert!(counts.split > 0 || pass > 1, "{counts:?}");
        // Every id is an average of original ids, so it stays in range.
        assert!(verts.iter().all(|t| (0.0..v0.len() as f64).contains(&t.id)));
    }
}
