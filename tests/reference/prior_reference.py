#!/usr/bin/env python3
"""Fixtures for prior training (lgaa-train with a [prior] section), from plain PyTorch written
independently of the Rust code: one training step's loss and gradients, in float64.

1. prior_mvdream_step.safetensors: the multi-view diffusion objective on a small MVDream-shaped
   UNet (the tiny config with channel_mult [1, 2]; ldm names; f16-stored random weights). Two
   objects of 4 views: per object one timestep (150, 700) shared by its views, noise, a text
   context of 5 tokens — the second object's caption dropped, i.e. its context replaced by the
   empty prompt's — cameras per view. x_t = √ᾱ·x0 + √(1−ᾱ)·ε on SD's scaled-linear schedule; the
   loss is the mean squared error to ε (epsilon prediction) and to v = √ᾱ·ε − √(1−ᾱ)·x0
   (v prediction); gradients of both losses with respect to the weights along the whole path
   (MVDREAM_GRADS: the time and camera embeddings, the first convolution, a ResBlock's time
   projection, multi-view self-attention, cross-attention to the context, a skip connection,
   the output head).
2. prior_idarb_step.safetensors: the appearance (IDArb) objective on a small IDArb-shaped UNet
   (8 input channels, 3 domains, CaPE): see `idarb_fixture`.
3. prior_vae_step.safetensors: the autoencoder objective on the tiny SD VAE (ldm names): images in
   [−1, 1] → encoder → quant_conv → moments (mean, log-variance clamped to [−30, 20]) → z = μ + σ·ε
   → post_quant_conv → decoder; loss = mean|x − x̂| + w·Σ KL / (number of image elements) with
   KL = ½(μ² + σ² − 1 − log σ²) and w = 0.05 (large, so that the KL's gradient shows); the loss, its
   two parts, and the gradients with respect to a set of weights along the whole path.

Usage: prior_reference.py [--out DIR]   (default: tests/fixtures)
"""

import argparse
import json
import math
import os

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import torch.nn.functional as F
from safetensors.torch import save_file

from models_reference import DT, TINY, TINY_IDARB, Weights, conv, gn, unet, vae_attn, vae_decoder, vae_resblock

torch.set_num_threads(1)

# The UNet of the diffusion fixture: must equal `UNetConfig { channel_mult: vec![1, 2], ..tiny() }`.
SMALL = dict(TINY, channel_mult=[1, 2])
# The UNet of the appearance fixture: `UNetConfig { channel_mult: vec![1, 2], ..idarb_tiny() }`.
SMALL_IDARB = dict(TINY_IDARB, channel_mult=[1, 2])
# must equal `VaeConfig::tiny()`
VAE = dict(ch=32, ch_mult=[1, 2], num_res_blocks=1, z_channels=4, out_ch=3, norm_groups=8)


def alphas_cumprod():
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float64) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


def tracked(W, forward):
    """Runs `forward` once to create the weights, then makes every weight a float64 leaf that
    records its gradient (the stored f16/f32 values, widened exactly) and returns them with the
    stored copies."""
    with torch.no_grad():
        forward()
    stored = dict(W.w)
    for k, v in W.w.items():
        W.w[k] = v.to(DT).requires_grad_(True)
    return stored


P = "model.diffusion_model."
MVDREAM_GRADS = [
    P + n
    for n in [
        "time_embed.0.weight",
        "time_embed.2.bias",
        "camera_embed.0.weight",
        "camera_embed.2.weight",
        "input_blocks.0.0.weight",
        "input_blocks.0.0.bias",
        "input_blocks.3.0.emb_layers.1.weight",
        "input_blocks.1.1.transformer_blocks.0.attn1.to_q.weight",
        "input_blocks.1.1.transformer_blocks.0.attn1.to_v.weight",
        "input_blocks.3.1.transformer_blocks.0.attn2.to_k.weight",
        "middle_block.1.transformer_blocks.0.attn2.to_v.weight",
        "middle_block.1.proj_out.weight",
        "output_blocks.2.0.skip_connection.weight",
        "output_blocks.3.0.in_layers.2.weight",
        "out.0.weight",
        "out.2.weight",
        "out.2.bias",
    ]
]


def mvdream_fixture(out):
    cfg = SMALL
    views, b, hw, z, length = 4, 2, 8, cfg["in_channels"], 5
    g = torch.Generator().manual_seed(11)
    x0 = torch.randn(b * views, z, hw, hw, generator=g).float()
    eps = torch.randn(b * views, z, hw, hw, generator=g).float()
    ctx = torch.randn(b, length, cfg["context_dim"], generator=g).float()
    uncond = torch.randn(1, length, cfg["context_dim"], generator=g).float()
    cam = torch.randn(b * views, cfg["camera_dim"], generator=g).float()
    t_obj = torch.tensor([150, 700])
    drop = torch.tensor([0, 1])
    ab = alphas_cumprod()
    t_rows = t_obj.repeat_interleave(views)
    a = ab[t_rows].sqrt().view(-1, 1, 1, 1)
    s = (1.0 - ab[t_rows]).sqrt().view(-1, 1, 1, 1)
    x0d, epsd = x0.to(DT), eps.to(DT)
    xt = a * x0d + s * epsd
    rows = [uncond.to(DT) if drop[i] else ctx[i : i + 1].to(DT) for i in range(b)]
    context = torch.cat([r.expand(views, -1, -1) for r in rows], dim=0)
    W = Weights(12, torch.float16)

    def forward():
        return unet(W, cfg, xt, t_rows.to(DT), context, cam.to(DT), views)[0]

    stored = tracked(W, forward)
    tensors = dict(stored)
    out_eps = forward()
    loss_eps = ((out_eps - epsd) ** 2).mean()
    loss_eps.backward()
    for k in MVDREAM_GRADS:
        tensors["grad_eps/" + k] = W.w[k].grad.float()
    for v in W.w.values():
        v.grad = None
    v_target = a * epsd - s * x0d
    loss_v = ((forward() - v_target) ** 2).mean()
    loss_v.backward()
    for k in MVDREAM_GRADS:
        tensors["grad_v/" + k] = W.w[k].grad.float()
    tensors.update(
        {
            "input/x0": x0,
            "input/eps": eps,
            "input/context": ctx,
            "input/uncond": uncond,
            "input/camera": cam,
            "input/t": t_obj.to(torch.int64),
            "input/drop": drop.to(torch.int64),
            "input/x_t": xt.float(),
            "loss/eps": loss_eps.detach().reshape(1).float(),
            "loss/v": loss_v.detach().reshape(1).float(),
        }
    )
    meta = {"config": json.dumps({"unet": cfg, "num_views": views})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "prior_mvdream_step.safetensors"), metadata=meta)


IDARB_GRADS = [
    P + n
    for n in [
        "time_embed.0.weight",
        "input_blocks.0.0.weight",
        "input_blocks.1.1.transformer_blocks.0.attn1.to_q.weight",
        "input_blocks.1.1.transformer_blocks.0.attn_mv.to_k.weight",
        "input_blocks.1.1.transformer_blocks.0.attn_mv.to_v.weight",
        "input_blocks.3.1.transformer_blocks.0.attn2.to_k.weight",
        "middle_block.1.transformer_blocks.0.attn_mv.to_q.weight",
        "output_blocks.3.0.in_layers.2.weight",
        "out.2.weight",
        "out.2.bias",
    ]
]


def idarb_fixture(out):
    """The appearance (IDArb) objective: 2 objects × 2 views × 3 domains, order (object, view,
    domain); per object one timestep (50, 700) for all its views and domains; noise per element;
    the input cat([x_t, condition]) with the RGB views' latents repeated per domain — zeros for
    the second object (its condition dropped); the domain contexts tiled per view; CaPE poses;
    v prediction; the per-sample mean squared error weighted by min(SNR, 5)/SNR, then averaged."""
    cfg = SMALL_IDARB
    b, m, nt, hw, z, length = 2, 2, 3, 8, 4, 5
    g = torch.Generator().manual_seed(15)
    x0 = torch.randn(b * m * nt, z, hw, hw, generator=g).float()
    eps = torch.randn(b * m * nt, z, hw, hw, generator=g).float()
    cond = torch.randn(b * m, z, hw, hw, generator=g).float()
    dom_ctx = torch.randn(nt, length, cfg["context_dim"], generator=g).float()
    pose = ((2 * torch.rand(b, m, 4, generator=g) - 1) * math.pi).float()
    # t = 50: SNR ≈ 19, weight min(SNR, 5)/SNR < 1 (at SNR < 5 the weight is 1)
    t_obj = torch.tensor([50, 700])
    drop = torch.tensor([0, 1])
    gamma = 5.0
    ab = alphas_cumprod()
    t_rows = t_obj.repeat_interleave(m * nt)
    a = ab[t_rows].sqrt().view(-1, 1, 1, 1)
    s = (1.0 - ab[t_rows]).sqrt().view(-1, 1, 1, 1)
    x0d, epsd = x0.to(DT), eps.to(DT)
    xt = a * x0d + s * epsd
    c = cond.to(DT).clone()
    for i in range(b):
        if drop[i]:
            c[i * m : (i + 1) * m] = 0.0
    x = torch.cat([xt, c.repeat_interleave(nt, dim=0)], dim=1)
    ctx = dom_ctx.to(DT).repeat(b * m, 1, 1)
    W = Weights(16, torch.float16)

    def forward():
        return unet(W, cfg, x, t_rows.to(DT), ctx, None, m, pose.to(DT))[0]

    stored = tracked(W, forward)
    tensors = dict(stored)
    target = a * epsd - s * x0d
    per_sample = ((forward() - target) ** 2).reshape(b, -1).mean(dim=1)
    snr = ab[t_obj] / (1.0 - ab[t_obj])
    w = torch.minimum(snr, torch.tensor(gamma, dtype=DT)) / snr
    loss = (w * per_sample).mean()
    loss.backward()
    for k in IDARB_GRADS:
        tensors["grad/" + k] = W.w[k].grad.float()
    tensors.update(
        {
            "input/x0": x0,
            "input/eps": eps,
            "input/condition": cond,
            "input/domain_context": dom_ctx,
            "input/pose": pose,
            "input/t": t_obj.to(torch.int64),
            "input/drop": drop.to(torch.int64),
            "input/min_snr_gamma": torch.tensor([gamma], dtype=torch.float32),
            "loss/v_min_snr": loss.detach().reshape(1).float(),
        }
    )
    meta = {"config": json.dumps({"unet": cfg, "num_views": m})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "prior_idarb_step.safetensors"), metadata=meta)


def vae_encoder(W, cfg, x):
    pre = "first_stage_model."
    g = cfg.get("norm_groups", 32)
    e = pre + "encoder."
    h = conv(W, e + "conv_in", x, cfg["out_ch"], cfg["ch"], 3)
    block_in = cfg["ch"]
    for level, mult in enumerate(cfg["ch_mult"]):
        block_out = cfg["ch"] * mult
        for i in range(cfg["num_res_blocks"]):
            h = vae_resblock(W, f"{e}down.{level}.block.{i}", h, block_in, block_out, g)
            block_in = block_out
        if level != len(cfg["ch_mult"]) - 1:
            # ldm's asymmetric padding: right and bottom only, then a stride-2 3×3 conv
            h = conv(W, f"{e}down.{level}.downsample.conv", F.pad(h, (0, 1, 0, 1)), block_in, block_in, 3, stride=2, pad=0)
    h = vae_resblock(W, e + "mid.block_1", h, block_in, block_in, g)
    h = vae_attn(W, e + "mid.attn_1", h, block_in, g)
    h = vae_resblock(W, e + "mid.block_2", h, block_in, block_in, g)
    h = conv(W, e + "conv_out", F.silu(gn(W, e + "norm_out", h, block_in, 1e-6, g)), block_in, 2 * cfg["z_channels"], 3)
    return conv(W, pre + "quant_conv", h, 2 * cfg["z_channels"], 2 * cfg["z_channels"], 1)


VAE_GRADS = [
    "encoder.conv_in.weight",
    "encoder.down.0.block.0.conv1.weight",
    "encoder.mid.attn_1.q.weight",
    "encoder.norm_out.weight",
    "encoder.conv_out.bias",
    "quant_conv.weight",
    "quant_conv.bias",
    "post_quant_conv.weight",
    "decoder.conv_in.weight",
    "decoder.mid.attn_1.proj_out.weight",
    "decoder.up.1.upsample.conv.weight",
    "decoder.conv_out.weight",
    "decoder.conv_out.bias",
]


def vae_fixture(out):
    cfg = VAE
    kl_weight = 0.05
    g = torch.Generator().manual_seed(13)
    x = (torch.rand(3, 3, 8, 8, generator=g) * 2 - 1).float()
    zc = cfg["z_channels"]
    noise = torch.randn(3, zc, 4, 4, generator=g).float()
    W = Weights(14, torch.float16)
    xd = x.to(DT)

    def forward():
        m = vae_encoder(W, cfg, xd)
        mean, logvar = m[:, :zc], m[:, zc:].clamp(-30.0, 20.0)
        zz = mean + torch.exp(0.5 * logvar) * noise.to(DT)
        # vae_decoder decodes diffusion latents (it divides by 0.18215 first)
        recon = vae_decoder(W, cfg, zz * 0.18215)
        l1 = (recon - xd).abs().mean()
        kl = 0.5 * (mean**2 + logvar.exp() - 1.0 - logvar).sum()
        return l1 + kl_weight * kl / xd.numel(), l1, kl

    stored = tracked(W, forward)
    tensors = dict(stored)
    loss, l1, kl = forward()
    loss.backward()
    for k in VAE_GRADS:
        tensors["grad/first_stage_model." + k] = W.w["first_stage_model." + k].grad.float()
    tensors.update(
        {
            "input/x": x,
            "input/noise": noise,
            "input/kl_weight": torch.tensor([kl_weight], dtype=torch.float32),
            "loss/total": loss.detach().reshape(1).float(),
            "loss/l1": l1.detach().reshape(1).float(),
            "loss/kl_sum": kl.detach().reshape(1).float(),
        }
    )
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "prior_vae_step.safetensors"))


# The tiny text tower trained with the prior (`prior.train_text_tower`): open_clip's own text
# model (2 blocks, width = the UNet's context width), random weights; its penultimate features
# are the contexts of two captions and of the empty prompt, the second caption dropped.
TEXT = dict(context_length=8, vocab_size=64, width=24, heads=3, layers=2)
TEXT_GRADS = [
    "token_embedding.weight",
    "positional_embedding",
    "transformer.resblocks.0.attn.in_proj_weight",
    "transformer.resblocks.0.mlp.c_fc.bias",
    "ln_final.weight",
    "ln_final.bias",
]
TOWER = "cond_stage_model.model."


def text_tower_fixture(out):
    import clip_reference as cr  # open_clip and its tiny-model helpers

    cfg = SMALL
    assert cfg["context_dim"] == TEXT["width"]
    torch.manual_seed(0)
    m = cr.open_clip.model.CLIP(
        embed_dim=TEXT["width"],
        vision_cfg=dict(image_size=28, patch_size=7, width=48, head_width=16, layers=1),
        text_cfg=TEXT,
    )
    cr.seeded_weights(m, 21)
    m = m.double()
    tower = {k: v for k, v in m.named_parameters() if not k.startswith("visual.") and k != "logit_scale"}
    V, L = TEXT["vocab_size"], TEXT["context_length"]
    sot, eot = V - 2, V - 1
    rows = [[sot, 5, 17, 33, eot], [sot, 5, 40, 9, 21, eot], [sot, eot]]
    tokens = torch.tensor([r + [0] * (L - len(r)) for r in rows], dtype=torch.int64)

    views, b, hw, z = 4, 2, 8, cfg["in_channels"]
    g = torch.Generator().manual_seed(23)
    x0 = torch.randn(b * views, z, hw, hw, generator=g).float()
    eps = torch.randn(b * views, z, hw, hw, generator=g).float()
    cam = torch.randn(b * views, cfg["camera_dim"], generator=g).float()
    t_obj = torch.tensor([320, 880])
    drop = torch.tensor([0, 1])
    ab = alphas_cumprod()
    t_rows = t_obj.repeat_interleave(views)
    a = ab[t_rows].sqrt().view(-1, 1, 1, 1)
    sg = (1.0 - ab[t_rows]).sqrt().view(-1, 1, 1, 1)
    xt = a * x0.to(DT) + sg * eps.to(DT)
    W = Weights(24, torch.float16)

    def forward():
        feats = cr.ldm_text_features(m, tokens, skip_last=True)
        rows = [feats[2:3] if drop[i] else feats[i : i + 1] for i in range(b)]
        context = torch.cat([r.expand(views, -1, -1) for r in rows], dim=0)
        return unet(W, cfg, xt, t_rows.to(DT), context, cam.to(DT), views)[0]

    stored = tracked(W, forward)
    v_target = a * eps.to(DT) - sg * x0.to(DT)
    loss = ((forward() - v_target) ** 2).mean()
    loss.backward()
    tensors = dict(stored)
    tensors.update({TOWER + k: v.detach().float() for k, v in tower.items()})
    for k in TEXT_GRADS:
        tensors["grad/" + TOWER + k] = tower[k].grad.float()
    for k in ["input_blocks.1.1.transformer_blocks.0.attn2.to_k.weight", "out.2.weight"]:
        tensors["grad/" + P + k] = W.w[P + k].grad.float()
    tensors.update(
        {
            "input/tokens": tokens,
            "input/x0": x0,
            "input/eps": eps,
            "input/camera": cam,
            "input/t": t_obj.to(torch.int64),
            "input/drop": drop.to(torch.int64),
            "loss/v": loss.detach().reshape(1).float(),
        }
    )
    meta = {"config": json.dumps({"unet": cfg, "text": TEXT, "num_views": views})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "prior_text_step.safetensors"), metadata=meta)


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    mvdream_fixture(a.out)
    idarb_fixture(a.out)
    vae_fixture(a.out)
    text_tower_fixture(a.out)


if __name__ == "__main__":
    main()
