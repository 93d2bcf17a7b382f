"""Variant selection. Never done at import time: the CLI and test fixtures call this."""

from __future__ import annotations

from ._errors import OptionError
from ._llvm import ensure_libllvm

DEFAULT_VARIANT = "llvm_ad_rgb"
SUPPORTED = ("llvm_ad_rgb", "cuda_ad_rgb", "llvm_rgb", "cuda_rgb")


def set_variant(name: str = DEFAULT_VARIANT) -> str:
    """Select a Mitsuba variant, finding a usable libLLVM first for LLVM variants."""
    if name not in SUPPORTED:
        raise OptionError("variant", f"choose one of {', '.join(SUPPORTED)}", name)
    if name.startswith("llvm"):
        ensure_libllvm()
    import drjit as dr
    import mitsuba as mi

    if name not in mi.variants():
        raise OptionError("variant", "is not compiled into this Mitsuba build", name)
    backend = dr.JitBackend.LLVM if name.startswith("llvm") else dr.JitBackend.CUDA
    if not dr.has_backend(backend):
        what = "libLLVM" if name.startswith("llvm") else "a CUDA GPU and driver"
        raise OptionError("variant", f"Dr.Jit found no {what} on this machine", name)
    mi.set_variant(name)
    return name
