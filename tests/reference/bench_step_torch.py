#!/usr/bin/env python3
"""PyTorch twin of the `prior_<config>_fwd_bwd` case of `lgaa bench step`: the functional tiny MVDream
UNet of models_reference.py in float32 on 2 threads, at the shapes of the tiny training step (4 views,
latent = resolution / 8, 77 context tokens), forward under no_grad and forward + backward to the input
with frozen weights. Prints one JSON line with the same keys.

Usage: bench_step_torch.py [--runs N] [--resolution 32]
"""

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import models_reference as mr  # noqa: E402

torch.set_num_threads(int(os.environ.get("RAYON_NUM_THREADS", "2")))


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=32)
    a, _ = ap.parse_known_args()
    mr.DT = torch.float32
    cfg = mr.TINY
    v, hw = 4, a.resolution // 8
    g = torch.Generator().manual_seed(0)
    x = torch.randn(v, cfg["in_channels"], hw, hw, generator=g)
    ctx = torch.randn(v, 77, cfg["context_dim"], generator=g)
    cam = torch.randn(v, cfg["camera_dim"], generator=g)
    t = torch.full((v,), 500.0)
    W = mr.Weights(1, torch.float32)

    def fwd():
        with torch.no_grad():
            mr.unet(W, cfg, x, t, ctx, cam, v)

    def fwd_bwd():
        xv = x.clone().requires_grad_(True)
        y, _ = mr.unet(W, cfg, xv, t, ctx, cam, v)
        y.sum().backward()

    def timed(f):
        f()
        ts = []
        for _ in range(max(1, a.runs)):
            t0 = time.perf_counter()
            f()
            ts.append((time.perf_counter() - t0) * 1e3)
        return median(ts)

    print(json.dumps({"case": "prior_tiny_fwd_bwd", "views": v, "latent": hw, "fwd_ms": timed(fwd), "fwd_bwd_ms": timed(fwd_bwd)}))


if __name__ == "__main__":
    main()
