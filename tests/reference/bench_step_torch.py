#!/usr/bin/env python3
"""PyTorch twins of `lgaa bench step` (float32, `RAYON_NUM_THREADS` or 2 threads). Prints one JSON
line per case with the keys of the Rust case:

- `prior_<config>_fwd_bwd`: the functional tiny MVDream UNet of models_reference.py at the step's
  shapes (4 views, latent = resolution / VAE factor, 77 context tokens), forward under no_grad and
  forward + backward to the input with frozen weights.

- `lgaa_step_<config>`: the whole tiny LGAA training step, at the shapes and settings of
  `lgaa_step_tiny` (crates/models/src/lgaa.rs, crates/train/src/lgaa_task.rs, configs/tiny.toml
  with `model.appearance_kind = "mvdream"`, which scripts/bench-vs-torch and scripts/gpu-bench set):
  1. the frozen tiny SD VAE encoder (lgaa_reference.encoder) on the 4 input views at 32² under
     no_grad, latents 0.18215·mean [4, 4, 16, 16], noised to a random t with the SD scaled-linear ᾱ;
  2. the two frozen priors (geometry and appearance, the same functional UNet with separate weights)
     under no_grad, zero text context [4, 77, 24], the 16-float cameras, returning their features
     (encoder skips, middle output, every output-block output, the time+camera embedding);
  3. each prior's decoder re-run through the LGAA Wrapper with the frozen weights:
     `Y' = F(X_in, X_res + ZC(X_res), C) + ZC(Y)` with zero-initialised 1×1 zero convs (`zc_skip`,
     `zc_out`; the middle block only `zc_out`), and after every aligned block (middle, then each
     output block) the Switcher `Y'_g = Y_g + ZC(Y_a)`, `Y'_a = Y_a + ZC(Y_g)` (zero-initialised);
     at initialisation the wrapped stream must equal the prior's own outputs (checked once);
  4. per branch the Gaussian decoder: trainable 1×1 `proj` (32 → 4), 3×3 `conv_in` (4 → 64), the
     frozen VAE decoder trunk (mid block with attention, up levels, norm_out, SiLU) and a trainable
     3×3 head (13 geometry channels, 5 material channels), PyTorch default init as in Rust; the
     splat activations of `Splats::from_raw` (0.5·tanh positions, normalised quaternions, the smooth
     scale clamp 1e-4 + (0.05 − 1e-4)·sigmoid(s − 2), sigmoid opacity/colour/albedo/metallic/
     roughness); 4·32² = 4096 splats;
  5. a 2DGS render of the 8 views (4 input + 4 supervision orbit cameras as the synthetic dataset
     places them: FoV 0.6911, radius 1.8, 32²) with 8 feature channels (colour, albedo, metallic,
     roughness) and a random background, by the rules of gs2d_reference.render_view (docs/facts.md §6),
     vectorised (see below);
  6. the tiny config's losses: RGB and albedo (albedo + (1 − α)·bg) `1·MSE + 2·kornia SSIM loss`,
     `1·BCE(clamp(α, 1e-6, 1 − 1e-6))`, `1·MSE` metallic and roughness, `2e4·mean(distortion)`
     (epoch 0 < distortion_epochs) and `0.05·normal consistency` of the expected depth (the
     regularisers of crates/render/src/regularisers.rs); LPIPS weight 0;
  7. backward and one `torch.optim.AdamW` step (lr 1e-3, betas (0.9, 0.999), eps 1e-8, weight decay
     0.01: the bench's `AdamWConfig::default()` and `optim.lr`; no clipping, as the bench).
  `trainable` is the number of trainable parameters (it must equal the Rust case's);
  `peak_bytes` is the peak resident set size above the level before the step: /proc/self/status
  VmHWM after resetting it with /proc/self/clear_refs (`5`) at the step's start, with glibc's mmap
  threshold fixed at 64 KiB (the script re-executes itself with MALLOC_MMAP_THRESHOLD_) so that freed
  tensors go back to the OS; so it counts every allocation of the process (autograd graph, kernels'
  scratch), not only tensors as the Rust allocator counter does. `peak_rss_bytes` is the process's
  lifetime ru_maxrss.

The renderer here against the tiled Rust rasterizer (crates/render/src/raster): the same (pixel,
splat) candidates — per 16×16 tile, the splats whose getRect rectangle covers the tile, in centre-depth
order — but every candidate pair is evaluated as a dense [tile pixels, tile splats] array (no hit-box
row spans, no per-pixel early exit: pixels past the T < 1e-4 stop are computed and masked), the
front-to-back transmittance is an exclusive cumulative sum of log(1 − α), and each tile is run under
torch.utils.checkpoint (its pair arrays are recomputed in backward rather than stored; the Rust
reverse pass also re-walks the pairs, from the back). Arithmetic is float32 (Rust: f64 inside the
rasterizer). `pairs` counts the evaluated pairs, `pairs_to_stop` those before each pixel's stop (what a
sequential rasterizer with early exit evaluates, still without hit boxes). The median depth is not
computed (no loss uses it; Rust computes it). The data are random tensors made once (Rust: a sample
of the synthetic dataset from the prefetching loader, whose 2 worker threads share the cores), and
the frozen weights are models_reference / lgaa_reference random weights (Rust: its own random init),
so the splat layout, hence the renderer's work, differs somewhat.

Batches (`--batch B`, the Rust side's `data.batch_size`): B objects of 4 input views through the
priors, the wrapped streams and the decoders as one batch, each object with its own timestep and
noise; each object rendered from its own 8 cameras; every loss a mean over the B·8 views.

Configs (`--config tiny|paper`): `paper` is configs/paper.toml as `lgaa bench step` runs it with
the text and image encoders off: the SD-2.1-shaped MVDream geometry prior (320 channels, 1024-wide
context, latent resolution / 8), the IDArb appearance prior (8 input channels `cat(x_t, z_0)`, its 3
domains batched per view with one zero context token each, no camera embedding, CaPE cross-view
attention over random poses), the Switcher and the appearance decoder over the domains stacked into
channels, the SD VAE decoder trunk, LPIPS-VGG (weight 5; the lpips package's VGG at random with its
pretrained linear layers) and recompute (each wrapped block, each decoder trunk and LPIPS under
torch.utils.checkpoint, as in Rust), the priors' weights held in bf16 and widened to float32 at
each use (model.prior_dtype = "bf16"; compute in float32 as in Rust). The renderer is the per-tile loop described above, whose Python overhead grows with the
tile count (16·16 tiles × 8 views per object at 256²).

Devices (`--device cpu|cuda`): tensors are made on the default device (`torch.set_default_device`;
random values drawn on the CPU, so the same on every device); each timed run ends with
`torch.cuda.synchronize()`; float32 without TF32 (`allow_tf32` off for matmul and cuDNN), as the
wgpu kernels compute. `peak_bytes` on cuda is `torch.cuda.max_memory_allocated` above the level
before the step (`peak_kind` `cuda_allocated`).

Usage: bench_step_torch.py [--runs N] [--resolution 32] [--only prior|step] [--batch 1]
                           [--config tiny|paper] [--device cpu|cuda]
"""

import argparse
import json
import math
import os
import resource
import sys
import time

if os.environ.get("MALLOC_MMAP_THRESHOLD_") is None:
    # Before torch allocates anything: fixed mmap threshold, so RSS follows the live tensors.
    os.environ["MALLOC_MMAP_THRESHOLD_"] = "65536"
    os.execv(sys.executable, [sys.executable] + sys.argv)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch.utils.checkpoint import checkpoint  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_device  # noqa: E402
import gs2d_reference as gs  # noqa: E402
import lgaa_reference as lr  # noqa: E402
import models_reference as mr  # noqa: E402

torch.set_num_threads(int(os.environ.get("RAYON_NUM_THREADS", "2")))
# Denormals (exp(−ρ/2) of far pixels) would make the renderer's arrays many times slower.
torch.set_flush_denormal(True)
mr.DT = torch.float32
lr.DT = torch.float32
F32 = torch.float32

# configs/tiny.toml and LgaaConfig::tiny()
VAE = lr.VAE_TINY  # ch 32, ch_mult [1, 2], 1 res block, z 4: factor 2
VAE_FACTOR = 2 ** (len(VAE["ch_mult"]) - 1)
LOSS = dict(mse=1.0, ssim=2.0, bce_alpha=1.0, mse_mr=1.0, distortion=2e4, normal_consistency=0.05)
LR = 1e-3
FOV = 0.6911
SCALE_MIN, SCALE_MAX, SCALE_LOGIT_OFFSET = 1e-4, 0.05, 2.0


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def timed(f, runs):
    f()
    ts = []
    for _ in range(max(1, runs)):
        bench_device.sync()
        t0 = time.perf_counter()
        f()
        bench_device.sync()
        ts.append((time.perf_counter() - t0) * 1e3)
    return median(ts)


def on_device(t):
    """A tensor drawn on the CPU, moved to the default device."""
    return t.to(torch.get_default_device())


# --------------------------------------------------------------------------------------------
# Memory: peak RSS above the level at the start.


def rss_bytes(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return None


def reset_peak_rss():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# --------------------------------------------------------------------------------------------
# The prior: features and decoder blocks of the functional UNet.


def unet_emb(W, cfg, t, cam):
    """The time + camera embedding every ResBlock gets (models_reference.unet's first lines)."""
    mc = cfg["model_channels"]
    ted = 4 * mc
    pre = "model.diffusion_model."
    emb = mr.linear(W, pre + "time_embed.2", F.silu(mr.linear(W, pre + "time_embed.0", mr.timestep_embedding(t, mc), mc, ted)), ted, ted)
    if not cfg.get("camera_dim"):
        return emb
    return emb + mr.linear(W, pre + "camera_embed.2", F.silu(mr.linear(W, pre + "camera_embed.0", cam, cfg["camera_dim"], ted)), ted, ted)


def decoder_plan(cfg):
    """The output blocks of models_reference.unet as data: (index, in, out, skip, attention, upsample)."""
    mc, nrb, attn = cfg["model_channels"], cfg["num_res_blocks"], cfg["attention_resolutions"]
    chans, ch, ds = [mc], mc, 1
    for level, mult in enumerate(cfg["channel_mult"]):
        for _ in range(nrb):
            ch = mult * mc
            chans.append(ch)
        if level != len(cfg["channel_mult"]) - 1:
            chans.append(ch)
            ds *= 2
    plan, idx = [], 0
    for level, mult in list(enumerate(cfg["channel_mult"]))[::-1]:
        for i in range(nrb + 1):
            ich = chans.pop()
            up = bool(level) and i == nrb
            plan.append(dict(idx=idx, cin=ch + ich, cout=mc * mult, skip=ich, attn=ds in attn, up=up))
            ch = mc * mult
            if up:
                ds //= 2
            idx += 1
    return plan, ch


def middle_block(W, cfg, h, emb, ctx, views, pose=None):
    ted, ch = 4 * cfg["model_channels"], h.shape[1]
    p = "model.diffusion_model.middle_block"
    h = mr.resblock(W, p + ".0", h, emb, ch, ch, ted, cfg.get("norm_groups", 32))
    h = mr.spatial_transformer(W, p + ".1", h, ctx, ch, cfg, views, pose)
    return mr.resblock(W, p + ".2", h, emb, ch, ch, ted, cfg.get("norm_groups", 32))


def output_block(W, cfg, b, h, emb, ctx, views, pose=None):
    """Output block b (of decoder_plan) on its concatenated input."""
    ted = 4 * cfg["model_channels"]
    p = f"model.diffusion_model.output_blocks.{b['idx']}"
    h = mr.resblock(W, p + ".0", h, emb, b["cin"], b["cout"], ted, cfg.get("norm_groups", 32))
    n = 1
    if b["attn"]:
        h = mr.spatial_transformer(W, p + ".1", h, ctx, b["cout"], cfg, views, pose)
        n = 2
    if b["up"]:
        h = mr.conv(W, f"{p}.{n}.conv", F.interpolate(h, scale_factor=2, mode="nearest"), b["cout"], b["cout"], 3)
    return h


def prior_features(W, cfg, x, t, ctx, cam, views, pose=None):
    """The frozen prior under no_grad: (skips, middle, outputs, emb) as Rust's UNetOutput."""
    with torch.no_grad():
        _, feats = mr.unet(W, cfg, x, t, ctx, cam, views, pose)
        emb = unet_emb(W, cfg, t, cam)
    ns = sum(1 for k in feats if k.startswith("skip."))
    no = sum(1 for k in feats if k.startswith("output."))
    return dict(skips=[feats[f"skip.{i}"] for i in range(ns)], middle=feats["middle"],
                outputs=[feats[f"output.{i}"] for i in range(no)], emb=emb)


# --------------------------------------------------------------------------------------------
# Trainable layers.


class Trainable:
    def __init__(self, seed):
        self.g = torch.Generator().manual_seed(seed)
        self.params = {}

    def conv(self, name, cin, cout, k, zero=False):
        """weight [cout, cin, k, k] and bias; zeros, or PyTorch's default (±1/√fan_in) as Rust."""
        if zero:
            w, b = torch.zeros(cout, cin, k, k), torch.zeros(cout)
        else:
            bound = 1.0 / math.sqrt(cin * k * k)
            with torch.device("cpu"):
                w = on_device((torch.rand(cout, cin, k, k, generator=self.g) * 2 - 1) * bound)
                b = on_device((torch.rand(cout, generator=self.g) * 2 - 1) * bound)
        self.params[name + ".weight"] = w.requires_grad_(True)
        self.params[name + ".bias"] = b.requires_grad_(True)
        return name

    def apply(self, name, x, pad=None):
        w = self.params[name + ".weight"]
        return F.conv2d(x, w, self.params[name + ".bias"], padding=w.shape[-1] // 2 if pad is None else pad)

    def count(self):
        return sum(p.numel() for p in self.params.values())


def vae_trunk(W, cfg, h):
    """VaeDecoder::trunk: mid block, up levels, norm_out, SiLU (no conv_in / conv_out)."""
    d = "first_stage_model.decoder."
    g = cfg.get("norm_groups", 32)
    ci = cfg["ch"] * cfg["ch_mult"][-1]
    h = mr.vae_resblock(W, d + "mid.block_1", h, ci, ci, g)
    h = mr.vae_attn(W, d + "mid.attn_1", h, ci, g)
    h = mr.vae_resblock(W, d + "mid.block_2", h, ci, ci, g)
    for level in reversed(range(len(cfg["ch_mult"]))):
        co = cfg["ch"] * cfg["ch_mult"][level]
        for i in range(cfg["num_res_blocks"] + 1):
            h = mr.vae_resblock(W, f"{d}up.{level}.block.{i}", h, ci, co, g)
            ci = co
        if level != 0:
            h = mr.conv(W, f"{d}up.{level}.upsample.conv", F.interpolate(h, scale_factor=2, mode="nearest"), ci, ci, 3)
    return F.silu(mr.gn(W, d + "norm_out", h, ci, 1e-6, g))


class Lgaa:
    """The trainable adapter around two frozen priors and the frozen VAE (LgaaModel): the geometry
    prior `cfg`, the appearance prior `acfg` (IDArb: `domains`, its T domain images of a view
    stacked into channels for the Switcher and the appearance decoder)."""

    def __init__(self, cfg, acfg, seed=0, recompute=False):
        self.cfg, self.acfg, self.recompute = cfg, acfg, recompute
        self.nt = acfg["domains"]["num_domains"] if acfg.get("domains") else 1
        self.plan, self.last = decoder_plan(cfg)
        self.T = Trainable(seed)
        mid = cfg["model_channels"] * cfg["channel_mult"][-1]
        self.widths = [mid] + [b["cout"] for b in self.plan]
        for br in ("wrapper_geometry", "wrapper_appearance"):
            self.T.conv(f"{br}.middle_block.zc_out", mid, mid, 1, zero=True)
            for b in self.plan:
                self.T.conv(f"{br}.output_blocks.{b['idx']}.zc_skip", b["skip"], b["skip"], 1, zero=True)
                self.T.conv(f"{br}.output_blocks.{b['idx']}.zc_out", b["cout"], b["cout"], 1, zero=True)
        for k, c in enumerate(self.widths):
            self.T.conv(f"switcher.{k}.to_geometry", self.nt * c, c, 1, zero=True)
            self.T.conv(f"switcher.{k}.to_appearance", c, self.nt * c, 1, zero=True)
        z, cin, cout = VAE["z_channels"], VAE["ch"] * VAE["ch_mult"][-1], VAE["ch"] * VAE["ch_mult"][0]
        for br, inp, out in (("decoder_geometry", self.last, 13), ("decoder_appearance", self.nt * self.last, 5)):
            self.T.conv(f"{br}.proj", inp, z, 1)
            self.T.conv(f"{br}.conv_in", z, cin, 3)
            self.T.conv(f"{br}.head", cout, out, 3)

    def wrapped_step(self, br, W, cfg, k, x_in, prior, ctx, views, pose=None):
        T = self.T
        if k == 0:
            f = middle_block(W, cfg, x_in, prior["emb"], ctx, views, pose)
            return f + T.apply(f"{br}.middle_block.zc_out", prior["middle"])
        b = self.plan[k - 1]
        skip = prior["skips"][len(prior["skips"]) - 1 - (k - 1)]
        h = torch.cat([x_in, skip + T.apply(f"{br}.output_blocks.{b['idx']}.zc_skip", skip)], 1)
        f = output_block(W, cfg, b, h, prior["emb"], ctx, views, pose)
        return f + T.apply(f"{br}.output_blocks.{b['idx']}.zc_out", prior["outputs"][k - 1])

    def step(self, *args):
        """A wrapped block, under gradient checkpointing with `recompute` (as Rust's Wrapper)."""
        if self.recompute:
            return checkpoint(self.wrapped_step, *args, use_reentrant=False)
        return self.wrapped_step(*args)

    def stack(self, x):
        """[B·V·T, C, h, w] → [B·V, T·C, h, w] (domains into channels, a free reshape)."""
        n, c, h, w = x.shape
        return x.reshape(n // self.nt, self.nt * c, h, w)

    def streams(self, Wg, Wa, pg, pa, ctx, actx, views, pose=None):
        hg, ha = pg["skips"][-1], pa["skips"][-1]
        for k in range(len(self.widths)):
            hg = self.step("wrapper_geometry", Wg, self.cfg, k, hg, pg, ctx, views)
            ha = self.step("wrapper_appearance", Wa, self.acfg, k, ha, pa, actx, views, pose)
            sa = self.stack(ha)
            hg, ha = (hg + self.T.apply(f"switcher.{k}.to_geometry", sa),
                      (sa + self.T.apply(f"switcher.{k}.to_appearance", hg)).reshape(ha.shape))
        return hg, self.stack(ha)

    def decode(self, br, Wv, x):
        T = self.T
        h = T.apply(f"{br}.conv_in", T.apply(f"{br}.proj", x))
        if self.recompute:
            h = checkpoint(vae_trunk, Wv, VAE, h, use_reentrant=False)
        else:
            h = vae_trunk(Wv, VAE, h)
        return T.apply(f"{br}.head", h)


def to_splats(x):
    """[V, C, H, W] → [V·H·W, C] (splat n = (v·H + y)·W + x)."""
    v, c, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(v * h * w, c)


def activations(g, m):
    q = g[:, 3:7]
    q = q / (q * q).sum(1, keepdim=True).add(1e-12).sqrt()
    return dict(
        positions=0.5 * torch.tanh(g[:, 0:3]), quaternions=q,
        scales=SCALE_MIN + (SCALE_MAX - SCALE_MIN) * torch.sigmoid(g[:, 7:9] - SCALE_LOGIT_OFFSET),
        opacity=torch.sigmoid(g[:, 9:10]), color=torch.sigmoid(g[:, 10:13]),
        albedo=torch.sigmoid(m[:, 0:3]), metallic=torch.sigmoid(m[:, 3:4]), roughness=torch.sigmoid(m[:, 4:5]))


# --------------------------------------------------------------------------------------------
# 2DGS render, vectorised per tile (rules of gs2d_reference.render_view).


def project(pos, quat, scale, opac, r_cw, t_cw, intr, W, H):
    """Per-splat part of gs2d_reference.render_view (float32): the rows Tu, Tv, Tw, the centre,
    camera-facing normals, the tile rectangle and the culling mask."""
    fx, fy, cx, cy = [float(v) for v in intr]
    rot = gs.quat_to_rot(quat / quat.norm(dim=1, keepdim=True))
    t_u, t_v, n_w = rot[:, :, 0] * scale[:, 0:1], rot[:, :, 1] * scale[:, 1:2], rot[:, :, 2]
    pc = pos @ r_cw.T + t_cw
    a, b, n_c = t_u @ r_cw.T, t_v @ r_cw.T, n_w @ r_cw.T
    cos = -(pc * n_c).sum(1)
    flip = torch.where(cos > 0, 1.0, -1.0).detach()
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=F32)
    M = K @ torch.stack([a, b, pc], 2)
    Tu, Tv, Tw = M[:, 0], M[:, 1], M[:, 2]
    tvec = torch.tensor([9.0, 9.0, -1.0], dtype=F32)
    d = (tvec * Tw * Tw).sum(1)
    f = tvec / d[:, None]
    centre = torch.stack([(f * Tu * Tw).sum(1), (f * Tv * Tw).sum(1)], 1)
    ext = torch.stack([(f * Tu * Tu).sum(1), (f * Tv * Tv).sum(1)], 1)
    cd = centre.detach()
    half = (cd ** 2 - ext.detach()).clamp_min(1e-4).sqrt()
    radius = torch.maximum(half.max(1).values, torch.tensor(3 * 0.707106)).ceil()
    gx, gy = -(-W // gs.TILE), -(-H // gs.TILE)
    rect = [((cd[:, 0] - radius) / gs.TILE).trunc().clamp(0, gx), ((cd[:, 0] + radius + gs.TILE - 1) / gs.TILE).trunc().clamp(0, gx),
            ((cd[:, 1] - radius) / gs.TILE).trunc().clamp(0, gy), ((cd[:, 1] + radius + gs.TILE - 1) / gs.TILE).trunc().clamp(0, gy)]
    keep = (pc[:, 2] > gs.NEAR) & (cos != 0) & (d != 0) & (rect[1] > rect[0]) & (rect[3] > rect[2]) & (opac[:, 0] >= gs.ALPHA_MIN)
    return Tu, Tv, Tw, centre, flip[:, None] * n_c, flip[:, None] * n_w, pc[:, 2].detach(), rect, keep


def blend_tile(x, y, Tu, Tv, Tw, centre, opac, featx, bg, nb, stats):
    """One tile: pixels (x, y) [P], its splats in depth order [n]. Returns per pixel the features
    (background under the first nb channels) followed by Σ w·n_cam, Σ w·n_world, then alpha,
    expected depth and distortion: [P, C + 6 + 3]."""
    # p = k × l with k = x·Tw − Tu, l = y·Tw − Tv is x·(Tv × Tw) + y·(Tw × Tu) + Tu × Tv: one
    # [P, 3] × [3, n] product per component (the same value; float rounding differs).
    A, B, Cc = torch.linalg.cross(Tv, Tw, dim=1), torch.linalg.cross(Tw, Tu, dim=1), torch.linalg.cross(Tu, Tv, dim=1)
    xy1 = torch.stack([x, y, torch.ones_like(x)], 1)
    px, py, pz = (xy1 @ torch.stack([A[:, i], B[:, i], Cc[:, i]]) for i in range(3))
    # 2|c − pix|² = 2|c|² − 4 c·pix + 2|pix|², also as a product
    cx, cy = centre[:, 0], centre[:, 1]
    q = torch.stack([x, y, x * x + y * y, torch.ones_like(x)], 1)
    rho2d = q @ torch.stack([-4 * cx, -4 * cy, torch.full_like(cx, 2.0), 2 * (cx * cx + cy * cy)])
    pz_ok = pz != 0
    pz = torch.where(pz_ok, pz, 1.0)
    u, v = px / pz, py / pz
    rho3d = u * u + v * v
    low = ~(rho3d <= rho2d)
    rho = torch.where(low, rho2d, rho3d)
    depth = torch.where(low, Tw[:, 2].expand_as(rho), u * Tw[:, 0] + v * Tw[:, 1] + Tw[:, 2])
    raw = opac[:, 0] * torch.exp(-0.5 * rho)
    alpha = torch.where(raw > gs.ALPHA_MAX, torch.tensor(gs.ALPHA_MAX), raw)
    valid = pz_ok & (depth >= gs.NEAR) & (alpha >= gs.ALPHA_MIN)
    a = torch.where(valid, alpha, 0.0)
    log_om = torch.log1p(-a)
    T = torch.exp(torch.cumsum(log_om, 1) - log_om)  # exclusive: T before each splat
    stop = valid & (T * (1 - a) < gs.T_MIN)
    blend = valid & (torch.cumsum(stop.to(torch.int32), 1) == 0)
    if stats is not None:
        stats["pairs"] += rho.numel()
        if stop.shape[1] > 0:  # a tile no splat covers has no pairs
            stop_at = torch.where(stop.any(1), stop.float().argmax(1) + 1, stop.shape[1])
            stats["pairs_to_stop"] += int(stop_at.sum())
    w = torch.where(blend, a * T, 0.0)
    d_safe = torch.where(blend, depth, 1.0)
    m = 100.0 / (100.0 - 0.2) * (1.0 - 0.2 / d_safe)
    mw, m2w = m * w, m * m * w
    m1 = torch.cumsum(mw, 1) - mw
    m2 = torch.cumsum(m2w, 1) - m2w
    dist = (w * (m * m * (1 - T) + m2 - 2 * m * m1)).sum(1)
    t_final = torch.exp(torch.where(blend, log_om, 0.0).sum(1))
    acc = w @ featx  # [P, C + 6]
    alpha_out = 1 - t_final
    a_safe = torch.where(alpha_out > 0, alpha_out, 1.0)
    depth_out = torch.where(alpha_out > 0, (w * d_safe).sum(1) / a_safe, 0.0)
    acc = torch.cat([acc[:, :nb] + t_final[:, None] * bg, acc[:, nb:]], 1)
    return torch.cat([acc, alpha_out[:, None], depth_out[:, None], dist[:, None]], 1)


def render(sp, bg, cams, W, H, stats=None, recompute=True):
    """Every view: features [V, C, H, W], alpha, depth, normal_cam, normal_world, distortion."""
    feat = torch.cat([sp["color"], sp["albedo"], sp["metallic"], sp["roughness"]], 1)
    C, nb = feat.shape[1], bg.shape[0]
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    outs = []
    for r_cw, t_cw, intr in cams:
        Tu, Tv, Tw, centre, n_c, n_w, z, rect, keep = project(sp["positions"], sp["quaternions"], sp["scales"], sp["opacity"], r_cw, t_cw, intr, W, H)
        featx = torch.cat([feat, n_c, n_w], 1)
        order = torch.argsort(z, stable=True)
        order = order[keep[order]]
        tiles = []
        for ty in range(-(-H // gs.TILE)):
            for tx in range(-(-W // gs.TILE)):
                ids = order[(rect[0][order] <= tx) & (rect[1][order] > tx) & (rect[2][order] <= ty) & (rect[3][order] > ty)]
                y0, x0 = ty * gs.TILE, tx * gs.TILE
                py, px = ys[y0:y0 + gs.TILE, x0:x0 + gs.TILE], xs[y0:y0 + gs.TILE, x0:x0 + gs.TILE]
                x, y = px.reshape(-1).to(F32) + 0.5, py.reshape(-1).to(F32) + 0.5
                args = (x, y, Tu[ids], Tv[ids], Tw[ids], centre[ids], sp["opacity"][ids], featx[ids], bg, nb, None)
                if stats is not None:
                    with torch.no_grad():
                        blend_tile(*args[:-1], stats)
                if recompute:
                    o = checkpoint(blend_tile, *args, use_reentrant=False)
                else:
                    o = blend_tile(*args)
                tiles.append((py, px, o))
        rows = [torch.cat([o.reshape(py.shape[0], py.shape[1], -1) for (py, _, o) in tiles[r * (-(-W // gs.TILE)):(r + 1) * (-(-W // gs.TILE))]], 1)
                for r in range(-(-H // gs.TILE))]
        outs.append(torch.cat(rows, 0).permute(2, 0, 1))  # [C + 9, H, W]
    o = torch.stack(outs)
    return dict(features=o[:, :C], normal_cam=o[:, C:C + 3], normal_world=o[:, C + 3:C + 6],
                alpha=o[:, C + 6:C + 7], depth=o[:, C + 7:C + 8], distortion=o[:, C + 8:C + 9])


# --------------------------------------------------------------------------------------------
# Losses (crates/render/src/regularisers.rs, lgaa_task.rs).


def depth_to_normal(depth, cams):
    v, _, h, w = depth.shape
    out = []
    for vi, (_, _, intr) in enumerate(cams):
        fx, fy, cx, cy = [float(c) for c in intr]
        gy, gx = torch.meshgrid(torch.arange(h, dtype=F32), torch.arange(w, dtype=F32), indexing="ij")
        z = depth[vi, 0]
        p = torch.stack([z * (gx + 0.5 - cx) / fx, z * (gy + 0.5 - cy) / fy, z])
        du = p[:, 1:-1, 2:] - p[:, 1:-1, :-2]
        dv = p[:, 2:, 1:-1] - p[:, :-2, 1:-1]
        n = torch.linalg.cross(dv, du, dim=0)
        out.append(n / (n * n).sum(0, keepdim=True).clamp_min(1e-24).sqrt())
    return torch.stack(out)


def normal_consistency(normal_cam, depth, alpha, cams):
    v, _, h, w = normal_cam.shape
    n_s = depth_to_normal(depth, cams)
    a = alpha.detach()[:, :, 1:-1, 1:-1]
    dot = (normal_cam[:, :, 1:-1, 1:-1] * n_s * a).sum()
    return 1.0 - dot / (v * h * w)


def step_loss(model, Wg, Wa, Wv, data):
    import kornia

    cfg, acfg, views = model.cfg, model.acfg, 4
    b = len(data["t"])
    with torch.no_grad():
        lat = 0.18215 * lr.encoder(Wv, VAE, data["images"] * 2 - 1)[:, : VAE["z_channels"]]
        ab = torch.tensor(data["alpha_bar"], dtype=F32).repeat_interleave(views)[:, None, None, None]
        xt = ab.sqrt() * lat + (1 - ab).sqrt() * data["eps"]
    t = torch.tensor([float(x) for x in data["t"]], dtype=F32).repeat_interleave(views)
    pg = prior_features(Wg, cfg, xt, t, data["context"], data["cameras"], views)
    if model.nt > 1:
        # IDArb: cat(x_t, z_0) repeated per domain (object, view, domain), the domains' contexts
        # tiled, no camera embedding, the views' CaPE poses.
        nt = model.nt
        xa, ta = torch.cat([xt, lat], 1).repeat_interleave(nt, 0), t.repeat_interleave(nt)
        actx, pose = model.domain_context.repeat(xt.shape[0], 1, 1), data["poses"]
        pa = prior_features(Wa, acfg, xa, ta, actx, None, views, pose)
    else:
        actx, pose = data["context"], None
        pa = prior_features(Wa, acfg, xt, t, actx, data["cameras"], views)
    hg, ha = model.streams(Wg, Wa, pg, pa, data["context"], actx, views, pose)
    dg, da = model.decode("decoder_geometry", Wv, hg), model.decode("decoder_appearance", Wv, ha)
    res = data["images"].shape[-1]
    renders = []
    for j in range(b):
        o = slice(j * views, (j + 1) * views)
        sp = activations(to_splats(dg[o]), to_splats(da[o]))
        renders.append(render(sp, data["bg"][j], data["cams"][j], res, res, data.get("stats")))
    out = {k: torch.cat([r[k] for r in renders]) for k in renders[0]}
    f = out["features"]
    rgb = f[:, 0:3]
    bg_views = data["bg"].repeat_interleave(len(data["cams"][0]), 0)[:, :, None, None]
    albedo = f[:, 3:6] + (1 - out["alpha"]) * bg_views
    L = LOSS
    total = 0.0
    for pred, target in ((rgb, data["gt_rgb"]), (albedo, data["gt_albedo"])):
        total = total + L["mse"] * F.mse_loss(pred, target) + L["ssim"] * kornia.losses.ssim_loss(pred, target, 11)
        if L.get("lpips"):
            # Lpips::loss01: inputs in [0, 1]; its trunk under checkpointing with recompute.
            lp = lambda x, y: model.lpips(x * 2 - 1, y * 2 - 1).mean()
            total = total + L["lpips"] * (checkpoint(lp, pred, target, use_reentrant=False) if model.recompute else lp(pred, target))
    total = total + L["bce_alpha"] * F.binary_cross_entropy(out["alpha"].clamp(1e-6, 1 - 1e-6), data["gt_alpha"])
    total = total + L["mse_mr"] * (F.mse_loss(f[:, 6:7], data["gt_metallic"]) + F.mse_loss(f[:, 7:8], data["gt_roughness"]))
    total = total + L["distortion"] * out["distortion"].mean()
    all_cams = [c for cams in data["cams"] for c in cams]
    total = total + L["normal_consistency"] * normal_consistency(out["normal_cam"], out["depth"], out["alpha"], all_cams)
    return total, (pg, hg)


def make_data(res, seed, ctx_dim):
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    fx = 0.5 * res / math.tan(0.5 * FOV)
    deg = math.pi / 180
    high, low, radius = 17.0 * deg, 2.0 * deg, 1.8
    # 4 input views on the high ring 90° apart, 4 supervision views (ring, top, low ring)
    placements = [(high, a * deg) for a in (30, 120, 210, 300)] + [(high, 75 * deg), (math.pi / 2, 0.0), (low, 60 * deg), (low, 240 * deg)]
    cams = []
    for e, a in placements:
        r_cw, t_cw, intr = gs.orbit_camera(e, a, radius, fx, fx, res / 2, res / 2)
        cams.append((r_cw.float(), t_cw.float(), intr.float()))
    cam16 = []
    for r_cw, t_cw, _ in cams[:4]:
        c2w = torch.eye(4)
        c2w[:3, :3] = r_cw.T
        c2w[:3, 3] = -r_cw.T @ t_cw
        gl = c2w @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
        gl[:3, 3] = gl[:3, 3] / gl[:3, 3].norm()
        cam16.append(gl.reshape(16))
    t = int(rng.integers(0, 1000))
    betas = np.linspace(0.00085 ** 0.5, 0.012 ** 0.5, 1000, dtype=np.float64) ** 2
    hw = res // VAE_FACTOR
    alpha = (torch.rand(8, 1, res, res, generator=g) > 0.5).float()
    return dict(
        images=torch.rand(4, 3, res, res, generator=g), cams=cams, cameras=torch.stack(cam16),
        context=torch.zeros(4, 77, ctx_dim), t=t, alpha_bar=float(np.cumprod(1 - betas)[t]),
        poses=(torch.rand(1, 4, 4, generator=g) * 2 - 1) * math.pi,
        eps=torch.randn(4, VAE["z_channels"], hw, hw, generator=g), bg=torch.rand(3, generator=g),
        gt_rgb=torch.rand(8, 3, res, res, generator=g), gt_albedo=torch.rand(8, 3, res, res, generator=g), gt_alpha=alpha,
        gt_metallic=torch.rand(8, 1, res, res, generator=g) * alpha, gt_roughness=torch.rand(8, 1, res, res, generator=g) * alpha)


def make_batch(res, seed, b, ctx_dim):
    """`b` objects of make_data (seeds seed, seed + 1, …): tensors stacked along the views (object
    major), on the default device; `t`, `alpha_bar` and `cams` one entry per object."""
    with torch.device("cpu"):
        objs = [make_data(res, seed + j, ctx_dim) for j in range(b)]
    out = {}
    for k, v in objs[0].items():
        if isinstance(v, torch.Tensor):
            out[k] = on_device(torch.stack([o[k] for o in objs]) if k == "bg" else torch.cat([o[k] for o in objs]))
        elif k == "cams":
            out[k] = [[tuple(on_device(x) for x in c) for c in o[k]] for o in objs]
        else:
            out[k] = [o[k] for o in objs]
    return out


def step_case(a):
    c = STEPS[a.config]
    cfg, acfg = c["geometry"], c["appearance"]
    Wg, Wa, Wv = mr.Weights(1, c["prior_dtype"]), mr.Weights(2, c["prior_dtype"]), lr.Weights(3, F32)
    model = Lgaa(cfg, acfg, seed=4, recompute=c["recompute"])
    if model.nt > 1:
        # model.text_encoder = none: one zero token per domain.
        model.domain_context = torch.zeros(model.nt, 1, acfg["context_dim"])
    if LOSS.get("lpips"):
        import lpips
        model.lpips = lpips.LPIPS(net="vgg", pretrained=True, pnet_rand=True, verbose=False).eval().to(torch.get_default_device())
        for p in model.lpips.parameters():
            p.requires_grad_(False)
    data = make_batch(a.resolution, 5, a.batch, cfg["context_dim"])
    params = list(model.T.params.values())
    opt = torch.optim.AdamW(params, lr=LR, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01)

    # Warm-up step (creates every frozen weight); at initialisation the wrapped geometry stream must
    # reproduce the prior's own decoder (all zero convs are zero).
    data["stats"] = dict(pairs=0, pairs_to_stop=0)
    loss, (pg, hg) = step_loss(model, Wg, Wa, Wv, data)
    err = (hg - pg["outputs"][-1]).abs().max().item()
    if err > 1e-5:
        raise SystemExit(f"the wrapped stream differs from the prior's decoder at initialisation by {err}")
    stats = data.pop("stats")
    loss.backward()
    zc = model.T.params["wrapper_geometry.output_blocks.0.zc_skip.weight"].grad
    if zc is None or not bool((zc != 0).any()):
        raise SystemExit("no gradient reached the zero convs")
    opt.step()
    opt.zero_grad(set_to_none=True)
    del loss, pg, hg

    def one():
        loss, _ = step_loss(model, Wg, Wa, Wv, data)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        return float(loss.detach())

    cuda = torch.get_default_device().type == "cuda"
    times, peak, exact = [], 0, True
    for _ in range(max(1, a.runs)):
        bench_device.sync()
        if cuda:
            base = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
        else:
            base = rss_bytes("VmRSS")
            exact = reset_peak_rss() and exact
        t0 = time.perf_counter()
        one()
        bench_device.sync()
        times.append((time.perf_counter() - t0) * 1e3)
        hwm = torch.cuda.max_memory_allocated() if cuda else rss_bytes("VmHWM")
        peak = max(peak, (hwm - base) if exact else 0)
    return {"case": f"lgaa_step_{a.config}", "device": a.device, "resolution": a.resolution, "batch": a.batch,
            "trainable": model.T.count(), "step_ms": median(times),
            "peak_bytes": peak if exact else None, "peak_kind": "cuda_allocated" if cuda else "rss_delta",
            "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "splats": 4 * a.resolution ** 2, "views": 8, "pairs": stats["pairs"], "pairs_to_stop": stats["pairs_to_stop"],
            "threads": torch.get_num_threads()}


# The MVDream UNet on SD-2.1 (configs/paper.toml's geometry prior): ImageDream's without the image prompt.
PAPER_MVDREAM = {k: v for k, v in mr.PAPER_IMAGEDREAM.items() if k != "image_prompt"}
# The SD VAE (sd-v2 `first_stage_config`): must equal `VaeConfig::paper()` in crates/models/src/vae.rs.
VAE_PAPER = dict(ch=128, ch_mult=[1, 2, 4, 4], num_res_blocks=2, z_channels=4, in_channels=3)
# Per config: the priors, the VAE, the loss weights and the learning rate of configs/<name>.toml
# (the bench's AdamW otherwise: betas (0.9, 0.999), eps 1e-8, weight decay 0.01), recompute and
# the priors' weight storage (model.prior_dtype).
STEPS = dict(
    tiny=dict(geometry=mr.TINY, appearance=mr.TINY, vae=lr.VAE_TINY, loss=LOSS, lr=1e-3, recompute=False, prior_dtype=F32),
    paper=dict(geometry=PAPER_MVDREAM, appearance=mr.PAPER_IDARB, vae=VAE_PAPER,
               loss=dict(LOSS, lpips=5.0), lr=4e-4, recompute=True, prior_dtype=torch.bfloat16),
)


def configure(name):
    """The module-level VAE, loss weights and learning rate of config `name`."""
    global VAE, VAE_FACTOR, LOSS, LR
    c = STEPS[name]
    VAE, LOSS, LR = c["vae"], c["loss"], c["lr"]
    VAE_FACTOR = 2 ** (len(VAE["ch_mult"]) - 1)


def prior_case(a):
    cfg = STEPS[a.config]["geometry"]
    views, hw = 4, a.resolution // VAE_FACTOR
    v = a.batch * views
    g = torch.Generator().manual_seed(0)
    with torch.device("cpu"):
        x, ctx, cam = (torch.randn(v, cfg["in_channels"], hw, hw, generator=g), torch.randn(v, 77, cfg["context_dim"], generator=g),
                       torch.randn(v, cfg["camera_dim"], generator=g))
    x, ctx, cam = on_device(x), on_device(ctx), on_device(cam)
    t = torch.full((v,), 500.0)
    W = mr.Weights(1, STEPS[a.config]["prior_dtype"])

    def fwd():
        with torch.no_grad():
            mr.unet(W, cfg, x, t, ctx, cam, views)

    def fwd_bwd():
        xv = x.clone().requires_grad_(True)
        y, _ = mr.unet(W, cfg, xv, t, ctx, cam, views)
        y.sum().backward()

    return {"case": f"prior_{a.config}_fwd_bwd", "device": a.device, "batch": a.batch, "views": views, "latent": hw,
            "fwd_ms": timed(fwd, a.runs), "fwd_bwd_ms": timed(fwd_bwd, a.runs)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--only", choices=["prior", "step"])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--config", choices=["tiny", "paper"], default="tiny")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    a, _ = ap.parse_known_args()
    if a.batch < 1:
        raise SystemExit(f"--batch {a.batch}: expected at least 1")
    configure(a.config)
    bench_device.use(a.device)
    if a.only != "prior":
        print(json.dumps(step_case(a)), flush=True)
    if a.only != "step":
        print(json.dumps(prior_case(a)), flush=True)


if __name__ == "__main__":
    main()
