#!/usr/bin/env python3
"""Fixtures for the image losses: torch F.mse_loss / l1_loss / binary_cross_entropy(_with_logits),
kornia ssim map and ssim_loss, the 3DGS SSIM (zero-padded Gaussian conv, as the 3DGS training code),
and scikit-image structural_similarity (Gaussian weights, sigma 1.5, population covariance) for the
map interior. Values and input gradients under a random upstream gradient; f64.

Usage: losses_reference.py [--out DIR]
"""

import argparse
import json
import os

import kornia
import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import torch.nn.functional as F
from safetensors.torch import save_file
from skimage.metrics import structural_similarity

torch.manual_seed(1)
torch.set_num_threads(1)
T = {}
CASES = []


def put(name, **tensors):
    for k, v in tensors.items():
        T[f"{name}/{k}"] = v.detach().contiguous().clone()


def with_grads(name, fn, inputs, meta):
    leaves = [x.clone().requires_grad_(True) for x in inputs]
    out = fn(*leaves)
    up = torch.randn(out.shape, dtype=out.dtype) if out.dim() else torch.tensor(1.0, dtype=out.dtype)
    out.backward(up)
    put(name, out=out, up=up, **{f"in{i}": x for i, x in enumerate(inputs)},
        **{f"grad{i}": l.grad for i, l in enumerate(leaves)})
    CASES.append(dict(meta, name=name))


def gs3d_ssim_map(x, y):
    # The 3DGS training SSIM: depthwise 11x11 Gaussian conv with zero padding 5.
    c = x.shape[1]
    g = torch.exp(-((torch.arange(11, dtype=x.dtype) - 5) ** 2) / (2 * 1.5 ** 2))
    g = g / g.sum()
    w = (g[:, None] @ g[None, :]).expand(c, 1, 11, 11).contiguous()
    mu1 = F.conv2d(x, w, padding=5, groups=c)
    mu2 = F.conv2d(y, w, padding=5, groups=c)
    s11 = F.conv2d(x * x, w, padding=5, groups=c) - mu1 ** 2
    s22 = F.conv2d(y * y, w, padding=5, groups=c) - mu2 ** 2
    s12 = F.conv2d(x * y, w, padding=5, groups=c) - mu1 * mu2
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return ((2 * mu1 * mu2 + c1) * (2 * s12 + c2)) / ((mu1 ** 2 + mu2 ** 2 + c1) * (s11 + s22 + c2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures"))
    out_dir = ap.parse_args().out
    os.makedirs(out_dir, exist_ok=True)
    d = torch.float64
    x, y = torch.rand(2, 3, 5, 6, dtype=d), torch.rand(2, 3, 5, 6, dtype=d)
    w = (torch.rand(2, 1, 5, 6) > 0.3).to(d)
    with_grads("mse", F.mse_loss, [x, y], {"op": "mse"})
    with_grads("l1", F.l1_loss, [x, y], {"op": "l1"})
    with_grads("mse_masked", lambda a, b: ((a - b) ** 2 * w).sum() / w.expand_as(a).sum(), [x, y], {"op": "mse", "weight": "w"})
    put("mse_masked", w=w)
    # BCE with the clamping cases: p = 0, 1, 1e-15 against targets 0/1/0.3.
    p = torch.tensor([0.0, 1.0, 1e-15, 0.3, 0.999, 1.0, 0.0, 0.5], dtype=d)
    t = torch.tensor([1.0, 0.0, 1.0, 0.3, 1.0, 1.0, 0.0, 0.2], dtype=d)
    with_grads("bce_edges", F.binary_cross_entropy, [p, t], {"op": "bce"})
    with_grads("bce", F.binary_cross_entropy, [torch.rand(4, 7, dtype=d) * 0.98 + 0.01, torch.rand(4, 7, dtype=d)], {"op": "bce"})
    with_grads("bce_logits", F.binary_cross_entropy_with_logits, [torch.randn(4, 7, dtype=d) * 30, torch.rand(4, 7, dtype=d)], {"op": "bce_with_logits"})
    # SSIM, both variants, on a batch with structure (smooth + noise) at odd sizes.
    base = torch.rand(2, 3, 23, 19, dtype=d)
    xs = (base + 0.2 * torch.rand(2, 3, 23, 19, dtype=d)).clamp(0, 1)
    ys = base
    with_grads("ssim_map_kornia", lambda a, b: kornia.metrics.ssim(a, b, 11), [xs, ys], {"op": "ssim_map", "variant": "kornia"})
    with_grads("ssim_loss_kornia", lambda a, b: kornia.losses.ssim_loss(a, b, 11), [xs, ys], {"op": "ssim_loss", "variant": "kornia"})
    with_grads("ssim_map_gs3d", gs3d_ssim_map, [xs, ys], {"op": "ssim_map", "variant": "gs3d"})
    with_grads("ssim_loss_gs3d", lambda a, b: 1 - gs3d_ssim_map(a, b).mean(), [xs, ys], {"op": "ssim_loss", "variant": "gs3d"})
    small_x, small_y = torch.rand(1, 1, 4, 5, dtype=d), torch.rand(1, 1, 4, 5, dtype=d)
    with_grads("ssim_map_kornia_tiny", lambda a, b: kornia.metrics.ssim(a, b, 11), [small_x, small_y], {"op": "ssim_map", "variant": "kornia"})
    # scikit-image: per-channel map with Gaussian weights, population covariance, data range 1.
    maps = []
    for b in range(2):
        _, m = structural_similarity(xs[b].numpy(), ys[b].numpy(), channel_axis=0, gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False, data_range=1.0, full=True)
        maps.append(torch.from_numpy(np.ascontiguousarray(m)))
    put("skimage", map=torch.stack(maps), in0=xs, in1=ys)
    path = os.path.join(out_dir, "losses.safetensors")
    save_file(T, path, metadata={"cases": json.dumps(CASES)})
    print(path, len(CASES), "cases")


if __name__ == "__main__":
    main()
