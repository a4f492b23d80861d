#!/usr/bin/env python3
"""Torch CPU fixtures for every engine op: inputs, output, a random upstream gradient, and the
gradient with respect to every float input.

One safetensors file per op family, `ops_<family>.safetensors`. Tensor keys are
`<case>/in<i>`, `<case>/out`, `<case>/up`, `<case>/grad<i>`; the `cases` metadata entry is a JSON
list of {name, op, args, dtype, views}. `views[i]`, when not null, is a permutation that the Rust
test applies to the stored (contiguous) input to obtain a non-contiguous view equal to the input
torch saw (torch also received that permuted view).

Usage: ops_reference.py [--out DIR]   (default: tests/fixtures next to this script's parent)
"""

import argparse
import json
import os

import torch
import portable_random  # noqa: F401  (CPU-independent random draws; before any draw)
import torch.nn.functional as F
from safetensors.torch import save_file

torch.manual_seed(0)
torch.set_num_threads(1)


class Family:
    def __init__(self, name):
        self.name = name
        self.tensors = {}
        self.cases = []

    def case(self, name, op, fn, inputs, args=None, dtype=torch.float64, views=None, grad=True):
        """inputs: list of tensors (already the values torch sees). views: per input, a
        permutation p such that the stored tensor s satisfies input = s.permute(p)."""
        assert name not in {c["name"] for c in self.cases}, name
        views = views or [None] * len(inputs)
        # Narrow cases take inputs rounded to their dtype but compute in float64 and round the
        # output and gradients once: torch's own float32 kernels sum in an order that depends on
        # the CPU's vector width (AVX-512, AVX2, NEON, none), which moves ill-conditioned elements
        # (a softmax gradient's cancelling terms) by more than the Rust tests allow. Rounded exact
        # values are the same on every CPU, and closer to what each of those computes.
        wide = dtype if dtype == torch.float64 else torch.float64
        stored_inputs, leaves = [], []
        for x in inputs:
            if x.is_floating_point():
                x = x.to(dtype).detach()
                stored_inputs.append(x)
                x = x.to(wide).detach()
                x.requires_grad_(grad)
            else:
                stored_inputs.append(x)
            leaves.append(x)
        out = fn(*leaves)
        key = f"{name}/"
        for i, (x, p) in enumerate(zip(stored_inputs, views)):
            stored = x.detach()
            if p is not None:
                inv = [0] * len(p)
                for j, d in enumerate(p):
                    inv[d] = j
                stored = stored.permute(inv)
                assert torch.equal(stored.permute(p), x.detach())
            self.tensors[key + f"in{i}"] = stored.contiguous().clone()
        narrow = lambda t: t.to(dtype) if t.dtype == wide and dtype != wide else t
        self.tensors[key + "out"] = narrow(out.detach()).contiguous().clone()
        has_grad = grad and out.is_floating_point() and any(x.requires_grad for x in leaves)
        if has_grad:
            up = torch.randn(out.shape, dtype=narrow(out.detach()).dtype)
            self.tensors[key + "up"] = up
            out.backward(up.to(out.dtype))
            for i, x in enumerate(leaves):
                if x.is_floating_point() and x.requires_grad:
                    g = x.grad if x.grad is not None else torch.zeros_like(x)
                    self.tensors[key + f"grad{i}"] = narrow(g.detach()).contiguous().clone()
        self.cases.append({
            "name": name, "op": op, "args": args or {}, "dtype": str(dtype).replace("torch.", ""),
            "views": views, "grad": has_grad,
        })

    def save(self, out_dir):
        path = os.path.join(out_dir, f"ops_{self.name}.safetensors")
        save_file(self.tensors, path, metadata={"cases": json.dumps(self.cases)})
        return path


def randn(*shape):
    return torch.randn(*shape, dtype=torch.float64)


def rand(lo, hi, *shape):
    return torch.rand(*shape, dtype=torch.float64) * (hi - lo) + lo


def elementwise():
    f = Family("elementwise")
    x = randn(3, 7)
    pos = rand(0.2, 3.0, 3, 7)
    unary = {
        "neg": (torch.neg, x, {}), "abs": (torch.abs, x, {}), "exp": (torch.exp, x, {}),
        "log": (torch.log, pos, {}), "sqrt": (torch.sqrt, pos, {}), "rsqrt": (torch.rsqrt, pos, {}),
        "sin": (torch.sin, x, {}), "cos": (torch.cos, x, {}), "tanh": (torch.tanh, x, {}),
        "sigmoid": (torch.sigmoid, x, {}), "relu": (torch.relu, x, {}), "silu": (F.silu, x, {}),
        "gelu": (F.gelu, x, {}), "gelu_tanh": (lambda t: F.gelu(t, approximate="tanh"), x, {}),
        "softplus": (lambda t: F.softplus(t, beta=2.0, threshold=3.0), x * 4, {"beta": 2.0, "threshold": 3.0}),
        "clamp": (lambda t: t.clamp(-0.5, 0.7), x, {"lo": -0.5, "hi": 0.7}),
        "powf": (lambda t: t.pow(2.5), pos, {"e": 2.5}),
        "sign": (torch.sign, x, {}),
        "add_scalar": (lambda t: t + 0.25, x, {"s": 0.25}),
        "mul_scalar": (lambda t: t * -1.5, x, {"s": -1.5}),
    }
    for dtype in (torch.float64, torch.float32):
        tag = "f64" if dtype == torch.float64 else "f32"
        for name, (fn, inp, args) in unary.items():
            f.case(f"{name}_{tag}", name, fn, [inp], args, dtype=dtype)
        # Non-contiguous input: a transposed view.
        f.case(f"exp_transposed_{tag}", "exp", torch.exp, [randn(5, 4).t()], dtype=dtype, views=[[1, 0]])
        a, b = randn(2, 3, 5), randn(3, 1)
        binary = {
            "add": torch.add, "sub": torch.sub, "mul": torch.mul, "div": torch.div,
            "maximum": torch.maximum, "minimum": torch.minimum,
        }
        for name, fn in binary.items():
            rhs = rand(0.5, 2.0, 3, 1) if name == "div" else b
            f.case(f"{name}_broadcast_{tag}", name, fn, [a, rhs], dtype=dtype)
        f.case(f"pow_broadcast_{tag}", "pow", torch.pow, [rand(0.5, 2.0, 4, 5), randn(5)], dtype=dtype)
        f.case(f"mul_both_broadcast_{tag}", "mul", torch.mul, [randn(4, 1, 3), randn(1, 5, 1)], dtype=dtype)
        f.case(f"add_strided_{tag}", "add", torch.add, [randn(6, 5).t(), randn(5, 6)], dtype=dtype, views=[[1, 0], None])
    # Odd sizes and a large enough tensor to take the parallel path.
    f.case("tanh_large_f32", "tanh", torch.tanh, [randn(257, 131)], dtype=torch.float32)
    f.case("mul_large_broadcast_f32", "mul", torch.mul, [randn(64, 33, 17), randn(33, 1)], dtype=torch.float32)
    # Comparisons and selection.
    a, b = torch.randint(-2, 3, (3, 4)).double(), torch.randint(-2, 3, (4,)).double()
    for name, fn in {"eq": torch.eq, "ne": torch.ne, "lt": torch.lt, "le": torch.le, "gt": torch.gt, "ge": torch.ge}.items():
        f.case(f"cmp_{name}", "cmp", lambda x, y, fn=fn: fn(x, y).double(), [a, b], {"cmp": name}, grad=False)
    cond = (torch.rand(3, 4) > 0.5).long()
    f.case("where", "where", lambda c, x, y: torch.where(c != 0, x, y), [cond, randn(3, 4), randn(4)])
    f.case("masked_fill", "masked_fill", lambda x, m: x.masked_fill(m != 0, 0.5), [randn(2, 3, 4), cond[0]], {"value": 0.5})
    return f


def reductions():
    f = Family("reduce")
    x = randn(3, 4, 5)
    for dtype in (torch.float64, torch.float32):
        tag = "f64" if dtype == torch.float64 else "f32"
        for axes in ([0], [1, 2], [0, 2], [0, 1, 2]):
            for keep in (False, True):
                ax = "".join(map(str, axes)) + ("k" if keep else "")
                args = {"axes": axes, "keepdim": keep}
                f.case(f"sum_{ax}_{tag}", "sum", lambda t: t.sum(axes, keep), [x], args, dtype)
                f.case(f"mean_{ax}_{tag}", "mean", lambda t: t.mean(axes, keep), [x], args, dtype)
                f.case(f"max_{ax}_{tag}", "max", lambda t: t.amax(axes, keep), [x], args, dtype)
                f.case(f"min_{ax}_{tag}", "min", lambda t: t.amin(axes, keep), [x], args, dtype)
                f.case(f"var_{ax}_{tag}", "var", lambda t: t.var(axes, keepdim=keep), [x], dict(args, unbiased=True), dtype)
                f.case(f"lse_{ax}_{tag}", "logsumexp", lambda t: t.logsumexp(axes, keep), [x], args, dtype)
        for axis in range(3):
            f.case(f"softmax_{axis}_{tag}", "softmax", lambda t: t.softmax(axis), [x * 3], {"axis": axis}, dtype)
            f.case(f"log_softmax_{axis}_{tag}", "log_softmax", lambda t: t.log_softmax(axis), [x * 3], {"axis": axis}, dtype)
        f.case(f"sum_transposed_{tag}", "sum", lambda t: t.sum([0], False), [randn(5, 6).t()], {"axes": [0], "keepdim": False}, dtype, views=[[1, 0]])
    f.case("var_biased_f64", "var", lambda t: t.var([1], unbiased=False), [x], {"axes": [1], "keepdim": False, "unbiased": False})
    f.case("argmax_1", "argmax", lambda t: t.argmax(1).double(), [x], {"axis": 1}, grad=False)
    f.case("softmax_large_f32", "softmax", lambda t: t.softmax(1), [randn(64, 1000) * 5], {"axis": 1}, torch.float32)
    return f


def linalg():
    f = Family("matmul")
    for dtype in (torch.float64, torch.float32):
        tag = "f64" if dtype == torch.float64 else "f32"
        f.case(f"mm_{tag}", "matmul", torch.matmul, [randn(7, 5), randn(5, 9)], dtype=dtype)
        f.case(f"bmm_broadcast_{tag}", "matmul", torch.matmul, [randn(2, 1, 4, 6), randn(3, 6, 5)], dtype=dtype)
        f.case(f"mm_transposed_{tag}", "matmul", torch.matmul, [randn(6, 4).t(), randn(3, 6).t()], dtype=dtype, views=[[1, 0], [1, 0]])
        f.case(f"mm_odd_{tag}", "matmul", torch.matmul, [randn(33, 65), randn(65, 17)], dtype=dtype)
    f.case("mm_large_f32", "matmul", torch.matmul, [randn(128, 256), randn(256, 96)], dtype=torch.float32)
    return f


def shapes():
    f = Family("shape")
    x = randn(2, 3, 4)
    f.case("permute", "permute", lambda t: t.permute(2, 0, 1).contiguous(), [x], {"dims": [2, 0, 1]})
    f.case("reshape", "reshape", lambda t: t.reshape(6, 4), [x], {"shape": [6, 4]})
    f.case("narrow", "narrow", lambda t: t.narrow(2, 1, 2), [x], {"dim": 2, "start": 1, "len": 2})
    f.case("broadcast_to", "broadcast_to", lambda t: t.expand(2, 3, 4), [randn(3, 1)], {"shape": [2, 3, 4]})
    f.case("cat", "cat", lambda a, b: torch.cat([a, b], 1), [x, randn(2, 2, 4)], {"dim": 1})
    f.case("stack", "stack", lambda a, b: torch.stack([a, b], 0), [x, randn(2, 3, 4)], {"dim": 0})
    idx = torch.tensor([2, 0, 2, 1])
    f.case("index_select", "index_select", lambda t, i: t.index_select(1, i), [x, idx], {"dim": 1})
    gidx = torch.randint(0, 3, (2, 2, 4))
    f.case("gather", "gather", lambda t, i: t.gather(1, i), [x, gidx], {"dim": 1})
    f.case("scatter_add", "scatter_add", lambda t, i, s: t.scatter_add(1, i, s), [x, gidx, randn(2, 2, 4)], {"dim": 1})
    f.case("cat_f32", "cat", lambda a, b: torch.cat([a, b], 0), [x, randn(1, 3, 4)], {"dim": 0}, dtype=torch.float32)
    return f


def conv():
    f = Family("conv")
    configs = [
        # name, x shape, w shape, stride, padding, dilation, groups
        ("3x3", (2, 3, 9, 8), (4, 3, 3, 3), 1, 1, 1, 1),
        ("stride2", (1, 4, 11, 10), (6, 4, 3, 3), 2, 1, 1, 1),
        ("dilation", (1, 2, 12, 9), (3, 2, 3, 3), 1, 2, 2, 1),
        ("groups", (2, 6, 7, 7), (9, 2, 3, 3), 1, 1, 1, 3),
        ("depthwise", (1, 4, 8, 8), (4, 1, 5, 5), 2, 2, 1, 4),
        ("1x1", (2, 5, 6, 7), (3, 5, 1, 1), 1, 0, 1, 1),
        ("rect", (1, 3, 10, 7), (2, 3, 3, 1), (2, 1), (1, 0), 1, 1),
    ]
    for dtype in (torch.float64, torch.float32):
        tag = "f64" if dtype == torch.float64 else "f32"
        for name, xs, ws, s, p, d, g in configs:
            pair = lambda v: list(v) if isinstance(v, tuple) else [v, v]
            args = {"stride": pair(s), "padding": pair(p), "dilation": pair(d), "groups": g}
            f.case(f"conv2d_{name}_{tag}", "conv2d",
                   lambda x, w, b: F.conv2d(x, w, b, s, p, d, g), [randn(*xs), randn(*ws), randn(ws[0])], args, dtype)
        f.case(f"conv2d_nobias_transposed_{tag}", "conv2d", lambda x, w: F.conv2d(x, w, None, 1, 1),
               [randn(2, 8, 7, 3).permute(0, 3, 1, 2), randn(4, 3, 3, 3)],
               {"stride": [1, 1], "padding": [1, 1], "dilation": [1, 1], "groups": 1}, dtype, views=[[0, 3, 1, 2], None])
        tconfigs = [
            ("s2", (1, 4, 5, 6), (4, 3, 3, 3), 2, 1, 1, 1, 1),
            ("groups", (2, 4, 4, 4), (4, 3, 3, 3), 2, 0, 0, 1, 2),
            ("dil", (1, 2, 5, 5), (2, 2, 3, 3), 1, 1, 0, 2, 1),
        ]
        for name, xs, ws, s, p, op_, d, g in tconfigs:
            args = {"stride": [s, s], "padding": [p, p], "output_padding": [op_, op_], "dilation": [d, d], "groups": g}
            f.case(f"conv_transpose2d_{name}_{tag}", "conv_transpose2d",
                   lambda x, w, b: F.conv_transpose2d(x, w, b, s, p, op_, g, d), [randn(*xs), randn(*ws), randn(ws[1] * g)], args, dtype)
    x = randn(2, 3, 9, 10)
    f.case("max_pool2d_k3s2p1", "max_pool2d", lambda t: F.max_pool2d(t, 3, 2, 1), [x], {"kernel": [3, 3], "stride": [2, 2], "padding": [1, 1]})
    f.case("max_pool2d_k2", "max_pool2d", lambda t: F.max_pool2d(t, 2, 2, 0), [x], {"kernel": [2, 2], "stride": [2, 2], "padding": [0, 0]})
    for cip in (True, False):
        f.case(f"avg_pool2d_k3s2p1_{cip}", "avg_pool2d", lambda t: F.avg_pool2d(t, 3, 2, 1, count_include_pad=cip), [x],
               {"kernel": [3, 3], "stride": [2, 2], "padding": [1, 1], "count_include_pad": cip})
    f.case("upsample_nearest2x", "upsample_nearest2x", lambda t: F.interpolate(t, scale_factor=2, mode="nearest"), [randn(2, 3, 4, 5)])
    for oh, ow in ((7, 9), (3, 4), (16, 5)):
        f.case(f"resize_bilinear_{oh}x{ow}", "resize_bilinear",
               lambda t: F.interpolate(t, size=(oh, ow), mode="bilinear", align_corners=False), [randn(2, 2, 6, 7)], {"out_h": oh, "out_w": ow})
    for mode, tmode in (("zero", "constant"), ("reflect", "reflect"), ("replicate", "replicate")):
        f.case(f"pad2d_{mode}", "pad2d", lambda t: F.pad(t, (2, 1, 3, 0), mode=tmode), [randn(2, 3, 5, 6)],
               {"pad": [2, 1, 3, 0], "mode": mode})
    return f


def norms():
    f = Family("norm")
    for dtype in (torch.float64, torch.float32):
        tag = "f64" if dtype == torch.float64 else "f32"
        f.case(f"group_norm_{tag}", "group_norm", lambda x, w, b: F.group_norm(x, 4, w, b, 1e-5),
               [randn(2, 8, 5, 3) * 2 + 1, randn(8), randn(8)], {"groups": 4, "eps": 1e-5}, dtype)
        f.case(f"group_norm_1d_{tag}", "group_norm", lambda x, w, b: F.group_norm(x, 3, w, b, 1e-6),
               [randn(3, 6, 10), randn(6), randn(6)], {"groups": 3, "eps": 1e-6}, dtype)
        f.case(f"layer_norm_{tag}", "layer_norm", lambda x, w, b: F.layer_norm(x, (12,), w, b, 1e-5),
               [randn(2, 5, 12) * 3, randn(12), randn(12)], {"normalized_len": 12, "eps": 1e-5}, dtype)
        f.case(f"layer_norm_2d_{tag}", "layer_norm", lambda x, w, b: F.layer_norm(x, (3, 4), w, b, 1e-5),
               [randn(4, 3, 4), randn(3, 4), randn(3, 4)], {"normalized_len": 12, "eps": 1e-5}, dtype)
        for causal in (False, True):
            name = f"sdpa_{'causal_' if causal else ''}{tag}"
            f.case(name, "sdpa", lambda q, k, v: F.scaled_dot_product_attention(q, k, v, is_causal=causal, scale=0.3),
                   [randn(2, 3, 37, 8), randn(2, 3, 37, 8), randn(2, 3, 37, 6)], {"scale": 0.3, "causal": causal}, dtype)
        f.case(f"sdpa_cross_{tag}", "sdpa", lambda q, k, v: F.scaled_dot_product_attention(q, k, v, scale=0.125),
               [randn(1, 2, 70, 16), randn(1, 2, 300, 16), randn(1, 2, 300, 16)], {"scale": 0.125, "causal": False}, dtype)
    return f


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    for fam in (elementwise(), reductions(), linalg(), shapes(), conv(), norms()):
        print(fam.save(a.out), len(fam.cases), "cases")


if __name__ == "__main__":
    main()
