"""What a camera ray sees where it hits a patch: B / pi, flat or Gouraud-interpolated, with the
detail of the patch's textures (``_texture``)."""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._formfactors._tracing import blend_corners, shading_normals, surface_offset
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


class SurfacePoints:
    """Points on the patches' triangles where rays leave them (a gather's, a shadow ray's), in
    a frame shifted by -``origin`` from the world's (as ``TraceScene`` builds)."""

    def __init__(self, patches: Patches, origin=(0.0, 0.0, 0.0)):
        origin = np.asarray(origin, dtype=np.float64)
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.vertices = mi.Point3f(*(patches.vertices - origin).T.astype(np.float32))
        tri = patches.vertices[patches.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        cross /= np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        self.tri_normal = mi.Vector3f(*cross.T.astype(np.float32))
        self.shading_normals = shading_normals(patches)

    def at(self, tri, uv, front, active=True):
        """(origin just off the surface, unit normal of the side ``front``) at barycentrics
        ``uv`` of triangle ``tri``. The point comes from the corners, not o + t d, whose
        float32 error of the camera distance is far more than the offset (a gather would hit
        its own patch); the normal is the triangle's own, since a merged patch's normal is a
        mean over triangles up to ``_clusters.MERGE_ANGLE`` apart. The offset is OFFSET_ULPS
        ulps of x, as the form-factor rays leave their patches."""
        x = self.point(tri, uv, active)
        n = self.normal(tri, front, active)
        return self.leave(x, n), n

    def shading(self, tri, uv, n, active=True):
        """The shading normal at the point (``_tracing.ShadingNormals``) on the side of the
        normal ``n`` that ``at`` gave: the cosines of light and gather rays are Mitsuba's
        (a direction below the triangle's plane reaches the point's own surface)."""
        if self.shading_normals is None:
            return n
        return self.shading_normals.at(tri, uv, n, active)

    def point(self, tri, uv, active=True):
        return blend_corners(self.faces, self.vertices, mi.Point3f, tri, uv, active)

    def normal(self, tri, front, active=True):
        n = dr.gather(mi.Vector3f, self.tri_normal, tri, active)
        return dr.select(front, n, -n)

    @staticmethod
    def leave(x, n):
        return mi.Point3f(x + surface_offset(x) * n)


class PatchShading:
    """The radiance B / pi a camera ray sees where it hits a patch side: flat (per patch) or
    Gouraud-interpolated from the area-weighted vertex values of that side, times the detail
    of a textured shape's reflectance and emission at the hit (``_texture``)."""

    def __init__(self, patches: Patches, radiosity: np.ndarray, *, smooth: bool = True,
                 detail: TextureDetail | None = None):  # fmt: skip
        """``detail``: another shading's TextureDetail of the same patches, to share."""
        self.smooth = smooth
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.nv = len(patches.vertices)
        radiance = np.asarray(radiosity, dtype=np.float64) / math.pi
        self.patch_radiance = mi.Color3f(*radiance.T.astype(np.float32))
        self.vertex_radiance = mi.Color3f(
            *(vertex_radiosity(patches, radiosity) / math.pi).T.astype(np.float32)
        )
        self.detail = detail if detail is not None else TextureDetail(patches)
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
