#!/usr/bin/env python3
"""Fixtures for continuous remeshing (`crates/mesh/src/remesh/`): a float64 PyTorch transcription of
Profactor/continuous-remeshing `core/opt.py` (MeshOptimizer.step, remesh, lerp_unbiased) and
`core/remesh.py` (prepend_dummies, calc_edges, calc_edge_length, calc_face_normals,
calc_vertex_normals, calc_face_ref_normals, calc_face_collapses, collapse_edges, split_edges, pack,
flip_edges), statement by statement, keeping the reference's dummy vertex 0 / dummy face 0 layout.

Changes to the reference, each needed for a reproducible fixture:
- `torch_scatter.scatter_mean` / `scatter_max` are written with `index_add_` / `scatter_reduce_`
  (`amax`, include_self=True, the semantics of torch_scatter's `out=` argument);
- every `sort` / `argsort` is `stable=True` (the reference's unit tests do the same), so ties go to
  the lower index;
- the random edge choice of `calc_face_collapses` (`randint(0, 10).clamp_max(2)` over the faces'
  edges sorted by decreasing length) takes its integer from the SplitMix64 finaliser of
  `pass << 32 | face` (face counted without the dummy, pass = the optimizer's step), mod 10, instead
  of torch's generator;
- float64 throughout.

Scenes are redrawn (next seed) until every discrete decision along the run (split / shortness /
small-area / flipped-face / flip-normal thresholds, the order of distinct collapse priorities and
of a flagged face's edge lengths) is at least 1e-9 (relative) away from its threshold, so an f64
implementation with another summation order takes the same decisions.

Cases (10 steps each; random gradients per step): `plain` (remesh_interval 1000: steps only),
`global` (the example script's defaults), `local` (local edge length, gammas, betas[2], interval
2). Per case: `{case}/vertices0`, `{case}/faces0`, `{case}/grad{t}` (t = 1..10) and after each step
`{case}/vertices{t}`, `{case}/faces{t}`, `{case}/m1{t}`, `{case}/m2{t}`, `{case}/nu{t}`,
`{case}/ref_len{t}`; the settings as JSON in the metadata under the case name. And the single
operations on one jittered sphere: `ops/collapse_*`, `ops/split_*`, `ops/flip_*` (inputs, the
reference's result after `pack` / `remove_dummies`).

Usage: mesh_remesh_reference.py [--out DIR]
"""

import argparse
import json
import os

import torch
import trimesh
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
from safetensors.torch import save_file

torch.set_num_threads(1)
torch.set_default_dtype(torch.float64)
MARGIN = 1e-9
MASK64 = (1 << 64) - 1


class NearThreshold(Exception):
    pass


def near(a, b, what):
    """Raises when a value sits within MARGIN (relative) of its threshold (NaN entries ignored)."""
    a = torch.as_tensor(a)
    b = torch.as_tensor(b)
    d = (a - b).abs()
    lim = MARGIN * torch.maximum(a.abs(), b.abs()) + 1e-300
    bad = d <= lim
    bad &= ~(a.isnan() | b.isnan())
    if bool(bad.any()):
        raise NearThreshold(what)


def distinct_near(values, what):
    """Raises when two different values lie within MARGIN (relative) of each other."""
    v = values[~values.isnan()]
    v, _ = v.sort()
    if v.numel() < 2:
        return
    d = v[1:] - v[:-1]
    bad = (d > 0) & (d <= MARGIN * v[1:].abs().clamp_min(1e-300))
    if bool(bad.any()):
        raise NearThreshold(what)


def face_pick_draw(pass_, n_faces):
    """The integer that replaces randint(0, 10) per face (dummy included, face f >= 1 uses f - 1)."""
    out = [0]
    for f in range(n_faces - 1):
        z = ((pass_ << 32) | f) & MASK64
        z = (z + 0x9E3779B97F4A7C15) & MASK64
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
        z ^= z >> 31
        out.append(z % 10)
    return torch.tensor(out, dtype=torch.long)


# ---------------------------------------------------------------- core/remesh.py


def prepend_dummies(vertices, faces):
    V, D = vertices.shape
    vertices = torch.concat((torch.full((1, D), fill_value=torch.nan), vertices), dim=0)
    faces = torch.concat((torch.zeros((1, 3), dtype=torch.long), faces + 1), dim=0)
    return vertices, faces


def remove_dummies(vertices, faces):
    return vertices[1:], faces[1:] - 1


def calc_edges(faces, with_edge_to_face=False):
    F = faces.shape[0]
    face_edges = torch.stack((faces, faces.roll(-1, 1)), dim=-1)  # F,3,2
    full_edges = face_edges.reshape(F * 3, 2)
    sorted_edges, _ = full_edges.sort(dim=-1, stable=True)
    edges, full_to_unique = torch.unique(input=sorted_edges, sorted=True, return_inverse=True, dim=0)
    E = edges.shape[0]
    face_to_edge = full_to_unique.reshape(F, 3)
    if not with_edge_to_face:
        return edges, face_to_edge
    is_right = full_edges[:, 0] != sorted_edges[:, 0]
    edge_to_face = torch.zeros((E, 2, 2), dtype=torch.long)
    scatter_src = torch.cartesian_prod(torch.arange(0, F), torch.arange(0, 3))
    edge_to_face.reshape(2 * E, 2).scatter_(
        dim=0, index=(2 * full_to_unique + is_right)[:, None].expand(F * 3, 2), src=scatter_src
    )
    edge_to_face[0] = 0
    return edges, face_to_edge, edge_to_face


def calc_edge_length(vertices, edges):
    full_vertices = vertices[edges]
    a, b = full_vertices.unbind(dim=1)
    return torch.norm(a - b, p=2, dim=-1)


def calc_face_normals(vertices, faces, normalize=False):
    full_vertices = vertices[faces]
    v0, v1, v2 = full_vertices.unbind(dim=1)
    face_normals = torch.cross(v1 - v0, v2 - v0, dim=1)
    if normalize:
        face_normals = torch.nn.functional.normalize(face_normals, eps=1e-6, dim=1)
    return face_normals


def calc_vertex_normals(vertices, faces, face_normals=None):
    F = faces.shape[0]
    if face_normals is None:
        face_normals = calc_face_normals(vertices, faces)
    vertex_normals = torch.zeros((vertices.shape[0], 3, 3), dtype=vertices.dtype)
    vertex_normals.scatter_add_(dim=0, index=faces[:, :, None].expand(F, 3, 3), src=face_normals[:, None, :].expand(F, 3, 3))
    vertex_normals = vertex_normals.sum(dim=1)
    return torch.nn.functional.normalize(vertex_normals, eps=1e-6, dim=1)


def calc_face_ref_normals(faces, vertex_normals, normalize=False):
    full_normals = vertex_normals[faces]
    ref_normals = full_normals.sum(dim=1)
    if normalize:
        ref_normals = torch.nn.functional.normalize(ref_normals, eps=1e-6, dim=1)
    return ref_normals


def pack(vertices, faces):
    V = vertices.shape[0]
    used_faces = faces[:, 0] != 0
    used_faces[0] = True
    faces = faces[used_faces]
    used_vertices = torch.zeros(V, 3, dtype=torch.long)
    used_vertices.scatter_add_(dim=0, index=faces, src=torch.ones_like(faces))
    used_vertices = (used_vertices != 0).any(dim=1)
    used_vertices[0] = True
    vertices = vertices[used_vertices]
    ind = torch.zeros(V, dtype=torch.long)
    V1 = used_vertices.sum()
    ind[used_vertices] = torch.arange(0, V1)
    faces = ind[faces]
    return vertices, faces


def split_edges(vertices, faces, edges, face_to_edge, splits, pack_faces=True):
    V = vertices.shape[0]
    F = faces.shape[0]
    S = splits.sum().item()
    if S == 0:
        return vertices, faces
    edge_vert = torch.zeros_like(splits, dtype=torch.long)
    edge_vert[splits] = torch.arange(V, V + S, dtype=torch.long)
    side_vert = edge_vert[face_to_edge]
    split_edges_ = edges[splits]
    split_vertices = vertices[split_edges_].mean(dim=1)
    vertices = torch.concat((vertices, split_vertices), dim=0)
    side_split = side_vert != 0
    shrunk_faces = torch.where(side_split, side_vert, faces)
    new_faces = side_split[:, :, None] * torch.stack((faces, side_vert, shrunk_faces.roll(1, dims=-1)), dim=-1)
    faces = torch.concat((shrunk_faces, new_faces.reshape(F * 3, 3)))
    if pack_faces:
        mask = faces[:, 0] != 0
        mask[0] = True
        faces = faces[mask]
    return vertices, faces


def scatter_amax_(out, index, src):
    """torch_scatter.scatter_max(src, index, dim=0, out=out) for 1-D out / src."""
    out.scatter_reduce_(0, index, src, reduce="amax", include_self=True)
    return out


def collapse_edges(vertices, faces, edges, priorities):
    V = vertices.shape[0]
    _, order = priorities.sort(stable=True)
    rank = torch.zeros_like(order)
    rank[order] = torch.arange(0, len(rank))
    vert_rank = torch.zeros(V, dtype=torch.long)
    edge_rank = rank
    for i in range(3):
        scatter_amax_(vert_rank, edges.reshape(-1), edge_rank[:, None].expand(-1, 2).reshape(-1))
        edge_rank, _ = vert_rank[edges].max(dim=-1)
    candidates = edges[(edge_rank == rank).logical_and_(priorities > 0)]

    vert_connections = torch.zeros(V, dtype=torch.long)
    vert_connections[candidates[:, 0]] = 1
    edge_connections = vert_connections[edges].sum(dim=-1)
    vert_connections.scatter_add_(dim=0, index=edges.reshape(-1), src=edge_connections[:, None].expand(-1, 2).reshape(-1))
    vert_connections[candidates] = 0
    edge_connections = vert_connections[edges].sum(dim=-1)
    vert_connections.scatter_add_(dim=0, index=edges.reshape(-1), src=edge_connections[:, None].expand(-1, 2).reshape(-1))
    collapses = candidates[vert_connections[candidates[:, 1]] <= 2]

    vertices[collapses[:, 0]] = vertices[collapses].mean(dim=1)

    dest = torch.arange(0, V, dtype=torch.long)
    dest[collapses[:, 1]] = dest[collapses[:, 0]]
    faces = dest[faces]
    c0, c1, c2 = faces.unbind(dim=-1)
    collapsed = (c0 == c1).logical_or_(c1 == c2).logical_or_(c0 == c2)
    faces[collapsed] = 0
    return vertices, faces


def calc_face_collapses(vertices, faces, edges, face_to_edge, edge_length, face_normals, vertex_normals,
                        min_edge_length, draw, area_ratio=0.5, shortest_probability=0.8):
    E = edges.shape[0]
    ref_normals = calc_face_ref_normals(faces, vertex_normals, normalize=False)
    dots = (face_normals * ref_normals).sum(dim=-1)
    face_collapses = dots < 0
    near(dots[1:], 0.0, "flipped-face test")

    min_face_length = min_edge_length[faces].mean(dim=-1)
    min_area = min_face_length ** 2 * area_ratio
    nrm = face_normals.norm(dim=-1)
    near(nrm[1:], (min_area * 2)[1:], "small-face test")
    face_collapses.logical_or_(nrm < min_area * 2)
    face_collapses[0] = False

    face_length = edge_length[face_to_edge]
    randlim = round(2 / (1 - shortest_probability))
    assert randlim == 10
    rand_ind = draw.clamp_max(2)
    sort_ind = torch.argsort(face_length, dim=-1, descending=True, stable=True)
    local_ind = sort_ind.gather(dim=-1, index=rand_ind[:, None])
    for f in torch.nonzero(face_collapses)[:, 0].tolist():
        distinct_near(face_length[f], "a flagged face's edge lengths")

    edge_ind = face_to_edge.gather(dim=1, index=local_ind)[:, 0]
    edge_collapses = torch.zeros(E, dtype=torch.long)
    edge_collapses.scatter_add_(dim=0, index=edge_ind, src=face_collapses.long())
    return edge_collapses.bool()


def flip_edges(vertices, faces, edges, edge_to_face, with_border=True, with_normal_check=True):
    V = vertices.shape[0]
    E = edges.shape[0]
    vertex_degree = torch.zeros(V, dtype=torch.long)
    vertex_degree.scatter_add_(dim=0, index=edges.reshape(E * 2), src=torch.ones(E * 2, dtype=torch.long))
    neighbor_corner = (edge_to_face[:, :, 1] + 2) % 3
    neighbors = faces[edge_to_face[:, :, 0], neighbor_corner]
    edge_is_inside = neighbors.all(dim=-1)
    assert not with_border  # the remesh pass uses with_border=False
    neighbor_degrees = vertex_degree[neighbors]
    edge_degrees = vertex_degree[edges]
    loss_change = 2 + neighbor_degrees.sum(dim=-1) - edge_degrees.sum(dim=-1)
    candidates = torch.logical_and(loss_change < 0, edge_is_inside)
    loss_change = loss_change[candidates]
    if loss_change.shape[0] == 0:
        return
    edges_neighbors = torch.concat((edges[candidates], neighbors[candidates]), dim=-1)
    _, order = loss_change.sort(descending=True, stable=True)
    rank = torch.zeros_like(order)
    rank[order] = torch.arange(0, len(rank))
    vertex_rank = torch.zeros((V, 4), dtype=torch.long)
    vertex_rank.scatter_reduce_(0, edges_neighbors, rank[:, None].expand(-1, 4), reduce="amax", include_self=True)
    vertex_rank, _ = vertex_rank.max(dim=-1)
    neighborhood_rank, _ = vertex_rank[edges_neighbors].max(dim=-1)
    flip = rank == neighborhood_rank
    if with_normal_check:
        v = vertices[edges_neighbors]
        v = v - v[:, 0:1]
        e1 = v[:, 1]
        cl = v[:, 2]
        cr = v[:, 3]
        n = torch.cross(e1, cl, dim=-1) + torch.cross(cr, e1, dim=-1)
        d1 = torch.sum(n * torch.cross(cr, cl, dim=-1), dim=-1)
        d2 = torch.sum(n * torch.cross(cl - e1, cr - e1, dim=-1), dim=-1)
        near(d1[flip], 0.0, "flip normal check 1")
        near(d2[flip], 0.0, "flip normal check 2")
        flip.logical_and_(d1 > 0)
        flip.logical_and_(d2 > 0)
    flip_edges_neighbors = edges_neighbors[flip]
    flip_edge_to_face = edge_to_face[candidates, :, 0][flip]
    flip_faces = flip_edges_neighbors[:, [[0, 3, 2], [1, 2, 3]]]
    faces.scatter_(dim=0, index=flip_edge_to_face.reshape(-1, 1).expand(-1, 3), src=flip_faces.reshape(-1, 3))


# ---------------------------------------------------------------- core/opt.py


@torch.no_grad()
def remesh(vertices_etc, faces, min_edgelen, max_edgelen, flip, pass_, max_vertices=1e6):
    vertices_etc, faces = prepend_dummies(vertices_etc, faces)
    vertices = vertices_etc[:, :3]
    nan_tensor = torch.tensor([torch.nan])
    min_edgelen = torch.concat((nan_tensor, min_edgelen))
    max_edgelen = torch.concat((nan_tensor, max_edgelen))

    edges, face_to_edge = calc_edges(faces)
    edge_length = calc_edge_length(vertices, edges)
    face_normals = calc_face_normals(vertices, faces, normalize=False)
    vertex_normals = calc_vertex_normals(vertices, faces, face_normals)
    draw = face_pick_draw(pass_, faces.shape[0])
    face_collapse = calc_face_collapses(vertices, faces, edges, face_to_edge, edge_length, face_normals,
                                        vertex_normals, min_edgelen, draw, area_ratio=0.5)
    min_mean = min_edgelen[edges].mean(dim=-1)
    near(edge_length[1:], min_mean[1:], "shortness threshold")
    shortness = (1 - edge_length / min_mean).clamp_min_(0)
    priority = face_collapse.double() + shortness
    distinct_near(priority[1:][priority[1:] > 0], "collapse priority order")
    vertices_etc, faces = collapse_edges(vertices_etc, faces, edges, priority)

    if vertices.shape[0] < max_vertices:
        edges, face_to_edge = calc_edges(faces)
        vertices = vertices_etc[:, :3]
        edge_length = calc_edge_length(vertices, edges)
        max_mean = max_edgelen[edges].mean(dim=-1)
        near(edge_length[1:], max_mean[1:], "split threshold")
        splits = edge_length > max_mean
        vertices_etc, faces = split_edges(vertices_etc, faces, edges, face_to_edge, splits, pack_faces=False)

    vertices_etc, faces = pack(vertices_etc, faces)
    vertices = vertices_etc[:, :3]

    if flip:
        edges, _, edge_to_face = calc_edges(faces, with_edge_to_face=True)
        flip_edges(vertices, faces, edges, edge_to_face, with_border=False)

    return remove_dummies(vertices_etc, faces)


def lerp_unbiased(a, b, weight, step):
    c_prev = 1 - weight ** (step - 1)
    c = 1 - weight ** step
    a_weight = weight * c_prev / c
    b_weight = (1 - weight) / c
    a.mul_(a_weight).add_(b, alpha=b_weight)


class MeshOptimizer:
    def __init__(self, vertices, faces, lr=0.3, betas=(0.8, 0.8, 0), gammas=(0, 0, 0), nu_ref=0.3,
                 edge_len_lims=(.01, .15), edge_len_tol=.5, gain=.2, laplacian_weight=.02, ramp=1,
                 grad_lim=10., remesh_interval=1, local_edgelen=True):
        self._faces = faces
        self._lr = lr
        self._betas = betas
        self._gammas = gammas
        self._nu_ref = nu_ref
        self._edge_len_lims = edge_len_lims
        self._edge_len_tol = edge_len_tol
        self._gain = gain
        self._laplacian_weight = laplacian_weight
        self._ramp = ramp
        self._grad_lim = grad_lim
        self._remesh_interval = remesh_interval
        self._local_edgelen = local_edgelen
        self._step = 0
        V = vertices.shape[0]
        self._vertices_etc = torch.zeros([V, 9])
        self._split_vertices_etc()
        self._vertices.copy_(vertices)
        self._ref_len.fill_(edge_len_lims[1])

    def _split_vertices_etc(self):
        self._vertices = self._vertices_etc[:, :3]
        self._m2 = self._vertices_etc[:, 3]
        self._nu = self._vertices_etc[:, 4]
        self._m1 = self._vertices_etc[:, 5:8]
        self._ref_len = self._vertices_etc[:, 8]
        with_gammas = any(g != 0 for g in self._gammas)
        self._smooth = self._vertices_etc[:, :8] if with_gammas else self._vertices_etc[:, :3]

    @torch.no_grad()
    def step(self, vertices_grad):
        eps = 1e-8
        self._step += 1
        edges, _ = calc_edges(self._faces)
        E = edges.shape[0]
        edge_smooth = self._smooth[edges]
        neighbor_smooth = torch.zeros_like(self._smooth)
        # torch_scatter.scatter_mean(src, index, dim=0, out=neighbor_smooth)
        src = edge_smooth.flip(dims=[1]).reshape(E * 2, -1)
        index = edges.reshape(E * 2)
        neighbor_smooth.index_add_(0, index, src)
        count = torch.zeros(neighbor_smooth.shape[0]).index_add_(0, index, torch.ones(E * 2))
        neighbor_smooth /= count.clamp_min(1)[:, None]

        if self._gammas[0]:
            self._m1.lerp_(neighbor_smooth[:, 5:8], self._gammas[0])
        if self._gammas[1]:
            self._m2.lerp_(neighbor_smooth[:, 3], self._gammas[1])
        if self._gammas[2]:
            self._nu.lerp_(neighbor_smooth[:, 4], self._gammas[2])

        laplace = self._vertices - neighbor_smooth[:, :3]
        grad = torch.addcmul(vertices_grad, laplace, self._nu[:, None], value=self._laplacian_weight)

        if self._step > 1:
            grad_lim = self._m1.abs().mul_(self._grad_lim)
            grad.clamp_(min=-grad_lim, max=grad_lim)

        lerp_unbiased(self._m1, grad, self._betas[0], self._step)
        lerp_unbiased(self._m2, (grad ** 2).sum(dim=-1), self._betas[1], self._step)

        velocity = self._m1 / self._m2[:, None].sqrt().add_(eps)
        speed = velocity.norm(dim=-1)

        if self._betas[2]:
            lerp_unbiased(self._nu, speed, self._betas[2], self._step)
        else:
            self._nu.copy_(speed)

        ramped_lr = self._lr * min(1, self._step * (1 - self._betas[0]) / self._ramp)
        self._vertices.add_(velocity * self._ref_len[:, None], alpha=-ramped_lr)

        if self._step % self._remesh_interval == 0:
            if self._local_edgelen:
                len_change = (1 + (self._nu - self._nu_ref) * self._gain)
            else:
                len_change = (1 + (self._nu.mean() - self._nu_ref) * self._gain)
            self._ref_len *= len_change
            self._ref_len.clamp_(*self._edge_len_lims)

    def remesh(self, flip=True):
        min_edge_len = self._ref_len * (1 - self._edge_len_tol)
        max_edge_len = self._ref_len * (1 + self._edge_len_tol)
        self._vertices_etc, self._faces = remesh(self._vertices_etc, self._faces, min_edge_len, max_edge_len,
                                                 flip, self._step)
        self._split_vertices_etc()


# ---------------------------------------------------------------- scenes

DEFAULTS = dict(lr=0.3, betas=[0.8, 0.8, 0.0], gammas=[0.0, 0.0, 0.0], nu_ref=0.3, edge_len_lims=[0.01, 0.15],
                edge_len_tol=0.5, gain=0.2, laplacian_weight=0.02, ramp=1.0, grad_lim=10.0, remesh_interval=1,
                local_edgelen=False)
CASES = {
    "plain": dict(DEFAULTS, remesh_interval=1000),
    "global": dict(DEFAULTS),
    "local": dict(DEFAULTS, local_edgelen=True, gammas=[0.3, 0.2, 0.1], betas=[0.8, 0.8, 0.5], remesh_interval=2),
}
STEPS = 10


def jittered_sphere(gen, subdivisions, radius, jitter):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = torch.tensor(m.vertices, dtype=torch.float64)
    v = v + jitter * torch.randn(v.shape, dtype=torch.float64, generator=gen)
    return v, torch.tensor(m.faces, dtype=torch.long)


def gradient(gen, v):
    """A pull toward the sphere of radius 0.3 plus noise."""
    r = v.norm(dim=-1, keepdim=True)
    return (r - 0.3) * v / r + 0.3 * torch.randn(v.shape, dtype=torch.float64, generator=gen)


def run_case(name, settings, seed):
    gen = torch.Generator().manual_seed(seed)
    v0, f0 = jittered_sphere(gen, 1, 0.35, 0.01)
    opt = MeshOptimizer(v0.clone(), f0.clone(), **{k: tuple(x) if isinstance(x, list) else x for k, x in settings.items()})
    out = {f"{name}/vertices0": v0, f"{name}/faces0": f0}
    for t in range(1, STEPS + 1):
        g = gradient(gen, opt._vertices)
        out[f"{name}/grad{t}"] = g.clone()
        opt.step(g)
        if t % settings["remesh_interval"] == 0:
            opt.remesh()
        out[f"{name}/vertices{t}"] = opt._vertices.clone()
        out[f"{name}/faces{t}"] = opt._faces.clone()
        out[f"{name}/m1{t}"] = opt._m1.clone()
        out[f"{name}/m2{t}"] = opt._m2.clone()
        out[f"{name}/nu{t}"] = opt._nu.clone()
        out[f"{name}/ref_len{t}"] = opt._ref_len.clone()
    return out


def run_ops(seed):
    """The single operations on a jittered sphere (positions only, no optimizer state)."""
    gen = torch.Generator().manual_seed(seed)
    v0, f0 = jittered_sphere(gen, 2, 0.5, 0.01)
    out = {"ops/vertices": v0, "ops/faces": f0}
    # collapse with given priorities (edges without the dummy, in calc_edges order)
    vd, fd = prepend_dummies(v0.clone(), f0.clone())
    edges, _ = calc_edges(fd)
    pri = torch.rand(edges.shape[0] - 1, generator=gen, dtype=torch.float64) * 1.5 - 0.5
    distinct_near(pri, "op priorities")
    pri_d = torch.concat((torch.tensor([torch.nan]), pri))
    vc, fc = collapse_edges(vd.clone(), fd.clone(), edges, pri_d)
    vc, fc = pack(vc, fc)
    vc, fc = remove_dummies(vc, fc)
    out["ops/collapse_priorities"] = pri
    out["ops/collapse_vertices"] = vc
    out["ops/collapse_faces"] = fc
    # split a random third of the edges
    edges, face_to_edge = calc_edges(fd)
    splits = torch.rand(edges.shape[0], generator=gen, dtype=torch.float64) < 1 / 3
    splits[0] = False
    vs, fs = split_edges(vd.clone(), fd.clone(), edges, face_to_edge, splits, pack_faces=False)
    vs, fs = pack(vs, fs)
    out["ops/split_mask"] = splits[1:].to(torch.long)
    vs_, fs_ = remove_dummies(vs, fs)
    out["ops/split_vertices"] = vs_
    out["ops/split_faces"] = fs_
    # flip on the split mesh (irregular valences)
    fflip = fs.clone()
    edges, _, edge_to_face = calc_edges(fflip, with_edge_to_face=True)
    flip_edges(vs[:, :3], fflip, edges, edge_to_face, with_border=False)
    out["ops/flip_faces"] = remove_dummies(vs, fflip)[1]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "fixtures"))
    args = ap.parse_args()
    tensors, meta = {}, {}
    for base, (name, settings) in enumerate(CASES.items()):
        seed = 0
        while True:
            try:
                tensors.update(run_case(name, settings, 100 * (base + 1) + seed))
                break
            except NearThreshold as e:
                print(f"{name}: seed {seed} too close to a threshold ({e}), redrawing")
                seed += 1
        meta[name] = json.dumps(settings, sort_keys=True)
    seed = 0
    while True:
        try:
            tensors.update(run_ops(777 + seed))
            break
        except NearThreshold as e:
            print(f"ops: seed {seed} too close to a threshold ({e}), redrawing")
            seed += 1
    tensors = {k: v.contiguous() for k, v in tensors.items()}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "mesh_remesh.safetensors")
    save_file(tensors, path, metadata=meta)
    for name in CASES:
        V = tensors[f"{name}/vertices{STEPS}"].shape[0]
        F = tensors[f"{name}/faces{STEPS}"].shape[0]
        print(f"{name}: V {tensors[f'{name}/vertices0'].shape[0]} -> {V}, F -> {F}")
    print(f"wrote {path} ({os.path.getsize(path)} bytes)")


if __name__ == "__main__":
    main()
