#!/usr/bin/env python3
"""Times the reference implementations of `lgaa bench mesh`'s stages on exactly the inputs our run
used, as `lgaa bench mesh --dump DIR` wrote them (`src/bench_mesh.rs` describes the files). One
JSON object per line, `{"suite": "mesh_ref", "stage", "ours_stage", "s", "impl", "runs", "threads",
"cpu", ...}`, `s` the median of `--runs` timed runs after a warm-up; `scripts/bench-mesh-vs-ref`
puts them next to ours.

Stages:
- `tsdf`: Open3D 0.20's `UniformTSDFVolume` over the bounding cube of our TSDF's units (origin at
  the lowest unit's corner, voxel and truncation from our parameters, so its voxels are ours), all
  views integrated, then `extract_triangle_mesh`. Open3D 0.20's `ScalableTSDFVolume` cannot be
  timed: it integrates nothing from float depth (docs/mesh.md). A dense volume integrates every
  voxel of the cube per view where the scalable one visits only the units near the surface.
- `tsdf_units`: the scalable algorithm built from Open3D's parts, as
  `tests/reference/mesh_tsdf_reference.py` does it (Open3D's back-projection for the units a view
  touches, one `UniformTSDFVolume` per unit, each view integrated into its units), with the units'
  marching cubes left out (Open3D cannot run them across units); Python's loop over units is part
  of its time.
- `mc`: `skimage.measure.marching_cubes` at level 0 on `sdf_grid` (the same grid our `mc::dense`
  was timed on, `ours_s.mc_dense`).
- `hull`: `scipy.spatial.ConvexHull` (Qhull) of `clean.ply`'s vertices, our hull's input.

The RGBD images are made as Open3D needs ours: intrinsics with the principal point shifted by
−1/2 (Open3D's pixel centres are integers), depth_scale 1, depth_trunc = depth_max (3),
convert_rgb_to_intensity False, TSDFVolumeColorType.RGB8. OpenMP gets 2 threads (our bench's
2 rayon threads) unless OMP_NUM_THREADS says otherwise.

Usage: bench_mesh_ref.py DIR [--runs N]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
import scipy  # noqa: E402
import skimage  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402
from skimage.measure import marching_cubes  # noqa: E402

I = o3d.pipelines.integration


def cpu_name():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def read_ply_vertices(path):
    """The vertices of our binary little-endian PLY (`double x, y, z`, optional colours)."""
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline().decode("ascii").strip()
            header.append(line)
            if line == "end_header":
                break
        body = f.read()
    assert "format binary_little_endian 1.0" in header, header
    n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    i = header.index(next(h for h in header if h.startswith("element vertex")))
    props = []
    for h in header[i + 1:]:
        if not h.startswith("property"):
            break
        props.append(h.split()[1:])
    kinds = {"double": "<f8", "float": "<f4", "uchar": "u1"}
    dt = np.dtype([(p[1], kinds[p[0]]) for p in props])
    v = np.frombuffer(body, dtype=dt, count=n)
    return np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)


def timed(runs, f):
    out = f()  # warm-up
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    info = json.load(open(os.path.join(a.dir, "bench.json")))
    t = load_file(os.path.join(a.dir, "views.safetensors"))
    p = info["tsdf"]
    voxel, trunc, res = p["voxel"], p["trunc"], p["unit_resolution"]
    stride, depth_max = p["depth_stride"], p["depth_max"]
    unit_len = voxel * res
    depth, color, intr = t["depth"], t["color"], t["intrinsics"]
    r_cw, t_cw, keys = t["r_cw"], t["t_cw"], t["unit_keys"]
    views, h, w = depth.shape
    threads = int(os.environ["OMP_NUM_THREADS"])
    common = {"suite": "mesh_ref", "case": info["case"], "runs": a.runs, "threads": threads,
              "cpu": cpu_name()}

    def line(**kw):
        print(json.dumps({**common, **kw}), flush=True)

    def inputs(k):
        fx, fy, cx, cy = intr[k]
        pin = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx - 0.5, cy - 0.5)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color[k])),
            o3d.geometry.Image(np.ascontiguousarray(depth[k])),
            depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=False)
        ext = np.eye(4)
        ext[:3, :3] = r_cw[k]
        ext[:3, 3] = t_cw[k]
        return pin, rgbd, ext

    # The bounding cube of our units: the lattice our TSDF's voxels lie on.
    kmin = keys.min(0)
    n = int((keys.max(0) - kmin + 1).max()) * res
    assert n == info["grid"]["n"], (n, info["grid"])
    origin = kmin.astype(np.float64) * unit_len

    def uniform():
        vol = I.UniformTSDFVolume(length=n * voxel, resolution=n, sdf_trunc=trunc,
                                  color_type=I.TSDFVolumeColorType.RGB8, origin=origin)
        for k in range(views):
            pin, rgbd, ext = inputs(k)
            vol.integrate(rgbd, pin, ext)
        return vol.extract_triangle_mesh()

    s, mesh = timed(a.runs, uniform)
    line(stage="tsdf", ours_stage="tsdf", s=s, impl=f"open3d {o3d.__version__} UniformTSDFVolume "
         f"{n}^3 + extract_triangle_mesh", V=len(mesh.vertices), F=len(mesh.triangles))

    def by_units():
        units = {}
        for k in range(views):
            pin, rgbd, ext = inputs(k)
            pts = np.asarray(o3d.geometry.PointCloud.create_from_depth_image(
                rgbd.depth, pin, ext, 1.0, 1000.0, stride).points)
            lo = np.floor((pts - trunc) / unit_len).astype(np.int64)
            hi = np.floor((pts + trunc) / unit_len).astype(np.int64)
            touched = set()
            for off in np.ndindex(2, 2, 2):
                # lo and hi differ by at most one unit per axis (2·trunc < the unit edge).
                c = np.where(np.asarray(off, dtype=bool), hi, lo)
                touched.update(map(tuple, c.tolist()))
            for key in sorted(touched):
                if key not in units:
                    units[key] = I.UniformTSDFVolume(
                        length=unit_len, resolution=res, sdf_trunc=trunc,
                        color_type=I.TSDFVolumeColorType.RGB8,
                        origin=np.asarray(key, dtype=np.float64) * unit_len)
                units[key].integrate(rgbd, pin, ext)
        return units

    assert 2 * trunc < unit_len, "tsdf_units assumes a point touches at most 2 units per axis"
    s, units = timed(a.runs, by_units)
    same = sorted(units) == sorted(map(tuple, keys.tolist()))
    line(stage="tsdf_units", ours_stage="tsdf", s=s,
         impl=f"open3d {o3d.__version__} UniformTSDFVolume per unit (ScalableTSDFVolume's "
         "algorithm from its parts, no marching cubes)", units=len(units), same_units=same)

    grid = t["sdf_grid"]
    s, (v, f, _, _) = timed(a.runs, lambda: marching_cubes(grid, level=0.0, spacing=(voxel,) * 3))
    line(stage="mc", ours_stage="mc_dense", s=s,
         impl=f"scikit-image {skimage.__version__} marching_cubes {grid.shape[0]}^3", V=len(v), F=len(f))

    pts = read_ply_vertices(os.path.join(a.dir, "clean.ply"))
    s, hull = timed(a.runs, lambda: ConvexHull(pts))
    line(stage="hull", ours_stage="hull", s=s, impl=f"scipy {scipy.__version__} ConvexHull (Qhull)",
         points=len(pts), V=len(hull.vertices), F=len(hull.simplices))


if __name__ == "__main__":
    main()
