"""Direct light of the area emitters by light and cosine sampling (``solve --area-lights sampled``).

With form-factor rays alone, the light a patch gets straight from a small area emitter is
the few of its ``rays`` cosine rays that happen to hit the emitter (2048 rays and a light of
projected solid angle 1/50 leave about 40 hits, 16% noise per patch), and that noise is
most of the error of the plain patch view of the Cornell box. Here the emitted part is
sampled instead. The radiosity splits as B = E + R, and R, the light that patches reflect,
solves

    R = rho H + rho F R,    H_i = sum_j F_ij E_j = (1 / A_i) int_{A_i} int_{lights}
                                  (E_j / pi) cos(theta_x) cos(theta_y) / r^2 V(x, y) dy dx,

where only H involves the emission. H is estimated at ``samples`` stratified points x per
patch (``Tracer.rays``' origins, on a seed of their own) with two samples each, combined
by the balance heuristic (Veach's multiple importance sampling): a shadow ray to a point y
on the emitting triangles, chosen by emitted power and uniform in area within a triangle
(a stratified 2D sample over all of them), and the cosine ray of the same point, where it
first hits the front of an emitter. Each contributes L cos(theta_x) / (p_light + p_cos)
(solid-angle densities), at most pi L: light sampling carries small, distant lights, the
cosine ray the parts of a light next to the receiver (a wall touching a ceiling light),
where r^2 -> 0 would give light sampling alone unbounded variance. F, still traced by
cosine rays, then only carries reflected light (R of the emitters included). Both parts
are unbiased.

The shadow rays also tell where a patch straddles a shadow edge of the area lights (some
of its rays blocked, some not): ``partial`` counts them for adaptive refinement.

Light reaching a patch by a mirror or through glass needs the mirror world of the
form-factor rays: with specular objects ``solve`` refuses this.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from ._raytrace import CHUNK_RAYS
from ._tracing import Tracer, _frac, _radical_inverse, kept_rays

DEFAULT_AREA_SAMPLES = 64  # shadow rays per patch to the area lights
_SALT = 0x2545F491  # this pass's seed offset: independent of the F rays and other lights


def _light_triangles(patches: Patches):
    """(patch, triangle, area, power) of every triangle side of an emitting patch."""
    patch, tri = patches.members()
    area = patches.member_area()
    power = area * patches.emission[patch].sum(axis=1)
    keep = power > 0
    return patch[keep], tri[keep], area[keep], power[keep]


def area_light_irradiance(
    patches: Patches, *, samples: int = DEFAULT_AREA_SAMPLES, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(H (n, 3) irradiance from the area emitters, partial (n,) bool: some of a patch's
    shadow rays reach a light and some are blocked); module docstring."""
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples > 0):
        raise DiffradError(f"--light-samples {samples}: must be a positive integer")
    n = patches.n
    H = np.zeros((n, 3))
    partial = np.zeros(n, dtype=bool)
    light_patch, light_tri, light_area, power = _light_triangles(patches)
    if len(light_tri) == 0:
        return H, partial
    tracer = Tracer(patches)
    corners = patches.vertices[patches.faces[light_tri]] - tracer.origin
    q0 = mi.Point3f(*corners[:, 0].T.astype(np.float32))
    q1 = mi.Vector3f(*(corners[:, 1] - corners[:, 0]).T.astype(np.float32))
    q2 = mi.Vector3f(*(corners[:, 2] - corners[:, 0]).T.astype(np.float32))
    qn = mi.Normal3f(*patches.normal[light_patch].T.astype(np.float32))
    # The area density of y (power share over triangle area), and radiance over it.
    total = power.sum()
    density = power / (total * light_area)
    q_density = mi.Float(density.astype(np.float32))
    q_radiance = mi.Color3f(*(patches.emission[light_patch] / np.pi).T.astype(np.float32))
    cdf = np.cumsum(power) / total
    cdf[-1] = 1.0
    q_cdf = mi.Float(cdf.astype(np.float32))
    count_tri = len(light_tri)
    # Which light entry a cosine ray sees on a triangle, from its front or its back.
    front_of = np.full(len(patches.faces), -1)
    back_of = np.full(len(patches.faces), -1)
    is_front = patches.tri_front[light_tri] == light_patch
    front_of[light_tri[is_front]] = np.flatnonzero(is_front)
    back_of[light_tri[~is_front]] = np.flatnonzero(~is_front)
    q_front = mi.Int32(front_of.astype(np.int32))
    q_back = mi.Int32(back_of.astype(np.int32))
    seed_v = dr.opaque(mi.UInt32, seed)
    eps = float(mi.math.RayEpsilon)
    per_chunk = max(1, CHUNK_RAYS // samples)
    for first in range(0, n, per_chunk):
        count = min(per_chunk, n - first)
        # The cosine rays of a form-factor pass (on this pass's seed) and their origins x.
        ray, nx = tracer.rays(first, count, samples, (seed + _SALT) % 2**32, normals=True)
        x = ray.o
        idx = dr.arange(mi.UInt32, count * samples)
        patch = dr.opaque(mi.UInt32, first) + idx // samples
        k = idx % samples
        # A rotated Hammersley point per (patch, sample), strata permuted per patch.
        r = [mi.sample_tea_float32(patch * 4 + c, seed_v ^ _SALT, 4) for c in (0, 1)]
        perm = mi.sample_tea_32(patch, seed_v ^ (_SALT + 0x9E3779B9), 4)[0]
        kk = mi.permute_kensler(k, samples, perm)
        u = _frac((mi.Float(kk) + 0.5) * (1.0 / samples) + r[0])
        v = _frac(_radical_inverse(kk) + r[1])
        # u picks the triangle by power, then (remapped) places the point with v on it.
        t = dr.binary_search(0, count_tri - 1, lambda i, u=u: dr.gather(mi.Float, q_cdf, i) <= u)
        hi = dr.gather(mi.Float, q_cdf, t)
        lo = dr.select(t > 0, dr.gather(mi.Float, q_cdf, t - 1, t > 0), 0.0)
        u = dr.clip((u - lo) / dr.maximum(hi - lo, 1e-30), 0.0, 0.99999994)
        s = dr.sqrt(1.0 - u)
        b1, b2 = 1.0 - s, s * v
        y = dr.gather(mi.Point3f, q0, t) + b1 * dr.gather(mi.Vector3f, q1, t)
        y += b2 * dr.gather(mi.Vector3f, q2, t)
        ny = dr.gather(mi.Normal3f, qn, t)
        y = y + (1.0 + dr.max(dr.abs(y))) * eps * ny
        d = y - x
        r2 = dr.squared_norm(d)
        dist = dr.sqrt(r2)
        cx = dr.dot(d, nx) / dist
        cy = -dr.dot(d, ny) / dist
        facing = (cx > 0) & (cy > 0)
        shadow = mi.Ray3f(x, d / dist)
        shadow.maxt = dist * (1.0 - float(mi.math.ShadowEpsilon))
        blocked = tracer.scene.ray_test(shadow, facing)
        seen = facing & ~blocked
        # Balance heuristic of both samples, in solid angle: each contributes
        # L cos_x / (p_light + p_cos), p_light = density r^2 / cos_y, p_cos = cos_x / pi.
        p_light = dr.gather(mi.Float, q_density, t) * r2 / dr.maximum(cy, 1e-30)
        h = dr.gather(mi.Color3f, q_radiance, t) * dr.select(
            seen, cx / (p_light + cx * (1.0 / math.pi)), 0.0
        )
        # The cosine ray: where it reaches an emitter first, the same weight for its hit.
        hit = tracer.scene.ray_intersect_preliminary(ray, coherent=False)
        on_mesh = hit.is_valid() & (hit.shape == tracer.patch_shape)
        prim = dr.select(on_mesh, hit.prim_index, 0)
        front, _ = tracer.sides.patch(ray.d, prim)
        light = dr.select(front, dr.gather(mi.Int32, q_front, prim),
                          dr.gather(mi.Int32, q_back, prim))  # fmt: skip
        lit = on_mesh & (light >= 0)
        light = dr.select(lit, light, 0)
        c_hit = dr.abs(dr.dot(ray.d, dr.gather(mi.Normal3f, qn, light)))
        c_x = dr.dot(ray.d, nx)
        p_hit = dr.gather(mi.Float, q_density, light) * dr.square(hit.t) / dr.maximum(c_hit, 1e-30)
        h += dr.gather(mi.Color3f, q_radiance, light) * dr.select(
            lit & (c_x > 0), c_x / (p_hit + c_x * (1.0 / math.pi)), 0.0
        )
        # A point whose cosine ray first meets a solid's inside is buried (``_patches._solids``):
        # the means are over the others, the patch's exposed area.
        buried = tracer.buried(prim, front, on_mesh)
        kept = np.maximum(kept_rays(buried, count, samples), 1)[:, None]
        if buried is not None:
            h, seen = dr.select(buried, 0.0, h), seen & ~buried
            blocked &= ~buried
        values = np.array(h, dtype=np.float64).reshape(3, count, samples)
        H[first : first + count] = values.sum(axis=2).T / kept
        got = np.array(seen, dtype=bool).reshape(count, samples).any(axis=1)
        miss = np.array(facing & blocked, dtype=bool).reshape(count, samples).any(axis=1)
        partial[first : first + count] = got & miss
    return H, partial
