#!/usr/bin/env python3
"""References for lgaa-mesh's convex hull (`crates/mesh/tests/hull.rs`) and mesh PLY reader
(`crates/mesh/tests/ply.rs`).

1. Hull vs Qhull. `scipy.spatial.ConvexHull` (Qhull, scipy's default options) of point sets that
   stress the coplanar and near-duplicate handling:
   - `ball`: uniform in a ball (general position);
   - `box`: an axis-aligned box's 8 corners plus many points exactly on its faces and edges and
     some inside (flat facets; only the corners are vertices);
   - `rotated_box`: the same, rotated, so the face points are coplanar only to rounding;
   - `sphere`: points on a sphere (every point is a vertex);
   - `near_dup`: a ball plus, for some hull vertices, a copy moved by 1e-11·extent towards or away
     from the centroid (then exactly one of the pair is extreme), plus near-copies of interior
     points.
   Stored per case: `hull/<case>/points` [n, 3] f64, `vertices` (sorted input indices) i64,
   `volume` and `area` f64 [1]. The script asserts what each case is meant to show (the box
   hulls are their corners, one point of each near-duplicate pair is a vertex).
2. PLY files written by other libraries, stored as their bytes (`ply/<file>/bytes`, one i64 per
   byte: the fixture comparison then checks them exactly), with the arrays a reader must get
   (`ply/<file>/vertices` f64, `faces` i64 (polygons fan-triangulated), `colors` f64 in [0, 1]):
   - `mesh_trimesh_ascii.ply`, `mesh_trimesh_binary.ply`: trimesh's exporter (float xyz, uchar
     RGBA), an icosphere with per-vertex colours; the expected arrays are trimesh's own load of
     each file;
   - `mesh_plyfile_quads.ply`: plyfile, big-endian, float xyz, ushort colours, quads and a pentagon
     with a ushort count and uint indices, an extra `edge` element; expected arrays built here.
3. Our writer's layout, read by trimesh: `ply/lgaa/{vertices, faces, colors}` is a mesh and
   `ply/lgaa/bytes` the file `lgaa_mesh::ply::write_mesh_to` must write for it (the layout its
   module doc states: binary little-endian, `double` xyz, `uchar` rgb, `list uchar int
   vertex_indices`), built here byte by byte; this script checks that trimesh loads those bytes
   as that mesh, and the Rust test that our writer produces exactly those bytes.

Random inputs come from torch's generator (`torch.rand` converts its bits exactly), so they do not
depend on the CPU.

Usage: mesh_hull_reference.py [--out DIR]
"""

import argparse
import io
import json
import struct
import os
import tempfile

import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import trimesh
from plyfile import PlyData, PlyElement
from safetensors.torch import save_file
from scipy.spatial import ConvexHull

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "fixtures")


def uniform(gen, n, lo=-1.0, hi=1.0):
    return (lo + (hi - lo) * torch.rand(n, 3, dtype=torch.float64, generator=gen)).numpy()


def in_ball(gen, n):
    out = []
    while sum(len(o) for o in out) < n:
        p = uniform(gen, 2 * n)
        out.append(p[(p * p).sum(1) <= 1.0])
    return np.concatenate(out)[:n]


def shuffle(gen, p):
    return p[torch.randperm(len(p), generator=gen).numpy()]


def box_points(gen, half):
    half = np.asarray(half)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64) * half
    faces = uniform(gen, 600) * half
    axis = (torch.rand(600, generator=gen) * 3).long().numpy()
    sign = np.where(torch.rand(600, generator=gen).numpy() < 0.5, -1.0, 1.0)
    faces[np.arange(600), axis] = sign * half[axis]
    edges = uniform(gen, 60) * half
    free = (torch.rand(60, generator=gen) * 3).long().numpy()
    for i in range(60):
        for k in range(3):
            if k != free[i]:
                edges[i, k] = (1.0 if torch.rand(1, generator=gen).item() < 0.5 else -1.0) * half[k]
    inside = uniform(gen, 200) * half * 0.9
    return shuffle(gen, np.concatenate([corners, faces, edges, inside])), corners


def rotation(gen):
    q = torch.randn(4, dtype=torch.float64, generator=gen).numpy()
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def hull_cases(gen):
    cases = {}
    cases["ball"] = in_ball(gen, 3000) * 0.7 + np.array([0.3, -0.2, 1.1])
    half = [1.0, 0.5, 0.75]
    p, corners = box_points(gen, half)
    cases["box"] = p
    r = rotation(gen)
    cases["rotated_box"] = p @ r.T + np.array([0.1, 0.2, -0.3])
    s = in_ball(gen, 2000)
    cases["sphere"] = s / np.linalg.norm(s, axis=1, keepdims=True) * 0.4 + np.array([0.0, 0.0, 0.5])
    base = in_ball(gen, 800)
    h = ConvexHull(base)
    c = base.mean(0)
    ext = np.linalg.norm(base.max(0) - base.min(0))
    dup_of = h.vertices[:80]
    moved = []
    for k, i in enumerate(dup_of):
        d = (c - base[i]) / np.linalg.norm(c - base[i])
        moved.append(base[i] + (1 if k % 2 == 0 else -1) * 1e-11 * ext * d)
    inner = np.setdiff1d(np.arange(len(base)), h.vertices)[:50]
    jitter = (torch.rand(50, 3, dtype=torch.float64, generator=gen).numpy() - 0.5) * 1e-12
    cases["near_dup"] = np.concatenate([base, np.array(moved), base[inner] + jitter])
    return cases, corners, dup_of, len(base)


def check(name, cond, what):
    if not cond:
        raise SystemExit(f"{name}: {what}")


def store_bytes(tensors, path, name):
    with open(path, "rb") as f:
        data = np.frombuffer(f.read(), dtype=np.uint8)
    tensors[f"ply/{name}/bytes"] = torch.tensor(data.astype(np.int64))


def ply_files(out_dir, tensors):
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.8)
    v = ico.vertices
    rgba = np.stack([(v[:, 0] + 1) * 127, (v[:, 1] + 1) * 127, (v[:, 2] + 1) * 127, np.full(len(v), 255.0)], 1)
    ico.visual.vertex_colors = np.round(rgba).astype(np.uint8)
    meta = []
    for enc in ["ascii", "binary"]:
        name = f"mesh_trimesh_{enc}.ply"
        path = os.path.join(out_dir, name)
        with open(path, "wb") as f:
            f.write(trimesh.exchange.ply.export_ply(ico, encoding=enc))
        store_bytes(tensors, path, name)
        back = trimesh.load(path, process=False)
        tensors[f"ply/{name}/vertices"] = torch.tensor(np.asarray(back.vertices, np.float64))
        tensors[f"ply/{name}/faces"] = torch.tensor(np.asarray(back.faces, np.int64))
        tensors[f"ply/{name}/colors"] = torch.tensor(np.asarray(back.visual.vertex_colors[:, :3], np.float64) / 255.0)
        meta.append({"file": name, "vertices": len(back.vertices), "faces": len(back.faces)})

    # plyfile: a grid of quads plus a pentagon, big-endian, ushort colours, an extra element.
    nx, ny = 4, 3
    xs, ys = np.meshgrid(np.arange(nx + 1, dtype=np.float64), np.arange(ny + 1, dtype=np.float64), indexing="xy")
    xyz = np.stack([xs.ravel() * 0.25, ys.ravel() * 0.5 - 0.3, 0.1 * xs.ravel() * ys.ravel()], 1).astype(np.float32)
    pent = np.array([[2.0, 0.0, 0.0], [2.5, 0.3, 0.0], [2.4, 0.9, 0.1], [1.9, 1.0, 0.1], [1.7, 0.4, 0.0]], np.float32)
    xyz = np.concatenate([xyz, pent])
    nv = len(xyz)
    col = (np.arange(nv * 3).reshape(nv, 3) * 2731 % 65536).astype(np.uint16)
    polys = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            polys.append([a, a + 1, a + nx + 2, a + nx + 1])
    first = (nx + 1) * (ny + 1)
    polys.append(list(range(first, first + 5)))
    vert = np.empty(nv, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", ">u2"), ("green", ">u2"), ("blue", ">u2")])
    for k, n in enumerate("xyz"):
        vert[n] = xyz[:, k]
    for k, n in enumerate(["red", "green", "blue"]):
        vert[n] = col[:, k]
    face = np.empty(len(polys), dtype=[("vertex_indices", "O"), ("flags", ">u1")])
    face["vertex_indices"] = [np.array(p, dtype=">u4") for p in polys]
    face["flags"] = np.arange(len(polys)) % 3
    edge = np.array([(0, 1), (1, 2)], dtype=[("vertex1", ">i4"), ("vertex2", ">i4")])
    name = "mesh_plyfile_quads.ply"
    PlyData([
        PlyElement.describe(vert, "vertex"),
        PlyElement.describe(face, "face", len_types={"vertex_indices": "u2"}, val_types={"vertex_indices": "u4"}),
        PlyElement.describe(edge, "edge"),
    ], byte_order=">", comments=["lgaa mesh reader fixture"]).write(os.path.join(out_dir, name))
    store_bytes(tensors, os.path.join(out_dir, name), name)
    tris = [[p[0], p[k], p[k + 1]] for p in polys for k in range(1, len(p) - 1)]
    tensors[f"ply/{name}/vertices"] = torch.tensor(xyz.astype(np.float64))
    tensors[f"ply/{name}/faces"] = torch.tensor(np.array(tris, np.int64))
    tensors[f"ply/{name}/colors"] = torch.tensor(col.astype(np.float64) / 65535.0)
    meta.append({"file": name, "vertices": nv, "faces": len(tris)})
    return meta


def lgaa_layout(gen, tensors):
    n = 7
    v = (torch.rand(n, 3, dtype=torch.float64, generator=gen).numpy() - 0.5) * 3.0
    faces = np.array([[0, 1, 2], [2, 1, 3], [3, 4, 5], [6, 5, 4], [0, 2, 6]], np.int64)
    rgb = (torch.rand(n, 3, generator=gen) * 256).long().clamp(max=255).numpy()
    header = ("ply\nformat binary_little_endian 1.0\ncomment lgaa-mesh\n"
              f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    data = header.encode()
    for i in range(n):
        data += struct.pack("<dddBBB", *v[i], *rgb[i])
    for f in faces:
        data += struct.pack("<Biii", 3, *f)
    m = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    check("lgaa", np.array_equal(np.asarray(m.vertices), v), "trimesh reads other vertices")
    check("lgaa", np.array_equal(np.asarray(m.faces), faces), "trimesh reads other faces")
    check("lgaa", np.array_equal(np.asarray(m.visual.vertex_colors)[:, :3], rgb), "trimesh reads other colours")
    tensors["ply/lgaa/vertices"] = torch.tensor(v)
    tensors["ply/lgaa/faces"] = torch.tensor(faces)
    tensors["ply/lgaa/colors"] = torch.tensor(rgb.astype(np.float64) / 255.0)
    tensors["ply/lgaa/bytes"] = torch.tensor(np.frombuffer(data, np.uint8).astype(np.int64))
    return {"file": "lgaa", "vertices": n, "faces": len(faces)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=FIXTURES)
    out_dir = ap.parse_args().out
    os.makedirs(out_dir, exist_ok=True)
    gen = torch.Generator().manual_seed(20261224)
    cases, corners, dup_of, n_base = hull_cases(gen)
    tensors, meta = {}, []
    for name, p in cases.items():
        h = ConvexHull(p)
        verts = np.sort(h.vertices).astype(np.int64)
        if name in ("box", "rotated_box"):
            check(name, len(verts) == 8, f"{len(verts)} vertices, expected the 8 corners")
            got = np.sort(cases["box"][verts], axis=0)
            check(name, np.array_equal(got, np.sort(corners, axis=0)), "vertices are not the corners")
        if name == "near_dup":
            for k, i in enumerate(dup_of):
                both = [i in verts, (n_base + k) in verts]
                check(name, sum(both) == 1, f"pair {k}: vertex flags {both}")
        tensors[f"hull/{name}/points"] = torch.tensor(p)
        tensors[f"hull/{name}/vertices"] = torch.tensor(verts)
        tensors[f"hull/{name}/volume"] = torch.tensor([h.volume], dtype=torch.float64)
        tensors[f"hull/{name}/area"] = torch.tensor([h.area], dtype=torch.float64)
        meta.append({"case": name, "points": len(p), "vertices": len(verts)})
    with tempfile.TemporaryDirectory() as tmp:
        meta += ply_files(tmp, tensors)
    meta.append(lgaa_layout(gen, tensors))
    path = os.path.join(out_dir, "mesh_hull.safetensors")
    save_file({k: v.contiguous() for k, v in tensors.items()}, path, metadata={"cases": json.dumps(meta)})
    print(path, json.dumps(meta))


if __name__ == "__main__":
    main()
