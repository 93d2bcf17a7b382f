"""Relighting by linearity: B = (I - diag(rho) F)^-1 E is linear in E, and so is the image.

For each emitting shape s a unit solution B_s (its emission pattern at unit scale, per colour
channel) is solved once; new emission strengths c_s (RGB) then give B = sum_s c_s * B_s and,
with one image I_s rendered per B_s, the image sum_s c_s * I_s: no solve and no rendering.
This covers new strengths and colours of the existing emitters; new emitters, a new emission
texture or new reflectances need ``solve`` again (form factors still unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._core._errors import DiffradError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches
from ._solve import solve

DIRECT = "direct light"  # the basis term of the non-area emitters, in ``LightBasis.ids``


@dataclass(frozen=True, eq=False)
class LightBasis:
    """Unit solutions per emitting shape: ``radiosity[k]`` is B for emitter ``ids[k]``."""

    ids: tuple[str, ...]
    radiosity: np.ndarray  # (k, n, 3)
    images: np.ndarray | None  # (k, H, W, 3) if rendered

    def combine(
        self, strengths: dict[str, tuple[float, float, float]]
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(B, image) for RGB emission strengths per emitter id (1 = as in the scene)."""
        unknown = set(strengths) - set(self.ids)
        if unknown:
            raise DiffradError(f"not an emitter of this scene: {', '.join(sorted(unknown))}")
        c = np.array([strengths.get(s, (1.0, 1.0, 1.0)) for s in self.ids], dtype=np.float64)
        if c.shape != (len(self.ids), 3) or not np.all(np.isfinite(c)) or c.min() < 0:
            raise DiffradError("emission strengths must be finite RGB triples >= 0")
        b = np.einsum("kc,knc->nc", c, self.radiosity)
        img = None if self.images is None else np.einsum("kc,khwc->hwc", c, self.images)
        return b, img


def light_basis(patches: Patches, ff: FormFactors, *, render=None, **solve_options) -> LightBasis:
    """Solve once per emitting shape; ``render(case, B) -> image`` also makes the basis
    images (``case``: the patches of that unit solution, whose direct light it holds)."""
    emitting = np.flatnonzero(
        np.bincount(
            patches.shape, weights=patches.emission.sum(axis=1), minlength=len(patches.shape_ids)
        )
    )
    direct = patches.irradiance is not None and bool(np.any(patches.irradiance > 0))
    if len(emitting) == 0 and not direct:
        raise DiffradError("the scene emits nothing: there is no light to relight")

    # One unit solution per emitting shape, without the light of the other emitters, and
    # one for all point, spot, directional and environment emitters together (their direct
    # light is one traced term).
    def dark(values):
        return None if values is None else np.zeros_like(values)

    cases = [
        (np.where((patches.shape == s)[:, None], patches.emission, 0.0),
         dark(patches.irradiance), dark(patches.light_irradiance))
        for s in emitting
    ]  # fmt: skip
    if direct:
        cases.append(
            (np.zeros_like(patches.emission), patches.irradiance, patches.light_irradiance)
        )
    solutions, images = [], []
    for unit, irradiance, shadow in cases:
        case = patches.with_sources(emission=unit, irradiance=irradiance, light_irradiance=shadow)
        b = solve(case, ff, **solve_options).radiosity
        solutions.append(b)
        if render is not None:
            images.append(render(case, b))
    return LightBasis(
        ids=tuple(patches.shape_ids[s] for s in emitting) + ((DIRECT,) if direct else ()),
        radiosity=np.stack(solutions),
        images=np.stack(images) if render is not None else None,
    )
