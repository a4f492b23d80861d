#!/usr/bin/env python3
"""Fixtures for the LGAA model's pieces, from plain PyTorch written independently of the Rust code.

lgaa_vae_encoder.safetensors:
  - a tiny SD VAE encoder (ldm `Encoder` semantics, names `first_stage_model.encoder.*` and
    `first_stage_model.quant_conv.*`, config as `VaeConfig::tiny()` in Rust) with random f16 weights;
  - input/image: [2, 3, 16, 16] in [0, 1]; output/moments: quant_conv's output for the image
    mapped to [-1, 1] (mean then log-variance); output/latents: 0.18215 * mean;
  - schedule/alphas_cumprod: ᾱ of the SD scaled-linear schedule (float64, as ldm's
    `make_beta_schedule("linear")` then `np.cumprod`).
Everything is computed in float64 from the stored weights; the output is deterministic.

Usage: lgaa_reference.py --out DIR   (default: tests/fixtures)
"""

import argparse
import json
import math
import os

import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import torch.nn.functional as F
from safetensors.torch import save_file

torch.set_num_threads(1)
DT = torch.float64
# must equal `VaeConfig::tiny()` in crates/models/src/vae.rs
VAE_TINY = dict(ch=32, ch_mult=[1, 2], num_res_blocks=1, z_channels=4, in_channels=3, norm_groups=8)


class Weights:
    def __init__(self, seed, dtype):
        self.g = torch.Generator().manual_seed(seed)
        self.dtype = dtype
        self.w = {}

    def get(self, name, shape, kind):
        if name not in self.w:
            if kind == "norm_w":
                t = 1.0 + 0.2 * torch.randn(shape, generator=self.g, device="cpu")
            elif kind == "bias":
                t = 0.2 * torch.randn(shape, generator=self.g, device="cpu")
            else:
                t = torch.randn(shape, generator=self.g, device="cpu") / math.sqrt(math.prod(shape[1:]))
            # Drawn on the CPU (the same values everywhere), kept on the default device.
            self.w[name] = t.to(self.dtype).to(torch.get_default_device())
        return self.w[name].to(DT)


def conv(W, p, x, i, o, k, stride=1, pad=None):
    pad = k // 2 if pad is None else pad
    return F.conv2d(x, W.get(p + ".weight", [o, i, k, k], "w"), W.get(p + ".bias", [o], "bias"), stride=stride, padding=pad)


def gn(W, p, x, c, groups):
    return F.group_norm(x, groups, W.get(p + ".weight", [c], "norm_w"), W.get(p + ".bias", [c], "bias"), 1e-6)


def resblock(W, p, x, cin, cout, groups):
    h = conv(W, p + ".conv1", F.silu(gn(W, p + ".norm1", x, cin, groups)), cin, cout, 3)
    h = conv(W, p + ".conv2", F.silu(gn(W, p + ".norm2", h, cout, groups)), cout, cout, 3)
    return (x if cin == cout else conv(W, p + ".nin_shortcut", x, cin, cout, 1)) + h


def attn(W, p, x, c, groups):
    h = gn(W, p + ".norm", x, c, groups)
    b, _, hh, ww = x.shape
    q, k, v = (conv(W, f"{p}.{n}", h, c, c, 1).reshape(b, c, hh * ww) for n in "qkv")
    a = torch.softmax(torch.einsum("bci,bcj->bij", q, k) * c**-0.5, dim=-1)
    o = torch.einsum("bij,bcj->bci", a, v).reshape(b, c, hh, ww)
    return x + conv(W, p + ".proj_out", o, c, c, 1)


def encoder(W, cfg, x):
    """ldm `Encoder` (double_z) + `quant_conv`; x in [-1, 1]."""
    e = "first_stage_model.encoder."
    g = cfg.get("norm_groups", 32)
    ch, mult = cfg["ch"], cfg["ch_mult"]
    h = conv(W, e + "conv_in", x, cfg["in_channels"], ch, 3)
    ci = ch
    for level, m in enumerate(mult):
        co = ch * m
        for j in range(cfg["num_res_blocks"]):
            h = resblock(W, f"{e}down.{level}.block.{j}", h, ci, co, g)
            ci = co
        if level != len(mult) - 1:
            # ldm Downsample(with_conv): pad (0, 1, 0, 1) with zeros, then a stride-2 conv without padding.
            h = conv(W, f"{e}down.{level}.downsample.conv", F.pad(h, (0, 1, 0, 1), value=0.0), ci, ci, 3, stride=2, pad=0)
    h = resblock(W, e + "mid.block_1", h, ci, ci, g)
    h = attn(W, e + "mid.attn_1", h, ci, g)
    h = resblock(W, e + "mid.block_2", h, ci, ci, g)
    z2 = 2 * cfg["z_channels"]
    h = conv(W, e + "conv_out", F.silu(gn(W, e + "norm_out", h, ci, g)), ci, z2, 3)
    return conv(W, "first_stage_model.quant_conv", h, z2, z2, 1)


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)

    g = torch.Generator().manual_seed(21)
    img = torch.rand(2, 3, 16, 16, generator=g).float()
    W = Weights(22, torch.float16)
    moments = encoder(W, VAE_TINY, img.to(DT) * 2.0 - 1.0)
    latents = 0.18215 * moments[:, : VAE_TINY["z_channels"]]
    betas = np.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=np.float64) ** 2
    ac = torch.from_numpy(np.cumprod(1.0 - betas))
    t = dict(W.w)
    t.update({"input/image": img, "output/moments": moments.float(), "output/latents": latents.float(), "schedule/alphas_cumprod": ac})
    meta = {"config": json.dumps({"vae": VAE_TINY})}
    save_file({k: v.contiguous() for k, v in t.items()}, os.path.join(a.out, "lgaa_vae_encoder.safetensors"), metadata=meta)


if __name__ == "__main__":
    main()
