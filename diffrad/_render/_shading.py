"""What a camera ray sees where it hits a patch: B / pi, flat or Gouraud-interpolated, with the
detail of the patch's textures (``_texture``)."""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._patches._mesh import Patches
from ._texture import TextureDetail


def vertex_radiosity(patches: Patches, radiosity: np.ndarray) -> np.ndarray:
    """(2V, 3): area-weighted mean B of the patch triangles around each vertex, front then
    back side (a merged patch's B on each of its triangles)."""
    nv = len(patches.vertices)
    patch, tri = patches.members()
    corners = patches.faces[tri]  # (m, 3)
    slot = (corners + nv * (patches.patch_side[patch] < 0)[:, None]).ravel()
    w = np.repeat(patches.member_area(), 3)
    total = np.bincount(slot, weights=w, minlength=2 * nv)
    b = radiosity[patch]
    out = np.stack(
        [np.bincount(slot, weights=w * np.repeat(b[:, c], 3), minlength=2 * nv) for c in range(3)],
        axis=1,
    )
    return out / np.maximum(total, np.finfo(float).tiny)[:, None]


class PatchShading:
    """The radiance B / pi a camera ray sees where it hits a patch side: flat (per patch) or
    Gouraud-interpolated from the area-weighted vertex values of that side, times the detail
    of a textured shape's reflectance and emission at the hit (``_texture``)."""

    def __init__(self, patches: Patches, radiosity: np.ndarray, *, smooth: bool = True):
        self.smooth = smooth
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.nv = len(patches.vertices)
        radiance = np.asarray(radiosity, dtype=np.float64) / math.pi
        self.patch_radiance = mi.Color3f(*radiance.T.astype(np.float32))
        self.vertex_radiance = mi.Color3f(
            *(vertex_radiosity(patches, radiosity) / math.pi).T.astype(np.float32)
        )
        self.detail = TextureDetail(patches)
        if self.detail.enabled:
            self.patch_emitted = mi.Color3f(*(patches.emission / math.pi).T.astype(np.float32))

    def radiance(self, tri, uv, front, patch, shown):
        """At barycentrics ``uv`` of triangle ``tri``, side ``front``, patch ``patch``."""
        L = self._interpolated(tri, uv, front, patch, shown)
        if not self.detail.enabled:
            return L
        j = mi.UInt32(dr.maximum(patch, 0))
        emitted = dr.gather(mi.Color3f, self.patch_emitted, j, shown)
        return self.detail.shown(L, emitted, tri, uv.x, uv.y, patch, shown)

    def _interpolated(self, tri, uv, front, patch, shown):
        if not self.smooth:
            j = mi.UInt32(dr.maximum(patch, 0))
            return dr.gather(mi.Color3f, self.patch_radiance, j, shown)
        side = dr.select(front, 0, self.nv)
        b1, b2 = uv.x, uv.y
        L = mi.Color3f(0.0)
        for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
            v = dr.gather(mi.UInt32, self.faces, tri * 3 + k) + side
            L += w * dr.gather(mi.Color3f, self.vertex_radiance, v, shown)
        return L


def environment_radiance(emitters, d, active):
    """Radiance of the environment ``emitters`` seen along directions ``d`` (Color3f)."""
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(d))
    si.wi = -d  # Mitsuba's environments look up -wi
    L = mi.Color3f(0.0)
    for emitter in emitters:
        L += emitter.eval(si, active)
    return dr.select(active, L, 0.0)
