#!/usr/bin/env python3
"""LPIPS fixtures from the `lpips` package with our converted trunk weights loaded into it.

Needs the weights made by `lgaa weights lpips` (--weights DIR, default $LGAA_HOME/weights or
~/.cache/lgaa/weights). Checks that the converted linear layers equal the `lpips` package's own v0.1
weights, then writes distances and input gradients (both images, random upstream) for VGG and AlexNet
on random images and on the example images, f32.

Usage: lpips_reference.py [--out DIR] [--weights DIR]
"""

import argparse
import json
import os

import lpips
import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from safetensors.torch import load_file, save_file
from skimage.io import imread

torch.manual_seed(2)
torch.set_num_threads(2)
HERE = os.path.dirname(os.path.abspath(__file__))


def default_weights():
    if os.environ.get("LGAA_HOME"):
        return os.path.join(os.environ["LGAA_HOME"], "weights")
    cache = os.environ.get("XDG_CACHE_HOME", os.path.join(os.path.expanduser("~"), ".cache"))
    return os.path.join(cache, "lgaa", "weights")


def model(net, weights_dir):
    m = lpips.LPIPS(net=net, pretrained=True, pnet_rand=True, verbose=False).eval()
    ours = load_file(os.path.join(weights_dir, f"lpips_{net}.safetensors"))
    sd = m.state_dict()
    # Trunk: torchvision `features.N` lives at `net.sliceK.N` in the lpips package.
    for k, v in ours.items():
        if k.startswith("features."):
            idx, kind = k.split(".")[1:]
            target = [s for s in sd if s.startswith("net.slice") and s.split(".")[2] == idx and s.endswith(kind)]
            assert len(target) == 1, (k, target)
            sd[target[0]] = v
        else:
            diff = (sd[k] - v).abs().max().item()
            assert diff == 0.0, f"converted {k} differs from the lpips package's v0.1 weights by {diff}"
    m.load_state_dict(sd)
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def load_png(name):
    im = imread(os.path.join(HERE, "..", "fixtures", "lpips", name)).astype(np.float32)
    return torch.from_numpy(im[..., :3]).permute(2, 0, 1)[None] / 127.5 - 1.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "..", "fixtures"))
    ap.add_argument("--weights", default=default_weights())
    a = ap.parse_args()
    T, cases = {}, []
    ref, p0, p1 = load_png("ex_ref.png"), load_png("ex_p0.png"), load_png("ex_p1.png")
    for net in ("alex", "vgg"):
        m = model(net, a.weights)
        inputs = {
            "random": (torch.rand(2, 3, 64, 48) * 2 - 1, torch.rand(2, 3, 64, 48) * 2 - 1),
            "examples": (torch.cat([ref, ref]), torch.cat([p0, p1])),
        }
        for tag, (x, y) in inputs.items():
            name = f"{net}_{tag}"
            x, y = x.clone().requires_grad_(True), y.clone().requires_grad_(True)
            d = m(x, y).reshape(-1)
            up = torch.randn(d.shape)
            d.backward(up)
            for k, v in dict(in0=x, in1=y, out=d, up=up, grad0=x.grad, grad1=y.grad).items():
                T[f"{name}/{k}"] = v.detach().contiguous().clone()
            cases.append({"name": name, "net": net})
            print(name, d.detach().numpy())
    path = os.path.join(a.out, "lpips.safetensors")
    save_file(T, path, metadata={"cases": json.dumps(cases)})
    print(path)


if __name__ == "__main__":
    main()
