"""The light of a scene on its patches: what relighting changes, and nothing else.

``Patches`` holds the mesh with its materials and one ``Sources``: the area emitters'
emission E, the other emitters (``lights``: point, spot, directional, environment) and, once
shadow rays have traced them (``_formfactors._direct``), their direct irradiance H, its part
per emitter and the sky guide. Form factors depend on the mesh alone (their cache key is
geometry), so a new ``Sources`` re-solves without them: ``Patches.with_sources``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .._scene._emitters import environments


@dataclass(frozen=True, eq=False)
class Sources:
    """What lighting determines, per patch (module docstring)."""

    emission: np.ndarray  # (n, 3) RGB radiant exitance E = pi L of the area emitters, W/m^2
    # Emitters other than area lights: they reach the patches as direct irradiance, traced by
    # shadow rays before the solve (``_scene._emitters.classify``: ``traced``).
    lights: tuple = ()
    irradiance: np.ndarray | None = None  # (n, 3) W/m^2 from ``lights``, once traced
    # (L, n, 3) the part of ``irradiance`` that shadow rays to each of ``lights`` found,
    # which the eye pass can draw anew at each pixel (``_render._pixel_direct``).
    light_irradiance: np.ndarray | None = None
    # (n, BINS) the share of each patch's sky light its shadow rays found unblocked, per
    # direction bin, if one environment lights the scene (``_formfactors._skyguide``): how
    # the eye pass samples the sky at the pixel.
    sky_guide: np.ndarray | None = None

    def rhs(self, reflectance: np.ndarray) -> np.ndarray:
        """(n, 3) the radiosity system's right-hand side S = E + rho H for the patches'
        ``reflectance`` rho: E itself in a scene lit by area lights only."""
        if self.irradiance is None:
            return self.emission
        return self.emission + reflectance * self.irradiance

    @property
    def environments(self) -> list:
        """The environments among ``lights``: what rays that leave the scene see."""
        return [self.lights[k] for k in environments(self.lights)]

    def replace(self, **changes) -> Sources:
        return dataclasses.replace(self, **changes)
