#!/usr/bin/env python3
"""Fixtures for the split-sum deferred shading (lgaa_shading, docs/facts.md §7).

An independent PyTorch/NumPy implementation, f64 throughout:
- lat-long -> cube (nvdiffrec `latlong_to_cubemap` mapping, bilinear, u wraps, v clamps);
- mips by 2x2 averaging, diffuse irradiance and GGX-prefiltered specular levels by dense sums over
  every source texel (no tiling), cutoff 0.99 of the GGX mass;
- seamless bilinear cube sampling by padding every face with a one-texel border taken from its
  neighbours (corner = mean of the 3 texels at the cube corner) and trilinear mixing across levels;
- nvdiffrec's `get_mip` roughness schedule;
- the BRDF LUT texels by tensor-product Gauss-Legendre quadrature over the GGX-distributed half
  vector with the n.l > 0 region found analytically (not Monte Carlo);
- the shading formula, with torch autograd for every gradient.

Usage: shading_reference.py [--out DIR]   (writes DIR/shading.safetensors)
"""

import argparse
import math
import os

import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from safetensors.torch import save_file

torch.set_num_threads(1)
DT = torch.float64
T = {}

# ---------------------------------------------------------------- cube geometry (nvdiffrec cube_to_dir)


def cube_to_dir(s, x, y):
    one = torch.ones_like(x)
    return [
        torch.stack((one, -y, -x), -1),
        torch.stack((-one, -y, x), -1),
        torch.stack((x, one, y), -1),
        torch.stack((x, -one, -y), -1),
        torch.stack((x, -y, one), -1),
        torch.stack((-x, -y, -one), -1),
    ][s]


def centres(n):
    return (torch.arange(n, dtype=DT) + 0.5) * 2.0 / n - 1.0


def face_grid(n):
    gy, gx = torch.meshgrid(centres(n), centres(n), indexing="ij")
    return gx, gy


def dir_to_face(d):
    """face index, sc, tc for directions [..., 3]; ties to x, then y, then z."""
    ax, ay, az = d[..., 0].abs(), d[..., 1].abs(), d[..., 2].abs()
    is_x = (ax >= ay) & (ax >= az)
    is_y = ~is_x & (ay >= az)
    is_z = ~is_x & ~is_y
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    face = torch.where(is_x, torch.where(x >= 0, 0, 1), torch.where(is_y, torch.where(y >= 0, 2, 3), torch.where(z >= 0, 4, 5)))
    ma = torch.where(is_x, ax, torch.where(is_y, ay, az))
    # sc, tc per face (OpenGL table): +X (-z, -y), -X (z, -y), +Y (x, z), -Y (x, -z), +Z (x, -y), -Z (-x, -y)
    sc_t = torch.stack((-z, z, x, x, x, -x), -1)
    tc_t = torch.stack((-y, -y, z, -z, -y, -y), -1)
    sc = torch.gather(sc_t, -1, face[..., None])[..., 0] / ma
    tc = torch.gather(tc_t, -1, face[..., None])[..., 0] / ma
    return face, sc, tc


def texel_dirs(n):
    gx, gy = face_grid(n)
    d = torch.stack([cube_to_dir(s, gx, gy) for s in range(6)])  # [6, n, n, 3]
    return d / d.norm(dim=-1, keepdim=True)


def solid_angles(n):
    """Exact texel solid angle by Gauss-Legendre integration of dx dy / (1 + x^2 + y^2)^1.5."""
    gxn, gw = np.polynomial.legendre.leggauss(12)
    h = 2.0 / n
    edges = -1.0 + h * np.arange(n)
    xs = (edges[:, None] + (gxn[None, :] + 1.0) * 0.5 * h).reshape(-1)  # [n*12]
    ws = np.tile(gw * 0.5 * h, n)
    f = 1.0 / (1.0 + xs[:, None] ** 2 + xs[None, :] ** 2) ** 1.5 * ws[:, None] * ws[None, :]
    om = f.reshape(n, 12, n, 12).sum(axis=(1, 3))
    return torch.tensor(np.broadcast_to(om, (6, n, n)).copy(), dtype=DT)


# ---------------------------------------------------------------- environment preprocessing


def latlong_dir(h, w):
    v = (torch.arange(h, dtype=DT) + 0.5) / h
    u = (torch.arange(w, dtype=DT) + 0.5) / w
    th, ph = torch.meshgrid(v * math.pi, (u - 0.5) * 2 * math.pi, indexing="ij")
    return torch.stack((th.sin() * ph.sin(), th.cos(), -th.sin() * ph.cos()), -1)


def make_latlong(h):
    """A smooth sky with a few lobes and a small bright sun, non-negative."""
    g = torch.Generator().manual_seed(7)
    d = latlong_dir(h, 2 * h)
    img = 0.2 + 0.3 * (d[..., 1:2] + 1.0) * torch.tensor([0.5, 0.7, 1.0], dtype=DT)
    for _ in range(5):
        c = torch.randn(3, generator=g, dtype=DT)
        c = c / c.norm()
        col = torch.rand(3, generator=g, dtype=DT) * 1.5
        sharp = 2.0 + 6.0 * torch.rand(1, generator=g, dtype=DT)
        img = img + col * torch.exp(sharp * ((d * c).sum(-1, keepdim=True) - 1.0))
    sun = torch.tensor([0.4, 0.8, -0.3], dtype=DT)
    sun = sun / sun.norm()
    img = img + torch.tensor([8.0, 7.0, 5.0], dtype=DT) * torch.exp(60.0 * ((d * sun).sum(-1, keepdim=True) - 1.0))
    return img


def latlong_to_cube(ll, n):
    h, w = ll.shape[0], ll.shape[1]
    d = texel_dirs(n)
    u = torch.atan2(d[..., 0], -d[..., 2]) / (2 * math.pi) + 0.5
    v = torch.acos(d[..., 1].clamp(-1, 1)) / math.pi
    x = u * w - 0.5
    y = (v * h - 0.5).clamp(0, h - 1)
    x0, y0 = x.floor(), y.floor()
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.long(), y0.long()
    y1 = (y0 + 1).clamp(max=h - 1)
    xa, xb = x0 % w, (x0 + 1) % w
    return (1 - fy) * ((1 - fx) * ll[y0, xa] + fx * ll[y0, xb]) + fy * ((1 - fx) * ll[y1, xa] + fx * ll[y1, xb])


def mip(c):
    return 0.25 * (c[:, 0::2, 0::2] + c[:, 0::2, 1::2] + c[:, 1::2, 0::2] + c[:, 1::2, 1::2])


def irradiance(c):
    n = c.shape[1]
    d = texel_dirs(n).reshape(-1, 3)
    w = (d @ d.T).clamp(min=0) * solid_angles(n).reshape(1, -1)
    return ((w @ c.reshape(-1, 3)) / w.sum(1, keepdim=True)).reshape(c.shape)


def prefilter(c, r, cutoff=0.99):
    n = c.shape[1]
    a2 = r ** 4
    cos2h = (1 - cutoff) / (1 + (a2 - 1) * cutoff)
    cos_cut = max(2 * cos2h - 1, 0.0)
    d = texel_dirs(n).reshape(-1, 3)
    nl = d @ d.T
    nh = torch.sqrt(((1 + nl) / 2).clamp(min=0))
    D = a2 / (math.pi * ((a2 - 1) * nh ** 2 + 1) ** 2)
    w = torch.where((nl > 0) & (nl >= cos_cut), D * nl, torch.zeros_like(nl)) * solid_angles(n).reshape(1, -1)
    return ((w @ c.reshape(-1, 3)) / w.sum(1, keepdim=True)).reshape(c.shape)


def level_roughness(m):
    return [0.08 + i / (m - 2) * (0.5 - 0.08) for i in range(m - 1)] + [1.0]


# ---------------------------------------------------------------- seamless trilinear sampling


def pad_index(n):
    """[6, n+2, n+2, 3] flat texel indices whose mean is the padded face texel."""
    idx = torch.zeros(6, n + 2, n + 2, 3, dtype=torch.long)

    def lookup(f, r, c):
        # Texel containing the projection of the (virtual) texel centre (r, c) of face f.
        sc, tc = 2 * (c + 0.5) / n - 1, 2 * (r + 0.5) / n - 1
        d = cube_to_dir(f, torch.tensor(float(sc), dtype=DT), torch.tensor(float(tc), dtype=DT))
        g, s2, t2 = dir_to_face(d)
        cc = min(max(int(math.floor((float(s2) + 1) / 2 * n)), 0), n - 1)
        rr = min(max(int(math.floor((float(t2) + 1) / 2 * n)), 0), n - 1)
        return int(g) * n * n + rr * n + cc

    for f in range(6):
        for r in range(-1, n + 1):
            for c in range(-1, n + 1):
                r_in, c_in = 0 <= r < n, 0 <= c < n
                if r_in or c_in:
                    i = lookup(f, r, c)
                    idx[f, r + 1, c + 1] = torch.tensor([i, i, i])
                else:
                    rc, ccl = min(max(r, 0), n - 1), min(max(c, 0), n - 1)
                    idx[f, r + 1, c + 1] = torch.tensor([f * n * n + rc * n + ccl, lookup(f, rc, c), lookup(f, r, ccl)])
    return idx


def padded(tex):
    n = tex.shape[1]
    flat = tex.reshape(-1, tex.shape[-1])
    idx = pad_index(n)
    return flat[idx].mean(dim=3)  # [6, n+2, n+2, C]


def bilinear(tex, face, sc, tc):
    n = tex.shape[1]
    p = padded(tex)
    x = (sc + 1) / 2 * n - 0.5 + 1
    y = (tc + 1) / 2 * n - 0.5 + 1
    x0, y0 = x.detach().floor().clamp(0, n), y.detach().floor().clamp(0, n)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.long(), y0.long()
    return ((1 - fy) * ((1 - fx) * p[face, y0, x0] + fx * p[face, y0, x0 + 1])
            + fy * ((1 - fx) * p[face, y0 + 1, x0] + fx * p[face, y0 + 1, x0 + 1]))


def cube_sample(levels, d, lod=None):
    """d [N, 3] (env frame), lod [N]; -> [N, C]."""
    face, sc, tc = dir_to_face(d)
    if len(levels) == 1:
        return bilinear(levels[0], face, sc, tc)
    m = len(levels)
    l = lod.clamp(0, m - 1)
    l0 = l.detach().floor().clamp(max=m - 2).long()
    f = (l - l0)[..., None]
    vals = torch.stack([bilinear(t, face, sc, tc) for t in levels])  # [M, N, C]
    ar = torch.arange(d.shape[0])
    return (1 - f) * vals[l0, ar] + f * vals[l0 + 1, ar]


def get_mip(r, m):
    # nvdiffrec EnvironmentLight.get_mip
    return torch.where(r < 0.5, (r.clamp(0.08, 0.5) - 0.08) / (0.5 - 0.08) * (m - 2), (r.clamp(0.5, 1.0) - 0.5) / (1.0 - 0.5) + m - 2)


# ---------------------------------------------------------------- BRDF LUT by quadrature


def lut_texels(rows, cols, n_xi=1024, n_phi=64):
    """(A, B) at LUT texels (rows = roughness index, cols = n.v index), Gauss-Legendre in
    (log(1 - xi), phi) with xi the GGX CDF variable; the n.l > 0 region is split off analytically:
    full phi range for theta_h < (pi/2 - theta_v)/2, phi in [0, phi_max] up to (pi/2 + theta_v)/2."""
    r = (np.asarray(rows, dtype=np.float64) + 0.5) / 256
    nv = (np.asarray(cols, dtype=np.float64) + 0.5) / 256
    a2 = r ** 4
    sv = np.sqrt(1 - nv ** 2)
    th_v = np.arccos(nv)

    def log_om_of(theta):
        # log(1 - xi) at half-vector angle theta, without cancellation: 1 - xi = a2 c^2 / (1 + c^2 (a2 - 1)).
        c2 = np.cos(theta) ** 2
        return np.log(a2 * c2) - np.log1p(c2 * (a2 - 1))

    s1, s2 = log_om_of((np.pi / 2 - th_v) / 2), log_om_of((np.pi / 2 + th_v) / 2)
    gx, gw = np.polynomial.legendre.leggauss(n_xi)
    px, pw = np.polynomial.legendre.leggauss(n_phi)

    def lam(c):
        return 0.5 * (np.sqrt(1 + a2[:, None, None] * (1 - c ** 2) / c ** 2) - 1)

    def piece(lo, hi, full):
        # Nodes uniform in s = log(1 - xi): at grazing n.v the integrand lives at 1 - xi down to ~1e-9.
        s = hi[:, None] + (gx[None, :] + 1) / 2 * (lo - hi)[:, None]  # [K, n_xi], lo > hi in s
        om = np.exp(s)
        wxi = gw[None, :] / 2 * (lo - hi)[:, None] * om
        c2 = om / (a2[:, None] + om * (1 - a2[:, None]))
        ct, st = np.sqrt(c2), np.sqrt(np.clip(1 - c2, 0, None))
        if full:
            pmax = np.full_like(om, np.pi)
        else:
            cstar = (nv[:, None] / (2 * ct) - nv[:, None] * ct) / np.maximum(sv[:, None] * st, 1e-300)
            pmax = np.arccos(np.clip(cstar, -1, 1))
        phi = (px[None, None, :] + 1) / 2 * pmax[..., None]  # [K, n_xi, n_phi]
        wphi = pw[None, None, :] / 2 * pmax[..., None]
        vh = sv[:, None, None] * st[..., None] * np.cos(phi) + nv[:, None, None] * ct[..., None]
        nl = 2 * vh * ct[..., None] - nv[:, None, None]
        ok = nl > 0
        nl = np.where(ok, nl, 1.0)
        g2 = 1 / (1 + lam(nv[:, None, None]) + lam(nl))
        gvis = np.where(ok, g2 * vh / (ct[..., None] * nv[:, None, None]), 0.0)
        fc = (1 - vh) ** 5
        w = wxi[..., None] * wphi / np.pi  # 2 * integral over [0, pi] / (2 pi)
        return np.stack([((1 - fc) * gvis * w).sum(axis=(1, 2)), (fc * gvis * w).sum(axis=(1, 2))], -1)

    return piece(np.zeros_like(s1), s1, True) + piece(s1, s2, False)


def lut_all(idx):
    out = np.zeros((len(idx), 2))
    for s in range(0, len(idx), 64):
        chunk = idx[s:s + 64]
        out[s:s + 64] = lut_texels(chunk // 256, chunk % 256)
    return out


def lut_bilinear(tex_of, nv, r):
    """nvdiffrast linear + clamp lookup; tex_of maps flat texel indices [N] -> [N, 2]."""
    def coord(t):
        x = (t * 256 - 0.5).clamp(0, 255)
        x0 = x.detach().floor().clamp(max=254)
        return x0.long(), (x - x0)
    c0, fx = coord(nv)
    r0, fy = coord(r)
    t = lambda rr, cc: tex_of(rr * 256 + cc)
    fx, fy = fx[..., None], fy[..., None]
    return (1 - fy) * ((1 - fx) * t(r0, c0) + fx * t(r0, c0 + 1)) + fy * ((1 - fx) * t(r0 + 1, c0) + fx * t(r0 + 1, c0 + 1))


def lut_footprint(nv, r):
    def coord(t):
        x = np.clip(t * 256 - 0.5, 0, 255)
        return np.minimum(np.floor(x), 254).astype(np.int64)
    c0, r0 = coord(nv), coord(r)
    return np.concatenate([(r0 + a) * 256 + c0 + b for a in (0, 1) for b in (0, 1)])


# ---------------------------------------------------------------- main


def put(name, t):
    T[name] = t.detach().contiguous().clone()


def unit(x):
    return x / x.norm(dim=1, keepdim=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures"))
    out_dir = ap.parse_args().out
    g = torch.Generator().manual_seed(3)

    # Environment: 64x32 lat-long -> 32^2 base cube, mips 32..4 (M = 4), irradiance from 4^2.
    ll = make_latlong(32)
    base = latlong_to_cube(ll, 32)
    mips = [base]
    while mips[-1].shape[1] > 4:
        mips.append(mip(mips[-1]))
    m = len(mips)
    spec = [prefilter(c, r) for c, r in zip(mips, level_roughness(m))]
    irr = irradiance(mips[-1])
    put("env/latlong", ll)
    put("env/base", base)
    put("env/irradiance", irr)
    for i, s in enumerate(spec):
        put(f"env/specular{i}", s)

    # Trilinear sampling: random directions plus some near edges and corners, random level coordinates.
    n_rand = 40
    dirs = torch.randn(n_rand, 3, generator=g, dtype=DT)
    special = torch.tensor([[1.0, 0.97, 0.95], [-0.99, 0.98, -1.0], [0.3, -1.0, 0.985], [0.999, -0.2, 1.0],
                            [-0.5, 0.993, 1.0], [0.02, 1.0, -0.99], [1.0, 1.0 - 1e-3, -0.4], [0.7, -0.6, -0.999]], dtype=DT)
    dirs = torch.cat([dirs, special * (1.0 + torch.rand(len(special), 1, generator=g, dtype=DT))])
    n = dirs.shape[0]
    lod = torch.rand(n, generator=g, dtype=DT) * (m - 1)
    levels = [s.clone().requires_grad_(True) for s in spec]
    d_l = dirs.clone().requires_grad_(True)
    lod_l = lod.clone().requires_grad_(True)
    out = cube_sample(levels, d_l, lod_l)
    up = torch.randn(out.shape, generator=g, dtype=DT)
    out.backward(up)
    # Stored as the Rust op's layout: dirs [1, 3, N], lod [1, 1, N], out [1, C, N].
    put("sample/dirs", dirs.T[None])
    put("sample/lod", lod[None, None])
    put("sample/out", out.T[None])
    put("sample/up", up.T[None])
    put("sample/grad_dirs", d_l.grad.T[None])
    put("sample/grad_lod", lod_l.grad[None, None])
    for i, l in enumerate(levels):
        put(f"sample/grad_level{i}", l.grad)

    # Shading: B = 2 views of 4x5 pixels, z-up world (rotated into the y-up map before lookups).
    b, h, w = 2, 4, 5
    sh = (b, 3, h, w)
    albedo = torch.rand(sh, generator=g, dtype=DT)
    metallic = torch.rand((b, 1, h, w), generator=g, dtype=DT)
    # Roughness away from the schedule kinks (0.08, 0.5) and covering both linear pieces and the clamp.
    rough = torch.rand((b, 1, h, w), generator=g, dtype=DT) * 0.9 + 0.05
    rough = torch.where((rough - 0.5).abs() < 0.03, rough + 0.06, rough)
    rough = torch.where((rough - 0.08).abs() < 0.02, rough + 0.04, rough)
    normal = torch.randn(sh, generator=g, dtype=DT) * (0.5 + torch.rand((b, 1, h, w), generator=g, dtype=DT))
    view = torch.randn(sh, generator=g, dtype=DT)
    # Mostly front-facing; a few back-facing pixels exercise the n.v clamp.
    flip = ((unit(normal) * unit(view)).sum(1, keepdim=True) < 0) & (torch.rand((b, 1, h, w), generator=g, dtype=DT) < 0.8)
    view = torch.where(flip, -view, view)
    alpha = torch.rand((b, 1, h, w), generator=g, dtype=DT)
    occl = torch.rand((b, 1, h, w), generator=g, dtype=DT)
    indirect = torch.rand(sh, generator=g, dtype=DT) * 2
    background = torch.tensor([0.2, 0.3, 0.4], dtype=DT).reshape(1, 3, 1, 1)

    nv_np = np.clip((unit(normal) * unit(view)).sum(1).reshape(-1).numpy(), 1e-4, None)
    fp = np.unique(np.concatenate([lut_footprint(nv_np, rough.reshape(-1).numpy()),
                                   np.array([rr * 256 + cc for rr in range(0, 256, 17) for cc in range(0, 256, 17)]),
                                   np.array([rr * 256 + cc for rr in (0, 255) for cc in (0, 1, 128, 254, 255)])]))
    vals = torch.tensor(lut_all(fp), dtype=DT)
    put("lut/idx", torch.tensor(fp, dtype=torch.int64))
    put("lut/val", vals)
    lut_map = {int(i): k for k, i in enumerate(fp)}
    tex_of = lambda ids: vals[torch.tensor([lut_map[int(i)] for i in ids.reshape(-1)])].reshape(*ids.shape, 2)

    leaves = {k: v.clone().requires_grad_(True) for k, v in dict(albedo=albedo, metallic=metallic, roughness=rough, normal=normal,
                                                                   view_dir=view, alpha=alpha, occlusion=occl, indirect=indirect).items()}
    env_l = [s.clone().requires_grad_(True) for s in spec]
    irr_l = irr.clone().requires_grad_(True)
    L = leaves
    nn = L["normal"] / L["normal"].pow(2).sum(1, keepdim=True).clamp(min=1e-20).sqrt()
    vv = L["view_dir"] / L["view_dir"].pow(2).sum(1, keepdim=True).clamp(min=1e-20).sqrt()
    nv_raw = (nn * vv).sum(1, keepdim=True)
    refl = 2 * nv_raw * nn - vv
    nv = nv_raw.clamp(min=1e-4)
    to_env = lambda x: torch.stack((x[:, 0], x[:, 2], -x[:, 1]), 1)  # z-up world -> y-up map
    flat = lambda x: x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])
    unflat = lambda x: x.reshape(b, h, w, -1).permute(0, 3, 1, 2)
    spec_v = unflat(cube_sample(env_l, flat(to_env(refl)), get_mip(flat(L["roughness"])[:, 0], m)))
    irr_v = unflat(cube_sample([irr_l], flat(to_env(nn))))
    ab = unflat(lut_bilinear(tex_of, flat(nv)[:, 0], flat(L["roughness"])[:, 0]))
    f0 = 0.04 * (1 - L["metallic"]) + L["metallic"] * L["albedo"]
    diffuse_light = (1 - L["occlusion"]) * irr_v + L["occlusion"] * L["indirect"]
    rgb = L["albedo"] * (1 - L["metallic"]) * diffuse_light + (f0 * ab[:, 0:1] + ab[:, 1:2]) * spec_v
    rgb = L["alpha"] * rgb + (1 - L["alpha"]) * background
    up = torch.randn(rgb.shape, generator=g, dtype=DT)
    rgb.backward(up)
    for k, v in dict(albedo=albedo, metallic=metallic, roughness=rough, normal=normal, view_dir=view, alpha=alpha,
                     occlusion=occl, indirect=indirect).items():
        put(f"shade/{k}", v)
        put(f"shade/grad_{k}", L[k].grad)
    put("shade/background", background.reshape(3))
    put("shade/out", rgb)
    put("shade/up", up)
    for i, l in enumerate(env_l):
        put(f"shade/grad_specular{i}", l.grad)
    put("shade/grad_irradiance", irr_l.grad)

    os.makedirs(out_dir, exist_ok=True)
    save_file(T, os.path.join(out_dir, "shading.safetensors"), metadata={"levels": str(m), "generator": "tests/reference/shading_reference.py"})


if __name__ == "__main__":
    main()
