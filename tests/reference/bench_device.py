"""The device of the PyTorch benchmark twins (bench_torch.py, bench_step_torch.py): `cpu`, or `cuda`
in float32 without TF32 (as the wgpu kernels compute), made the default device; and the
synchronisation that ends each timed run there."""

import torch


def use(device):
    if device == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: torch sees no CUDA device")
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    torch.set_default_device(device)


def sync():
    if torch.get_default_device().type == "cuda":
        torch.cuda.synchronize()
