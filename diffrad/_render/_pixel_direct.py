"""Direct light at the pixel: the emitters' light where an eye ray meets a patch.

A patch holds one direct irradiance per emitter, the mean over its area of what shadow rays
to a point, spot, directional or environment emitter found (``Patches.light_irradiance``).
Shown per patch, a shadow edge or a spot of light is blurred over the patch, and over its
neighbours by Gouraud interpolation. The eye pass can instead draw that light at the point x
it shows: it shows the patch value of B - rho H_i (the reflected light of everything else,
flat or Gouraud-interpolated) plus rho(x) f(x) / pi, f(x) one sample of L cos V / pdf of
each drawn emitter per eye sample, its shadow ray traced from x (rho(x): the texture's
detail at x). Its mean is H(x), and the per-patch estimate's own noise leaves the image.

For a point, spot or directional light f(x) is exact: one direction, one shadow ray, no noise
but the pixel's own coverage. An environment sampled by the importance of its luminance is
noisy where it is seen through openings, as most samples end on a wall: so it is sampled by
resampled importance sampling towards the directions in which the patch's own shadow rays
saw it (``_sky_light``, ``_formfactors._skyguide``). On the living room (sky through
windows) at 256 spp, luminance sampling adds a relative MSE of 2.7e-2, the guided sampling
1.6e-2 (4 candidates; 1.5e-2 with 8 at half again the time), while the blur it removes is
about 8e-3 (docs/benchmarks/real_scene.md).

``direct="auto"`` draws the delta lights, and an environment that has its sky guide where
the eye pass takes at least ``SKY_PIXEL_SPP`` samples per pixel; ``"pixel"`` draws every
emitter (environments without a guide by their luminance), ``"patch"`` none.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._direct import emitter_light
from .._formfactors._skyguide import BINS, bin_of
from .._formfactors._tracing import spawn_side
from .._patches._mesh import Patches
from .._scene._emitters import classify
from ._shading import SurfacePoints

DIRECT_CHOICES = ("auto", "pixel", "patch")
# Sky at the pixel by resampled importance sampling: candidate directions per shadow ray, and
# the visibility the target gives a bin its patch saw blocked (its share is estimated from the
# patch's shadow rays, so it may still be seen from a pixel).
CANDIDATES = 4
VISIBILITY_FLOOR = 0.05
# ``auto`` draws a guided sky at the pixel from this many eye samples per pixel on: its noise
# falls as 1 / spp, the blur it removes does not. On the living room at 256 spp the two
# balance (relative MSE 2.51e-2 with the sky at the pixel, 2.41e-2 without, 16 s against 7 s
# of rendering); at 1024 spp the pixel sky takes 1.92e-2 to 1.33e-2.
SKY_PIXEL_SPP = 512


def check_direct(direct: str) -> None:
    if direct not in DIRECT_CHOICES:
        raise DiffradError(f"--direct {direct!r}: choose {', '.join(DIRECT_CHOICES)}")


def drawn_lights(patches: Patches, direct: str, spp: int | None = None) -> list[int]:
    """Indices into ``patches.lights`` of the emitters drawn at the pixel (module docstring),
    among those with traced light on some patch, for an eye pass of ``spp`` samples per
    pixel (None: many)."""
    check_direct(direct)
    sources = patches.sources
    h = sources.light_irradiance
    if direct == "patch" or h is None or len(h) != len(sources.lights):
        return []
    guided = sources.sky_guide is not None and (spp is None or spp >= SKY_PIXEL_SPP)

    def drawn(light) -> bool:
        if direct == "pixel":
            return light.traced
        return light.exact_at_pixel or (light.sky and guided)

    lights = [classify(e) for e in sources.lights]
    return [k for k, light in enumerate(lights) if np.any(h[k] > 0) and drawn(light)]


def shown_radiosity(patches: Patches, radiosity: np.ndarray, lights: list[int]) -> np.ndarray:
    """What the patch view shows: B less rho H_i of the emitters ``lights`` drawn at the pixel."""
    radiosity = np.asarray(radiosity, dtype=np.float64)
    if not lights:
        return radiosity
    return radiosity - patches.reflectance * patches.sources.light_irradiance[lights].sum(axis=0)


class PixelDirect:
    """The direct light of the emitters ``lights`` (indices into ``patches.lights``) at
    eye-ray hits on patches (module docstring), traced in ``scene`` (a frame shifted by
    -``origin`` from the world's, as ``TraceScene`` builds); ``detail``: the shading's
    ``TextureDetail``, for rho(x) on textured shapes."""

    def __init__(self, patches: Patches, scene, detail, lights: list[int], origin=(0, 0, 0)):
        origin = np.asarray(origin, dtype=np.float64)
        sources = patches.sources
        self.scene = scene
        self.detail = detail
        self.lights = [sources.lights[k] for k in lights]
        self.shift = origin
        # The environment drawn through each patch's sky guide (``_skyguide``), if any.
        self.sky = None
        guide = sources.sky_guide
        if guide is not None and guide.shape == (patches.n, BINS):
            sky = [j for j, e in enumerate(self.lights) if classify(e).sky]
            if len(sky) == 1:
                self._setup_guide(guide.astype(np.float64))
                self.sky = self.lights.pop(sky[0])
        self.rho = mi.Color3f(*patches.reflectance.T.astype(np.float32))
        # H_i of the drawn emitters, which the patch view no longer shows (``shown_radiosity``).
        drawn = sources.light_irradiance[lights].sum(axis=0)
        self.h = mi.Color3f(*drawn.T.astype(np.float32))
        self.points = SurfacePoints(patches, origin)

    def _setup_guide(self, guide: np.ndarray):
        self.g_vis = mi.Float(guide.astype(np.float32).ravel())

    def _sky_light(self, x, n, plane, i, rng, active, shape=None):
        """L cos V / pdf of the sky at ``x`` by resampled importance sampling (Talbot et al.
        2005): CANDIDATES directions from the environment's own importance sampling, one of
        them chosen by the target lum(L) cos (v_i[b] + VISIBILITY_FLOOR), patch ``i``'s guide
        saying how much of bin b it saw; one shadow ray. Unbiased: the target is positive
        wherever L cos is. ``n``: the shading normal, ``plane`` the surface's own (as in
        ``emitter_light``)."""
        it = dr.zeros(mi.Interaction3f, dr.width(x))
        it.p = x + mi.Vector3f(*(float(c) for c in self.shift))
        it.n = n
        total = mi.Float(0.0)
        chosen_w = mi.Color3f(0.0)
        chosen_r = mi.Float(0.0)
        chosen_d = mi.Vector3f(0.0, 0.0, 1.0)
        base = i * BINS
        for _ in range(CANDIDATES):
            u = mi.Point2f(rng.next_float32(active), rng.next_float32(active))
            ds, weight = self.sky.sample_direction(it, u, active)
            w = dr.select(dr.dot(ds.d, n) > 0, weight * dr.dot(ds.d, n), 0.0)
            v = dr.gather(mi.Float, self.g_vis, base + bin_of(ds.d), active)
            r = mi.luminance(w) * (v + VISIBILITY_FLOOR)
            total += r
            take = active & (r > 0) & (rng.next_float32(active) * total < r)
            chosen_w = dr.select(take, w, chosen_w)
            chosen_r = dr.select(take, r, chosen_r)
            chosen_d = dr.select(take, ds.d, chosen_d)
        ok = active & (chosen_r > 0)
        ok &= ~self.scene.ray_test(mi.Ray3f(spawn_side(x, plane, chosen_d), chosen_d), ok)
        scale = total / (CANDIDATES * dr.maximum(chosen_r, 1e-30))
        if shape is not None:
            scale *= shape(chosen_d)
        return dr.select(ok, chosen_w * scale, 0.0)

    def irradiance(self, tri, uv, front, patch, rng, active, shape=None):
        """f(x) (Color3f): one sample of each drawn emitter at the hit, shadow-tested;
        ``shape``: a function of the light's direction that weights each sample (a split
        BSDF's diffuse lobe: ``_eyepass``)."""
        u = [mi.Point2f(rng.next_float32(active), rng.next_float32(active)) for _ in self.lights]
        x, plane = self.points.at(tri, uv, front, active)
        n = self.points.shading(tri, uv, plane, active)
        f = emitter_light(self.scene, self.lights, x, n, u, self.shift, active, plane=plane,
                          shape=shape)  # fmt: skip
        if self.sky is not None:
            i = mi.UInt32(dr.maximum(patch, 0))
            f.append(self._sky_light(x, n, plane, i, rng, active, shape))
        return dr.select(active, sum(f[1:], f[0]), 0.0)

    def radiance(self, tri, uv, front, patch, rng, active, shape=None):
        """rho(x) f(x) / pi: the drawn emitters' direct light, as radiance, at the hit."""
        rho = dr.gather(mi.Color3f, self.rho, mi.UInt32(dr.maximum(patch, 0)), active)
        if self.detail.enabled:
            rho *= self.detail.ratios(tri, uv.x, uv.y, patch, active)[0]
        f = self.irradiance(tri, uv, front, patch, rng, active, shape=shape)
        return rho * f * (1.0 / math.pi)
