"""Locate a libLLVM that Dr.Jit's LLVM backend can use (>= 16).

Debian 12's default LLVM 15 aborts in Dr.Jit ("Cannot select: fminimum"), so we pick the
newest library of version 16 or later unless ``DRJIT_LIBLLVM_PATH`` is already set.
"""

from __future__ import annotations

import glob
import os
import re
import sys

MIN_VERSION = 16
_PATTERNS = (
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib/*-linux-gnu/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
    "/usr/local/opt/llvm/lib/libLLVM*.dylib",
)
_VERSION = re.compile(r"(?:llvm-|libLLVM-?|\.so\.)(\d+)")

INSTALL_HINT = (
    "no libLLVM >= 16 found for Dr.Jit's LLVM backend: install one "
    "(Debian/Ubuntu: apt-get install libllvm19) or set DRJIT_LIBLLVM_PATH"
)


def _version(path: str) -> int | None:
    found = [int(m) for m in _VERSION.findall(path)]
    return max(found) if found else None


def find_libllvm() -> str | None:
    """Return the path of the newest libLLVM >= 16 on this machine, or None."""
    best: tuple[int, str] | None = None
    for pattern in _PATTERNS:
        for path in glob.glob(pattern):
            version = _version(path)
            if version is None or version < MIN_VERSION or not os.path.isfile(path):
                continue
            if best is None or version > best[0]:
                best = (version, path)
    return None if best is None else best[1]


def ensure_libllvm() -> str:
    """Set ``DRJIT_LIBLLVM_PATH`` (unless set) and return it; raise if none is usable."""
    from ._errors import DiffradError

    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path:
        if not os.path.isfile(path):
            raise DiffradError(f"DRJIT_LIBLLVM_PATH={path!r} does not exist")
        return path
    path = find_libllvm()
    if path is None:
        raise DiffradError(INSTALL_HINT)
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


if __name__ == "__main__":  # used by scripts/setup.sh before anything is installed
    found = os.environ.get("DRJIT_LIBLLVM_PATH") or find_libllvm()
    print(found or INSTALL_HINT)
    sys.exit(0 if found else 1)
