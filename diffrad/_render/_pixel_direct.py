"""Direct light at the pixel: the emitters' light where an eye ray meets a patch.

A patch holds one direct irradiance per emitter, the mean over its area of what shadow rays
to a point, spot, directional or environment emitter found (``Patches.light_irradiance``).
Shown per patch, a shadow edge or a spot of light is blurred over the patch, and over its
neighbours by Gouraud interpolation. The eye pass can instead draw that light at the point x
it shows: it shows the patch value of B - rho H_i (the reflected light of everything else,
flat or Gouraud-interpolated) plus rho(x) f(x) / pi, with

    f(x) = sum_e L_e cos V(x, w_e) / pdf_e(w_e)

one sample of each drawn emitter per eye sample, its shadow ray traced from x (rho(x) the
texture's detail at x). Its mean is H(x), and the per-patch estimate's own noise leaves the
image with it.

For a point, spot or directional light f(x) is exact: one direction, one shadow ray, no noise
but the pixel's own coverage. An environment is sampled by importance of its luminance, so
where it is seen through small openings most samples are blocked and f(x) is noisy: on the
living room (sky through windows) one sample per eye sample at 256 spp adds a relative MSE of
about 2.7e-2, more than the per-patch blur it removes (docs/benchmarks/real_scene.md). So
``direct="auto"`` draws the delta lights at the pixel and shows environments per patch;
``"pixel"`` draws every emitter, ``"patch"`` none.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._direct import emitter_light
from .._formfactors._tracing import OFFSET_ULPS
from .._patches._mesh import Patches

DIRECT_CHOICES = ("auto", "pixel", "patch")


def check_direct(direct: str) -> None:
    if direct not in DIRECT_CHOICES:
        raise DiffradError(f"--direct {direct!r}: choose {', '.join(DIRECT_CHOICES)}")


def drawn_lights(patches: Patches, direct: str) -> list[int]:
    """Indices into ``patches.lights`` of the emitters drawn at the pixel (module docstring):
    those with traced light on some patch."""
    check_direct(direct)
    h = patches.light_irradiance
    if direct == "patch" or h is None or len(h) != len(patches.lights):
        return []
    delta = int(mi.EmitterFlags.Delta)
    return [k for k, e in enumerate(patches.lights)
            if np.any(h[k] > 0) and (direct == "pixel" or int(e.flags()) & delta)]  # fmt: skip


def shown_radiosity(patches: Patches, radiosity: np.ndarray, lights: list[int]) -> np.ndarray:
    """What the patch view shows: B less rho H_i of the emitters ``lights`` drawn at the pixel."""
    radiosity = np.asarray(radiosity, dtype=np.float64)
    if not lights:
        return radiosity
    return radiosity - patches.reflectance * patches.light_irradiance[lights].sum(axis=0)


class PixelDirect:
    """The direct light of the emitters ``lights`` (indices into ``patches.lights``) at
    eye-ray hits on patches (module docstring), traced in ``scene`` (a frame shifted by
    -``origin`` from the world's, as ``TraceScene`` builds); ``detail``: the shading's
    ``TextureDetail``, for rho(x) on textured shapes."""

    def __init__(self, patches: Patches, scene, detail, lights: list[int], origin=(0, 0, 0)):
        origin = np.asarray(origin, dtype=np.float64)
        self.scene = scene
        self.detail = detail
        self.lights = [patches.lights[k] for k in lights]
        self.shift = origin
        self.rho = mi.Color3f(*patches.reflectance.T.astype(np.float32))
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.vertices = mi.Point3f(*(patches.vertices - origin).T.astype(np.float32))
        tri = patches.vertices[patches.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        unit = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        self.tri_normal = mi.Vector3f(*unit.T.astype(np.float32))

    def _point(self, tri, uv, front, active):
        """(ray origin just off the surface, normal of the side seen) at barycentrics ``uv``
        of triangle ``tri``: from the corners, not o + t d, whose float32 error of the camera
        distance is far more than the offset."""
        b1, b2 = uv.x, uv.y
        x = mi.Point3f(0.0)
        for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
            v = dr.gather(mi.UInt32, self.faces, tri * 3 + k, active)
            x += w * dr.gather(mi.Point3f, self.vertices, v, active)
        n = dr.gather(mi.Vector3f, self.tri_normal, tri, active)
        n = dr.select(front, n, -n)
        off = OFFSET_ULPS * dr.maximum(dr.max(dr.abs(x)), 1e-30) * 1.1920929e-07
        return x + off * n, n

    def irradiance(self, tri, uv, front, rng, active):
        """f(x) (Color3f): one sample of each drawn emitter at the hit, shadow-tested."""
        u = [mi.Point2f(rng.next_float32(active), rng.next_float32(active)) for _ in self.lights]
        x, n = self._point(tri, uv, front, active)
        f = emitter_light(self.scene, self.lights, x, n, u, self.shift, active)
        return dr.select(active, sum(f[1:], f[0]), 0.0)

    def radiance(self, tri, uv, front, patch, rng, active):
        """rho(x) f(x) / pi: the drawn emitters' direct light, as radiance, at the hit."""
        rho = dr.gather(mi.Color3f, self.rho, mi.UInt32(dr.maximum(patch, 0)), active)
        if self.detail.enabled:
            rho *= self.detail.ratios(tri, uv.x, uv.y, patch, active)[0]
        return rho * self.irradiance(tri, uv, front, rng, active) * (1.0 / math.pi)
