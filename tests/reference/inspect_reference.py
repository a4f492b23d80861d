#!/usr/bin/env python3
"""A shape-only MVDream checkpoint for `lgaa inspect`: every key and shape of the reference key list
(tests/fixtures/mvdream_sd21_ldm_keys.txt: the MVDream UNet and the SD VAE decoder, as the released
checkpoint names them) as a stride-0 view of one float16 zero, so the paper-size file is a few
hundred kilobytes. Written by torch.save as a Lightning-style `{"state_dict": …, "epoch": …}`, with
tampering the test looks for:

- `model.diffusion_model.input_blocks.1.1.proj_in.weight` removed (missing);
- `model.diffusion_model.out.2.weight` stored as [8, 320, 3, 3] (mis-shaped);
- `cond_stage_model.model.positional_embedding` [77, 1024] and the schedule buffer `betas` [1000]
  (float32) added (keys the model does not use);
- `model.diffusion_model.bogus.weight` [3] added (an extra key under the UNet's prefix).

Usage: inspect_reference.py [--out DIR]   (default: tests/fixtures) → inspect_mvdream.ckpt
"""

import argparse
import os

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    keys = os.path.join(here, "..", "fixtures", "mvdream_sd21_ldm_keys.txt")
    zero = torch.zeros(1, dtype=torch.float16)
    sd = {}
    for line in open(keys):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, shape = line.split(None, 1)
        dims = [int(d) for d in shape.strip("[]").split(",") if d.strip()]
        sd[name] = zero.view([1] * len(dims)).expand(dims) if dims else zero[0]
    del sd["model.diffusion_model.input_blocks.1.1.proj_in.weight"]
    sd["model.diffusion_model.out.2.weight"] = zero.view(1, 1, 1, 1).expand(8, 320, 3, 3)
    sd["model.diffusion_model.bogus.weight"] = zero.expand(3)
    sd["cond_stage_model.model.positional_embedding"] = zero.view(1, 1).expand(77, 1024)
    sd["betas"] = torch.zeros(1).expand(1000)
    torch.save({"state_dict": sd, "epoch": 0}, os.path.join(a.out, "inspect_mvdream.ckpt"))


if __name__ == "__main__":
    main()
