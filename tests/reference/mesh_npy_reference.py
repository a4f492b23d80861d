#!/usr/bin/env python3
"""Fixtures for `lgaa_mesh::npy` (the `.npy` reader behind `lgaa mesh mc --volume`): arrays written
by NumPy itself in the layouts the reader must handle, and their values in C order as a
safetensors file the Rust test compares against.

- `mesh_npy_c_f4.npy`: float32, little-endian, C order, shape (3, 4, 5);
- `mesh_npy_f_f8.npy`: float64, big-endian, Fortran order, shape (3, 4, 5);
- `mesh_npy_sphere.npy`: float32 C order (12, 10, 8): the signed distance to a sphere of radius 0.3
  centred in the grid, spacing 0.1, for the CLI's marching-cubes run;
- `mesh_npy.safetensors`: `c_f4`, `f_f8`, `sphere` as float64 arrays in C order.

Usage: mesh_npy_reference.py [--out DIR]
"""

import argparse
import os

import numpy as np
import torch
from safetensors.torch import save_file


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    idx = np.arange(60, dtype=np.float64).reshape(3, 4, 5)
    # Exactly representable values (no libm call whose last bit could differ between CPUs).
    c_f4 = (idx * 0.375 - 7.25).astype("<f4")
    f_f8 = np.asfortranarray(((idx * idx) / 64.0 - idx * 1.5).astype(">f8"))
    i, j, k = np.meshgrid(np.arange(12), np.arange(10), np.arange(8), indexing="ij")
    p = np.stack([i, j, k], -1) * 0.1 - np.array([0.55, 0.45, 0.35])
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    sphere = (np.sqrt(x * x + y * y + z * z) - 0.3).astype("<f4")  # sqrt is correctly rounded
    np.save(os.path.join(a.out, "mesh_npy_c_f4.npy"), c_f4)
    np.save(os.path.join(a.out, "mesh_npy_f_f8.npy"), f_f8)
    np.save(os.path.join(a.out, "mesh_npy_sphere.npy"), sphere)
    t = {
        "c_f4": torch.from_numpy(np.ascontiguousarray(c_f4, dtype=np.float64)),
        "f_f8": torch.from_numpy(np.ascontiguousarray(f_f8.astype("<f8"))),
        "sphere": torch.from_numpy(np.ascontiguousarray(sphere, dtype=np.float64)),
    }
    save_file(t, os.path.join(a.out, "mesh_npy.safetensors"))


if __name__ == "__main__":
    main()
