"""What every solver returns: the radiosity per patch and how the solver got there."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._core._errors import DiffradError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches

DEFAULT_TOL = 1e-6
DEFAULT_MAX_ITER = 1000  # sweeps of the forward solvers (the adjoint has its own cap)


@dataclass(frozen=True, eq=False)
class Solution:
    """Radiosity per patch plus how the solver got there."""

    radiosity: np.ndarray  # (n, 3) W/m^2
    method: str
    iterations: int
    residual: float  # true relative residual max|E - (I - rho F) B| / max|E| of the result
    history: tuple[float, ...]  # stopping quantity per iteration
    status: str  # "converged", "max_iter" or "no_emission"
    seconds: float
    channels: int = 3  # 1 when the scene is grey (rho and E equal in R, G and B)

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "no_emission")


def check_direct_light(patches: Patches) -> None:
    """A scene lit by point, spot, directional or environment emitters needs their direct
    irradiance traced before it can be solved (``compute_direct_light``)."""
    if patches.lights and patches.irradiance is None:
        raise DiffradError(
            f"the scene has {len(patches.lights)} emitter(s) other than area lights: trace "
            "their direct light first (diffrad.compute_direct_light)"
        )


def is_grey(patches: Patches) -> bool:
    """True when rho and E are the same in all three channels: one channel is solved."""
    rho, e = patches.reflectance, patches.source
    return bool(np.all(rho == rho[:, :1]) and np.all(e == e[:, :1]))


def solve_channels(patches: Patches, ff: FormFactors) -> int:
    """Colour channels a solve carries: 1 when rho, S and F are grey, else 3."""
    return 1 if is_grey(patches) and ff.channels == 1 else 3


def relative_residual(patches: Patches, ff: FormFactors, radiosity: np.ndarray) -> float:
    """max|S - (I - diag(rho) F) B| / max|S| (S = ``patches.source``, E in a scene of area
    lights only), evaluated in float64 on the host."""
    r = patches.source + patches.reflectance * ff.dot(radiosity) - radiosity
    scale = np.abs(patches.source).max()
    return float(np.abs(r).max() / scale) if scale > 0 else float(np.abs(r).max())
