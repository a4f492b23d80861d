#!/usr/bin/env python3
"""diffusers-named checkpoints, end to end: tiny diffusers models with seeded random weights.

1. diffusers_unet.safetensors: the state_dict (diffusers names, float16) of a tiny SD-2.x-like
   `UNet2DConditionModel` — linear projections, heads given through `attention_head_dim` (which
   diffusers uses as the head *count*), cross-attention to 24-d context — shaped as
   `UNetConfig::tiny()` without the camera embedding: channels (32, 32, 64), one resnet per level,
   attention at the first two levels.
2. diffusers_vae.safetensors: the state_dict (float16) of a tiny `AutoencoderKL` shaped as
   `VaeConfig::tiny()`: channels (32, 64), one resnet per level, 4 latent channels.
3. diffusers_io.safetensors: inputs and outputs of both models' forward in float64 (from the
   stored float16 weights): UNet `input/x`, `input/t`, `input/context` → `output/unet` (the noise
   prediction) and `output/unet_mid` (the mid block's output); VAE `input/image` →
   `output/vae_mean` (`latent_dist.mean`), `output/vae_moments` (`latent_dist.parameters`), and
   `input/latents` (scaled latents) → `output/vae_decoded` (`decode(latents / scaling_factor)`).

Usage: diffusers_reference.py [--out DIR]   (default: tests/fixtures)
"""

import argparse
import json
import math
import os

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from diffusers import AutoencoderKL, UNet2DConditionModel
from safetensors.torch import save_file

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)
DT = torch.float64

UNET = dict(
    sample_size=8,
    in_channels=4,
    out_channels=4,
    down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
    block_out_channels=(32, 32, 64),
    layers_per_block=1,
    cross_attention_dim=24,
    # heads per level = channels / 16 (UNetConfig::tiny's num_head_channels)
    attention_head_dim=(2, 2, 4),
    use_linear_projection=True,
    norm_num_groups=32,
    norm_eps=1e-5,
    flip_sin_to_cos=True,
    freq_shift=0,
)

VAE = dict(
    in_channels=3,
    out_channels=3,
    down_block_types=("DownEncoderBlock2D",) * 2,
    up_block_types=("UpDecoderBlock2D",) * 2,
    block_out_channels=(32, 64),
    layers_per_block=1,
    latent_channels=4,
    norm_num_groups=32,
    sample_size=16,
)


def randomize(model, g):
    """Seeded weights: norms 1 + 0.2·N, biases 0.2·N, others N/√fan_in; rounded to float16."""
    norms = set()
    for name, m in model.named_modules():
        if isinstance(m, (torch.nn.GroupNorm, torch.nn.LayerNorm)):
            norms.add(name + ".weight")
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name in norms:
                t = 1.0 + 0.2 * torch.randn(p.shape, generator=g)
            elif name.endswith("bias"):
                t = 0.2 * torch.randn(p.shape, generator=g)
            else:
                fan_in = math.prod(p.shape[1:]) if p.dim() > 1 else 1
                t = torch.randn(p.shape, generator=g) / math.sqrt(fan_in)
            p.copy_(t.half().float())
    return {k: v.half().contiguous().clone() for k, v in model.state_dict().items()}


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    g = torch.Generator().manual_seed(21)
    io = {}

    torch.manual_seed(0)  # diffusers' own init, overwritten below
    unet = UNet2DConditionModel(**UNET).eval()
    save_file(randomize(unet, g), os.path.join(a.out, "diffusers_unet.safetensors"))
    unet = unet.to(DT)
    x = torch.randn(2, 4, 8, 8, generator=g).float()
    t = torch.tensor([150.0, 999.0])
    ctx = torch.randn(2, 5, 24, generator=g).float()
    mid = {}
    unet.mid_block.register_forward_hook(lambda m, i, o: mid.setdefault("out", o))
    with torch.no_grad():
        y = unet(x.to(DT), t.to(DT), encoder_hidden_states=ctx.to(DT)).sample
    io.update({"input/x": x, "input/t": t, "input/context": ctx, "output/unet": y.float(), "output/unet_mid": mid["out"].float()})

    torch.manual_seed(0)
    vae = AutoencoderKL(**VAE).eval()
    save_file(randomize(vae, g), os.path.join(a.out, "diffusers_vae.safetensors"))
    vae = vae.to(DT)
    image = (2 * torch.rand(2, 3, 16, 16, generator=g) - 1).float()
    latents = (vae.config.scaling_factor * torch.randn(2, 4, 8, 8, generator=g)).float()
    with torch.no_grad():
        dist = vae.encode(image.to(DT)).latent_dist
        dec = vae.decode(latents.to(DT) / vae.config.scaling_factor).sample
    io.update(
        {
            "input/image": image,
            "input/latents": latents,
            "output/vae_mean": dist.mean.float(),
            "output/vae_moments": dist.parameters.float(),
            "output/vae_decoded": dec.float(),
        }
    )
    meta = {"config": json.dumps({"unet": UNET, "vae": VAE, "scaling_factor": vae.config.scaling_factor}, sort_keys=True)}
    save_file({k: v.contiguous() for k, v in io.items()}, os.path.join(a.out, "diffusers_io.safetensors"), metadata=meta)


if __name__ == "__main__":
    main()
