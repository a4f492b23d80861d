#!/usr/bin/env python3
"""Fails when regenerated fixtures drift from the committed ones.

Usage: compare_fixtures.py [--report] COMMITTED_DIR FRESH_DIR

Every file the generators wrote into FRESH_DIR must be committed, and every file at the top of
COMMITTED_DIR must have been regenerated, except the inputs listed in INPUTS (subfolders hold
inputs too: example images, environment maps).
Files are compared by content, whatever generator wrote them:

- `.safetensors`: the same tensor names, dtypes, shapes and metadata; values as below;
- `.pt`, `.ckpt` (PyTorch zip checkpoints, Lightning's included): loaded with
  `torch.load(weights_only=True)`, the same nested structure, equal non-tensor leaves, tensors as
  below; a file that `weights_only` refuses (a deliberately unsafe pickle) is loaded with every
  unknown global replaced by a stub that records its name and arguments (nothing is constructed
  or run) and compared the same way;
- `.ply`: the same format, comments, elements, counts and property types; values as below;
- anything else (key lists `.txt`, JSON, ...): byte-identical.

Values. Integers and booleans exactly; floats with the Rust tests' metric
`|a − b| / (|b| + 0.01·max|b|)` per element: f64 at most 1e-10, f32 at most 1e-5, f16/bf16 at most
1e-3 — no looser than the Rust tests on the same data (their f32 bounds are 1e-5 and up) — unless
PER_ELEMENT_AT or BY_NORM below name the tensor with the Rust test's own bound. The generators draw
their random inputs CPU-independently (portable_random.py) and compute the f32 op references in
f64, so between torch's AVX2 and its portable (`ATEN_CPU_CAPABILITY=default`) kernels every
fixture agrees to 3e-14 in f64 and exactly in
f32 but for the LPIPS gradients; against the committed fixtures made on an AVX-512 machine the same
holds for those whose inputs did not change (measured once, 2026-12-24).

Exceptions: LPIPS's input gradients move by up to 1.4e-4 between AVX-512 and AVX2 (small elements
of a 13-conv backward), judged per element at the Rust test's 1e-3; a VGG ReLU pre-activation within
1e-5 of zero passes its gradient or not by the order of summation (one in an earlier fixture's
random image: relative L2 5.6e-3 between AVX-512 and AVX2), and the example images have exact max-pool ties:
those gradients are compared as a whole (relative L2 of the difference), as the Rust test does,
at its bounds.

--report prints each tensor's error instead of stopping at the bounds (to measure drift).
"""

import fnmatch
import glob
import os
import sys
import pickle

import torch
from safetensors import safe_open

PER_ELEMENT = {torch.float64: 1e-10, torch.float32: 1e-5, torch.float16: 1e-3, torch.bfloat16: 1e-3}

# (file:tensor pattern, per-element bound, why): the Rust test's own bound, where it is looser than
# the default above and the drift needs it.
PER_ELEMENT_AT = [
    ("lpips.safetensors:*/grad*", 1e-3, "13-conv backward, small elements; Rust: 1e-3"),
    ("lpips.safetensors:*/out", 1e-4, "Rust: 1e-4"),
    ("train.safetensors:*_f32*/norm*", 1e-6, "an f32 gradient norm stored as f64; Rust: 1e-6"),
    ("metrics_mask.safetensors:lpips_*", 1e-4, "LPIPS run in f32, stored as f64 (moved 1.3e-6 between two machines); Rust: 1e-4"),
]

# Committed files that no generator writes: inputs the generators read or check.
INPUTS = {
    "mvdream_sd21_ldm_keys.txt": "the released checkpoint's key list, read by inspect_reference.py",
    "splats_lgaa.ply": "written by our .ply writer; ply_reference.py checks its bytes",
}

# (file:tensor pattern, relative L2 bound, why). The Rust tests judge these by relative L2 at 1e-3
# (`tests/lpips_parity.rs`); drift measured across avx512/avx2/default: at most 1.2e-5.
BY_NORM = [
    ("lpips.safetensors:vgg_random/grad*", 1e-2, "VGG ReLUs at their kinks; Rust: relative L2 1e-2"),
    ("lpips.safetensors:*_examples/grad*", 1e-3, "max-pool ties of 8-bit images; Rust: relative L2 1e-3"),
]

REPORT = False


def rel_errors(x, y):
    """Per-element `|x − y| / (|y| + 0.01·max|y|)` in float64; equal values and NaN pairs are 0."""
    x, y = x.double().flatten(), y.double().flatten()
    finite = y[torch.isfinite(y)].abs()
    floor = 0.01 * (finite.max().item() if finite.numel() else 0.0) + 1e-300
    e = (x - y).abs() / (y.abs() + floor)
    same = (x == y) | (torch.isnan(x) & torch.isnan(y))
    e = torch.where(same, torch.zeros_like(e), e)
    # A NaN on one side only, or infinities of opposite sign, are infinitely wrong.
    return torch.nan_to_num(e, nan=float("inf"))


def compare_tensor(what, x, y, bad, report):
    if x.shape != y.shape or x.dtype != y.dtype:
        bad.append(f"{what}: {tuple(x.shape)} {x.dtype} vs {tuple(y.shape)} {y.dtype}")
        return
    if x.numel() == 0:
        return
    if not (x.is_floating_point() or x.is_complex()):
        if not torch.equal(x, y):
            i = int(torch.argmax((x != y).flatten().to(torch.int8)))
            bad.append(f"{what}: element {i}: committed {x.flatten()[i].item()} regenerated {y.flatten()[i].item()}")
        return
    for pattern, bound, why in BY_NORM:
        if fnmatch.fnmatchcase(what, pattern):
            xd, yd = x.double(), y.double()
            r = ((xd - yd).norm() / yd.norm().clamp_min(1e-300)).item()
            report.append((r / bound, what, f"relative L2 {r:.3e} (bound {bound:.0e}, {why})"))
            if not r <= bound:
                bad.append(f"{what}: relative L2 error {r:.3e} > {bound:.0e} ({why})")
            return
    bound = PER_ELEMENT.get(x.dtype, 1e-5)
    for pattern, at, _why in PER_ELEMENT_AT:
        if fnmatch.fnmatchcase(what, pattern):
            bound = at
            break
    e = rel_errors(x, y)
    i = int(torch.argmax(e))
    worst = e[i].item()
    report.append((worst / bound, what, f"worst element {i}: {worst:.3e} (bound {bound:.0e})"))
    if not worst <= bound:
        bad.append(
            f"{what}: element {i}: committed {x.flatten()[i].item()} regenerated {y.flatten()[i].item()} "
            f"(error {worst:.3e} > {bound:.0e})"
        )


def compare_safetensors(name, a_path, b_path, bad, report):
    with safe_open(a_path, "pt") as a, safe_open(b_path, "pt") as b:
        if a.metadata() != b.metadata():
            bad.append(f"{name}: metadata differs")
        ka, kb = set(a.keys()), set(b.keys())
        if ka != kb:
            bad.append(f"{name}: tensors differ: {sorted(ka ^ kb)[:5]}")
        for k in sorted(ka & kb):
            compare_tensor(f"{name}:{k}", a.get_tensor(k), b.get_tensor(k), bad, report)


def compare_tree(what, x, y, bad, report):
    """Nested dicts/lists/tuples of tensors and plain values, as `torch.load` returns them."""
    if type(x) is not type(y):
        bad.append(f"{what}: {type(x).__name__} vs {type(y).__name__}")
    elif isinstance(x, torch.Tensor):
        compare_tensor(what, x, y, bad, report)
    elif isinstance(x, dict):
        if list(x.keys()) != list(y.keys()):
            bad.append(f"{what}: keys differ: {sorted(set(map(str, x)) ^ set(map(str, y)))[:5]} (or their order)")
        for k in x:
            if k in y:
                compare_tree(f"{what}/{k}", x[k], y[k], bad, report)
    elif isinstance(x, (list, tuple)):
        if len(x) != len(y):
            bad.append(f"{what}: length {len(x)} vs {len(y)}")
        for i, (u, v) in enumerate(zip(x, y)):
            compare_tree(f"{what}/{i}", u, v, bad, report)
    elif x != y and not (isinstance(x, float) and x != x and y != y):
        bad.append(f"{what}: committed {x!r} regenerated {y!r}")


class _Stub:
    """Stands for an object of a global the safe loader does not know: records how it was built."""

    def __new__(cls, *args, **kw):
        obj = super().__new__(cls)
        obj._args, obj._state = args, None
        return obj

    def __init__(self, *args, **kw):
        pass

    def __setstate__(self, state):
        self._state = state


def _stub_class(name):
    return type(name, (_Stub,), {"_global": name})


def _rebuild_from_type(func, new_type, args, state):
    """torch's `_rebuild_from_type_v2` without the subclass: the plain tensor and the type's name."""
    return {"__subclass__": new_type._global, "tensor": func(*args), "state": state}


class _StubUnpickler(pickle.Unpickler):
    """Loads tensors as torch does and every other global as a `_Stub` (nothing is constructed,
    nothing is run): a deliberately unsafe pickle compares by its tensors and structure."""

    def find_class(self, module, name):
        if module == "torch._tensor" and name == "_rebuild_from_type_v2":
            return _rebuild_from_type
        real = (
            (module == "collections" and name in ("OrderedDict", "defaultdict"))
            or (module in ("builtins", "__builtin__") and name in ("dict", "list", "set", "tuple"))
            or (module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_parameter"))
            or (module == "torch" and (name.endswith("Storage") or name == "Size"))
            or (module == "torch" and isinstance(getattr(torch, name, None), torch.dtype))
        )
        return super().find_class(module, name) if real else _stub_class(f"{module}.{name}")


class _StubPickle:
    Unpickler = _StubUnpickler
    load = staticmethod(lambda f, **kw: _StubUnpickler(f, **kw).load())


def _tree(v):
    """A `_Stub`-holding object as plain dicts, lists and tensors for `compare_tree`."""
    if isinstance(v, _Stub):
        return {"__global__": v._global, "args": _tree(list(v._args)), "state": _tree(v._state)}
    if isinstance(v, type) and issubclass(v, _Stub):
        return {"__class__": v._global}
    if isinstance(v, dict):
        if any(isinstance(k, torch.Tensor) for k in v):  # an optimizer's state keyed by parameter
            return [[_tree(k), _tree(x)] for k, x in v.items()]
        return {k: _tree(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return type(v)(_tree(x) for x in v)
    return v


def compare_checkpoint(name, a_path, b_path, bad, report):
    try:
        a = torch.load(a_path, map_location="cpu", weights_only=True)
    except Exception:  # refused by the safe loader: a deliberately unsafe pickle
        load = lambda p: _tree(torch.load(p, map_location="cpu", weights_only=False, pickle_module=_StubPickle))
        compare_tree(name, load(a_path), load(b_path), bad, report)
        return
    b = torch.load(b_path, map_location="cpu", weights_only=True)
    compare_tree(name, a, b, bad, report)


def compare_ply(name, a_path, b_path, bad, report):
    from plyfile import PlyData

    a, b = PlyData.read(a_path), PlyData.read(b_path)
    if (a.text, a.byte_order, a.comments, a.obj_info) != (b.text, b.byte_order, b.comments, b.obj_info):
        bad.append(f"{name}: format, comments or obj_info differ")
    ea, eb = [e.name for e in a.elements], [e.name for e in b.elements]
    if ea != eb:
        bad.append(f"{name}: elements {ea} vs {eb}")
        return
    for x, y in zip(a.elements, b.elements):
        pa = [(p.name, str(p)) for p in x.properties]
        pb = [(p.name, str(p)) for p in y.properties]
        if pa != pb or x.count != y.count:
            bad.append(f"{name}:{x.name}: {x.count} × {pa} vs {y.count} × {pb}")
            continue
        for p, _ in pa:
            compare_tensor(
                f"{name}:{x.name}.{p}",
                torch.from_numpy(x.data[p].copy()),
                torch.from_numpy(y.data[p].copy()),
                bad,
                report,
            )


def compare_bytes(name, a_path, b_path, bad, report):
    with open(a_path, "rb") as f, open(b_path, "rb") as g:
        if f.read() != g.read():
            bad.append(f"{name}: contents differ")
    report.append((0.0, name, "byte-identical"))


COMPARERS = {
    ".safetensors": compare_safetensors,
    ".pt": compare_checkpoint,
    ".ckpt": compare_checkpoint,
    ".ply": compare_ply,
}


def top_files(d):
    return sorted(os.path.basename(p) for p in glob.glob(os.path.join(d, "*")) if os.path.isfile(p))


def main():
    args = sys.argv[1:]
    report_mode = "--report" in args
    args = [a for a in args if a != "--report"]
    committed, fresh = args
    made = top_files(fresh)
    have = [f for f in top_files(committed) if f != "README.md" and f not in INPUTS]
    if not have:
        sys.exit(f"no fixtures in {committed}")
    bad = [f"{f}: not regenerated" for f in have if f not in made]
    bad += [f"{f}: regenerated but not committed" for f in made if f not in have]
    report = []
    for name in have:
        if name not in made:
            continue
        ext = os.path.splitext(name)[1]
        before = len(bad)
        COMPARERS.get(ext, compare_bytes)(name, os.path.join(committed, name), os.path.join(fresh, name), bad, report)
        print(f"{name}: {'compared' if len(bad) == before else 'DRIFT'}")
    if report_mode:
        for score, what, msg in sorted(report, reverse=True)[:40]:
            print(f"{score:9.3e} {what}: {msg}")
    if bad:
        print("fixture drift:\n" + "\n".join(bad[:50]))
        sys.exit(1)
    print(f"{len(have)} fixture files match")


if __name__ == "__main__":
    main()
