"""The direct solver (method ``direct``): a dense float64 LU in numpy, per colour channel. A
reference for small scenes."""

from __future__ import annotations

import numpy as np

from .._core._errors import OptionError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches

DIRECT_MAX_PATCHES = 6000  # dense n x n float64 LU: 288 MB and ~1e11 flops per channel here


def direct(patches: Patches, ff: FormFactors) -> np.ndarray:
    """B of (I - diag(rho) F) B = E, (n, 3)."""
    if ff.n > DIRECT_MAX_PATCHES:
        raise OptionError(
            "solver", f"{ff.n} patches exceed the dense limit of {DIRECT_MAX_PATCHES}; use "
            "jacobi or gauss-seidel, or a larger patch edge", "direct",
        )  # fmt: skip
    F = ff.to_dense()
    eye = np.eye(ff.n)
    out = np.empty((ff.n, 3))
    for c in range(3):  # one LU per colour channel: rho (and a coloured F) differ per channel
        if c and ff.channels == 3:
            F = ff.to_dense(c)
        out[:, c] = np.linalg.solve(eye - patches.reflectance[:, c, None] * F, patches.source[:, c])
    return out
