#!/usr/bin/env python3
"""Fixture for TSDF fusion (`lgaa-mesh`, `crates/mesh/src/tsdf.rs`): Open3D 0.20's legacy TSDF
integration of ray-cast depth and colour images of an analytic scene, and its marching cubes.

Scene: the union of a sphere (radius 0.3 at the origin) and an axis-aligned box, ray cast in
float64 through pixel centres `(j + 1/2, i + 1/2)` (OpenCV camera, `p_c = R_cw·p + t_cw`). The ray
direction is `R_cwᵀ·((j + 1/2 − cx)/fx, (i + 1/2 − cy)/fy, 1)`, so the ray parameter is the planar
depth; a miss is 0. Colour (RGB8): the sphere's is `floor(255·(1/2 + n/2))` of its unit normal, the
box's varies with the hit point. 26 cameras on a sphere of radius 1.3 around the origin (rings at
elevations 10°, 15°, 20° of 8 azimuths each, plus top and bottom), 48×48, field of view
0.6911 rad, `cx = cy = 24`.

Why not `ScalableTSDFVolume` itself: in Open3D 0.20, `PointCloud.create_from_depth_image` divides
a float depth image by `depth_scale` (checked here: depth 2 with the default 1000 gives z = 0.002),
and `ScalableTSDFVolume::Integrate` calls it with a hard-wired 1000 to find the units a frame
touches, so it allocates units around the camera and integrates nothing near the surface (its
mesh is empty, checked here too). The reference therefore runs the scalable volume's algorithm
with Open3D's own parts:
1. the touched units of each frame: Open3D's back-projection (`create_from_depth_image` with
   `depth_scale = 1`, every `stride`-th pixel) and the rule `floor((p ± trunc)/L)` per axis for
   every point, `L = unit_resolution·voxel`;
2. each touched unit is what the scalable volume allocates, a `UniformTSDFVolume` of edge L,
   resolution `unit_resolution` and origin `key·L`, created at first touch; the frame is
   integrated (Open3D's code) into the units it touched only;
3. the units' voxels (`extract_volume_tsdf`, `extract_volume_color`) are injected into one
   uniform volume over the units' bounding box (weight 0 elsewhere, which is what a missing unit
   means to the scalable volume's marching cubes) and meshed by Open3D's `extract_triangle_mesh`
   (Bourke's tables, cubes with a zero-weight corner skipped, vertices at voxel centres plus the
   interpolation, colours divided by 255).

The RGBD images are made as the brief to the Rust code says Open3D needs them: intrinsics with
the principal point shifted by −1/2 (Open3D's pixel centres are integers), depth_scale 1,
depth_trunc = depth_max, convert_rgb_to_intensity False, TSDFVolumeColorType.RGB8.

Stored: the inputs (`depth` f32 [V, H, W], `color` u32 [V, H, W] as `r·65536 + g·256 + b`,
`r_cw` f64 [V, 3, 3], `t_cw` f64 [V, 3], `intrinsics` f64 [V, 4] = fx, fy, cx, cy in our
convention, `params` f64 = voxel, trunc, unit_resolution, stride, depth_max), the touched units
(`touched_count` i64 [V] per frame, `unit_keys` i64 [U, 3] sorted), and the mesh: `vertices` f64
[N, 3] sorted lexicographically, `colors` f32 [N, 3] in the same order, `faces` u32 [M, 3] into the
sorted vertices.

Usage: mesh_tsdf_reference.py [--out DIR]
"""

import argparse
import math
import os

import numpy as np
import open3d as o3d
from safetensors.numpy import save_file

HERE = os.path.dirname(os.path.abspath(__file__))
I = o3d.pipelines.integration

W = H = 48
FOV = 0.6911
RADIUS = 1.3
VOXEL, TRUNC, UNIT_RES, STRIDE, DEPTH_MAX = 0.016, 0.04, 8, 4, 3.0
SPHERE_R = 0.3
BOX_LO = np.array([0.05, -0.42, -0.28])
BOX_HI = np.array([0.41, -0.06, 0.17])


def orbit(elev, azim):
    se, ce = math.sin(elev), math.cos(elev)
    sa, ca = math.sin(azim), math.cos(azim)
    centre = RADIUS * np.array([ce * ca, ce * sa, se])
    forward = -centre / RADIUS
    right = np.array([-sa, ca, 0.0])
    down = np.cross(forward, right)
    r_c2w = np.stack([right, down, forward], axis=1)
    r_cw = r_c2w.T
    t_cw = -r_cw @ centre
    f = 0.5 * W / math.tan(0.5 * FOV)
    return r_cw, t_cw, np.array([f, f, 0.5 * W, 0.5 * H])


def cameras():
    out = []
    for ring, elev in enumerate([10.0, 15.0, 20.0]):
        for k in range(8):
            out.append(orbit(math.radians(elev), math.radians(45.0 * k + 15.0 * ring + 7.0)))
    out.append(orbit(math.pi / 2, 0.0))
    out.append(orbit(-math.pi / 2, 0.0))
    return out


def render(r_cw, t_cw, intr):
    fx, fy, cx, cy = intr
    j, i = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    dc = np.stack([(j + 0.5 - cx) / fx, (i + 0.5 - cy) / fy, np.ones_like(j)], axis=-1)
    d = dc @ r_cw  # rows: R_cwᵀ·dc
    o = -r_cw.T @ t_cw
    # Sphere: |o + t d|² = r².
    a = (d * d).sum(-1)
    b = 2.0 * (d @ o)
    c = o @ o - SPHERE_R * SPHERE_R
    disc = b * b - 4.0 * a * c
    ts = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), np.inf)
    ts = np.where(ts > 0, ts, np.inf)
    # Box: slabs.
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (BOX_LO - o) / d
        t2 = (BOX_HI - o) / d
    tmin = np.minimum(t1, t2).max(-1)
    tmax = np.maximum(t1, t2).min(-1)
    tb = np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)
    t = np.minimum(ts, tb)
    hit = np.isfinite(t)
    p = o + np.where(hit, t, 0.0)[..., None] * d
    n = p / SPHERE_R
    sphere_rgb = np.floor(255.0 * (0.5 + 0.5 * np.clip(n, -1.0, 1.0)))
    u = (p - BOX_LO) / (BOX_HI - BOX_LO)
    box_rgb = np.stack([np.full_like(u[..., 0], 230.0), 40.0 + 200.0 * np.clip(u[..., 2], 0, 1),
                        30.0 + 200.0 * np.clip(u[..., 0], 0, 1)], axis=-1)
    rgb = np.where((ts <= tb)[..., None], sphere_rgb, np.floor(box_rgb))
    depth = np.where(hit, t, 0.0).astype(np.float32)
    color = np.where(hit[..., None], rgb, 0.0).astype(np.uint8)
    return depth, color


def open3d_inputs(depth, color, intr):
    fx, fy, cx, cy = intr
    pin = o3d.camera.PinholeCameraIntrinsic(W, H, fx, fy, cx - 0.5, cy - 0.5)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(depth),
        depth_scale=1.0, depth_trunc=DEPTH_MAX, convert_rgb_to_intensity=False)
    return pin, rgbd


def extrinsic(r_cw, t_cw):
    e = np.eye(4)
    e[:3, :3] = r_cw
    e[:3, 3] = t_cw
    return e


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "..", "fixtures"))
    args = ap.parse_args()
    unit_len = VOXEL * UNIT_RES
    cams = cameras()
    frames = [render(*c) for c in cams]

    # The 0.20 defect, so that a fixed Open3D shows up here.
    pin, rgbd = open3d_inputs(*frames[0], cams[0][2])
    probe = o3d.geometry.PointCloud.create_from_depth_image(
        rgbd.depth, pin, extrinsic(*cams[0][:2]), 1000.0, 1000.0, STRIDE)
    broken_scale = np.allclose(np.asarray(probe.points).mean(0), cams[0][0].T @ -cams[0][1], atol=0.01)
    scalable = I.ScalableTSDFVolume(VOXEL, TRUNC, I.TSDFVolumeColorType.RGB8, UNIT_RES, STRIDE)
    for (r_cw, t_cw, intr), (depth, color) in zip(cams, frames):
        pin, rgbd = open3d_inputs(depth, color, intr)
        scalable.integrate(rgbd, pin, extrinsic(r_cw, t_cw))
    n_scalable = len(scalable.extract_triangle_mesh().vertices)
    assert broken_scale and n_scalable == 0, (
        f"Open3D's ScalableTSDFVolume now integrates ({n_scalable} vertices): compare with it directly")

    units = {}
    touched_count = []
    for (r_cw, t_cw, intr), (depth, color) in zip(cams, frames):
        pin, rgbd = open3d_inputs(depth, color, intr)
        ext = extrinsic(r_cw, t_cw)
        pts = np.asarray(o3d.geometry.PointCloud.create_from_depth_image(
            rgbd.depth, pin, ext, 1.0, 1000.0, STRIDE).points)
        assert len(pts) == int((np.asarray(rgbd.depth)[::STRIDE, ::STRIDE] > 0).sum())
        lo = np.floor((pts - TRUNC) / unit_len).astype(np.int64)
        hi = np.floor((pts + TRUNC) / unit_len).astype(np.int64)
        touched = set()
        for a, b in zip(lo, hi):
            for x in range(a[0], b[0] + 1):
                for y in range(a[1], b[1] + 1):
                    for z in range(a[2], b[2] + 1):
                        touched.add((x, y, z))
        touched_count.append(len(touched))
        for key in sorted(touched):
            if key not in units:
                units[key] = I.UniformTSDFVolume(
                    length=unit_len, resolution=UNIT_RES, sdf_trunc=TRUNC,
                    color_type=I.TSDFVolumeColorType.RGB8,
                    origin=np.asarray(key, dtype=np.float64) * unit_len)
            units[key].integrate(rgbd, pin, ext)

    keys = np.array(sorted(units), dtype=np.int64)
    kmin = keys.min(0)
    n = int((keys.max(0) - kmin + 1).max()) * UNIT_RES
    tsdf = np.zeros((n, n, n))
    weight = np.zeros((n, n, n))
    col = np.zeros((n, n, n, 3))
    for key, vol in units.items():
        s = (np.asarray(key) - kmin) * UNIT_RES
        tw = np.asarray(vol.extract_volume_tsdf()).reshape(UNIT_RES, UNIT_RES, UNIT_RES, 2)
        sl = tuple(slice(s[a], s[a] + UNIT_RES) for a in range(3))
        tsdf[sl] = tw[..., 0]
        weight[sl] = tw[..., 1]
        col[sl] = np.asarray(vol.extract_volume_color()).reshape(UNIT_RES, UNIT_RES, UNIT_RES, 3)
    big = I.UniformTSDFVolume(length=n * VOXEL, resolution=n, sdf_trunc=TRUNC,
                              color_type=I.TSDFVolumeColorType.RGB8,
                              origin=kmin.astype(np.float64) * unit_len)
    big.inject_volume_tsdf(o3d.utility.Vector2dVector(np.stack([tsdf.reshape(-1), weight.reshape(-1)], 1)))
    big.inject_volume_color(o3d.utility.Vector3dVector(col.reshape(-1, 3)))
    mesh = big.extract_triangle_mesh()
    verts = np.asarray(mesh.vertices)
    colors = np.asarray(mesh.vertex_colors)
    faces = np.asarray(mesh.triangles).astype(np.int64)
    order = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    print(f"{len(units)} units, {len(verts)} vertices, {len(faces)} faces, touched {touched_count}")

    out = {
        "depth": np.stack([f[0] for f in frames]),
        "color": np.stack([(f[1][..., 0].astype(np.uint32) << 16) | (f[1][..., 1].astype(np.uint32) << 8)
                           | f[1][..., 2].astype(np.uint32) for f in frames]),
        "r_cw": np.stack([c[0] for c in cams]),
        "t_cw": np.stack([c[1] for c in cams]),
        "intrinsics": np.stack([c[2] for c in cams]),
        "params": np.array([VOXEL, TRUNC, UNIT_RES, STRIDE, DEPTH_MAX]),
        "touched_count": np.array(touched_count, dtype=np.int64),
        "unit_keys": keys,
        "vertices": verts[order],
        "colors": colors[order].astype(np.float32),
        "faces": rank[faces].astype(np.uint32),
    }
    os.makedirs(args.out, exist_ok=True)
    # safetensors writes an array's memory as it lies: a stack of transposed views would be stored
    # transposed.
    out = {k: np.ascontiguousarray(v) for k, v in out.items()}
    save_file(out, os.path.join(args.out, "mesh_tsdf.safetensors"))


if __name__ == "__main__":
    main()
