#!/usr/bin/env python3
"""Cross-checks LGAA's `.ply` splat files against `plyfile`, the PLY library of the 3DGS/2DGS
reference code, in both directions without either side running the other:

1. plyfile → LGAA. Writes `splats_plyfile.ply`, a 2DGS-layout file as the official training code
   saves it (x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0 scale_1 rot_0..3, float) plus the
   PBR properties albedo_0..2 metallic roughness, with known raw values, and `ply.safetensors` with
   the raw values (`plyfile/raw_*`) and the values a reader must decode (`plyfile/*`): scale = exp,
   opacity = sigmoid, colour = 0.5 + C0·f_dc (C0 = 0.28209479177387814), quaternion as stored,
   computed in float64 from the float32 values in the file. `tests/gs2d_parity.rs`
   (`ply_written_by_plyfile_decodes_to_the_reference_values`) reads the file with
   `SplatAsset::read_ply` and compares.
2. LGAA → plyfile. `ply.safetensors` also holds an asset in activated form (`lgaa/*`). The Rust test
   `lgaa_ply_writer_output_is_the_committed_fixture` writes it with `SplatAsset::write_ply` and
   requires the bytes to equal the committed `tests/fixtures/splats_lgaa.ply` (`LGAA_BLESS=1`
   rewrites it). This script reads that committed file with plyfile and checks the header (one
   `vertex` element of float properties with the 3DGS names) and that every property is the 3DGS
   encoding of `lgaa/*` (log scale, logit opacity, (rgb − 0.5)/C0, zero normals) to float32 rounding.
   So a change of the Rust writer fails the Rust test, and a committed file plyfile does not read
   as 3DGS fails here (in `.ci/run`, which runs every `*_reference.py`).

Usage: ply_reference.py [--out DIR]
"""

import argparse
import json
import os
import sys

import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from plyfile import PlyData, PlyElement
from safetensors.torch import save_file

C0 = 0.28209479177387814
HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "fixtures")
LGAA_PLY = os.path.join(FIXTURES, "splats_lgaa.ply")
N = 16


def t64(a):
    return torch.tensor(np.asarray(a, dtype=np.float64))


def plyfile_to_lgaa(out_dir, tensors):
    rng = np.random.default_rng(7)
    f32 = lambda a: np.asarray(a, dtype=np.float32)
    raw = {
        "xyz": f32(rng.uniform(-0.5, 0.5, (N, 3))),
        "f_dc": f32(rng.uniform(-1.5, 1.5, (N, 3))),
        "f_rest": f32(rng.uniform(-0.1, 0.1, (N, 45))),
        "opacity": f32(rng.uniform(-4.0, 4.0, (N,))),
        "scale": f32(rng.uniform(-7.0, -1.0, (N, 2))),
        "rot": f32(rng.standard_normal((N, 4))),
        "albedo": f32(rng.uniform(0.0, 1.0, (N, 3))),
        "metallic": f32(rng.uniform(0.0, 1.0, (N,))),
        "roughness": f32(rng.uniform(0.0, 1.0, (N,))),
    }
    names = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(45)]
             + ["opacity", "scale_0", "scale_1"] + [f"rot_{i}" for i in range(4)]
             + ["albedo_0", "albedo_1", "albedo_2", "metallic", "roughness"])
    cols = np.concatenate([raw["xyz"], np.zeros((N, 3), np.float32), raw["f_dc"], raw["f_rest"], raw["opacity"][:, None],
                           raw["scale"], raw["rot"], raw["albedo"], raw["metallic"][:, None], raw["roughness"][:, None]], 1)
    verts = np.empty(N, dtype=[(n, "f4") for n in names])
    for i, n in enumerate(names):
        verts[n] = cols[:, i]
    path = os.path.join(out_dir, "splats_plyfile.ply")
    PlyData([PlyElement.describe(verts, "vertex")], byte_order="<").write(path)
    # The decoded values, from the float32 numbers actually in the file.
    d = lambda a: a.astype(np.float64)
    tensors["plyfile/positions"] = t64(d(raw["xyz"]))
    tensors["plyfile/quaternions"] = t64(d(raw["rot"]))
    tensors["plyfile/scales"] = t64(np.exp(d(raw["scale"])))
    tensors["plyfile/opacity"] = t64(1.0 / (1.0 + np.exp(-d(raw["opacity"]))))
    tensors["plyfile/colour"] = t64(0.5 + C0 * d(raw["f_dc"]))
    tensors["plyfile/albedo"] = t64(d(raw["albedo"]))
    tensors["plyfile/metallic"] = t64(d(raw["metallic"]))
    tensors["plyfile/roughness"] = t64(d(raw["roughness"]))
    for k, v in raw.items():
        tensors[f"plyfile/raw_{k}"] = torch.from_numpy(v.copy())
    return path


def lgaa_asset(tensors):
    """The activated asset the Rust writer test writes (values exactly representable in float32)."""
    rng = np.random.default_rng(11)
    f = lambda a: np.asarray(a, dtype=np.float32).astype(np.float64)
    a = {
        "positions": f(rng.uniform(-0.5, 0.5, (N, 3))),
        "quaternions": f(rng.standard_normal((N, 4))),
        "scales": f(np.exp(rng.uniform(-6.0, -1.0, (N, 2)))),
        "opacity": f(rng.uniform(0.01, 0.99, (N,))),
        "colour": f(rng.uniform(0.0, 1.0, (N, 3))),
        "albedo": f(rng.uniform(0.0, 1.0, (N, 3))),
        "metallic": f(rng.uniform(0.0, 1.0, (N,))),
        "roughness": f(rng.uniform(0.0, 1.0, (N,))),
    }
    for k, v in a.items():
        tensors[f"lgaa/{k}"] = t64(v)
    return a


def check_lgaa_ply(a):
    """The committed Rust-written file, read by plyfile, is the 3DGS encoding of `a`."""
    if not os.path.exists(LGAA_PLY):
        sys.exit(f"{LGAA_PLY} is missing: run `LGAA_BLESS=1 cargo test --test gs2d_parity` to write it")
    ply = PlyData.read(LGAA_PLY)
    if [e.name for e in ply.elements] != ["vertex"] or ply.elements[0].count != N:
        sys.exit(f"{LGAA_PLY}: expected one `vertex` element of {N}, got {[(e.name, e.count) for e in ply.elements]}")
    v = ply["vertex"].data
    want = {
        "x": a["positions"][:, 0], "y": a["positions"][:, 1], "z": a["positions"][:, 2],
        "nx": np.zeros(N), "ny": np.zeros(N), "nz": np.zeros(N),
        **{f"f_dc_{i}": (a["colour"][:, i] - 0.5) / C0 for i in range(3)},
        "opacity": np.log(a["opacity"] / (1 - a["opacity"])),
        "scale_0": np.log(a["scales"][:, 0]), "scale_1": np.log(a["scales"][:, 1]),
        **{f"rot_{i}": a["quaternions"][:, i] for i in range(4)},
        **{f"albedo_{i}": a["albedo"][:, i] for i in range(3)},
        "metallic": a["metallic"], "roughness": a["roughness"],
    }
    props = [p.name for p in ply["vertex"].properties]
    if props != list(want):
        sys.exit(f"{LGAA_PLY}: properties {props}, expected {list(want)}")
    bad = [p.name for p in ply["vertex"].properties if p.val_dtype not in ("f4", "<f4", "float32")]
    if bad:
        sys.exit(f"{LGAA_PLY}: properties {bad} are not float")
    for k, w in want.items():
        got = np.asarray(v[k], dtype=np.float64)
        tol = 2e-7 * (np.abs(w) + 1.0)  # float32 rounding of the encoded value
        if not np.all(np.abs(got - w) <= tol):
            i = int(np.argmax(np.abs(got - w) - tol))
            sys.exit(f"{LGAA_PLY}: `{k}`[{i}] = {got[i]}, expected {w[i]} (the 3DGS encoding)")
    print(f"{LGAA_PLY}: plyfile reads it as the 3DGS encoding of lgaa/* ({N} splats)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=FIXTURES)
    out_dir = ap.parse_args().out
    os.makedirs(out_dir, exist_ok=True)
    tensors = {}
    path = plyfile_to_lgaa(out_dir, tensors)
    a = lgaa_asset(tensors)
    st = os.path.join(out_dir, "ply.safetensors")
    save_file({k: v.contiguous() for k, v in tensors.items()}, st, metadata={"cases": json.dumps([{"name": "plyfile", "splats": N}, {"name": "lgaa", "splats": N}])})
    print(path, st)
    check_lgaa_ply(a)


if __name__ == "__main__":
    main()
