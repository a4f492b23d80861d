#!/usr/bin/env python3
"""`lgaa metrics --mask` reference: PSNR over the masked pixels (numpy, from the 8-bit files), the
kornia and 3DGS SSIM maps averaged over them, and LPIPS (the `lpips` package with our converted
trunk weights, as lpips_reference.py) between the images with everything outside the mask set to
white. The example images ex_ref.png / ex_p1.png and a mask (a disc and a bar), f64 scalars.

Usage: metrics_reference.py [--out DIR] [--weights DIR]
"""

import argparse
import os
import sys

import kornia
import numpy as np
import torch
from safetensors.torch import save_file
from skimage.io import imread

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from losses_reference import gs3d_ssim_map  # noqa: E402
from lpips_reference import default_weights, model  # noqa: E402

torch.set_num_threads(1)


def image(name):
    im = imread(os.path.join(HERE, "..", "fixtures", "lpips", name)).astype(np.float64)[..., :3] / 255.0
    return im


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "..", "fixtures"))
    ap.add_argument("--weights", default=default_weights())
    a = ap.parse_args()
    x, y = image("ex_ref.png"), image("ex_p1.png")
    h, w, _ = x.shape
    yy, xx = np.mgrid[0:h, 0:w]
    mask = ((xx - 0.4 * w) ** 2 + (yy - 0.55 * h) ** 2 < (0.3 * min(h, w)) ** 2) | (
        (yy > 0.1 * h) & (yy < 0.2 * h) & (xx > 0.2 * w)
    )
    m = mask.astype(np.float64)
    mse = (((x - y) ** 2) * m[..., None]).sum() / (3 * m.sum())
    psnr = -10 * np.log10(mse)
    tx = torch.from_numpy(x).permute(2, 0, 1)[None]
    ty = torch.from_numpy(y).permute(2, 0, 1)[None]
    tm = torch.from_numpy(m)[None, None]

    def masked_mean(t):
        return float((t * tm).sum() / (tm.sum() * t.shape[1]))

    ssim_k = masked_mean(kornia.metrics.ssim(tx, ty, 11))
    ssim_g = masked_mean(gs3d_ssim_map(tx, ty))
    white = lambda t: (t * tm + (1 - tm)).float() * 2 - 1
    T = {
        "mask": tm[0, 0].float().contiguous(),
        "psnr": torch.tensor(psnr, dtype=torch.float64),
        "ssim_kornia": torch.tensor(ssim_k, dtype=torch.float64),
        "ssim_3dgs": torch.tensor(ssim_g, dtype=torch.float64),
    }
    with torch.no_grad():
        for net in ("vgg", "alex"):
            d = model(net, a.weights)(white(tx), white(ty)).reshape(())
            T[f"lpips_{net}"] = d.double()
    for k, v in T.items():
        if v.dim() == 0:
            print(k, v.item())
    path = os.path.join(a.out, "metrics_mask.safetensors")
    save_file(T, path)
    print(path)


if __name__ == "__main__":
    main()
