#!/usr/bin/env python3
"""Fixtures for the triangle rasterizer of `lgaa-mesh` (`crates/mesh/src/raster/`).

Two independent references:

1. Forward (`fwd_random`, `fwd_sphere`): every pixel centre's ray is intersected with the mesh by
   trimesh's pure-numpy `ray_triangle_id` (plane intersection + barycentric test; a stand-in for
   its r-tree returns every triangle as a candidate). Rules mirrored: pinhole cameras in OpenCV
   axes (`p_c = R·p + t`, pixel (i, j) centred at (i + 0.5, j + 0.5)); a triangle with any vertex
   at camera z < 0.2 is not drawn in that view; both windings are drawn; the nearest hit by camera
   depth wins, ties to the lower triangle id. Stored per pixel: tri_id (−1 background),
   barycentrics (b0, b1, b2) and depth, and `mask` = 1 where the result is unambiguous: the pixel
   centre is at least 1 px from every projected edge of every drawn triangle and the two nearest
   hits (if two) differ in depth by more than 1e-6.

2. Antialiasing (`aa`): a dense PyTorch float64 transcription of nvdiffrast's analytic
   antialiasing (Laine et al. 2020, §4.3, `antialias.cu`) on the rasterization of part 1 (every
   pixel), differentiated by torch autograd: for every right and down neighbour pair with
   different tri_id, the front triangle (covered one, or smaller depth; ties to the second pixel),
   the silhouette test of its edges (no neighbour across the edge, or the neighbour's third vertex
   on the same screen side as the triangle's own), the crossing edge farthest towards the other
   pixel (must be a silhouette edge with |d across| >= |d along|), crossing distance dc within
   (−1/16, 1 + 1/16) clamped to [0, 1], alpha = s·(1/2 − dc), and alpha·(c1 − c0) added to the first
   pixel if alpha > 0 else to the second. Stored: the colour, a random upstream gradient `up`,
   the output and the gradients of Σ out·up with respect to colour and vertex positions.

Usage: mesh_raster_reference.py [--out DIR]
"""

import argparse
import math
import os

import numpy as np
import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import trimesh
from trimesh.ray import ray_triangle
from safetensors.torch import save_file

torch.set_num_threads(1)
DT = torch.float64
NEAR = 0.2
EDGE_MARGIN = 1.0
DEPTH_MARGIN = 1e-6
SLACK = 1.0 / 16.0
W, H = 64, 52


def look_at(centre, target, fov_deg, w, h, dcx=0.0, dcy=0.0):
    """World-to-camera (R, t) and intrinsics of a camera at `centre` looking at `target`, z-up."""
    centre = np.asarray(centre, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - centre
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    r_c2w = np.stack([right, down, fwd], axis=1)
    r = r_c2w.T
    t = -r @ centre
    f = 0.5 * w / math.tan(math.radians(fov_deg) / 2)
    return dict(r=r, t=t, fx=f, fy=f * 1.02, cx=0.5 * w + dcx, cy=0.5 * h + dcy)


def cam_tensor(cams):
    rows = []
    for c in cams:
        rows.append(np.concatenate([c["r"].reshape(-1), c["t"], [c["fx"], c["fy"], c["cx"], c["cy"]]]))
    return torch.tensor(np.stack(rows), dtype=DT)


class AllCandidates:
    """Duck-typed stand-in for trimesh's r-tree: every triangle is a candidate for every ray."""

    def __init__(self, tris):
        self.n = len(tris)
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        self.bounds = np.concatenate([lo - 1.0, hi + 1.0])

    def intersection(self, _bounds):
        return range(self.n)


def raycast(verts, faces, cam):
    """Per pixel: tri_id, barycentrics, depth and the unambiguity mask (module doc)."""
    pc = verts @ cam["r"].T + cam["t"]
    drawn = np.where((pc[faces][:, :, 2] >= NEAR).all(axis=1))[0]
    tris = verts[faces[drawn]]
    cx = cam["r"].T @ (-cam["t"])  # camera centre
    ii, jj = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([(ii - cam["cx"]) / cam["fx"], (jj - cam["cy"]) / cam["fy"], np.ones_like(ii)], -1)
    d_cam = d_cam.reshape(-1, 3)
    dirs = d_cam @ cam["r"]  # R^T d, row vectors
    origins = np.repeat(cx[None], len(dirs), 0)
    idx_tri, idx_ray, loc = ray_triangle.ray_triangle_id(
        tris, origins, dirs, tree=AllCandidates(tris), multiple_hits=True
    )
    n = W * H
    tri_id = np.full(n, -1, dtype=np.int64)
    bary = np.zeros((n, 3))
    depth = np.zeros(n)
    mask = np.ones(n, dtype=np.int64)
    z = (loc @ cam["r"].T + cam["t"])[:, 2]
    bc = trimesh.triangles.points_to_barycentric(tris[idx_tri], loc) if len(idx_tri) else np.zeros((0, 3))
    for p in range(n):
        hits = np.where(idx_ray == p)[0]
        if len(hits) == 0:
            continue
        order = sorted(hits, key=lambda h: (z[h], drawn[idx_tri[h]]))
        h0 = order[0]
        tri_id[p] = drawn[idx_tri[h0]]
        bary[p] = bc[h0]
        depth[p] = z[h0]
        if len(order) > 1 and abs(z[order[1]] - z[h0]) <= DEPTH_MARGIN * max(1.0, abs(z[h0])):
            mask[p] = 0
    # A pixel is ambiguous near an edge of its own triangle, or near an edge of a triangle whose
    # plane lies in front of its hit along the ray (that triangle might cover it), or, on the
    # background, near any edge.
    uv = np.stack([cam["fx"] * pc[:, 0] / pc[:, 2] + cam["cx"], cam["fy"] * pc[:, 1] / pc[:, 2] + cam["cy"]], -1)
    pix = np.stack([ii.reshape(-1), jj.reshape(-1)], -1)
    front = np.where(tri_id >= 0, depth, np.inf)
    for f_id in drawn:
        f = faces[f_id]
        p0, p1, p2 = pc[f[0]], pc[f[1]], pc[f[2]]
        nrm = np.cross(p1 - p0, p2 - p0)
        denom = d_cam @ nrm
        with np.errstate(divide="ignore", invalid="ignore"):
            zt = np.where(denom != 0, (p0 @ nrm) / denom, -np.inf)
        relevant = (tri_id == f_id) | (zt <= front * (1 + DEPTH_MARGIN)) | (tri_id < 0)
        for k in range(3):
            a, b = uv[f[k]], uv[f[(k + 1) % 3]]
            ab = b - a
            t = np.clip(((pix - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
            dist = np.linalg.norm(pix - (a + t[:, None] * ab), axis=1)
            mask[(dist < EDGE_MARGIN) & relevant] = 0
    return tri_id.reshape(H, W), bary.reshape(H, W, 3), depth.reshape(H, W), mask.reshape(H, W)


def opposite_table(faces):
    """Undirected edge -> the third vertices of the first two faces on it (distinct, face order)."""
    table = {}
    for f in faces.tolist():
        if len(set(f)) < 3:
            continue
        for k in range(3):
            a, b, o = f[(k + 1) % 3], f[(k + 2) % 3], f[k]
            e = table.setdefault((min(a, b), max(a, b)), [])
            if o not in e and len(e) < 2:
                e.append(o)
    return table


def across(table, a, b, own):
    e = table.get((min(a, b), max(a, b)), [])
    if own not in e:
        return -1
    others = [o for o in e if o != own]
    return others[0] if others else -1


def signbit(x):
    return torch.signbit(x)


def antialias_dense(color, pos, faces, cams, tri_id, depth):
    """The dense antialias: returns the output image (autograd tracks colour and positions)."""
    V, C = color.shape[0], color.shape[1]
    table = opposite_table(faces)
    F = len(faces)
    opp = torch.tensor(
        [[across(table, f[2], f[1], f[0]), across(table, f[0], f[2], f[1]), across(table, f[1], f[0], f[2])]
         for f in faces.tolist()],
        dtype=torch.long,
    ).reshape(F, 3)
    fcs = torch.tensor(faces, dtype=torch.long)
    out = color.clone()
    flat_out = out.reshape(V, C, H * W)
    flat_col = color.reshape(V, C, H * W)
    contribs = []
    for v in range(V):
        c = cams[v]
        R, t = torch.tensor(c["r"], dtype=DT), torch.tensor(c["t"], dtype=DT)
        P = pos @ R.T + t
        uvs = torch.stack([c["fx"] * P[:, 0] / P[:, 2] + c["cx"], c["fy"] * P[:, 1] / P[:, 2] + c["cy"]], -1)
        tid = torch.tensor(tri_id[v].reshape(-1), dtype=torch.long)
        dep = torch.tensor(depth[v].reshape(-1), dtype=DT)
        ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        ys, xs = ys.reshape(-1), xs.reshape(-1)
        for down in (False, True):
            ok = (ys + 1 < H) if down else (xs + 1 < W)
            q0 = (ys * W + xs)[ok]
            q1 = q0 + (W if down else 1)
            t0, t1 = tid[q0], tid[q1]
            keep = t0 != t1
            q0, q1, t0, t1 = q0[keep], q1[keep], t0[keep], t1[keep]
            tri = torch.where(t0 >= 0, t0, t1)
            both = (t0 >= 0) & (t1 >= 0)
            tri = torch.where(both, torch.where(dep[q0] < dep[q1], t0, t1), tri)
            use1 = tri == t1
            qc = torch.where(use1, q1, q0)
            centre = torch.stack([(qc % W).to(DT) + 0.5, (qc // W).to(DT) + 0.5], -1)
            fv = fcs[tri]  # [M, 3]
            p = uvs[fv] - centre[:, None, :]  # [M, 3, 2]
            ov = opp[tri]
            o = torch.where((ov >= 0)[..., None], uvs[ov.clamp(min=0)] - centre[:, None, :], p)

            def cross(a, b, cc):
                return (b[..., 0] - a[..., 0]) * (cc[..., 1] - a[..., 1]) - (cc[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])

            bb = cross(p[:, 0], p[:, 1], p[:, 2])
            sil = torch.stack(
                [signbit(cross(o[:, k], p[:, (k + 1) % 3], p[:, (k + 2) % 3])) == signbit(bb) for k in range(3)], -1
            )
            q = p.flip(-1) if down else p
            ds = torch.where(use1, -1.0, 1.0).to(DT)
            ratios, steep = [], []
            for k in range(3):
                a, b = q[:, (k + 1) % 3], q[:, (k + 2) % 3]
                dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
                crossing = (signbit(a[:, 1]) != signbit(b[:, 1])) & (dy != 0)
                safe = torch.where(crossing, dy, torch.ones_like(dy))
                r = ds * (a[:, 0] * dy - a[:, 1] * dx) / safe
                ratios.append(torch.where(crossing, r, torch.full_like(r, -math.inf)))
                steep.append(dy.abs() >= dx.abs())
            r = torch.stack(ratios, -1)
            rd = r.detach()
            di = torch.where(
                (rd[:, 2] > rd[:, 0]) & (rd[:, 2] > rd[:, 1]),
                torch.full_like(tri, 2),
                torch.where(rd[:, 1] > rd[:, 0], torch.full_like(tri, 1), torch.full_like(tri, 0)),
            )
            dc = r.gather(1, di[:, None])[:, 0]
            valid = (
                sil.gather(1, di[:, None])[:, 0]
                & torch.stack(steep, -1).gather(1, di[:, None])[:, 0]
                & (dc.detach() > -SLACK)
                & (dc.detach() < 1 + SLACK)
            )
            dc = torch.where(valid, dc, torch.zeros_like(dc)).clamp(0.0, 1.0)
            alpha = ds * (0.5 - dc)
            target = torch.where(alpha > 0, q0, q1)
            m = valid
            diff = flat_col[v][:, q1[m]] - flat_col[v][:, q0[m]]  # [C, M]
            contribs.append((v, target[m], alpha[m][None, :] * diff, int(m.sum())))
    flat_out = flat_out.clone()
    for v, tgt, val, _ in contribs:
        flat_out[v] = flat_out[v].index_add(1, tgt, val)
    return flat_out.reshape(V, C, H, W), sum(c[3] for c in contribs)


def scene_random(gen):
    n_tri = 22
    centres = (torch.rand(n_tri, 3, generator=gen, dtype=DT) - 0.5) * 1.0
    offs = torch.randn(n_tri, 3, 3, generator=gen, dtype=DT) * 0.3
    verts = (centres[:, None, :] + offs).reshape(-1, 3).numpy()
    faces = np.arange(3 * n_tri).reshape(n_tri, 3)
    cams = [
        look_at([2.4, -0.6, 0.9], [0, 0, 0], 40, W, H, 0.3, -0.2),
        look_at([-0.8, 2.2, -0.7], [0.05, 0, 0], 45, W, H),
    ]
    # A triangle with a vertex 0.1 in front of camera 0 (camera z < 0.2): skipped in that view.
    c0 = cams[0]
    near = c0["r"].T @ (np.array([0.02, 0.01, 0.1]) - c0["t"])
    extra = np.stack([near, [0.1, 0.2, 0.0], [-0.1, -0.2, 0.1]])
    verts = np.concatenate([verts, extra])
    faces = np.concatenate([faces, [[len(verts) - 3, len(verts) - 2, len(verts) - 1]]])
    return verts, faces, cams


def scene_sphere(gen):
    """A perturbed icosphere with a small box in front of part of it (occlusion edges)."""
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.55)
    v = ico.vertices * (1 + 0.08 * torch.randn(len(ico.vertices), 1, generator=gen, dtype=DT).numpy())
    box = trimesh.creation.box(extents=[0.3, 0.35, 0.25])
    bv = box.vertices + np.array([0.75, -0.1, 0.15])
    verts = np.concatenate([v, bv])
    faces = np.concatenate([ico.faces, box.faces + len(v)])
    cams = [
        look_at([2.6, -0.3, 0.5], [0, 0, 0], 38, W, H, -0.25, 0.15),
        look_at([1.2, 2.1, -1.0], [0, 0, 0], 42, W, H),
    ]
    return verts, faces, cams


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures"))
    args = ap.parse_args()
    gen = torch.Generator().manual_seed(20261231)
    tensors = {}
    scenes = {"fwd_random": scene_random(gen), "fwd_sphere": scene_sphere(gen)}
    raster = {}
    for name, (verts, faces, cams) in scenes.items():
        outs = [raycast(verts, faces, c) for c in cams]
        raster[name] = outs
        tensors[f"{name}/positions"] = torch.tensor(verts, dtype=DT)
        tensors[f"{name}/faces"] = torch.tensor(faces, dtype=torch.int64)
        tensors[f"{name}/cameras"] = cam_tensor(cams)
        tensors[f"{name}/size"] = torch.tensor([W, H], dtype=torch.int64)
        tensors[f"{name}/tri_id"] = torch.tensor(np.stack([o[0] for o in outs]), dtype=torch.int64)
        tensors[f"{name}/bary"] = torch.tensor(np.stack([o[1] for o in outs]), dtype=DT)
        tensors[f"{name}/depth"] = torch.tensor(np.stack([o[2] for o in outs]), dtype=DT)
        tensors[f"{name}/mask"] = torch.tensor(np.stack([o[3] for o in outs]), dtype=torch.int64)
        m = tensors[f"{name}/mask"]
        covered = (tensors[f"{name}/tri_id"] >= 0) & (m == 1)
        print(f"{name}: {int(m.sum())} of {m.numel()} pixels unambiguous, {int(covered.sum())} covered")

    # Antialiasing on the sphere scene's rasterization (every pixel).
    verts, faces, cams = scenes["fwd_sphere"]
    tri_id = np.stack([o[0] for o in raster["fwd_sphere"]])
    depth = np.stack([o[2] for o in raster["fwd_sphere"]])
    V, C = len(cams), 2
    color = torch.rand(V, C, H, W, generator=gen, dtype=DT).requires_grad_(True)
    pos = torch.tensor(verts, dtype=DT).requires_grad_(True)
    up = torch.randn(V, C, H, W, generator=gen, dtype=DT)
    out, count = antialias_dense(color, pos, faces, cams, tri_id, depth)
    (out * up).sum().backward()
    print(f"aa: {count} blending pairs")
    tensors["aa/color"] = color.detach()
    tensors["aa/up"] = up
    tensors["aa/out"] = out.detach()
    tensors["aa/grad_color"] = color.grad
    tensors["aa/grad_positions"] = pos.grad
    tensors["aa/pairs"] = torch.tensor([count], dtype=torch.int64)

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "mesh_raster.safetensors")
    save_file({k: v.contiguous() for k, v in tensors.items()}, path)
    print("wrote", path)


if __name__ == "__main__":
    main()
