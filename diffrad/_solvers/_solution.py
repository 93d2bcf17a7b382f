"""What every solver returns: the radiosity per patch and how the solver got there."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .._core._errors import DiffradError, OptionError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches

DEFAULT_TOL = 1e-6
DEFAULT_MAX_ITER = 1000  # sweeps of the forward solvers (the adjoint has its own cap)


@dataclass(frozen=True, eq=False)
class Solution:
    """Radiosity per patch plus how the solver got there."""

    # The fields that scale with the source S (``rescaled``); residuals and histories are
    # relative to max|S|, iteration counts and times are not in W/m^2: none of them scales.
    SCALED: ClassVar[tuple[str, ...]] = ("radiosity",)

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


def check_tol(tol) -> None:
    """tol is a relative residual (or unshot power) to stop at: in (0, 1). At 1 or above the
    starting guess B = S already meets it (one sweep reported "converged", B far too low)."""
    if not (isinstance(tol, numbers.Real) and not isinstance(tol, bool) and 0 < tol < 1):
        raise OptionError("tol", "must be a number in (0, 1), a relative residual", tol)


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


def source_exponent(patches: Patches) -> int:
    """The e of max|S| = m 2^e, m in [0.5, 1) (``math.frexp``): S / 2^e has its largest
    magnitude in [0.5, 1). 0 where S is zero (nothing to scale) or not finite (a solve
    says so)."""
    top = float(np.abs(patches.source).max()) if patches.n else 0.0
    if not (top > 0 and math.isfinite(top)):
        return 0
    return math.frexp(top)[1]


def normalised(patches: Patches, exponent: int) -> Patches:
    """``patches`` with the source S divided by 2^exponent: E, the direct irradiance H and its
    per-light parts. A power of two, so S / 2^e = E / 2^e + rho H / 2^e exactly (outside
    subnormals): the solve of the normalised system is the same arithmetic at another
    exponent, and radiosity is linear in S."""
    if not exponent:
        return patches
    down = {
        name: np.ldexp(value, -exponent)
        for name in ("emission", "irradiance", "light_irradiance")
        if (value := getattr(patches.sources, name)) is not None
    }
    return patches.with_sources(**down)


def rescaled(result, exponent: int):
    """``result`` (a ``Solution`` or a progressive ``Frame``) with every field its class lists
    in ``SCALED`` multiplied by 2^exponent, exactly: the answer of the system that
    ``normalised`` divided by 2^exponent."""
    if not exponent:
        return result
    up = {
        name: np.ldexp(value, exponent)
        for name in type(result).SCALED
        if (value := getattr(result, name)) is not None
    }
    return dataclasses.replace(result, **up)
