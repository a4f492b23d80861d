#!/usr/bin/env python3
"""DDIM fixtures from diffusers' DDIMScheduler (the oracle), configured as SD-2.1 ships it.

ddim.safetensors holds
- `alphas_cumprod`: the scheduler's ᾱ table (float32, as diffusers computes it);
- `timesteps/<spacing>/<n>`: DDIMScheduler.set_timesteps(n).timesteps for the spacings
  leading (steps_offset 1), trailing and linspace and several n (int64);
- sampling runs `run/<name>/...` driven by a fixed pseudo model (no network): for a latent x at
  timestep t and a condition c ∈ {uncond, cond},
      model_c(x, t) = a_c · tanh(x) + sin(t / 97 + φ_c) · base_c
  with a_uncond = 0.6, φ_uncond = 0.3, a_cond = −0.4, φ_cond = 1.1 and base_c stored
  (`base_uncond`, `base_cond`). The guided output is uncond + g·(cond − uncond). Every run stores
  `x_T`, and per step i the input sample `x/i`, the guided model output `out/i`, the variance
  noise `z/i` (η > 0 only), `pred_original/i` and `prev/i` (DDIMScheduler.step's outputs);
  `final` is the last prev sample. Run settings are in the metadata (JSON).

All computed in float64 on the CPU. The sampling runs step on `alphas_cumprod_f64`, ldm's float64
scaled-linear table (betas = (√β₀ + (√β₁ − √β₀)·i/999)², ᾱ their running product of 1 − β) computed in
plain Python, loaded into the scheduler in place of its own table: diffusers builds its float32 table
with torch's vectorised linspace/pow/cumprod, whose last bits differ between CPU kernels (AVX2 and
the portable ones differ by 6e-8), and 50 guided steps amplify that to 1e-5 — too much for a drift
gate that must hold on any CPU. diffusers' own table is still stored (`alphas_cumprod`) and checked
against ours; the step arithmetic stays diffusers'.

Usage: ddim_reference.py [--out DIR]   (default: tests/fixtures)
"""

import argparse
import json
import math
import os

import torch
from diffusers import DDIMScheduler
from safetensors.torch import save_file

torch.set_num_threads(1)
DT = torch.float64

SD21 = dict(
    num_train_timesteps=1000,
    beta_start=0.00085,
    beta_end=0.012,
    beta_schedule="scaled_linear",
    steps_offset=1,
    set_alpha_to_one=False,
    clip_sample=False,
    timestep_spacing="leading",
    prediction_type="epsilon",
)

RUNS = [
    # name, steps, eta, prediction, guidance
    ("eps_eta0_50", 50, 0.0, "epsilon", 7.5),
    ("eps_eta05_20", 20, 0.5, "epsilon", 3.0),
    ("eps_eta1_10", 10, 1.0, "epsilon", 1.0),
    ("v_eta0_25", 25, 0.0, "v_prediction", 5.0),
    ("sample_eta0_8", 8, 0.0, "sample", 2.0),
]

MODEL = {"uncond": (0.6, 0.3), "cond": (-0.4, 1.1)}


def pseudo_model(x, t, base, which):
    a, phi = MODEL[which]
    return a * torch.tanh(x) + math.sin(t / 97.0 + phi) * base


def ldm_alphas_cumprod(n, beta_start, beta_end):
    """ldm's `make_beta_schedule("linear")` in float64, one IEEE operation at a time (portable)."""
    a, b = math.sqrt(beta_start), math.sqrt(beta_end)
    out, acc = [], 1.0
    for i in range(n):
        s = a + (b - a) * (i / (n - 1))
        acc *= 1.0 - s * s
        out.append(acc)
    return torch.tensor(out, dtype=DT)


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)

    tensors = {}
    sched = DDIMScheduler(**SD21)
    tensors["alphas_cumprod"] = sched.alphas_cumprod.clone()
    table = ldm_alphas_cumprod(SD21["num_train_timesteps"], SD21["beta_start"], SD21["beta_end"])
    tensors["alphas_cumprod_f64"] = table
    for spacing in ["leading", "trailing", "linspace"]:
        for n in [1, 3, 7, 20, 50, 333, 999]:
            s = DDIMScheduler(**dict(SD21, timestep_spacing=spacing))
            s.set_timesteps(n)
            tensors[f"timesteps/{spacing}/{n}"] = s.timesteps.clone().to(torch.int64)

    g = torch.Generator().manual_seed(11)
    shape = (2, 4, 4, 4)
    base = {k: torch.randn(shape, generator=g, dtype=DT) for k in MODEL}
    tensors["base_uncond"] = base["uncond"]
    tensors["base_cond"] = base["cond"]
    runs = {}
    for name, steps, eta, pred, scale in RUNS:
        s = DDIMScheduler(**dict(SD21, prediction_type=pred))
        # The portable float64 table (set_alpha_to_one=False: the final ᾱ is ᾱ_0).
        s.alphas_cumprod = table.clone()
        s.final_alpha_cumprod = table[0].clone()
        s.set_timesteps(steps)
        x = torch.randn(shape, generator=g, dtype=DT)
        tensors[f"run/{name}/x_T"] = x.clone()
        for i, t in enumerate(s.timesteps.tolist()):
            u = pseudo_model(x, t, base["uncond"], "uncond")
            c = pseudo_model(x, t, base["cond"], "cond")
            out = u + scale * (c - u)
            kw = {}
            if eta > 0:
                z = torch.randn(shape, generator=g, dtype=DT)
                tensors[f"run/{name}/z/{i}"] = z
                kw["variance_noise"] = z
            r = s.step(out, t, x, eta=eta, **kw)
            tensors[f"run/{name}/x/{i}"] = x.clone()
            tensors[f"run/{name}/out/{i}"] = out
            tensors[f"run/{name}/pred_original/{i}"] = r.pred_original_sample
            tensors[f"run/{name}/prev/{i}"] = r.prev_sample
            x = r.prev_sample
        tensors[f"run/{name}/final"] = x.clone()
        runs[name] = dict(steps=steps, eta=eta, prediction=pred, guidance=scale)
    meta = {"config": json.dumps({"scheduler": SD21, "runs": runs, "model": MODEL}, sort_keys=True)}
    save_file({k: v.contiguous().clone() for k, v in tensors.items()}, os.path.join(a.out, "ddim.safetensors"), metadata=meta)


if __name__ == "__main__":
    main()
