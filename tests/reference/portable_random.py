"""Random draws that do not depend on the CPU.

torch draws float32 normals with SIMD code chosen at run time (AVX2 on x86-64, scalar elsewhere),
whose logarithms and cosines round differently: the same seed gives inputs that differ by up to
1e-3 relative on an AVX2 machine, an aarch64 one and one without SIMD (`ATEN_CPU_CAPABILITY=
default`), and the fixtures built from them drift far beyond any tolerance. float64 normals go
through the same scalar code everywhere, so importing this module (before any draw) makes every
float32/float16/bfloat16 normal draw — `torch.randn`, `randn_like`, `Tensor.normal_` and so
`nn.init.normal_` — a float64 draw rounded to the requested dtype. The same for `Tensor.uniform_`
on a range (`from + (to − from)·u` is fused on some CPUs only; module initialisations use it);
`torch.rand` on [0, 1) converts the generator's bits exactly and needs nothing.
"""

import torch

_randn = torch.randn
_normal_ = torch.Tensor.normal_
_uniform_ = torch.Tensor.uniform_
_NARROW = (torch.float32, torch.float16, torch.bfloat16)


def _wide(dtype):
    return dtype in _NARROW


def randn(*size, dtype=None, generator=None, **kw):
    dtype = dtype or torch.get_default_dtype()
    if not _wide(dtype):
        return _randn(*size, dtype=dtype, generator=generator, **kw)
    requires_grad = kw.pop("requires_grad", False)
    out = _randn(*size, dtype=torch.float64, generator=generator, **kw).to(dtype)
    return out.requires_grad_(requires_grad)


def randn_like(t, dtype=None, **kw):
    return randn(t.shape, dtype=dtype or t.dtype, device=kw.pop("device", t.device), **kw)


def normal_(self, mean=0.0, std=1.0, *, generator=None):
    if not _wide(self.dtype):
        return _normal_(self, mean, std, generator=generator)
    wide = torch.empty(self.shape, dtype=torch.float64, device=self.device)
    _normal_(wide, mean, std, generator=generator)
    with torch.no_grad():
        return self.copy_(wide)


def uniform_(self, a=0.0, b=1.0, *, generator=None):
    if not _wide(self.dtype):
        return _uniform_(self, a, b, generator=generator)
    wide = torch.empty(self.shape, dtype=torch.float64, device=self.device)
    _uniform_(wide, a, b, generator=generator)
    with torch.no_grad():
        return self.copy_(wide)


torch.randn = randn
torch.randn_like = randn_like
torch.Tensor.normal_ = normal_
torch.Tensor.uniform_ = uniform_
