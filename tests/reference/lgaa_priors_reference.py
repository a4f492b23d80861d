#!/usr/bin/env python3
"""Fixture for LGAA over ImageDream + IDArb, from plain PyTorch (the functional UNets of
models_reference.py, independent of the Rust code): the priors' passes, both wrapped decoder
streams with the Switcher after every aligned block, in the layouts the Rust module docs describe:

- geometry prior (ImageDream, `UNetConfig::imagedream_tiny()`, ip weight 1): 4 noisy views plus
  each object's reference frame (the first view's clean latent, zero camera), context
  [text; 4 Resampler tokens] on every frame;
- appearance prior (IDArb, `UNetConfig::idarb_tiny()`): `cat(x_t, z_0)` per view, repeated for the
  3 domains (batch order view, domain), one context per domain, 4-DoF CaPE poses;
- Wrapper: `Y' = F(X_in, X_res + ZC(X_res)) + ZC(Y)` with the prior's frozen blocks;
- Switcher after each block: the geometry view frames `g` (reference frame dropped, passed
  through) and the appearance `a` stacked per view into `[V, 3·C, h, w]`:
  `g' = g + conv1x1(a)`, `a' = a + conv1x1(g)`.

The priors' weights are those of models_imagedream.safetensors and models_idarb.safetensors
(recreated here with the same seeds and call order; the Rust test loads them from those files).
The zero convs and switchers get random non-zero f16 weights (so they act). Stored: inputs, the
adapter weights, the final geometry view frames and stacked appearance features, and the
gradients of `Σ g·up_g + Σ a·up_a` for a few adapter parameters (torch autograd, float64).

Usage: lgaa_priors_reference.py [--out DIR]   (default: tests/fixtures)
"""

import argparse
import json
import os
import sys

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import torch.nn.functional as F
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import models_reference as mr  # noqa: E402

DT = torch.float64
V, T, HW, LT, LF, LD = 4, 3, 8, 5, 5, 6  # views, domains, latent side, token counts
GEO = dict(mr.TINY_IMAGEDREAM, image_prompt=dict(mr.TINY_IMAGEDREAM["image_prompt"], weight=1.0))
APP = mr.TINY_IDARB
GRADS = [
    "lgaa.wrapper_geometry.middle_block.zc_out.weight",
    "lgaa.wrapper_geometry.output_blocks.5.zc_skip.weight",
    "lgaa.wrapper_appearance.output_blocks.0.zc_out.weight",
    "lgaa.wrapper_appearance.output_blocks.3.zc_skip.bias",
    "lgaa.switcher.0.to_geometry.weight",
    "lgaa.switcher.0.to_appearance.weight",
    "lgaa.switcher.6.to_geometry.bias",
    "lgaa.switcher.6.to_appearance.weight",
]


def prior_weights():
    """The tiny ImageDream and IDArb weights of models_reference.py (same seeds, same call order)."""
    g = mr.Weights(9, torch.float16)
    m = lambda *s: torch.zeros(*s, dtype=DT)
    mr.imagedream_unet(g, mr.TINY_IMAGEDREAM, m(5, 4, 8, 8), m(5), m(5, 5, 24), m(5, 16), 5, m(5, 7, 20), m(1, 4, 8, 8))
    a = mr.Weights(12, torch.float16)
    mr.unet(a, APP, m(6, 8, 8, 8), m(6), m(6, 5, 24), None, 2, m(1, 2, 4))
    return g, a


def embedding(W, cfg, t, cam):
    mc = cfg["model_channels"]
    ted, pre = 4 * mc, "model.diffusion_model."
    emb = mr.linear(W, pre + "time_embed.2", F.silu(mr.linear(W, pre + "time_embed.0", mr.timestep_embedding(t, mc), mc, ted)), ted, ted)
    if cfg.get("camera_dim"):
        emb = emb + mr.linear(W, pre + "camera_embed.2", F.silu(mr.linear(W, pre + "camera_embed.0", cam, 16, ted)), ted, ted)
    return emb


def decoder_blocks(cfg):
    """(prefix, input width, output width, attention, upsample position) of every output block,
    and the encoder's final width: the bookkeeping of models_reference.unet."""
    mc, pre = cfg["model_channels"], "model.diffusion_model."
    chans, ch, ds = [mc], mc, 1
    for level, mult in enumerate(cfg["channel_mult"]):
        for _ in range(cfg["num_res_blocks"]):
            ch = mult * mc
            chans.append(ch)
        if level != len(cfg["channel_mult"]) - 1:
            chans.append(ch)
            ds *= 2
    mid = ch
    out, idx = [], 0
    for level, mult in list(enumerate(cfg["channel_mult"]))[::-1]:
        for i in range(cfg["num_res_blocks"] + 1):
            ich = chans.pop()
            attn = ds in cfg["attention_resolutions"]
            up = level and i == cfg["num_res_blocks"]
            out.append((f"{pre}output_blocks.{idx}", ch + ich, mc * mult, attn, up, ich))
            ch = mc * mult
            if up:
                ds //= 2
            idx += 1
    return mid, out


def run_block(W, cfg, k, x, emb, ctx, views, pose):
    """Block k of the stream: 0 the middle block, 1 + i output block i (x already concatenated)."""
    mid, outs = decoder_blocks(cfg)
    ted = 4 * cfg["model_channels"]
    if k == 0:
        p = "model.diffusion_model.middle_block"
        h = mr.resblock(W, p + ".0", x, emb, mid, mid, ted, cfg.get("norm_groups", 32))
        h = mr.spatial_transformer(W, p + ".1", h, ctx, mid, cfg, views, pose)
        return mr.resblock(W, p + ".2", h, emb, mid, mid, ted, cfg.get("norm_groups", 32))
    p, cin, cout, attn, up, _ = outs[k - 1]
    h = mr.resblock(W, p + ".0", x, emb, cin, cout, ted, cfg.get("norm_groups", 32))
    n = 1
    if attn:
        h = mr.spatial_transformer(W, p + ".1", h, ctx, cout, cfg, views, pose)
        n = 2
    if up:
        h = mr.conv(W, f"{p}.{n}.conv", F.interpolate(h, scale_factor=2, mode="nearest"), cout, cout, 3)
    return h


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    out = ap.parse_args().out
    os.makedirs(out, exist_ok=True)
    torch.set_num_threads(1)
    Wg, Wa = prior_weights()
    g = torch.Generator().manual_seed(40)
    f32 = lambda *s, std=1.0: (std * torch.randn(*s, generator=g)).float()
    xt, z0 = f32(V, 4, HW, HW), f32(V, 4, HW, HW)
    cams = f32(1, V, 16, std=0.5)
    text, feats = f32(1, LT, 24), f32(1, LF, 20)
    dom = f32(T, LD, 24)
    poses = ((2 * torch.rand(1, V, 4, generator=g) - 1) * 3.0).float()
    t = 300.0

    # Geometry prior (ImageDream): frames [views; reference], zero reference camera.
    xg = torch.cat([xt, z0[:1]], 0).to(DT)
    cg = torch.cat([cams[0], torch.zeros(1, 16)], 0).to(DT)
    tokens = mr.resampler(Wg, "model.diffusion_model.image_embed", feats.to(DT), GEO["image_prompt"]["resampler"])
    ctx_g = torch.cat([text.to(DT), tokens], 1).expand(V + 1, -1, -1)
    tg = torch.full((V + 1,), t, dtype=DT)
    _, fg = mr.unet(Wg, GEO, xg, tg, ctx_g, cg, V + 1)
    emb_g = embedding(Wg, GEO, tg, cg)

    # Appearance prior (IDArb): cat(x_t, z_0) per view, repeated per domain (order view, domain).
    xa = torch.cat([xt, z0], 1).to(DT).repeat_interleave(T, 0)
    ctx_a = dom.to(DT).repeat(V, 1, 1)
    ta = torch.full((V * T,), t, dtype=DT)
    _, fa = mr.unet(Wa, APP, xa, ta, ctx_a, None, V, poses.to(DT))
    emb_a = embedding(Wa, APP, ta, None)

    # The adapter: random f16 zero convs and switchers (computed from the stored f16 values).
    ad = {}

    def param(name, shape, std):
        ad[name] = (std * torch.randn(shape, generator=g)).half()
        return ad[name].to(DT).requires_grad_(True)

    mid, outs = decoder_blocks(GEO)
    nb = 1 + len(outs)
    widths = [mid] + [o[2] for o in outs]
    zc = {}
    for side in ["geometry", "appearance"]:
        p = f"lgaa.wrapper_{side}"
        zc[(side, 0, "out")] = (param(f"{p}.middle_block.zc_out.weight", [mid, mid, 1, 1], 0.05), param(f"{p}.middle_block.zc_out.bias", [mid], 0.05))
        for i, o in enumerate(outs):
            for kind, c in [("skip", o[5]), ("out", o[2])]:
                zc[(side, i + 1, kind)] = (param(f"{p}.output_blocks.{i}.zc_{kind}.weight", [c, c, 1, 1], 0.05), param(f"{p}.output_blocks.{i}.zc_{kind}.bias", [c], 0.05))
    sw = []
    for k, c in enumerate(widths):
        p = f"lgaa.switcher.{k}"
        sw.append(
            (
                param(f"{p}.to_geometry.weight", [c, T * c, 1, 1], 0.03),
                param(f"{p}.to_geometry.bias", [c], 0.05),
                param(f"{p}.to_appearance.weight", [T * c, c, 1, 1], 0.03),
                param(f"{p}.to_appearance.bias", [T * c], 0.05),
            )
        )

    def stream():
        hg, ha = fg[f"skip.{len(outs) - 1}"], fa[f"skip.{len(outs) - 1}"]
        skips = len(outs)
        for k in range(nb):
            for side in ["geometry", "appearance"]:
                W, cfg, f, emb, ctx, views, pose = (
                    (Wg, GEO, fg, emb_g, ctx_g, V + 1, None) if side == "geometry" else (Wa, APP, fa, emb_a, ctx_a, V, poses.to(DT))
                )
                h = hg if side == "geometry" else ha
                y = f["middle"] if k == 0 else f[f"output.{k - 1}"]
                if k == 0:
                    x = h
                else:
                    s = f[f"skip.{skips - k}"]
                    w, b = zc[(side, k, "skip")]
                    x = torch.cat([h, s + F.conv2d(s, w, b)], 1)
                w, b = zc[(side, k, "out")]
                h = run_block(W, cfg, k, x, emb, ctx, views, pose) + F.conv2d(y, w, b)
                if side == "geometry":
                    hg = h
                else:
                    ha = h
            # Switcher: view frames of the geometry stream, domains stacked per view.
            c = hg.shape[1]
            gv, ref = hg[:V], hg[V:]
            av = ha.reshape(V, T * c, ha.shape[2], ha.shape[3])
            wg_, bg_, wa_, ba_ = sw[k]
            g2 = gv + F.conv2d(av, wg_, bg_)
            a2 = av + F.conv2d(gv, wa_, ba_)
            hg = torch.cat([g2, ref], 0)
            ha = a2.reshape(V * T, c, ha.shape[2], ha.shape[3])
        return hg[:V], ha.reshape(V, T * ha.shape[1], ha.shape[2], ha.shape[3])

    og, oa = stream()
    up_g = torch.randn(og.shape, generator=g).half()
    up_a = torch.randn(oa.shape, generator=g).half()
    loss = (og * up_g.to(DT)).sum() + (oa * up_a.to(DT)).sum()
    named = {}
    for (side, k, kind), (w, b) in zc.items():
        p = f"lgaa.wrapper_{side}." + ("middle_block" if k == 0 else f"output_blocks.{k - 1}") + f".zc_{kind}"
        named[p + ".weight"], named[p + ".bias"] = w, b
    for k, (a, b, c, d) in enumerate(sw):
        p = f"lgaa.switcher.{k}"
        named.update({p + ".to_geometry.weight": a, p + ".to_geometry.bias": b, p + ".to_appearance.weight": c, p + ".to_appearance.bias": d})
    assert set(named) == set(ad)
    grads = torch.autograd.grad(loss, [named[n] for n in GRADS])

    tensors = dict(ad)
    tensors.update(
        {
            "input/x_t": xt,
            "input/clean": z0,
            "input/cameras": cams,
            "input/context": text,
            "input/image_features": feats,
            "input/domain_context": dom,
            "input/poses": poses,
            "input/up_geometry": up_g,
            "input/up_appearance": up_a,
            "output/geometry": og.detach().float(),
            "output/appearance": oa.detach().float(),
        }
    )
    for n, gr in zip(GRADS, grads):
        tensors["grad/" + n] = gr.float()
    meta = {"config": json.dumps({"t": t, "num_views": V, "grads": GRADS})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "lgaa_priors.safetensors"), metadata=meta)


if __name__ == "__main__":
    main()
