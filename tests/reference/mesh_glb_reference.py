#!/usr/bin/env python3
"""Fixture for the GLB exporter of `lgaa-mesh` (`crates/mesh/src/glb.rs`): a small textured mesh
that `crates/mesh/tests/glb.rs` writes as GLB and hands to `check_glb.py`, which reads it back with
pygltflib and trimesh and compares it with this fixture.

The mesh is an axis-aligned box with unequal sides, off the origin (x in [-0.3, 0.5], y in
[0.1, 0.3], z in [-0.2, 0.9]), so a swapped or mis-signed axis of the z-up → y-up conversion
changes its bounds. Each face has its own four vertices (24 in all: the uv seams split them) and
its own rectangle of the texture atlas (3 × 2 cells), outward normals and counter-clockwise
triangles seen from outside. The textures are deterministic patterns of power-of-two sizes:
albedo 32 × 16 (sRGB bytes), mr 8 × 8 with R = 255, G = roughness, B = metallic.

Stored (`mesh_glb.safetensors`): positions, normals [24, 3] and uvs [24, 2] float32 (uv with
v = 0 at the top image row, glTF's convention), faces [12, 3] int64, albedo [16, 32, 3] and
mr [8, 8, 3] int64 (rows top to bottom).

Usage: mesh_glb_reference.py [--out DIR]
"""

import argparse
import os

import numpy as np
import torch
from safetensors.torch import save_file

LO = np.array([-0.3, 0.1, -0.2])
HI = np.array([0.5, 0.3, 0.9])


def box():
    positions, normals, uvs, faces = [], [], [], []
    # (axis, sign): the six faces; the cell of the 3 × 2 atlas is the face's order.
    for cell, (axis, sign) in enumerate([(0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1)]):
        n = np.zeros(3)
        n[axis] = sign
        # Two tangents with t1 × t2 = n, so (0, 1, 2), (0, 2, 3) are counter-clockwise from outside.
        t1 = np.roll(np.eye(3)[axis], 1)
        t2 = np.cross(n, t1)
        centre = np.where(n > 0, HI, np.where(n < 0, LO, (LO + HI) / 2))
        half = (HI - LO) / 2
        base = len(positions)
        cu, cv = cell % 3, cell // 3
        for a, b in [(-1, -1), (1, -1), (1, 1), (-1, 1)]:
            positions.append(centre + a * half * t1 + b * half * t2)
            normals.append(n)
            # A margin of a quarter cell keeps bilinear lookups inside the cell.
            uvs.append([(cu + 0.5 + 0.25 * a) / 3, (cv + 0.5 - 0.25 * b) / 2])
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return (np.array(positions), np.array(normals), np.array(uvs), np.array(faces))


def textures():
    y, x = np.mgrid[0:16, 0:32]
    albedo = np.stack([(x * 37 + y * 11) % 256, (x * 5 + y * 53) % 256, (x * y * 7 + 19) % 256], -1)
    y, x = np.mgrid[0:8, 0:8]
    mr = np.stack([np.full_like(x, 255), (x * 29 + y * 3 + 10) % 256, (y * 31 + x) % 256], -1)
    return albedo, mr


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "fixtures"))
    out = ap.parse_args().out
    os.makedirs(out, exist_ok=True)
    p, n, uv, f = box()
    albedo, mr = textures()
    t = {
        "positions": torch.tensor(p, dtype=torch.float32),
        "normals": torch.tensor(n, dtype=torch.float32),
        "uvs": torch.tensor(uv, dtype=torch.float32),
        "faces": torch.tensor(f, dtype=torch.int64),
        "albedo": torch.tensor(albedo, dtype=torch.int64),
        "mr": torch.tensor(mr, dtype=torch.int64),
    }
    save_file(t, os.path.join(out, "mesh_glb.safetensors"))


if __name__ == "__main__":
    main()
