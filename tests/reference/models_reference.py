#!/usr/bin/env python3
"""Fixtures for lgaa-models, from plain PyTorch written independently of the Rust code.

1. PyTorch zip checkpoints written by torch.save (the Rust reader must parse them without Python):
   - models_ckpt_plain.pt: a plain dict with f32/f64/f16/bf16/i64/i32/bool tensors, a
     transposed (non-contiguous) tensor, a narrow view into a shared storage (storage offset), an
     nn.Parameter and non-tensor values;
   - models_ckpt_state_dict.pt: `module.state_dict()` (an OrderedDict with `_metadata`), nested in
     a Lightning-style {'state_dict': …, 'epoch': …};
   - models_ckpt_evil.pt: a checkpoint that also pickles an argparse.Namespace (must be refused);
   - models_ckpt_expected.safetensors: every tensor of the two good files, contiguous.
2. models_unet.safetensors: a tiny MVDream-style UNet (ldm names, as `UNetConfig::tiny()` in Rust)
   with random weights, inputs (x, t, context, camera; 2 views), the output, every encoder skip
   feature, the middle output and every output-block output, all computed in float64 from the
   stored float32 weights.
4. models_vae.safetensors: a tiny SD VAE decoder (ldm names, `VaeConfig::tiny()`), latents and
   the decoded image.
5. models_imagedream.safetensors: the ImageDream variant (`UNetConfig::imagedream_tiny()`, image
   weight 0.7): the Resampler (`image_embed`) over CLIP-like features, the image cross-attention
   (`to_k_ip`/`to_v_ip`, context = [text; image tokens]) and the 5th reference view (the clean
   reference latent in place of the last frame, zero camera); inputs, output and features. Its
   metadata also lists every key and shape of the paper-size ImageDream UNet, found by running the
   same functional model on PyTorch's meta device (no memory, no compute).
6. models_idarb.safetensors: the IDArb-style appearance UNet (`UNetConfig::idarb_tiny()`: 8 input
   channels, no camera MLP, 3 domains): attn1 across the domains of a view, attn_mv across the
   views of a domain with 4-DoF CaPE on its queries and keys, batch order (object, view, domain);
   inputs, output and features; the metadata lists the paper-size keys (meta device).
3. models_grad.safetensors: gradient parity through frozen blocks: x → frozen ResBlock →
   trainable 1×1 conv → frozen SpatialTransformer (2 views) → Σ out·up; gradients with respect
   to the conv's weight and bias and to x (torch autograd, float64).

Usage: models_reference.py [--out DIR]   (default: tests/fixtures)
"""

import argparse
import collections
import json
import math
import os

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import torch.nn.functional as F
from safetensors.torch import save_file

torch.set_num_threads(1)
DT = torch.float64

# ---------------------------------------------------------------------------------------------
# Tiny UNet config: must equal `UNetConfig::tiny()` in crates/models/src/unet.rs.
TINY = dict(
    in_channels=4,
    out_channels=4,
    model_channels=32,
    channel_mult=[1, 1, 2],
    num_res_blocks=1,
    attention_resolutions=[1, 2],
    num_head_channels=16,
    context_dim=24,
    camera_dim=16,
    transformer_depth=1,
    # 8, not ldm's 32: a 32-channel block at 32 groups would normalise the time embedding away.
    norm_groups=8,
)


def checkpoints(out):
    g = torch.Generator().manual_seed(1)
    base = torch.randn(24, generator=g)
    plain = {
        "f32": torch.randn(3, 4, generator=g),
        "f64": torch.randn(5, generator=g, dtype=torch.float64),
        "f16": torch.randn(2, 3, generator=g).half(),
        "bf16": torch.randn(4, 2, generator=g).bfloat16(),
        "i64": torch.arange(-3, 3, dtype=torch.int64),
        "i32": torch.tensor([-7, 0, 2**31 - 1], dtype=torch.int32),
        "flag": torch.tensor([True, False, True]),
        "transposed": torch.randn(3, 5, generator=g).t(),
        # views into one storage: storage offsets 0 and 6, shared storage written once
        "view_a": base[:6].view(2, 3),
        "view_b": base[6:18].view(3, 4)[:, 1:3],
        "scalar": torch.tensor(2.5),
        "param": torch.nn.Parameter(torch.randn(2, 2, generator=g)),
        "nested": {"inner": torch.randn(3, generator=g), "step": 7},
        "epoch": 3,
        "name": "tiny",
    }
    torch.save(plain, os.path.join(out, "models_ckpt_plain.pt"))

    m = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3), torch.nn.GroupNorm(1, 3), torch.nn.Linear(3, 2))
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g))
    sd = m.state_dict()
    torch.save({"state_dict": sd, "epoch": 1, "global_step": 10}, os.path.join(out, "models_ckpt_state_dict.pt"))

    torch.save({"w": torch.ones(2), "args": argparse.Namespace(lr=1.0)}, os.path.join(out, "models_ckpt_evil.pt"))

    expected = {}
    for k, v in plain.items():
        if isinstance(v, torch.Tensor):
            expected[k] = v.detach().contiguous().clone()
    expected["nested.inner"] = plain["nested"]["inner"].clone()
    # safetensors has no bool; the Rust reader widens integer storages to i64.
    expected["flag"] = expected["flag"].to(torch.int64)
    expected["i32"] = expected["i32"].to(torch.int64)
    for k, v in sd.items():
        expected["state_dict." + k] = v.contiguous().clone()
    save_file(expected, os.path.join(out, "models_ckpt_expected.safetensors"))


# ---------------------------------------------------------------------------------------------
# Plain functional MVDream UNet (ldm `openaimodel.py` MultiViewUNetModel semantics), float64.


class Weights:
    """Creates random weights on first use, named as the ldm checkpoint names them."""

    def __init__(self, seed, dtype=torch.float32):
        self.dtype = dtype
        self.g = torch.Generator().manual_seed(seed)
        self.w = collections.OrderedDict()

    def get(self, name, shape, kind):
        if name not in self.w:
            if kind == "latent":  # the Resampler's queries: N / √dim as IP-Adapter initialises them
                t = torch.randn(shape, generator=self.g, device="cpu") / math.sqrt(shape[-1])
            elif kind == "norm_w":
                t = 1.0 + 0.2 * torch.randn(shape, generator=self.g, device="cpu")
            elif kind == "bias":
                t = 0.2 * torch.randn(shape, generator=self.g, device="cpu")
            else:  # weight: fan-in scaled
                fan_in = 1
                for s in shape[1:]:
                    fan_in *= s
                t = torch.randn(shape, generator=self.g, device="cpu") / math.sqrt(fan_in)
            # Drawn on the CPU (the same values everywhere), kept on the default device.
            self.w[name] = t.to(self.dtype).to(torch.get_default_device())
        return self.w[name].to(DT)


class MetaWeights:
    """Records names and shapes only: weights on PyTorch's meta device (paper-size key lists)."""

    def __init__(self):
        self.w = collections.OrderedDict()

    def get(self, name, shape, kind):
        self.w.setdefault(name, list(shape))
        return torch.empty(shape, dtype=DT, device="meta")


def linear(W, p, x, i, o, bias=True):
    return F.linear(x, W.get(p + ".weight", [o, i], "w"), W.get(p + ".bias", [o], "bias") if bias else None)


def conv(W, p, x, i, o, k, stride=1, pad=None):
    pad = k // 2 if pad is None else pad
    return F.conv2d(x, W.get(p + ".weight", [o, i, k, k], "w"), W.get(p + ".bias", [o], "bias"), stride=stride, padding=pad)


def gn(W, p, x, c, eps, groups=32):
    return F.group_norm(x, groups, W.get(p + ".weight", [c], "norm_w"), W.get(p + ".bias", [c], "bias"), eps)


def ln(W, p, x, c):
    return F.layer_norm(x, [c], W.get(p + ".weight", [c], "norm_w"), W.get(p + ".bias", [c], "bias"), 1e-5)


def timestep_embedding(t, dim):
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=DT, device=t.device) / half)
    args = t.to(DT)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def resblock(W, p, x, emb, cin, cout, emb_dim, groups=32):
    h = conv(W, p + ".in_layers.2", F.silu(gn(W, p + ".in_layers.0", x, cin, 1e-5, groups)), cin, cout, 3)
    h = h + linear(W, p + ".emb_layers.1", F.silu(emb), emb_dim, cout)[:, :, None, None]
    h = conv(W, p + ".out_layers.3", F.silu(gn(W, p + ".out_layers.0", h, cout, 1e-5, groups)), cout, cout, 3)
    skip = x if cin == cout else conv(W, p + ".skip_connection", x, cin, cout, 1)
    return skip + h


def attention(W, p, x, ctx, c, cctx, heads, ip=None):
    """ip = (image tokens, weight): ImageDream's decoupled image cross-attention on the last tokens."""
    q = linear(W, p + ".to_q", x, c, c, bias=False)
    if ip is not None:
        n_img, ip_weight = ip
        ctx, ctx_img = ctx[:, :-n_img], ctx[:, -n_img:]
    k = linear(W, p + ".to_k", ctx, cctx, c, bias=False)
    v = linear(W, p + ".to_v", ctx, cctx, c, bias=False)
    b, n, _ = q.shape
    d = c // heads
    split = lambda t: t.reshape(t.shape[0], t.shape[1], heads, d).permute(0, 2, 1, 3)
    q, k, v = split(q), split(k), split(v)
    w = torch.softmax(q @ k.transpose(-1, -2) * d**-0.5, dim=-1)
    o = w @ v
    if ip is not None:
        ki = split(linear(W, p + ".to_k_ip", ctx_img, cctx, c, bias=False))
        vi = split(linear(W, p + ".to_v_ip", ctx_img, cctx, c, bias=False))
        o = o + ip_weight * (torch.softmax(q @ ki.transpose(-1, -2) * d**-0.5, dim=-1) @ vi)
    o = o.permute(0, 2, 1, 3).reshape(b, n, c)
    return linear(W, p + ".to_out.0", o, c, c)


def rotate_every_two(x):
    """IDArb's CaPE helper: (x0, x1, x2, x3, …) → (−x1, x0, −x3, x2, …)."""
    x = x.reshape(*x.shape[:-1], x.shape[-1] // 2, 2)
    x1, x2 = x.unbind(dim=-1)
    return torch.stack((-x2, x1), dim=-1).flatten(-2)


def cape_attention(W, p, x, c, heads, pose, n_domains, n_views, l):
    """IDArb's cross-view attention: x is (b·t, m·l, c); pose (b, m, n) is repeated to every
    domain and token ('b t d -> (b m) (t l) d' in IDArb's names, m = domains, t = views) and
    rotates q and k: m = repeat(p, 'b l n -> b l (n k)'), q·cos(m) + rotate_every_two(q)·sin(m)."""
    q = linear(W, p + ".to_q", x, c, c, bias=False)
    k = linear(W, p + ".to_k", x, c, c, bias=False)
    v = linear(W, p + ".to_v", x, c, c, bias=False)
    if pose is not None:
        b = pose.shape[0]
        pe = pose[:, None, :, None, :].expand(b, n_domains, n_views, l, pose.shape[-1]).reshape(b * n_domains, n_views * l, -1)
        m = pe.repeat_interleave(c // pose.shape[-1], dim=-1)
        q = q * m.cos() + rotate_every_two(q) * m.sin()
        k = k * m.cos() + rotate_every_two(k) * m.sin()
    bt, n, _ = q.shape
    d = c // heads
    split = lambda t: t.reshape(bt, n, heads, d).permute(0, 2, 1, 3)
    w = torch.softmax(split(q) @ split(k).transpose(-1, -2) * d**-0.5, dim=-1)
    o = (w @ split(v)).permute(0, 2, 1, 3).reshape(bt, n, c)
    return linear(W, p + ".to_out.0", o, c, c)


def spatial_transformer(W, p, x, ctx, c, cfg, views, pose=None):
    ip = cfg.get("image_prompt")
    ip = (ip["num_tokens"], ip["weight"]) if ip else None
    heads = c // cfg["num_head_channels"]
    cc = cfg["context_dim"]
    bf, _, hh, ww = x.shape
    h = gn(W, p + ".norm", x, c, 1e-6, cfg.get("norm_groups", 32))
    h = h.permute(0, 2, 3, 1).reshape(bf, hh * ww, c)
    h = linear(W, p + ".proj_in", h, c, c)
    dom = cfg.get("domains")
    for d in range(cfg["transformer_depth"]):
        q = f"{p}.transformer_blocks.{d}"
        if dom:
            # IDArb: cross-domain attention '(b t) l c -> b (t l) c' over the t domains of a view,
            # then cross-view attention '(b m t) l c -> (b t) (m l) c' with CaPE.
            nt, l = dom["num_domains"], hh * ww
            hm = h.reshape(bf // nt, nt * l, c)
            n1 = ln(W, q + ".norm1", hm, c)
            hm = attention(W, q + ".attn1", n1, n1, c, c, heads) + hm
            h = hm.reshape(bf, l, c)
            b = bf // (views * nt)
            hv = ln(W, q + ".norm_mv", h, c).reshape(b, views, nt, l, c).permute(0, 2, 1, 3, 4).reshape(b * nt, views * l, c)
            a = cape_attention(W, q + ".attn_mv", hv, c, heads, pose, nt, views, l)
            h = h + a.reshape(b, nt, views, l, c).permute(0, 2, 1, 3, 4).reshape(bf, l, c)
        else:
            # multi-view self-attention: (b·f, l, c) → (b, f·l, c)
            hm = h.reshape(bf // views, views * hh * ww, c)
            n1 = ln(W, q + ".norm1", hm, c)
            hm = attention(W, q + ".attn1", n1, n1, c, c, heads) + hm
            h = hm.reshape(bf, hh * ww, c)
        h = attention(W, q + ".attn2", ln(W, q + ".norm2", h, c), ctx, c, cc, heads, ip) + h
        f = linear(W, q + ".ff.net.0.proj", ln(W, q + ".norm3", h, c), c, 8 * c)
        val, gate = f.chunk(2, dim=-1)
        h = linear(W, q + ".ff.net.2", val * F.gelu(gate), 4 * c, c) + h
    h = linear(W, p + ".proj_out", h, c, c)
    return h.reshape(bf, hh, ww, c).permute(0, 3, 1, 2) + x


def resampler(W, p, feats, r):
    """ImageDream's image_embed (IP-Adapter's perceiver Resampler)."""
    dim, heads, dh = r["dim"], r["heads"], r["dim_head"]
    lat = W.get(p + ".latents", [1, r["num_queries"], dim], "latent").repeat(feats.shape[0], 1, 1)
    x = linear(W, p + ".proj_in", feats, r["embedding_dim"], dim)
    inner = heads * dh
    split = lambda t: t.reshape(t.shape[0], t.shape[1], heads, dh).transpose(1, 2)
    for i in range(r["depth"]):
        a = f"{p}.layers.{i}.0"
        xn, ln_ = ln(W, a + ".norm1", x, dim), ln(W, a + ".norm2", lat, dim)
        q = split(linear(W, a + ".to_q", ln_, dim, inner, bias=False))
        k, v = linear(W, a + ".to_kv", torch.cat([xn, ln_], dim=1), dim, 2 * inner, bias=False).chunk(2, dim=-1)
        k, v = split(k), split(v)
        # the original scales q and k by dh^-1/4 each
        sc = 1 / math.sqrt(math.sqrt(dh))
        w = torch.softmax((q * sc) @ (k * sc).transpose(-2, -1), dim=-1)
        o = (w @ v).transpose(1, 2).reshape(lat.shape[0], lat.shape[1], inner)
        lat = linear(W, a + ".to_out", o, inner, dim, bias=False) + lat
        f = f"{p}.layers.{i}.1"
        hmid = linear(W, f + ".1", ln(W, f + ".0", lat, dim), dim, r["ff_mult"] * dim, bias=False)
        lat = linear(W, f + ".3", F.gelu(hmid), r["ff_mult"] * dim, dim, bias=False) + lat
    out = linear(W, p + ".proj_out", lat, dim, r["output_dim"])
    return ln(W, p + ".norm_out", out, r["output_dim"])


def unet(W, cfg, x, t, ctx, cam, views, pose=None):
    mc = cfg["model_channels"]
    ted = 4 * mc
    g = cfg.get("norm_groups", 32)
    pre = "model.diffusion_model."
    emb = linear(W, pre + "time_embed.2", F.silu(linear(W, pre + "time_embed.0", timestep_embedding(t, mc), mc, ted)), ted, ted)
    if cfg.get("camera_dim"):
        emb = emb + linear(W, pre + "camera_embed.2", F.silu(linear(W, pre + "camera_embed.0", cam, cfg["camera_dim"], ted)), ted, ted)
    feats = {}
    hs = []
    h = conv(W, pre + "input_blocks.0.0", x, cfg["in_channels"], mc, 3)
    hs.append(h)
    chans = [mc]
    ch, ds, idx = mc, 1, 1
    nl = len(cfg["channel_mult"])
    for level, mult in enumerate(cfg["channel_mult"]):
        for _ in range(cfg["num_res_blocks"]):
            p = f"{pre}input_blocks.{idx}"
            h = resblock(W, p + ".0", h, emb, ch, mult * mc, ted, g)
            ch = mult * mc
            if ds in cfg["attention_resolutions"]:
                h = spatial_transformer(W, p + ".1", h, ctx, ch, cfg, views, pose)
            hs.append(h)
            chans.append(ch)
            idx += 1
        if level != nl - 1:
            h = conv(W, f"{pre}input_blocks.{idx}.0.op", h, ch, ch, 3, stride=2, pad=1)
            hs.append(h)
            chans.append(ch)
            idx += 1
            ds *= 2
    for i, f in enumerate(hs):
        feats[f"skip.{i}"] = f
    p = pre + "middle_block"
    h = resblock(W, p + ".0", h, emb, ch, ch, ted, g)
    h = spatial_transformer(W, p + ".1", h, ctx, ch, cfg, views, pose)
    h = resblock(W, p + ".2", h, emb, ch, ch, ted, g)
    feats["middle"] = h
    idx = 0
    for level, mult in list(enumerate(cfg["channel_mult"]))[::-1]:
        for i in range(cfg["num_res_blocks"] + 1):
            ich = chans.pop()
            p = f"{pre}output_blocks.{idx}"
            h = torch.cat([h, hs.pop()], dim=1)
            h = resblock(W, p + ".0", h, emb, ch + ich, mc * mult, ted, g)
            ch = mc * mult
            n = 1
            if ds in cfg["attention_resolutions"]:
                h = spatial_transformer(W, p + ".1", h, ctx, ch, cfg, views, pose)
                n = 2
            if level and i == cfg["num_res_blocks"]:
                h = conv(W, f"{p}.{n}.conv", F.interpolate(h, scale_factor=2, mode="nearest"), ch, ch, 3)
                ds //= 2
            feats[f"output.{idx}"] = h
            idx += 1
    h = F.silu(gn(W, pre + "out.0", h, ch, 1e-5, g))
    out = conv(W, pre + "out.2", h, mc, cfg["out_channels"], 3)
    return out, feats


def unet_fixture(out):
    cfg = TINY
    views, b, hw = 2, 1, 8
    g = torch.Generator().manual_seed(2)
    x = torch.randn(b * views, cfg["in_channels"], hw, hw, generator=g).float()
    t = torch.tensor([150.0, 999.0])
    ctx = torch.randn(b * views, 5, cfg["context_dim"], generator=g).float()
    cam = torch.randn(b * views, cfg["camera_dim"], generator=g).float()
    # float16 storage keeps the fixture small and exercises the f16 → f32 conversion at load.
    W = Weights(3, torch.float16)
    y, feats = unet(W, cfg, x.to(DT), t, ctx.to(DT), cam.to(DT), views)
    tensors = dict(W.w)
    tensors.update({"input/x": x, "input/t": t, "input/context": ctx, "input/camera": cam, "output/out": y.float()})
    for k, v in feats.items():
        tensors["output/" + k] = v.float()
    # One metadata entry: safetensors writes several in a hash order that changes between runs.
    meta = {"config": json.dumps({"unet": cfg, "num_views": views, "weights": len(W.w)})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "models_unet.safetensors"), metadata=meta)


# must equal `UNetConfig::imagedream_tiny()` apart from the weight (0.7 here, to see it act)
TINY_IMAGEDREAM = dict(
    TINY,
    image_prompt=dict(
        num_tokens=4,
        weight=0.7,
        resampler=dict(dim=24, depth=2, dim_head=8, heads=3, num_queries=4, embedding_dim=20, output_dim=24, ff_mult=2),
    ),
)

# ImageDream on SD-2.1 (sd_v2_base_ipmv.yaml)
PAPER_IMAGEDREAM = dict(
    in_channels=4,
    out_channels=4,
    model_channels=320,
    channel_mult=[1, 2, 4, 4],
    num_res_blocks=2,
    attention_resolutions=[1, 2, 4],
    num_head_channels=64,
    context_dim=1024,
    camera_dim=16,
    transformer_depth=1,
    image_prompt=dict(
        num_tokens=16,
        weight=1.0,
        resampler=dict(dim=1024, depth=4, dim_head=64, heads=12, num_queries=16, embedding_dim=1280, output_dim=1024, ff_mult=4),
    ),
)


def imagedream_unet(W, cfg, x, t, ctx, cam, views, feats, ref):
    """ImageDream's forward: the reference latent replaces the last frame of every object, and the
    Resampler's image tokens are appended to the text context."""
    x = x.clone()
    x[views - 1 :: views] = ref
    tokens = resampler(W, "model.diffusion_model.image_embed", feats, cfg["image_prompt"]["resampler"])
    return unet(W, cfg, x, t, torch.cat([ctx, tokens], dim=1), cam, views)


def imagedream_fixture(out):
    cfg = TINY_IMAGEDREAM
    views, hw, lt, lf = 5, 8, 5, 7  # 4 views + the reference view
    g = torch.Generator().manual_seed(8)
    x = torch.randn(views, cfg["in_channels"], hw, hw, generator=g).float()
    ref = torch.randn(1, cfg["in_channels"], hw, hw, generator=g).float()
    t = torch.full((views,), 500.0)
    ctx = torch.randn(views, lt, cfg["context_dim"], generator=g).float()
    cam = torch.randn(views, cfg["camera_dim"], generator=g).float()
    cam[views - 1] = 0.0  # the reference view has a zero camera
    feats = torch.randn(views, lf, cfg["image_prompt"]["resampler"]["embedding_dim"], generator=g).float()
    W = Weights(9, torch.float16)
    y, f = imagedream_unet(W, cfg, x.to(DT), t, ctx.to(DT), cam.to(DT), views, feats.to(DT), ref.to(DT))
    tokens = resampler(W, "model.diffusion_model.image_embed", feats.to(DT), cfg["image_prompt"]["resampler"])
    tensors = dict(W.w)
    tensors.update(
        {
            # the 4 noisy views (the 5th frame's x is replaced by the reference)
            "input/views": x[: views - 1].unsqueeze(0).contiguous(),
            "input/reference": ref,
            "input/cameras": cam[: views - 1].unsqueeze(0).contiguous(),
            "input/t": t,
            "input/context": ctx,
            "input/features": feats,
            "output/image_tokens": tokens.float(),
            "output/out": y.float(),
            "output/middle": f["middle"].float(),
            "output/output.5": f["output.5"].float(),
        }
    )
    # Paper-size key list: the same functional model on the meta device.
    M = MetaWeights()
    m = lambda *s: torch.empty(*s, dtype=DT, device="meta")
    imagedream_unet(
        M, PAPER_IMAGEDREAM, m(5, 4, 32, 32), m(5), m(5, 77, 1024), m(5, 16), 5, m(5, 257, 1280), m(1, 4, 32, 32)
    )
    meta = {"config": json.dumps({"unet": cfg, "num_views": views, "paper_keys": M.w})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "models_imagedream.safetensors"), metadata=meta)


# must equal `UNetConfig::idarb_tiny()`
TINY_IDARB = dict(TINY, in_channels=8, camera_dim=None, domains=dict(num_domains=3, pose_dim=4))
PAPER_IDARB = dict(
    {k: v for k, v in PAPER_IMAGEDREAM.items() if k != "image_prompt"},
    in_channels=8,
    camera_dim=None,
    domains=dict(num_domains=3, pose_dim=4),
)


def idarb_fixture(out):
    cfg = TINY_IDARB
    b, m, nt, hw = 1, 2, 3, 8
    n = b * m * nt
    g = torch.Generator().manual_seed(10)
    x = torch.randn(n, cfg["in_channels"], hw, hw, generator=g).float()
    t = torch.full((n,), 700.0)
    # one context per domain (the domain prompts), repeated for every view: order (b, m, t)
    dom_ctx = torch.randn(nt, 5, cfg["context_dim"], generator=g)
    ctx = dom_ctx.repeat(b * m, 1, 1).float()
    pose = ((2 * torch.rand(b, m, 4, generator=g) - 1) * math.pi).float()
    W = Weights(12, torch.float16)
    y, f = unet(W, cfg, x.to(DT), t, ctx.to(DT), None, m, pose.to(DT))
    tensors = dict(W.w)
    tensors.update(
        {
            "input/x": x,
            "input/t": t,
            "input/context": ctx,
            "input/pose": pose,
            "output/out": y.float(),
            "output/middle": f["middle"].float(),
            "output/output.5": f["output.5"].float(),
        }
    )
    M = MetaWeights()
    mt = lambda *s: torch.empty(*s, dtype=DT, device="meta")
    unet(M, PAPER_IDARB, mt(6, 8, 32, 32), mt(6), mt(6, 77, 1024), None, 2, mt(1, 2, 4))
    meta = {"config": json.dumps({"unet": cfg, "num_views": m, "paper_keys": M.w})}
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "models_idarb.safetensors"), metadata=meta)


def grad_fixture(out):
    # The Rust test builds the blocks with ldm's 32 groups (ResBlock / SpatialTransformer defaults).
    cfg = dict(TINY, norm_groups=32)
    views, c, cout, hw, ted = 2, 32, 64, 4, 128
    g = torch.Generator().manual_seed(4)
    W = Weights(5)
    x = torch.randn(views, c, hw, hw, generator=g).to(DT).requires_grad_(True)
    emb = torch.randn(views, ted, generator=g).to(DT)
    ctx = torch.randn(views, 3, cfg["context_dim"], generator=g).to(DT)
    zc_w = (0.1 * torch.randn(cout, cout, 1, 1, generator=g)).to(DT).requires_grad_(True)
    zc_b = (0.1 * torch.randn(cout, generator=g)).to(DT).requires_grad_(True)
    h = resblock(W, "res", x, emb, c, cout, ted)
    h = F.conv2d(h, zc_w, zc_b)
    y = spatial_transformer(W, "st", h, ctx, cout, cfg, views)
    up = torch.randn(y.shape, generator=g).to(DT)
    (y * up).sum().backward()
    tensors = dict(W.w)
    tensors.update(
        {
            "input/x": x.detach().float(),
            "input/emb": emb.float(),
            "input/context": ctx.float(),
            "input/up": up.float(),
            "zc.weight": zc_w.detach().float(),
            "zc.bias": zc_b.detach().float(),
            "output/y": y.detach().float(),
            "grad/x": x.grad.float(),
            "grad/zc.weight": zc_w.grad.float(),
            "grad/zc.bias": zc_b.grad.float(),
        }
    )
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "models_grad.safetensors"))


def vae_resblock(W, p, x, cin, cout, groups=32):
    h = conv(W, p + ".conv1", F.silu(gn(W, p + ".norm1", x, cin, 1e-6, groups)), cin, cout, 3)
    h = conv(W, p + ".conv2", F.silu(gn(W, p + ".norm2", h, cout, 1e-6, groups)), cout, cout, 3)
    skip = x if cin == cout else conv(W, p + ".nin_shortcut", x, cin, cout, 1)
    return skip + h


def vae_attn(W, p, x, c, groups=32):
    h = gn(W, p + ".norm", x, c, 1e-6, groups)
    b, _, hh, ww = x.shape
    q, k, v = (conv(W, f"{p}.{n}", h, c, c, 1).reshape(b, c, hh * ww) for n in "qkv")
    w = torch.softmax(q.transpose(1, 2) @ k * c**-0.5, dim=-1)  # [b, hw(q), hw(k)]
    o = (w @ v.transpose(1, 2)).transpose(1, 2).reshape(b, c, hh, ww)
    return x + conv(W, p + ".proj_out", o, c, c, 1)


def vae_decoder(W, cfg, z):
    pre = "first_stage_model."
    g = cfg.get("norm_groups", 32)
    d = pre + "decoder."
    z = conv(W, pre + "post_quant_conv", z / 0.18215, cfg["z_channels"], cfg["z_channels"], 1)
    ci = cfg["ch"] * cfg["ch_mult"][-1]
    h = conv(W, d + "conv_in", z, cfg["z_channels"], ci, 3)
    h = vae_resblock(W, d + "mid.block_1", h, ci, ci, g)
    h = vae_attn(W, d + "mid.attn_1", h, ci, g)
    h = vae_resblock(W, d + "mid.block_2", h, ci, ci, g)
    for level in reversed(range(len(cfg["ch_mult"]))):
        co = cfg["ch"] * cfg["ch_mult"][level]
        for i in range(cfg["num_res_blocks"] + 1):
            h = vae_resblock(W, f"{d}up.{level}.block.{i}", h, ci, co, g)
            ci = co
        if level != 0:
            h = conv(W, f"{d}up.{level}.upsample.conv", F.interpolate(h, scale_factor=2, mode="nearest"), ci, ci, 3)
    return conv(W, d + "conv_out", F.silu(gn(W, d + "norm_out", h, ci, 1e-6, g)), ci, cfg["out_ch"], 3)


def vae_fixture(out):
    # must equal `VaeConfig::tiny()`
    cfg = dict(ch=32, ch_mult=[1, 2], num_res_blocks=1, z_channels=4, out_ch=3, norm_groups=8)
    g = torch.Generator().manual_seed(6)
    z = (0.18215 * torch.randn(2, 4, 4, 4, generator=g)).float()
    W = Weights(7, torch.float16)
    y = vae_decoder(W, cfg, z.to(DT))
    tensors = dict(W.w)
    tensors.update({"input/z": z, "output/image": y.float()})
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(out, "models_vae.safetensors"))


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    checkpoints(a.out)
    unet_fixture(a.out)
    grad_fixture(a.out)
    vae_fixture(a.out)
    imagedream_fixture(a.out)
    idarb_fixture(a.out)


if __name__ == "__main__":
    main()
