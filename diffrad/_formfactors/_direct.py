"""Direct light from the emitters that are not patches: point, spot, directional, environment.

The irradiance of patch i from those emitters,

    H_i = (1 / A_i) int_{A_i} int L_e(x, w) cos(theta) V(x, w) dw dx,

enters the radiosity system as the source term rho_i H_i (``Patches.source``). It is found by
next-event estimation: at ``samples`` stratified points per patch (``Tracer.rays``' origins,
on a seed of their own) every emitter is sampled with its own ``sample_direction`` (delta
lights exactly, an environment map by importance sampling of its luminance), and a shadow ray
through the patch mesh and the specular objects tests visibility: Mitsuba's own estimator of
direct light.

A shadow ray cannot find light that reaches a patch through glass, by a mirror or off the
coating of a split BSDF (a rough plastic floor reflecting the sky seen through a window onto
the walls). Where the scene has specular objects or split BSDFs, the same points also shoot
cosine-distributed rays through them (``_specular.transport``), continued off the coatings of
the split patches they reach (``_specular.coating_rays``, up to ``COATING_BOUNCES`` times,
as the form-factor rays are); a ray that leaves the scene after at least one specular bounce
or coating reflection adds pi L_env(w) times its throughput / samples (cosine sampling:
pdf = cos / pi). Paths with neither are the shadow rays' and the others these rays', so each
is counted once and H is unbiased. (The coating's reflection of the sky onto the patches was
missing before: on the living room it is 5-20% of the light on its walls.)

Points buried inside a solid (``_patches._solids``: the cosine ray of the point first meets
the solid's inside) are left out, and H is the mean over the rest, the patch's exposed area.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._patches._mesh import Patches
from .._scene._emitters import environments
from ._lobes import lobe_shapes
from ._raytrace import CHUNK_RAYS
from ._skyguide import BINS, visibility
from ._specular import (
    DEFAULT_MAX_BOUNCES,
    check_max_bounces,
    coating_chain,
    ray_rng,
    transport,
)
from ._tracing import Tracer, _frac, _radical_inverse, kept_rays, spawn_side

DEFAULT_LIGHT_SAMPLES = 256  # points per patch, each with one sample of every emitter
_SHADOW_EPSILON = 1e-4  # relative: a shadow ray stops this short of a point light


def _emitter_samples(patch, k, samples: int, seed_v, salt: int):
    """A rotated Hammersley 2D sample per (patch, point), strata permuted per patch and
    emitter so that they are independent of the point strata."""
    r = [mi.sample_tea_float32(patch * 4 + c, seed_v ^ salt, 4) for c in (2, 3)]
    perm = mi.sample_tea_32(patch, seed_v ^ (0x632BE5AB + salt), 4)[0]
    kk = mi.permute_kensler(k, samples, perm)
    x = _frac((mi.Float(kk) + 0.5) * (1.0 / samples) + r[0])
    y = _frac(_radical_inverse(kk) + r[1])
    return mi.Point2f(x, y)


def emitter_light(scene, lights, o, n, u, shift=(0.0, 0.0, 0.0), active=True, *, seen=None,
                  plane=None, shape=None):  # fmt: skip
    """L cos / pdf of each emitter at the points ``o`` (normals ``n``), tested by a shadow ray
    through ``scene`` (a list, a Color3f per emitter): ``u[index]`` is the 2D sample of
    emitter ``index``, and ``o + shift`` the points in the emitters' world frame. A list
    ``seen`` receives each emitter's (direction, L cos / pdf before the shadow test). With a
    shading normal ``n``, ``plane`` is the surface's own normal (``o`` in front of it): a
    shadow ray behind that plane leaves from behind it (``_tracing.spawn_side``). ``shape``: a
    function of the direction that multiplies each sample (a split lobe's angular shape)."""
    it = dr.zeros(mi.Interaction3f, dr.width(o))
    it.p = o + mi.Vector3f(*(float(c) for c in shift))
    it.n = n
    out = []
    for index, emitter in enumerate(lights):
        ds, weight = emitter.sample_direction(it, u[index], active)
        cos = dr.dot(ds.d, n)
        lit = active & (cos > 0) & (dr.max(weight) > 0)
        start = o if plane is None else spawn_side(o, plane, ds.d)
        maxt = dr.select(dr.isfinite(ds.dist), ds.dist * (1.0 - _SHADOW_EPSILON), dr.inf)
        blocked = scene.ray_test(mi.Ray3f(start, ds.d, maxt), lit)
        # An unlit lane's direction may be NaN (an inactive lane's sample is undefined):
        # ``shape`` looks g(mu) up in a table, and a NaN mu's index (0x80000000 on AVX2)
        # gathers 8 GiB before it (SIGSEGV). Unlit lanes are dropped below anyway.
        value = weight * cos if shape is None else weight * cos * shape(dr.select(lit, ds.d, n))
        out.append(dr.select(lit & ~blocked, value, 0.0))
        if seen is not None:  # an inactive lane's sample is undefined: it reports n
            seen.append((dr.select(active, ds.d, n), dr.select(lit, value, 0.0)))
    return out


def _direct(tracer: Tracer, lights, ray, n, patch, k, samples, seed_v, seen=None,
            shapes=None, active=True) -> list:  # fmt: skip
    """L cos / pdf of each emitter at the ray origins (normals ``n``) where ``active``,
    shadow-tested (a Color3f per emitter; ``seen``: as ``emitter_light``), times g(mu) of a
    split patch's diffuse lobe (``shapes``: ``_lobes.LobeShapes``)."""
    u = [_emitter_samples(patch, k, samples, seed_v, 0x9E37 * (index + 1))
         for index in range(len(lights))]  # fmt: skip
    shape = None if shapes is None else (lambda d: shapes.of_patch(patch, dr.dot(d, n)))
    return emitter_light(tracer.scene, lights, ray.o, n, u, tracer.origin, active, seen=seen,
                         shape=shape)  # fmt: skip


def _sky(environments, out, throughput, escaped):
    """throughput L_env along the last rays of ``out`` where they ``escaped``."""
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(escaped))
    si.wi = -out.ray.d
    total = mi.Color3f(0.0)
    for env in environments:
        total += dr.select(escaped, throughput * env.eval(si, escaped), 0.0)
    return total


def _through_specular(tracer: Tracer, environments, ray, stream, seed: int, max_bounces: int):
    """(pi L_env throughput of cosine rays that escape after one or more specular bounces or
    reflections off split BSDFs' coatings (module docstring), which rays start buried:
    ``TraceScene.buried_of``, None without solids)."""
    out = transport(tracer, ray, ray_rng(stream, seed), max_bounces)
    total = _sky(environments, out, out.throughput, out.escaped & (out.bounces > 0))
    dr.eval(tuple(out), total)  # one kernel for the loop's outputs (each read reruns it)
    buried = tracer.buried_of(out)
    if tracer.glossy:
        for lanes, after, throughput in coating_chain(tracer, out, out.throughput, max_bounces):
            sky = _sky(environments, after, throughput * after.throughput, after.escaped)
            dr.scatter_add(total, sky, lanes)
            dr.eval(total)
    return math.pi * total, buried


def direct_irradiance(
    patches: Patches,
    *,
    samples: int = DEFAULT_LIGHT_SAMPLES,
    seed: int = 0,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    show_progress: bool = True,
) -> np.ndarray:
    """(n, 3) irradiance H (W/m^2) of every patch from ``patches.lights`` (module docstring):
    ``samples`` points per patch, one shadow ray per emitter each."""
    return _traced(patches, samples=samples, seed=seed, max_bounces=max_bounces,
                   show_progress=show_progress)[0]  # fmt: skip


def check_light_options(samples, seed, max_bounces) -> None:
    if not (isinstance(samples, int) and not isinstance(samples, bool) and samples > 0):
        raise DiffradError(f"--light-samples {samples}: must be a positive integer")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise DiffradError(f"--seed {seed}: must be an integer in [0, 2^32)")
    check_max_bounces(max_bounces)


@dataclass
class LightBlock:
    """Patches [first, stop) of the direct light: ``through`` (count, 3) the specular and
    coating paths' part of H, ``shadow`` (L, count, 3) the shadow rays' per emitter, ``guide``
    (count, BINS) the sky guide or None."""

    first: int
    stop: int
    through: np.ndarray
    shadow: np.ndarray
    guide: np.ndarray | None
    seconds: float = 0.0  # tracing the block

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in (self.through, self.shadow, self.guide) if x is not None)


class LightTracer:
    """The direct light of one geometry, its emitters and one setting: built once per
    process (a Dask worker keeps its own), then ``trace`` gives any block of patches. A
    patch's samples are seeded by its index and the seed alone and summed over that patch,
    so a block holds the rows of one pass over all patches bit for bit."""

    def __init__(
        self,
        patches: Patches,
        *,
        samples: int = DEFAULT_LIGHT_SAMPLES,
        seed: int = 0,
        max_bounces: int = DEFAULT_MAX_BOUNCES,
    ):
        check_light_options(samples, seed, max_bounces)
        self.n, self.lights = patches.n, patches.sources.lights
        self.samples, self.seed, self.max_bounces = samples, seed, max_bounces
        self.sky = environments(self.lights)
        self.per_chunk = max(1, CHUNK_RAYS // samples)
        if not self.lights:
            return
        self.tracer = Tracer(patches)
        self.shapes = lobe_shapes(patches)
        self.envs = [self.lights[k] for k in self.sky]
        self.caustic = bool(patches.specular or patches.glossy) and bool(self.envs)
        self.seed_v = dr.opaque(mi.UInt32, seed)

    def trace(self, first: int, stop: int, *, show_progress: bool = False) -> LightBlock:
        """Patches [first, stop), traced in kernels of at most ``CHUNK_RAYS`` samples."""
        import time

        t0 = time.perf_counter()
        count = stop - first
        block = LightBlock(first, stop, np.zeros((count, 3)),
                           np.zeros((len(self.lights), count, 3)),
                           np.zeros((count, BINS), dtype=np.float32)
                           if len(self.sky) == 1 else None)  # fmt: skip
        if self.lights:
            starts = range(first, stop, self.per_chunk)
            for c in progress(starts, desc="direct light", unit="chunk",
                              disable=not show_progress):  # fmt: skip
                self._chunk(block, c, min(c + self.per_chunk, stop))
        block.seconds = time.perf_counter() - t0
        return block

    def _chunk(self, block: LightBlock, first: int, stop: int) -> None:
        tracer, lights, samples, seed = self.tracer, self.lights, self.samples, self.seed
        shapes, sky, guide = self.shapes, self.sky, block.guide
        count, rows = stop - first, slice(first - block.first, stop - block.first)
        # Seeded apart from the form factors: a patch's light samples are then independent
        # of its form-factor rays.
        ray, normal = tracer.rays(first, count, samples, (seed + 0x5BD1E995) % 2**32, normals=True)
        idx = dr.arange(mi.UInt32, count * samples)
        patch = dr.opaque(mi.UInt32, first) + idx // samples
        k = idx % samples
        # A buried point (inside a solid: ``_patches._solids``) is no point of the patch: the
        # means are over the others, the patch's exposed area. The cosine rays tell which (the
        # caustic pass traces them anyway).
        through = buried = None
        if self.caustic:
            stream = idx + dr.opaque(mi.UInt32, (first * samples) % 2**32)
            through, buried = _through_specular(tracer, self.envs, ray, stream, seed,
                                                self.max_bounces)  # fmt: skip
        elif tracer.tri_solid is not None:
            buried = tracer.first_hit(ray, details=True)[3]
        kept = np.maximum(kept_rays(buried, count, samples), 1)[:, None]
        seen = []
        hs = _direct(tracer, lights, ray, normal, patch, k, samples, self.seed_v, seen,
                     shapes, True if buried is None else ~buried)  # fmt: skip
        dr.eval(*hs, *(x for pair in seen for x in pair))  # one kernel: the guide reads them too
        for index, h in enumerate(hs):
            values = np.array(h, dtype=np.float64).reshape(3, count, samples)
            block.shadow[index, rows] = values.sum(axis=2).T / kept
            if guide is not None and index == sky[0]:
                d, unblocked = seen[index]
                guide[rows] = visibility(h, unblocked, d, count, samples)
        if through is not None:
            h = through
            if shapes is not None:  # the cosine rays' directions, as ``_direct``'s
                h = h * shapes.of_patch(patch, dr.dot(ray.d, normal))
            if buried is not None:
                h = dr.select(buried, 0.0, h)
            values = np.array(h, dtype=np.float64).reshape(3, count, samples)
            block.through[rows] = values.sum(axis=2).T / kept


def assemble_light(blocks: list[LightBlock], n: int):
    """(H (n, 3), its shadow-ray part per emitter (L, n, 3), the sky guide or None) of
    blocks that tile [0, n), in any order: H summed per patch as one pass sums it."""
    blocks = sorted(blocks, key=lambda b: b.first)
    if [b.first for b in blocks] != [0, *(b.stop for b in blocks[:-1])] or (
        blocks and blocks[-1].stop != n
    ):
        raise DiffradError(f"direct-light blocks do not tile the {n} patches")
    through = np.concatenate([b.through for b in blocks])
    shadow = np.concatenate([b.shadow for b in blocks], axis=1)
    guide = None if blocks[0].guide is None else np.concatenate([b.guide for b in blocks])
    return through + shadow.sum(axis=0), shadow, guide


def _traced(
    patches: Patches,
    *,
    samples: int = DEFAULT_LIGHT_SAMPLES,
    seed: int = 0,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    show_progress: bool = True,
):
    """(H (n, 3), the part of H the shadow rays to each emitter found (L, n, 3), the sky
    guide (n, BINS) of the one environment emitter, or None: ``_skyguide``)."""
    tracer = LightTracer(patches, samples=samples, seed=seed, max_bounces=max_bounces)
    if not tracer.lights:
        return np.zeros((patches.n, 3)), np.zeros((0, patches.n, 3)), None
    return assemble_light([tracer.trace(0, patches.n, show_progress=show_progress)], patches.n)


def compute_direct_light(patches: Patches, **options) -> Patches:
    """``patches`` with their sources' ``irradiance`` traced from the non-area emitters
    (``direct_irradiance`` options), its shadow-ray part per emitter ``light_irradiance``
    (what the eye pass can draw anew at each pixel) and the sky guide; the mesh is the same
    objects, and ``patches`` are returned unchanged when the scene has no such emitter."""
    if not patches.sources.lights:
        return patches
    total, shadow, guide = _traced(patches, **options)
    return patches.with_sources(irradiance=total, light_irradiance=shadow, sky_guide=guide)
