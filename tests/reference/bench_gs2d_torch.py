#!/usr/bin/env python3
"""The `render_small` case of `lgaa bench render` through the dense PyTorch float64 reference
(`gs2d_reference.render_view`, every pixel × every splat, autograd), printing the same JSON fields,
so the two can be compared on the same scene: the splat sphere of `lgaa_render::scenes::sphere`
(1024 splats, radius 0.5, stored as float32 like a `.ply`), 2 views of 64², FoV 39.6°, distances
1.5 to 2, 8 feature channels, white background, loss Σ out·up over features, alpha, depth, world
normals and distortion.

`pairs` counts every (pixel, kept splat) pair the dense loop evaluates; `peak_bytes` is null (torch
CPU has no allocator counter); `peak_rss_bytes` is the process's lifetime peak (`ru_maxrss`).

Usage: bench_gs2d_torch.py [--runs N (default 1; one run takes minutes)] [--threads T]
"""

import argparse
import json
import math
import os
import resource
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gs2d_reference as ref  # noqa: E402

ref.CHECK_MARGINS = False
GOLDEN_ANGLE = 2.399963229728653


def sphere(n, radius):
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2 * i + 1) / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    a = i * GOLDEN_ANGLE
    nrm = np.stack([r * np.cos(a), r * np.sin(a), z], 1)
    scale = 0.6 * math.sqrt(4 * math.pi * radius * radius / n)
    f32 = lambda x: torch.tensor(np.asarray(x, dtype=np.float32).astype(np.float64))
    quat = np.stack([1.0 + nrm[:, 2], -nrm[:, 1], nrm[:, 0], np.zeros(n)], 1)
    col = 0.5 * (nrm + 1.0)
    feat = np.concatenate([col, col, np.full((n, 1), 0.2), np.full((n, 1), 0.6)], 1)
    return [f32(radius * nrm), f32(quat), f32(np.full((n, 2), scale)), f32(np.full((n, 1), 0.8)), f32(feat),
            torch.ones(3, dtype=torch.float64)]


def cameras(views, size):
    fx = 0.5 * size / math.tan(0.5 * math.radians(39.6))
    cams = []
    for v in range(views):
        f = v / (views - 1) if views > 1 else 0.0
        elev = math.radians([20.0, -30.0, 45.0, 0.0][v % 4])
        cams.append(ref.orbit_camera(elev, math.radians(45.0 * v), 1.5 + 0.5 * f, fx, fx, size / 2, size / 2))
    return cams


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    n, views, size = 1024, 2, 64
    inputs = sphere(n, 0.5)
    cams = cameras(views, size)

    def render(leaves):
        stats = dict(low_pass=0, splat_branch=0, clamped=0, early_stop=0)
        outs = [ref.render_view(*leaves, *cam, size, size, stats) for cam in cams]
        return {k: torch.stack([o[k] for o in outs]) for k in ref.OUTPUTS}

    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        shapes = {k: v.shape for k, v in render(inputs).items()}
    ups = {k: torch.randn(shapes[k], dtype=torch.float64, generator=gen) for k in ["features", "alpha", "depth", "normal_world", "distortion"]}

    def fwd():
        with torch.no_grad():
            render(inputs)

    def fwd_bwd():
        leaves = [x.clone().requires_grad_(True) for x in inputs]
        out = render(leaves)
        sum((out[k] * u).sum() for k, u in ups.items()).backward()

    def timed(f):
        f()
        walls, c0 = [], time.process_time()
        for _ in range(a.runs):
            t = time.perf_counter()
            f()
            walls.append((time.perf_counter() - t) * 1e3)
        return sorted(walls)[len(walls) // 2], (time.process_time() - c0) * 1e3 / a.runs

    fwd_ms, fwd_cpu = timed(fwd)
    fb_ms, fb_cpu = timed(fwd_bwd)
    # Every kept splat is evaluated at every pixel (all splats are in front of these cameras).
    pairs = n * size * size * views
    print(json.dumps({
        "case": "render_small", "impl": "torch_dense_f64", "splats": n, "views": views, "size": size,
        "threads": a.threads, "fwd_ms": fwd_ms, "fwd_bwd_ms": fb_ms, "fwd_cpu_ms": fwd_cpu, "fwd_bwd_cpu_ms": fb_cpu,
        "pairs": pairs, "pairs_per_s": pairs / (fwd_ms * 1e-3), "peak_bytes": None,
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }))


if __name__ == "__main__":
    main()
