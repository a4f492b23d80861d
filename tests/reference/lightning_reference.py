#!/usr/bin/env python3
"""Lightning-style `.ckpt` fixtures for the restricted unpickler (written by torch.save, as
PyTorch Lightning's `trainer.save_checkpoint` does), independently of the Rust reader:

- models_ckpt_lightning.ckpt: `{"state_dict", "callbacks", "hyper_parameters", "optimizer_states",
  "lr_schedulers", "epoch", "global_step", ...}` where the callbacks are instances of classes
  defined here (`__main__.EmaCallback`, and a torch Adam optimizer object), the hyper-parameters
  hold an `argparse.Namespace`, an instance of `__main__.RunConfig` and the class
  `torch.optim.adam.Adam` itself, and `optimizer_states` / `lr_schedulers` are the state dicts of
  a real Adam after two steps and of a StepLR. The reader must return every tensor (the weights
  and the optimizer's moments) without constructing any of those objects;
- models_ckpt_lightning_expected.safetensors: every tensor of that file under its flattened key
  (nested dict keys joined with '.'), and in its metadata the `module.name` of every object the
  reader must skip, with its key;
- models_ckpt_lightning_evil.ckpt: the same layout, but one state_dict tensor is an instance of a
  tensor subclass defined here, which torch pickles through `torch._tensor._rebuild_from_type_v2`
  (a rebuild through a global the reader does not know: it must be refused by name);
- models_ckpt_lightning_code.ckpt: a state_dict entry whose `__reduce__` is `os.system(...)`
  (pickled as `posix.system` on Linux): refused by name, never run.

Usage: lightning_reference.py [--out DIR]   (default: tests/fixtures)
"""

import argparse
import json
import os

import torch
from safetensors.torch import save_file


class EmaCallback:
    """Stands for a user callback pickled into the checkpoint (`__main__.EmaCallback`)."""

    def __init__(self):
        self.decay = 0.999
        self.every_n_steps = 4
        self.history = [0.5, 0.25]


class RunConfig:
    """Stands for a custom hyper-parameter object (`__main__.RunConfig`)."""

    def __init__(self):
        self.lr = 1e-3
        self.layers = {"width": 8, "depth": 2}


class TaggedTensor(torch.Tensor):
    """A tensor subclass: torch pickles it through `torch._tensor._rebuild_from_type_v2`."""


class Shell:
    """An object whose unpickling would run a shell command."""

    def __reduce__(self):
        return (os.system, ("echo this must never run",))


def flatten(prefix, v, out):
    """Every tensor under its key as the reader names it (dict keys joined by '.')."""
    if isinstance(v, torch.Tensor):
        out[prefix] = v.detach().contiguous().clone()
    elif isinstance(v, dict):
        for k, x in v.items():
            flatten(f"{prefix}.{k}" if prefix else str(k), x, out)
    elif isinstance(v, (list, tuple)):
        for i, x in enumerate(v):
            flatten(f"{prefix}.{i}" if prefix else str(i), x, out)


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "fixtures"))
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    g = torch.Generator().manual_seed(3)
    m = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.SiLU(), torch.nn.Linear(4, 2))
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g))
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    x = torch.randn(5, 3, generator=g)
    for _ in range(2):
        opt.zero_grad()
        m(x).square().mean().backward()
        opt.step()
        sched.step()
    sd = m.state_dict()
    ckpt = {
        "epoch": 2,
        "global_step": 2,
        "pytorch-lightning_version": "2.4.0",
        "state_dict": sd,
        "loops": {"fit_loop": {"epoch_progress": {"total": {"ready": 2}}}},
        "callbacks": {
            "EmaCallback": EmaCallback(),
            "ModelCheckpoint{'monitor': 'loss'}": {"best_model_score": torch.tensor(0.125), "best_model_path": "best.ckpt"},
            "optimizer_object": opt,
        },
        "optimizer_states": [opt.state_dict()],
        "lr_schedulers": [sched.state_dict()],
        "hyper_parameters": {
            "args": argparse.Namespace(lr=1e-3, name="tiny"),
            "config": RunConfig(),
            "optimizer_class": torch.optim.Adam,
        },
    }
    torch.save(ckpt, os.path.join(a.out, "models_ckpt_lightning.ckpt"))

    expected = {}
    flatten("", ckpt, expected)
    ignored = {
        "callbacks.EmaCallback": "__main__.EmaCallback",
        "callbacks.optimizer_object": "torch.optim.adam.Adam",
        "hyper_parameters.args": "argparse.Namespace",
        "hyper_parameters.config": "__main__.RunConfig",
        "hyper_parameters.optimizer_class": "torch.optim.adam.Adam",
    }
    save_file(expected, os.path.join(a.out, "models_ckpt_lightning_expected.safetensors"),
              metadata={"ignored": json.dumps(ignored, sort_keys=True)})

    evil = dict(ckpt, state_dict=dict(sd))
    evil["state_dict"]["0.weight"] = sd["0.weight"].clone().as_subclass(TaggedTensor)
    torch.save(evil, os.path.join(a.out, "models_ckpt_lightning_evil.ckpt"))

    code = dict(ckpt, state_dict=dict(sd))
    code["state_dict"]["2.bias"] = Shell()
    torch.save(code, os.path.join(a.out, "models_ckpt_lightning_code.ckpt"))


if __name__ == "__main__":
    main()
