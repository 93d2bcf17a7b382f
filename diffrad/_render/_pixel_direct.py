"""Direct light at the pixel: the emitters' light where an eye ray meets a patch.

A patch holds one direct irradiance H_i, the mean over its area of what shadow rays to the
point, spot, directional and environment emitters find (``Patches.shadow_irradiance``). Shown
per patch, a shadow edge or a patch of sunlight through a window is blurred over the patch
(and over its neighbours by Gouraud interpolation): on the living room this blur was most of
the error left at the defaults (docs/benchmarks/real_scene.md). Here the eye pass draws it
anew at the point x it shows, by a correlated (control-variate) estimate:

    H(x) ~ H_i + f(x, u) - f(y, u),   f(p, u) = sum_e L_e cos_p V(p, w_e(u)) / pdf_e(u),

with y a point uniform in area on the same patch and u the same emitter samples at both. Its
mean is H_i + H(x) - H_i = H(x) whatever u is, and where x and y see the same emitters (the
whole patch lit, or the whole patch in shadow) the two terms cancel: the estimate is noisy
only where visibility changes inside a patch, which is where the patch value is wrong.

So the eye pass shows the patch value of B - rho H_i (the reflected light of everything
else, flat or Gouraud-interpolated) plus rho(x) (H_i + f(x) - f(y)) / pi (with rho(x) the
texture's detail at x): only the emitters' direct light is drawn per pixel, its noise is paid
for only where it varies, and the expected image is the patch view with H(x) in place of H_i.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._formfactors._direct import emitter_light
from .._formfactors._tracing import OFFSET_ULPS, PatchPoints
from .._patches._mesh import Patches

DIRECT_CHOICES = ("pixel", "patch")


def has_pixel_direct(patches: Patches) -> bool:
    """Whether there is shadow-ray light to draw per pixel."""
    h = patches.shadow_irradiance
    return bool(patches.lights) and h is not None and bool(np.any(h > 0))


def shown_radiosity(patches: Patches, radiosity: np.ndarray, direct: str) -> np.ndarray:
    """What the patch view shows: B, or with ``direct="pixel"`` B - rho H_i (the eye pass adds
    the emitters' light per pixel, ``PixelDirect``)."""
    radiosity = np.asarray(radiosity, dtype=np.float64)
    if direct != "pixel" or not has_pixel_direct(patches):
        return radiosity
    return radiosity - patches.reflectance * patches.shadow_irradiance


class PixelDirect:
    """The emitters' direct light at eye-ray hits on patches (module docstring), traced in
    ``scene`` (a frame shifted by -``origin`` from the world's, as ``TraceScene`` builds)."""

    def __init__(self, patches: Patches, scene, detail, origin=(0.0, 0.0, 0.0)):
        origin = np.asarray(origin, dtype=np.float64)
        self.scene = scene
        self.detail = detail  # the shading's TextureDetail: rho(x) on textured shapes
        self.rho = mi.Color3f(*patches.reflectance.T.astype(np.float32))
        self.lights = patches.lights
        self.shift = origin
        self.points = PatchPoints(patches, origin)
        self.h = mi.Color3f(*patches.shadow_irradiance.T.astype(np.float32))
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

    def correction(self, tri, uv, front, patch, rng, active):
        """f(x, u) - f(y, u) (Color3f): what H(x) differs by from the patch's H_i, in mean."""
        u = [mi.Point2f(rng.next_float32(active), rng.next_float32(active)) for _ in self.lights]
        i = mi.UInt32(dr.maximum(patch, 0))
        x, nx = self._point(tri, uv, front, active)
        y, ny = self.points.sample(i, rng.next_float32(active), rng.next_float32(active), active)
        fx = emitter_light(self.scene, self.lights, x, nx, u, self.shift, active)
        fy = emitter_light(self.scene, self.lights, y, mi.Vector3f(ny), u, self.shift, active)
        return dr.select(active, fx - fy, 0.0)

    def radiance(self, tri, uv, front, patch, rng, active):
        """rho(x) (H_i + f(x) - f(y)) / pi: the direct light's radiance at the hit."""
        i = mi.UInt32(dr.maximum(patch, 0))
        rho = dr.gather(mi.Color3f, self.rho, i, active)
        if self.detail.enabled:
            rho *= self.detail.ratios(tri, uv.x, uv.y, patch, active)[0]
        h = dr.gather(mi.Color3f, self.h, i, active)
        h += self.correction(tri, uv, front, patch, rng, active)
        return dr.select(active, rho * h * (1.0 / math.pi), 0.0)
