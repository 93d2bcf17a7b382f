"""The eye pass of two-pass rendering: ray tracing on top of the radiosity solution.

The pass traces a *derived scene*: every diffuse surface is its patches, which emit their
radiosity (B / pi) and reflect nothing, while specular objects keep their own BSDFs. An eye
ray is followed through mirrors and glass by sampling their BSDFs (``_specular.transport``)
until it reaches a diffuse patch, so paths through glass and mirrors end on radiosity.

Mitsuba's own ``path`` integrator is not used on that scene: Mitsuba 3.9's area emitters
evaluate a per-vertex or per-face radiance (``mesh_attribute``) at the wrong place when they
are sampled for next-event estimation (measured: 2-7x off against BSDF sampling alone on a
two-quad probe), and patches as thousands of separate emitters would be flat and slow. At
smooth specular surfaces Mitsuba's path tracer does no next-event estimation anyway, so the
BSDF-sampled chain here is the same estimator there; only rough or glossy objects are
noisier.

**Final gather** (``final_gather=N``): at the first diffuse hit x of an eye path, instead of
showing the patch's value, B(x) = E_i + rho_i H(x) is computed at x from N cosine-weighted
rays that gather the radiosity solution. The emitted part of radiosity is taken by
next-event estimation (N shadow rays to points on emissive patches, chosen by power) and the
reflected part B - E by the gather rays; a gather ray that reaches an emitter through a
mirror or glass adds its full B, which the shadow rays cannot reach. Each part is counted
once, so H(x) is unbiased given B, and the blotches of noisy form factors average out.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ._errors import DiffradError
from ._patches import Patches
from ._render import vertex_radiosity
from ._specular import DEFAULT_MAX_BOUNCES, transport
from ._tracing import OFFSET_ULPS, TraceScene, _frac, _radical_inverse

_INTEGRATORS: dict[str, type] = {}


def eye_pass_integrator(
    trace: TraceScene,
    patches: Patches,
    radiosity: np.ndarray,
    *,
    smooth: bool = True,
    final_gather: int = 0,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
):
    """A Mitsuba integrator for the eye pass over ``trace`` (built in the sensor's frame)."""
    if not (isinstance(final_gather, int) and not isinstance(final_gather, bool)):
        raise DiffradError(f"--final-gather {final_gather}: must be a non-negative integer")
    if final_gather < 0:
        raise DiffradError(f"--final-gather {final_gather}: must be a non-negative integer")
    variant = mi.variant()
    if variant not in _INTEGRATORS:
        _INTEGRATORS[variant] = _define_integrator()
    return _INTEGRATORS[variant](
        trace, patches, radiosity, smooth=smooth, final_gather=final_gather,
        max_bounces=max_bounces,
    )  # fmt: skip


def _color(a: np.ndarray):
    return mi.Color3f(*np.asarray(a, dtype=np.float64).T.astype(np.float32))


def _define_integrator() -> type:
    class EyePassIntegrator(mi.SamplingIntegrator):
        def __init__(self, trace, patches, radiosity, *, smooth, final_gather, max_bounces):
            super().__init__(mi.Properties())
            self.trace = trace
            self.smooth = smooth
            self.gather = final_gather
            self.max_bounces = max_bounces
            self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
            self.nv = len(patches.vertices)
            radiosity = np.asarray(radiosity, dtype=np.float64)
            self.patch_radiance = _color(radiosity / math.pi)
            self.vertex_radiance = _color(vertex_radiosity(patches, radiosity) / math.pi)
            if final_gather:
                self._setup_gather(patches, radiosity)

        def _setup_gather(self, patches, radiosity):
            e = patches.emission
            self.emission = _color(e)
            self.reflected = _color(radiosity - e)  # what gather rays take; NEE takes E
            self.rho = _color(patches.reflectance)
            self.normal = mi.Vector3f(*patches.normal.T.astype(np.float32))
            self.vertices = mi.Point3f(*(patches.vertices - self.trace.origin).T.astype(np.float32))
            power = patches.area * e.mean(axis=1)
            self.has_lights = bool(power.sum() > 0)
            if self.has_lights:
                lights = np.flatnonzero(power > 0)
                self.lights = mi.UInt32(lights.astype(np.uint32))
                self.light_dist = mi.DiscreteDistribution(
                    mi.Float((power[lights] / power.sum()).astype(np.float32))
                )
                # Area / probability of each light: turns a point sample into irradiance.
                self.light_scale = mi.Float(
                    (patches.area[lights] * power.sum() / power[lights]).astype(np.float32)
                )
                corners = patches.vertices[patches.faces[patches.patch_tri[lights]]]
                corners -= self.trace.origin
                self.l0 = mi.Point3f(*corners[:, 0].T.astype(np.float32))
                self.l1 = mi.Vector3f(*(corners[:, 1] - corners[:, 0]).T.astype(np.float32))
                self.l2 = mi.Vector3f(*(corners[:, 2] - corners[:, 0]).T.astype(np.float32))
                self.light_normal = mi.Vector3f(*patches.normal[lights].T.astype(np.float32))

        def _shade(self, hit, shown):
            """B / pi of the patch side hit: flat, or Gouraud from the vertex values."""
            if not self.smooth:
                j = mi.UInt32(dr.maximum(hit.patch, 0))
                return dr.gather(mi.Color3f, self.patch_radiance, j, shown)
            side = dr.select(hit.front, 0, self.nv)
            b1, b2 = hit.uv.x, hit.uv.y
            L = mi.Color3f(0.0)
            for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
                v = dr.gather(mi.UInt32, self.faces, hit.tri * 3 + k) + side
                L += w * dr.gather(mi.Color3f, self.vertex_radiance, v, shown)
            return L

        def _final_gather(self, hit, shown, rng):
            """L = (E_i + rho_i H(x)) / pi at the hit point x of patch i."""
            i = mi.UInt32(dr.maximum(hit.patch, 0))
            n = dr.gather(mi.Vector3f, self.normal, i, shown)
            # x from the barycentrics and the triangle's corners, not o + t d: a camera ray's
            # t carries float32 error of the camera distance, which is far more than the
            # offset below, and gathers would hit their own patch.
            b1, b2 = hit.uv.x, hit.uv.y
            x = mi.Point3f(0.0)
            for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
                v = dr.gather(mi.UInt32, self.faces, hit.tri * 3 + k)
                x += w * dr.gather(mi.Point3f, self.vertices, v, shown)
            # Leave the surface by OFFSET_ULPS ulps of x (as the form-factor rays do).
            off = OFFSET_ULPS * dr.maximum(dr.max(dr.abs(x)), 1e-30) * 1.1920929e-07
            origin = x + off * n
            frame = mi.Frame3f(n)
            count = self.gather
            inv = 1.0 / count
            r = [rng.next_float32(shown) for _ in range(3)]

            def body(k, acc, rng):
                # Directions: a Hammersley set rotated per eye sample (stratified gathers).
                u = mi.Point2f(_frac((mi.Float(k) + 0.5) * inv + r[0]),
                               _frac(_radical_inverse(k) + r[1]))  # fmt: skip
                d = frame.to_world(mi.warp.square_to_cosine_hemisphere(u))
                g = transport(self.trace, mi.Ray3f(origin, d), rng, self.max_bounces, shown)
                rng = g.rng
                j = mi.UInt32(dr.maximum(g.patch, 0))
                reached = shown & (g.patch >= 0)
                value = dr.gather(mi.Color3f, self.reflected, j, reached)
                value += dr.select(
                    g.bounces > 0, dr.gather(mi.Color3f, self.emission, j, reached), 0.0
                )
                acc += g.weight * value
                if self.has_lights:
                    acc += self._direct(origin, n, k, r[2], inv, rng, shown)
                return k + 1, acc, rng

            _, acc, _ = dr.while_loop(
                (mi.UInt32(0), dr.zeros(mi.Color3f, dr.width(x)), rng),
                lambda k, acc, rng: k < count,
                body,
                label="diffrad_final_gather",
            )
            e = dr.gather(mi.Color3f, self.emission, i, shown)
            rho = dr.gather(mi.Color3f, self.rho, i, shown)
            return (e + rho * acc * inv) * (1.0 / math.pi)

        def _direct(self, origin, n, k, r, inv, rng, active):
            """Irradiance at ``origin`` from one point on an emissive patch (one shadow ray)."""
            u = _frac((mi.Float(k) + 0.5) * inv + r)  # stratified choice of the light
            idx = self.light_dist.sample(u, active)
            light = dr.gather(mi.UInt32, self.lights, idx, active)
            s = mi.Point2f(rng.next_float32(active), rng.next_float32(active))
            t = dr.sqrt(1.0 - s.x)
            b1, b2 = 1.0 - t, t * s.y
            y = (dr.gather(mi.Point3f, self.l0, idx, active)
                 + b1 * dr.gather(mi.Vector3f, self.l1, idx, active)
                 + b2 * dr.gather(mi.Vector3f, self.l2, idx, active))  # fmt: skip
            ny = dr.gather(mi.Vector3f, self.light_normal, idx, active)
            to = y - origin
            dist2 = dr.squared_norm(to)
            dist = dr.sqrt(dist2)
            d = to / dist
            cos_x = dr.dot(n, d)
            cos_y = -dr.dot(ny, d)
            ok = active & (cos_x > 0) & (cos_y > 0)
            shadow = mi.Ray3f(mi.Ray3f(origin, d), dist * (1.0 - 1e-4))  # (o, d, maxt)
            ok &= ~self.trace.scene.ray_test(shadow, ok)
            e = dr.gather(mi.Color3f, self.emission, light, ok)
            scale = dr.gather(mi.Float, self.light_scale, idx, ok)
            g = cos_x * cos_y / dr.maximum(dist2, 1e-30) * scale * (1.0 / math.pi)
            return dr.select(ok, e * g, 0.0)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            width = dr.width(ray.d)
            seed = mi.UInt64(mi.UInt32(sampler.next_1d(active) * 4294967296.0))
            rng = mi.PCG32(width, initstate=seed, initseq=seed ^ 0x5851F42D4C957F2D)
            hit = transport(self.trace, ray, rng, self.max_bounces, active)
            shown = active & (hit.patch >= 0)
            if self.gather:
                L = self._final_gather(hit, shown, hit.rng)
            else:
                L = self._shade(hit, shown)
            return dr.select(shown, hit.weight * L, 0.0), shown | ~active, []

    return EyePassIntegrator
