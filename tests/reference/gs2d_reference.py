#!/usr/bin/env python3
"""Fixtures for the 2DGS rasterizer (`lgaa-render`): an independent dense PyTorch float64
implementation of the rules of docs/facts.md §6 as the Rust module doc of `crates/render/src/raster/mod.rs`
states them, differentiated by torch autograd.

Dense means: for every pixel, every splat in centre-depth order (ties by index); no tile lists. The
rules mirrored exactly (each is a discrete choice both sides must take the same way):
- quaternion (w, x, y, z) normalised; tangents s_u·R[:,0], s_v·R[:,1]; normal R[:,2] flipped to face
  the camera (cos = −p_c·n_c > 0); a splat with camera depth ≤ 0.2 (official `in_frustum`) or
  cos = 0 or d = 0 is culled;
- M = K·[R_cw t_u | R_cw t_v | R_cw μ + t_cw], rows Tu, Tv, Tw; 3σ box t = (9, 9, −1), d = t·(Tw∘Tw),
  f = t/d, centre c = (f·(Tu∘Tw), f·(Tv∘Tw)) (differentiable), half extent
  sqrt(max(1e-4, c² − (f·(Tu∘Tu), f·(Tv∘Tv)))), radius ceil(max(hx, hy, 3·0.707106));
- the splat touches only pixels of the 16×16 tiles its c ± radius rectangle covers (official getRect:
  trunc((c − r)/16) to trunc((c + r + 15)/16), clamped to the grid); an empty rectangle culls it;
- per pixel centre (x, y) = (i + 0.5, j + 0.5): k = x·Tw − Tu, l = y·Tw − Tv, p = k × l (skip p.z = 0),
  (u, v) = p.xy/p.z, ρ3d = u² + v², ρ2d = 2|c − pix|²; where ρ3d ≤ ρ2d: ρ = ρ3d and depth
  u·Tw.x + v·Tw.y + Tw.z, else (the low-pass) ρ = ρ2d and the centre depth Tw.z; skip depth < 0.2;
  α = min(0.99, o·exp(−ρ/2)) (the clamped value is a constant), skip α < 1/255; stop before a splat
  with T·(1 − α) < 1e-4 (it is not blended);
- w = α·T; features Σ w·f plus T_final·bg on the first len(bg) channels; alpha 1 − T; expected depth
  Σ w·d / alpha (0 where alpha = 0); median = depth of the last blended splat with T (before) > 0.5;
  normals Σ w·n in camera and world space; distortion with m = 100/99.8·(1 − 0.2/d):
  dist += (m²·(1 − T) + M2 − 2m·M1)·w, then M1 += m·w, M2 += m²·w.

Scenes are redrawn (next seed) until every evaluated (pixel, splat) pair is at least 1e-6 (relative)
away from each threshold, so the two implementations take the same discrete decisions; each scene
must exercise both ρ branches, the 0.99 clamp and the early stop. Writes `gs2d.safetensors`:
per scene `{name}/` inputs, cameras, every output, a random upstream gradient per output
(`up_*`) and the gradients of Σ out·up with respect to every input (`grad_*`).

Usage: gs2d_reference.py [--out DIR]
"""

import argparse
import json
import math
import os

import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from safetensors.torch import save_file

torch.set_num_threads(1)
DT = torch.float64
NEAR, ALPHA_MAX, ALPHA_MIN, T_MIN, T_MEDIAN = 0.2, 0.99, 1.0 / 255.0, 1e-4, 0.5
TILE = 16
MARGIN = 1e-6
# The fixture scenes must keep away from the thresholds; the benchmark (bench_gs2d_torch.py) turns
# the check off.
CHECK_MARGINS = True
OUTPUTS = ["features", "alpha", "depth", "median_depth", "normal_cam", "normal_world", "distortion"]
INPUTS = ["positions", "quaternions", "scales", "opacity", "features", "background"]


class NearThreshold(Exception):
    pass


def near(a, b, what):
    """Raises when a value sits within MARGIN (relative) of a threshold."""
    if not CHECK_MARGINS:
        return
    a = torch.as_tensor(a, dtype=DT)
    if a.numel() and bool(((a - b).abs() <= MARGIN * max(abs(b), 1e-300) + MARGIN * 1e-3).any()):
        raise NearThreshold(what)


def orbit_camera(elev, azim, radius, fx, fy, cx, cy):
    """World-to-camera (R_cw, t_cw) of an OpenCV camera (x right, y down, z forward) on a sphere
    around the origin of a z-up world, looking at the origin."""
    ce, se, ca, sa = math.cos(elev), math.sin(elev), math.cos(azim), math.sin(azim)
    centre = radius * np.array([ce * ca, ce * sa, se])
    fwd = -centre / radius
    right = np.array([-sa, ca, 0.0])
    down = np.cross(fwd, right)
    r_cw = np.stack([right, down, fwd])  # rows: the camera axes in world coordinates
    return torch.tensor(r_cw, dtype=DT), torch.tensor(-r_cw @ centre, dtype=DT), torch.tensor([fx, fy, cx, cy], dtype=DT)


def quat_to_rot(q):
    w, x, y, z = q.unbind(1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], 1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], 1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1),
    ], 1)  # [N, 3 (row), 3 (col)]


def render_view(pos, quat, scale, opac, feat, bg, r_cw, t_cw, intr, W, H, stats):
    n, c = pos.shape[0], feat.shape[1]
    fx, fy, cx, cy = [float(v) for v in intr]
    rot = quat_to_rot(quat / quat.norm(dim=1, keepdim=True))
    t_u = rot[:, :, 0] * scale[:, 0:1]
    t_v = rot[:, :, 1] * scale[:, 1:2]
    n_w = rot[:, :, 2]
    pc = pos @ r_cw.T + t_cw
    a, b, n_c = t_u @ r_cw.T, t_v @ r_cw.T, n_w @ r_cw.T
    cos = -(pc * n_c).sum(1)
    flip = torch.where(cos > 0, 1.0, -1.0).to(DT).detach()
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=DT)
    M = K @ torch.stack([a, b, pc], 2)  # [N, 3, 3], columns a, b, pc; rows Tu, Tv, Tw
    Tu, Tv, Tw = M[:, 0], M[:, 1], M[:, 2]
    tvec = torch.tensor([9.0, 9.0, -1.0], dtype=DT)
    d = (tvec * Tw * Tw).sum(1)
    f = tvec / d[:, None]
    centre = torch.stack([(f * Tu * Tw).sum(1), (f * Tv * Tw).sum(1)], 1)
    ext = torch.stack([(f * Tu * Tu).sum(1), (f * Tv * Tv).sum(1)], 1)
    half = (centre.detach() ** 2 - ext.detach()).clamp_min(1e-4).sqrt()
    rad_raw = torch.maximum(half.max(1).values, torch.tensor(3 * 0.707106, dtype=DT))
    radius = rad_raw.ceil()
    gx, gy = -(-W // TILE), -(-H // TILE)
    cd = centre.detach()
    lo_x, hi_x = (cd[:, 0] - radius) / TILE, (cd[:, 0] + radius + TILE - 1) / TILE
    lo_y, hi_y = (cd[:, 1] - radius) / TILE, (cd[:, 1] + radius + TILE - 1) / TILE
    rect = [lo_x.trunc().clamp(0, gx), hi_x.trunc().clamp(0, gx), lo_y.trunc().clamp(0, gy), hi_y.trunc().clamp(0, gy)]
    keep = (pc[:, 2] > NEAR) & (cos != 0) & (d != 0) & (rect[1] > rect[0]) & (rect[3] > rect[2]) & (opac[:, 0] >= ALPHA_MIN)
    # Splat-level decisions away from their thresholds.
    near(pc[:, 2].detach(), NEAR, "in_frustum")
    near(cos.detach(), 0.0, "edge-on")
    near(rad_raw[keep] - rad_raw[keep].round(), 0.0, "radius ceil")
    for e, g in [(lo_x, gx), (hi_x, gx), (lo_y, gy), (hi_y, gy)]:
        inside = keep & (e > 0) & (e < g)
        near((e[inside] - e[inside].round()), 0.0, "tile rectangle")

    order = [int(i) for i in torch.argsort(pc[:, 2].detach(), stable=True) if bool(keep[i])]
    py, px = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    px, py = px.reshape(-1), py.reshape(-1)
    x, y = px.to(DT) + 0.5, py.to(DT) + 0.5
    tile_x, tile_y = px // TILE, py // TILE
    P = W * H
    T = torch.ones(P, dtype=DT)
    active = torch.ones(P, dtype=torch.bool)
    acc_f = torch.zeros(P, c, dtype=DT)
    acc_d, m1, m2, dist, median = (torch.zeros(P, dtype=DT) for _ in range(5))
    acc_nc, acc_nw = torch.zeros(P, 3, dtype=DT), torch.zeros(P, 3, dtype=DT)
    for i in order:
        in_rect = (tile_x >= rect[0][i]) & (tile_x < rect[1][i]) & (tile_y >= rect[2][i]) & (tile_y < rect[3][i])
        k = x[:, None] * Tw[i] - Tu[i]
        l = y[:, None] * Tw[i] - Tv[i]
        p = torch.linalg.cross(k, l, dim=1)
        pz_ok = p[:, 2] != 0
        pz = torch.where(pz_ok, p[:, 2], 1.0)
        u, v = p[:, 0] / pz, p[:, 1] / pz
        rho3d = u * u + v * v
        rho2d = 2.0 * ((centre[i, 0] - x) ** 2 + (centre[i, 1] - y) ** 2)
        low_pass = ~(rho3d <= rho2d)
        rho = torch.where(low_pass, rho2d, rho3d)
        depth = torch.where(low_pass, Tw[i, 2].expand(P), u * Tw[i, 0] + v * Tw[i, 1] + Tw[i, 2])
        raw = opac[i, 0] * torch.exp(-0.5 * rho)
        clamped = raw > ALPHA_MAX
        alpha = torch.where(clamped, torch.tensor(ALPHA_MAX, dtype=DT), raw)
        evaluated = in_rect & pz_ok & active
        valid = evaluated & (depth >= NEAR) & (alpha >= ALPHA_MIN)
        test_t = T * (1 - alpha)
        stop = valid & (test_t < T_MIN)
        blend = valid & ~stop
        # Every decision this pair takes, away from its threshold.
        ev = evaluated
        near((rho3d - rho2d)[ev].detach() / (rho3d + rho2d)[ev].detach(), 0.0, "low-pass branch")
        near(depth[ev].detach(), NEAR, "hit depth")
        near(raw[ev].detach(), ALPHA_MAX, "0.99 clamp")
        near(alpha[ev].detach(), ALPHA_MIN, "1/255 skip")
        near(test_t[valid].detach(), T_MIN, "early stop")
        near(T[blend].detach(), T_MEDIAN, "median")
        stats["low_pass"] += int((blend & low_pass).sum())
        stats["splat_branch"] += int((blend & ~low_pass).sum())
        stats["clamped"] += int((blend & clamped).sum())
        stats["early_stop"] += int(stop.sum())

        wgt = torch.where(blend, alpha * T, 0.0)
        d_safe = torch.where(blend, depth, 1.0)
        m = 100.0 / (100.0 - 0.2) * (1.0 - 0.2 / d_safe)
        dist = dist + torch.where(blend, (m * m * (1 - T) + m2 - 2 * m * m1) * wgt, 0.0)
        m1 = m1 + m * wgt
        m2 = m2 + m * m * wgt
        median = torch.where(blend & (T > T_MEDIAN), d_safe, median)
        acc_f = acc_f + wgt[:, None] * feat[i]
        acc_d = acc_d + wgt * d_safe
        acc_nc = acc_nc + wgt[:, None] * (flip[i] * n_c[i])
        acc_nw = acc_nw + wgt[:, None] * (flip[i] * n_w[i])
        T = torch.where(blend, test_t, T)
        active = active & ~stop
    nb = bg.shape[0]
    acc_f = torch.cat([acc_f[:, :nb] + T[:, None] * bg, acc_f[:, nb:]], 1)
    alpha_out = 1 - T
    a_safe = torch.where(alpha_out > 0, alpha_out, 1.0)
    depth_out = torch.where(alpha_out > 0, acc_d / a_safe, 0.0)
    img = lambda t, ch: t.reshape(H, W, ch).permute(2, 0, 1)
    return {
        "features": img(acc_f, c), "alpha": img(alpha_out, 1), "depth": img(depth_out, 1),
        "median_depth": img(median, 1), "normal_cam": img(acc_nc, 3), "normal_world": img(acc_nw, 3),
        "distortion": img(dist, 1),
    }


def draw_scene(rng, kind, n, c):
    """Random splats of one of three kinds (what they exercise is asserted after rendering)."""
    if kind == "sparse":  # medium splats, medium opacity: mostly the splat (3D) branch
        pos = rng.uniform(-0.4, 0.4, (n, 3))
        scale = rng.uniform(0.05, 0.15, (n, 2))
        opac = rng.uniform(0.2, 0.9, (n, 1))
    elif kind == "dense":  # a thick opaque cluster: the 0.99 clamp and the early stop
        pos = rng.uniform(-0.2, 0.2, (n, 3))
        scale = rng.uniform(0.15, 0.35, (n, 2))
        opac = np.where(rng.uniform(0, 1, (n, 1)) < 0.5, rng.uniform(0.993, 0.999, (n, 1)), rng.uniform(0.6, 0.95, (n, 1)))
    else:  # "small": sub-pixel splats, so the screen-space low-pass wins often
        pos = rng.uniform(-0.45, 0.45, (n, 3))
        scale = rng.uniform(0.005, 0.12, (n, 2))
        opac = rng.uniform(0.3, 0.98, (n, 1))
    quat = rng.standard_normal((n, 4))
    feat = rng.uniform(-1.0, 1.0, (n, c))
    bg = rng.uniform(0.0, 1.0, 3)
    return [torch.tensor(v, dtype=DT) for v in (pos, quat, scale, opac, feat, bg)]


def make_case(name, kind, n, seed, W=24, H=20, C=5):
    for attempt in range(200):
        rng = np.random.default_rng(seed + attempt)
        inputs = draw_scene(rng, kind, n, C)
        cams = [orbit_camera(0.35, 0.4, 2.1, 31.0, 29.0, W / 2 + 0.3, H / 2 - 0.2),
                orbit_camera(-0.25, 2.3, 1.9, 28.0, 28.0, W / 2, H / 2)]
        leaves = [x.clone().requires_grad_(True) for x in inputs]
        stats = dict(low_pass=0, splat_branch=0, clamped=0, early_stop=0)
        try:
            views = [render_view(*leaves, *cam, W, H, stats) for cam in cams]
        except NearThreshold as e:
            print(f"{name}: seed {seed + attempt} has a pair near the {e} threshold, redrawing")
            continue
        out = {k: torch.stack([v[k] for v in views]) for k in OUTPUTS}
        gen = torch.Generator().manual_seed(seed + attempt)
        ups = {k: torch.randn(out[k].shape, dtype=DT, generator=gen) for k in OUTPUTS}
        loss = sum((out[k] * ups[k]).sum() for k in OUTPUTS)
        grads = torch.autograd.grad(loss, leaves)
        break
    else:
        raise SystemExit(f"{name}: no scene away from the thresholds in 200 draws")
    need = {"sparse": ["splat_branch"], "dense": ["clamped", "early_stop", "splat_branch", "low_pass"],
            "small": ["low_pass", "splat_branch"]}[kind]
    for k in need:
        if stats[k] == 0:
            raise SystemExit(f"{name}: the scene exercises no `{k}` pixel: {stats}")
    T = {}
    shapes = {"opacity": None}
    for k, x in zip(INPUTS, inputs):
        T[f"{name}/{k}"] = x
    for k, g in zip(INPUTS, grads):
        T[f"{name}/grad_{k}"] = g
    T[f"{name}/cam_r_cw"] = torch.stack([c[0] for c in cams])
    T[f"{name}/cam_t_cw"] = torch.stack([c[1] for c in cams])
    T[f"{name}/cam_intrinsics"] = torch.stack([c[2] for c in cams])
    for k in OUTPUTS:
        T[f"{name}/out_{k}"] = out[k].detach()
        T[f"{name}/up_{k}"] = ups[k]
    meta = dict(name=name, kind=kind, splats=n, seed=seed + attempt, width=W, height=H, channels=C, views=len(cams), **stats)
    return {k: v.detach().contiguous().clone() for k, v in T.items()}, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures"))
    out_dir = ap.parse_args().out
    os.makedirs(out_dir, exist_ok=True)
    tensors, cases = {}, []
    for name, kind, n, seed in [("sparse", "sparse", 20, 100), ("dense", "dense", 40, 200), ("small", "small", 60, 300)]:
        t, meta = make_case(name, kind, n, seed)
        tensors.update(t)
        cases.append(meta)
        print(meta)
    path = os.path.join(out_dir, "gs2d.safetensors")
    save_file(tensors, path, metadata={"cases": json.dumps(cases)})
    print(path, len(cases), "cases")


if __name__ == "__main__":
    main()
