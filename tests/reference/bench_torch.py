#!/usr/bin/env python3
"""PyTorch timings of the `lgaa bench ops` and `lgaa bench losses` cases, same JSON lines:
{"case", "device", "fwd_ms", "fwd_bwd_ms", "gflops"}; median of --runs runs after a warm-up, 2 CPU
threads. forward+backward is `(op(x) * u).sum().backward()`, as on the Rust side.
`--device cuda`: the inputs on the GPU (drawn there by the default generator), each timed run ends
with `torch.cuda.synchronize()`, float32 without TF32 (as the wgpu kernels compute).

Usage: bench_torch.py [ops|losses] [--runs N] [--case SUBSTRING] [--device cpu|cuda]
"""

import argparse
import json
import time

import torch
import torch.nn.functional as F

import bench_device


def loss_cases():
    import kornia
    import lpips
    shape = (8, 3, 256, 256)
    vgg = lpips.LPIPS(net="vgg", pretrained=True, pnet_rand=True, verbose=False).eval().to(torch.get_default_device())
    for p in vgg.parameters():
        p.requires_grad_(False)
    return [
        ("ssim_8x3x256", 0.0, lambda: ([torch.rand(shape), torch.rand(shape)], lambda x, y: kornia.losses.ssim_loss(x, y.detach(), 11))),
        ("lpips_vgg_8x3x256", 0.0, lambda: ([torch.rand(shape) * 2 - 1, torch.rand(shape) * 2 - 1], lambda x, y: vgg(x, y.detach()).reshape(-1))),
    ]


def cases():
    out = []
    for n in (256, 1024, 2048):
        out.append((f"matmul_{n}", 2.0 * n ** 3, lambda n=n: ([torch.randn(n, n), torch.randn(n, n)], torch.matmul)))
    for b, c, h in ((4, 320, 32), (4, 640, 16), (4, 1280, 8), (4, 128, 256), (4, 512, 64)):
        flops = 2.0 * b * c * h * h * c * 9
        out.append((f"conv3x3_{b}x{c}x{h}", flops,
                    lambda b=b, c=c, h=h: ([torch.randn(b, c, h, h), torch.randn(c, c, 3, 3) * 0.02, torch.randn(c)],
                                           lambda x, w, bias: F.conv2d(x, w, bias, padding=1))))
    out.append(("group_norm_4x320x32", 0.0,
                lambda: ([torch.randn(4, 320, 32, 32), torch.randn(320), torch.randn(320)],
                         lambda x, w, bias: F.group_norm(x, 32, w, bias, 1e-5))))
    flops = 4.0 * 5 * 4096 * 4096 * 64
    out.append(("attention_1x5x4096x64", flops,
                lambda: ([torch.randn(1, 5, 4096, 64) for _ in range(3)],
                         lambda q, k, v: F.scaled_dot_product_attention(q, k, v))))
    return out


def median(xs):
    return sorted(xs)[len(xs) // 2]


def timed(runs, f):
    f()
    ts = []
    for _ in range(runs):
        bench_device.sync()
        t = time.perf_counter()
        f()
        bench_device.sync()
        ts.append((time.perf_counter() - t) * 1e3)
    return median(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("suite", nargs="?", default="ops", choices=["ops", "losses"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--case", default="")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    a = ap.parse_args()
    torch.set_num_threads(2)
    bench_device.use(a.device)
    torch.manual_seed(0)
    for name, flops, build in (cases() if a.suite == "ops" else loss_cases()):
        if a.case not in name:
            continue
        xs, fn = build()
        with torch.no_grad():
            fwd = timed(a.runs, lambda: fn(*xs))
        leaves = [x.clone().requires_grad_(True) for x in xs]
        up = torch.randn_like(fn(*xs))

        def fb():
            for x in leaves:
                x.grad = None
            (fn(*leaves) * up).sum().backward()

        fwd_bwd = timed(a.runs, fb)
        print(json.dumps({"case": name, "device": a.device, "fwd_ms": fwd, "fwd_bwd_ms": fwd_bwd,
                          "gflops": flops / (fwd * 1e-3) / 1e9 if flops else None}), flush=True)


if __name__ == "__main__":
    main()
