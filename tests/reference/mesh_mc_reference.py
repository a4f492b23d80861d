#!/usr/bin/env python3
"""Fixture for dense marching cubes (`lgaa-mesh`, `crates/mesh/src/mc.rs`): scikit-image's
`measure.marching_cubes(level=0)` (the Lewiner variant, `allow_degenerate=True`, `step_size=1`)
on two analytic signed-distance grids.

Grids (both sides build them the same way, so only a few samples are stored as a check): point
`(i, j, k)` is at `origin + (i·sx, j·sy, k·sz)` in float64; its value is the signed distance in
float64, written with an explicit operation order, rounded to float32 (numpy's and Rust's +, ·,
sqrt are IEEE-exact, so the float32 grids are identical):
- `sphere`: `sqrt((dx·dx + dy·dy) + dz·dz) − r` around an off-lattice centre, anisotropic spacing;
- `torus`: `sqrt((sqrt(dx·dx + dy·dy) − R)·(sqrt(dx·dx + dy·dy) − R) + dz·dz) − r` about the z axis.

scikit-image returns vertices in index space times `spacing`; the origin is added here in float64.
Its vertex on an edge is the linear interpolation of the level crossing, the same point as
Bourke's `p0 + |F0|/(|F0|+|F1|)·edge` up to rounding (it computes in float32). Its triangulation
is not Bourke's: the Lewiner tables split many non-ambiguous cases along the other diagonal (about
70 % of the faces differ, measured), which moves the total area by about 1e-6 relative. So the
skimage cases store the vertex set and skimage's area and volume only: `{name}/vertices` (f64,
rows sorted lexicographically), `{name}/area`, `{name}/volume` (f64, divergence theorem with
skimage's faces, which are outward too), `{name}/sample_index` / `sample_value` (every 97th grid
value, to check that the Rust grid is bit-identical), and the grid's `dims`, `spacing`, `origin`,
`params`.

The triangulation itself is checked against Bourke's tables as Open3D uses them: the grids
`sphere_o3d` and `torus_o3d` (cubic, isotropic: what `UniformTSDFVolume` takes) are injected as
its TSDF with weight 1 (`inject_volume_tsdf`) and meshed by its `extract_triangle_mesh`, which
puts lattice point (i, j, k) at `origin + (i + 1/2)·voxel` and emits `(t0, t2, t1)`. Stored:
`{name}/vertices` (sorted as above, with the grid origin added), `{name}/faces` (u32, indices into
the sorted vertices, Open3D's winding), `area`, `volume` and the grid's parameters.

Usage: mesh_mc_reference.py [--out DIR]
"""

import argparse
import os

import numpy as np
import open3d as o3d
from safetensors.numpy import save_file
from skimage import measure

HERE = os.path.dirname(os.path.abspath(__file__))

# Cubic, isotropic grids for Open3D's UniformTSDFVolume (its marching cubes needs resolution³ and
# one voxel length).
O3D_GRIDS = {
    "sphere_o3d": ("sphere", 40, 0.021, (-0.41, -0.43, -0.42), (0.013, -0.021, 0.007, 0.33)),
    "torus_o3d": ("torus", 40, 0.02, (-0.4, -0.4, -0.4), (0.27, 0.1)),
}

GRIDS = {
    # name: dims, spacing, origin, params
    "sphere": ((48, 44, 40), (0.02, 0.025, 0.03), (-0.5, -0.55, -0.6), (0.013, -0.021, 0.007, 0.37)),
    "torus": ((48, 48, 26), (0.019, 0.019, 0.014), (-0.45, -0.45, -0.18), (0.3, 0.12)),
}


def grid(name, dims, spacing, origin, params):
    ax = [origin[a] + np.arange(dims[a], dtype=np.float64) * spacing[a] for a in range(3)]
    x, y, z = np.meshgrid(*ax, indexing="ij")
    if name == "sphere":
        cx, cy, cz, r = params
        dx, dy, dz = x - cx, y - cy, z - cz
        f = np.sqrt((dx * dx + dy * dy) + dz * dz) - r
    else:
        big, small = params
        q = np.sqrt(x * x + y * y) - big
        f = np.sqrt(q * q + z * z) - small
    return f.astype(np.float32)


def canonical(verts, faces):
    order = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return verts[order], rank[faces]


def area_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    volume = (a * np.cross(b, c)).sum() / 6.0
    return float(area), float(volume)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "..", "fixtures"))
    args = ap.parse_args()
    out = {}
    for name, (dims, spacing, origin, params) in GRIDS.items():
        g = grid(name, dims, spacing, origin, params)
        verts, faces, _, _ = measure.marching_cubes(g, level=0.0, spacing=spacing)
        verts = verts.astype(np.float64) + np.asarray(origin)
        verts, faces = canonical(verts, faces.astype(np.int64))
        area, volume = area_volume(verts, faces)
        idx = np.arange(0, g.size, 97, dtype=np.int64)
        out[f"{name}/vertices"] = verts
        out[f"{name}/area"] = np.array([area])
        out[f"{name}/volume"] = np.array([volume])
        out[f"{name}/sample_index"] = idx
        out[f"{name}/sample_value"] = g.reshape(-1)[idx]
        out[f"{name}/dims"] = np.asarray(dims, dtype=np.int64)
        out[f"{name}/spacing"] = np.asarray(spacing, dtype=np.float64)
        out[f"{name}/origin"] = np.asarray(origin, dtype=np.float64)
        out[f"{name}/params"] = np.asarray(params, dtype=np.float64)
        print(f"{name}: {len(verts)} vertices, {len(faces)} faces, area {area:.6f}, volume {volume:.6f}")
    for name, (shape, n, voxel, origin, params) in O3D_GRIDS.items():
        g = grid(shape, (n, n, n), (voxel,) * 3, origin, params)
        vol = o3d.pipelines.integration.UniformTSDFVolume(
            length=voxel * n, resolution=n, sdf_trunc=1.0,
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
            origin=np.zeros((3, 1)))
        tw = np.stack([g.reshape(-1).astype(np.float64), np.ones(g.size)], axis=1)
        vol.inject_volume_tsdf(o3d.utility.Vector2dVector(tw))
        assert np.array_equal(np.asarray(vol.extract_volume_tsdf())[:, 0].astype(np.float32), g.reshape(-1))
        m = vol.extract_triangle_mesh()
        # Open3D puts lattice point (i, j, k) at origin + (i + 1/2)·voxel: the volume's origin is
        # zero here and the grid's origin is added in float64.
        verts = np.asarray(m.vertices) + np.asarray(origin)
        verts, faces = canonical(verts, np.asarray(m.triangles).astype(np.int64))
        area, volume = area_volume(verts, faces)
        out[f"{name}/vertices"] = verts
        out[f"{name}/faces"] = faces.astype(np.uint32)
        out[f"{name}/area"] = np.array([area])
        out[f"{name}/volume"] = np.array([volume])
        out[f"{name}/dims"] = np.asarray((n, n, n), dtype=np.int64)
        out[f"{name}/spacing"] = np.asarray((voxel,) * 3, dtype=np.float64)
        out[f"{name}/origin"] = np.asarray(origin, dtype=np.float64)
        out[f"{name}/params"] = np.asarray(params, dtype=np.float64)
        print(f"{name}: {len(verts)} vertices, {len(faces)} faces, area {area:.6f}, volume {volume:.6f}")
    os.makedirs(args.out, exist_ok=True)
    # safetensors writes an array's memory as it lies: a stack of transposed views would be stored
    # transposed.
    out = {k: np.ascontiguousarray(v) for k, v in out.items()}
    save_file(out, os.path.join(args.out, "mesh_mc.safetensors"))


if __name__ == "__main__":
    main()
