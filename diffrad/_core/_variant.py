"""Variant selection. Never done at import time: the CLI and test fixtures call this."""

from __future__ import annotations

import sys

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
    _log_to_stderr(mi)
    return name


_APPENDERS = []  # the Python appenders Mitsuba's logger calls back: kept alive here


def _log_to_stderr(mi) -> None:
    """Mitsuba's log (its warnings about textures, say) on stderr: its own appender writes
    to stdout, where it broke ``--json`` output, which must be JSON alone."""
    logger = mi.logger()
    if logger is None:
        return
    current = [logger.appender(k) for k in range(logger.appender_count())]
    if any(getattr(a, "to_stderr", False) for a in current):
        return

    class StderrAppender(mi.Appender):
        to_stderr = True

        def append(self, level, text):
            sys.stderr.write(text + "\n")

        def log_progress(self, progress, name, formatted, eta, ptr=None):
            pass  # diffrad draws its own progress bars

    logger.clear_appenders()
    _APPENDERS.append(StderrAppender())
    logger.add_appender(_APPENDERS[-1])
