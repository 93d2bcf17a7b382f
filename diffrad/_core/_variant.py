"""Variant selection. Never done at import time: the CLI and test fixtures call this."""

from __future__ import annotations

from ._errors import DiffradError
from ._llvm import ensure_libllvm

DEFAULT_VARIANT = "llvm_ad_rgb"
SUPPORTED = ("llvm_ad_rgb", "cuda_ad_rgb", "llvm_rgb", "cuda_rgb")


def set_variant(name: str = DEFAULT_VARIANT) -> str:
    """Select a Mitsuba variant, finding a usable libLLVM first for LLVM variants."""
    if name not in SUPPORTED:
        raise DiffradError(f"--variant {name!r}: choose one of {', '.join(SUPPORTED)}")
    if name.startswith("llvm"):
        ensure_libllvm()
    import drjit as dr
    import mitsuba as mi

    if name not in mi.variants():
        raise DiffradError(f"--variant {name!r} is not compiled into this Mitsuba build")
    backend = dr.JitBackend.LLVM if name.startswith("llvm") else dr.JitBackend.CUDA
    if not dr.has_backend(backend):
        what = "libLLVM" if name.startswith("llvm") else "a CUDA GPU and driver"
        raise DiffradError(f"--variant {name!r}: Dr.Jit found no {what} on this machine")
    mi.set_variant(name)
    return name
