#!/usr/bin/env python3
"""torch.optim.AdamW (foreach=False, the CPU default) and clip_grad_norm_ fixtures: a fixed
sequence of gradients applied for 6 steps at a varying learning rate; the parameters after every
step, f32 and f64.

Usage: train_reference.py [--out DIR]
"""

import argparse
import json
import os

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from safetensors.torch import save_file

torch.manual_seed(3)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures"))
    out = ap.parse_args().out
    T, cases = {}, []
    lrs = [1e-3, 5e-3, 2e-2, 1e-2, 3e-3, 1e-3]
    for dtype, tag in ((torch.float64, "f64"), (torch.float32, "f32")):
        for clip in (None, 0.5):
            name = f"adamw_{tag}_{'clip' if clip else 'noclip'}"
            ps = [torch.randn(4, 3, dtype=dtype), torch.randn(5, dtype=dtype)]
            for i, p in enumerate(ps):
                T[f"{name}/init{i}"] = p.clone()
            params = [p.clone().requires_grad_(True) for p in ps]
            opt = torch.optim.AdamW(params, lr=lrs[0], betas=(0.9, 0.99), eps=1e-8, weight_decay=0.05, foreach=False)
            for s, lr in enumerate(lrs):
                for g in opt.param_groups:
                    g["lr"] = lr
                grads = [torch.randn_like(p) * (3.0 if s % 2 else 0.3) for p in params]
                for i, (p, g) in enumerate(zip(params, grads)):
                    p.grad = g.clone()
                    T[f"{name}/grad{s}_{i}"] = g.clone()
                if clip:
                    n = torch.nn.utils.clip_grad_norm_(params, clip)
                    T[f"{name}/norm{s}"] = n.detach().reshape(1).double()
                opt.step()
                for i, p in enumerate(params):
                    T[f"{name}/param{s}_{i}"] = p.detach().clone()
            cases.append({"name": name, "lrs": lrs, "clip": clip, "betas": [0.9, 0.99], "eps": 1e-8, "weight_decay": 0.05})
    path = os.path.join(out, "train.safetensors")
    save_file(T, path, metadata={"cases": json.dumps(cases)})
    print(path)


if __name__ == "__main__":
    main()
