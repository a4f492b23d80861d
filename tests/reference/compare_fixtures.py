#!/usr/bin/env python3
"""Fails when regenerated fixtures drift from the committed ones.

Usage: compare_fixtures.py COMMITTED_DIR FRESH_DIR
Every committed `*.safetensors` must exist in FRESH_DIR with the same tensor names, shapes and case
metadata, and values within |a - b| <= rtol * (|b| + max|b|) with rtol 1e-9 for f64 and 1e-4 for f32
(BLAS kernels may differ between CPU models in the last bits; anything larger means the reference
itself changed).
"""

import glob
import os
import sys

import torch
from safetensors import safe_open


def main():
    committed, fresh = sys.argv[1], sys.argv[2]
    bad = []
    files = sorted(glob.glob(os.path.join(committed, "*.safetensors")))
    if not files:
        sys.exit(f"no fixtures in {committed}")
    for path in files:
        name = os.path.basename(path)
        other = os.path.join(fresh, name)
        if not os.path.exists(other):
            bad.append(f"{name}: not regenerated")
            continue
        with safe_open(path, "pt") as a, safe_open(other, "pt") as b:
            if a.metadata() != b.metadata():
                bad.append(f"{name}: case metadata differs")
            ka, kb = set(a.keys()), set(b.keys())
            if ka != kb:
                bad.append(f"{name}: tensors differ: {sorted(ka ^ kb)[:5]}")
            for k in sorted(ka & kb):
                x, y = a.get_tensor(k), b.get_tensor(k)
                if x.shape != y.shape or x.dtype != y.dtype:
                    bad.append(f"{name}:{k}: {x.shape} {x.dtype} vs {y.shape} {y.dtype}")
                    continue
                rtol = 1e-9 if x.dtype == torch.float64 else 1e-4
                x, y = x.double(), y.double()
                finite = y[torch.isfinite(y)].abs()
                tol = rtol * (y.abs() + (finite.max() if finite.numel() else 0.0))
                # Equal values (infinities included) and NaN pairs match.
                ok = (x == y) | ((x - y).abs() <= tol) | (torch.isnan(x) & torch.isnan(y))
                if not torch.all(ok):
                    i = int(torch.argmin(ok.to(torch.int8)))
                    bad.append(f"{name}:{k}: element {i}: committed {x.flatten()[i].item()} regenerated {y.flatten()[i].item()}")
        print(f"{name}: compared")
    if bad:
        print("fixture drift:\n" + "\n".join(bad[:50]))
        sys.exit(1)
    print(f"{len(files)} fixture files match")


if __name__ == "__main__":
    main()
