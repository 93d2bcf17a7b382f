"""Specular objects in the tracing scenes, and mirror-world transport through them.

The lecture's four transport mechanisms are diffuse-to-diffuse (form factors), and
diffuse-to-specular, specular-to-diffuse and specular-to-specular, which radiosity alone
cannot carry. A form-factor ray of patch i that hits a mirror or glass is continued by
sampling that object's BSDF (Mitsuba's own ``bsdf.sample``: a smooth conductor reflects with
its Fresnel reflectance, a smooth dielectric reflects or refracts with probability F or 1 - F),
until it reaches a diffuse patch j. Its throughput is then added to F_ij: the *extended form
factor* of the mirror world, in which patch i sees the mirrored image of j. Radiance is
conserved along the specular chain up to the BSDF weights, so the weights are exactly what
multiplies B_j on its way to i.
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError, OptionError
from ._tracing import surface_offset

DEFAULT_MAX_BOUNCES = 32  # specular bounces a ray may take before it is dropped
# A BSDF weight whose channels differ by more than this (relative) is coloured: form factors
# through it are then stored per colour channel (F is one scalar per patch pair otherwise).
_GREY_TOLERANCE = 1e-5


def coloured_objects(tracer, bad) -> list[str]:
    """Ids of the specular objects whose BSDF weight was not grey (``bad``: scene shape
    indices from ``transport``); reduced on the device, so one number comes back if none."""
    if int(dr.max(bad)[0]) < 0:
        return []
    hit = np.unique(np.array(bad, dtype=np.int64))
    return [tracer.specular[tracer.specular_index[k]].id for k in hit[hit >= 0]]


def check_grey(tracer, bad, what: str = "this pass") -> None:
    """Raise naming the first specular object whose BSDF weight was not grey, for passes that
    carry one number per sample (camera weights)."""
    coloured = coloured_objects(tracer, bad)
    if coloured:
        raise DiffradError(
            f"shape {coloured[0]!r}: its specular reflectance or transmittance is coloured; "
            f"{what} carries grey weights only"
        )


class Transported(NamedTuple):
    """Where rays ended after their specular bounces."""

    patch: object  # Int32 patch id, -1 for none (missed, absorbed or out of bounces)
    weight: object  # Color3f throughput of the specular chain (0 where no patch)
    bounces: object  # UInt32 specular bounces taken
    ray: object  # the last ray (its origin leaves the last specular object)
    t: object  # distance along it to the patch
    tri: object  # UInt32 triangle hit on the patch mesh
    uv: object  # Point2f barycentrics (b1, b2) of the hit in that triangle
    front: object  # Bool: the hit side is the triangle's front
    bad: object  # Int32 scene index of a specular object with a coloured weight, or -1
    rng: object  # the random generator, advanced
    escaped: object  # Bool: the last ray left the scene (it sees the environment)
    throughput: object  # Color3f weight of the chain, also where no patch was reached


def ray_rng(stream, seed: int):
    """One PCG32 sequence per ray, seeded by its global index ``stream`` and ``seed`` alone.
    The constructor would add each lane's position in the launch to both seeds (so a ray's
    numbers changed with the chunk it was traced in); the global index takes its place here,
    which leaves a launch that starts at index 0 exactly as before."""
    stream = mi.UInt64(stream)
    rng = mi.PCG32(dr.width(stream))
    rng.seed(
        initstate=stream + stream + (mi.UInt64(dr.opaque(mi.UInt32, seed)) << 32),
        initseq=stream + mi.UInt64(0x9E3779B97F4A7C15),
    )
    return rng


def check_max_bounces(max_bounces) -> None:
    if not (isinstance(max_bounces, int) and not isinstance(max_bounces, bool)) or max_bounces < 0:
        raise OptionError("max_bounces", "must be a non-negative integer", max_bounces)


def mirror_world_hits(
    tracer,
    ray,
    stream,
    seed: int,
    max_bounces: int,
    shape,
    *,
    coatings: bool = False,
    lobes=None,
    per_ray: bool = False,
):
    """Form-factor rays through the mirror world, on the host: (patch ids reshaped to
    ``shape``, weights, coloured, buried: which rays start inside a solid, ``shape``, or None
    where the scene has none: ``TraceScene.buried_of``). The weights are grey, ``shape``,
    unless a coloured mirror or glass was met (``coloured`` True): then ``shape + (3,)``, RGB.
    ``stream`` is each ray's global raytrace index, so that stored (``raytrace``) and shot
    (``progressive``) form factors use the same rays.

    With ``coatings``, a ray that reaches the patch of a split BSDF also continues off its
    coating (``coating_rays``), up to ``COATING_BOUNCES`` times: every ray then has one
    record per reflection, and the arrays are ``shape`` with the last axis that many times
    longer (each record's weight the product along the chain). With ``lobes`` (a
    ``_lobes.LobeShapes``), each record also weighs g of the angle its ray sees a split
    patch at (``LobeShapes.seen``).

    With ``per_ray``, ``coloured`` is a bool mask of ``shape`` instead: which rays met a
    coloured weight (on any record), so that a caller can decide per patch, not per chunk."""
    out = transport(tracer, ray, ray_rng(stream, seed), max_bounces)
    # One kernel for every output of the loop (each read would rerun it). A NamedTuple is no
    # PyTree to Dr.Jit (dr.eval(out) does nothing): pass its fields.
    dr.eval(tuple(out))
    buried = tracer.buried_of(out)
    buried = None if buried is None else np.array(buried, dtype=bool).reshape(shape)

    def seen(hit):  # the lobe's shape towards the ray that reached a split patch
        if lobes is None:
            return 1.0
        return lobes.seen(tracer, hit.tri, hit.uv, hit.patch >= 0)(hit.ray.d)

    records = [(out.patch, out.weight * seen(out))]
    bads = []  # (lanes, bad) of each coating bounce
    coloured = bool(coloured_objects(tracer, out.bad))
    if coatings and tracer.glossy:
        n = dr.width(out.patch)
        for lanes, after, throughput in coating_chain(tracer, out, mi.Color3f(out.weight),
                                                      max_bounces):  # fmt: skip
            weight = dr.select(after.patch >= 0, throughput * after.weight * seen(after), 0.0)
            patch = dr.full(mi.Int32, -1, n)
            dr.scatter(patch, after.patch, lanes)
            full = dr.zeros(mi.Color3f, n)
            dr.scatter(full, weight, lanes)
            dr.eval(patch, full)
            coloured |= bool(coloured_objects(tracer, after.bad))
            records.append((patch, full))
            bads.append((lanes, after.bad))
    if not coloured:  # coatings may tint (a plastic's specular_reflectance)
        coloured = any(bool(dr.any(_tinted(w))) for _, w in records[1:])
    if per_ray:
        coloured = _coloured_rays(out, records, bads, shape) if coloured else np.zeros(shape, bool)
    # float32 and int32 off the device, widened in one pass (np.array(w, np.float64) is slower).
    hit = np.concatenate([np.array(h).reshape(shape) for h, _ in records], -1, dtype=np.int64)
    if not np.any(coloured):  # one grey channel (exactly as before coatings existed)
        weight = [np.array(w.x).reshape(shape) for _, w in records]
        return hit, np.concatenate(weight, axis=-1, dtype=np.float64), coloured, buried
    rgb = [np.moveaxis(np.array(w).reshape((3, *shape)), 0, -1) for _, w in records]
    return hit, np.concatenate(rgb, axis=-2, dtype=np.float64), coloured, buried


def _coloured_rays(out, records, bads, shape) -> np.ndarray:
    """(shape) bool: the rays that met a coloured BSDF weight, on their first chain or a
    coating's, or whose coating record is tinted (the lane-wise ``mirror_world_hits`` test)."""
    mask = out.bad >= 0
    for lanes, bad in bads:
        met = dr.zeros(mi.Bool, dr.width(mask))
        dr.scatter(met, bad >= 0, lanes)
        mask |= met
    for _, w in records[1:]:
        mask |= _tinted(w)
    return np.array(mask, dtype=bool).reshape(shape)


def _tinted(w):
    """Weights whose channels differ by more than the grey tolerance."""
    w_max = dr.max(w)
    return w_max - dr.min(w) > _GREY_TOLERANCE * w_max


# Reflections off split BSDFs' coatings followed per ray: each weighs about a coating's
# albedo (a plastic's 5-10%), so a third would add under 1% of a percent.
COATING_BOUNCES = 2
_NON_DIFFUSE = int(mi.BSDFFlags.All) & ~int(mi.BSDFFlags.Diffuse)


def coating_chain(tracer, out, throughput, max_bounces: int):
    """Follow reflections off split BSDFs' coatings from the hits ``out``, up to
    COATING_BOUNCES times: per bounce yields (lanes, the transport of the reflected rays,
    their throughput up to it), ``lanes`` the full-width lane of each (compacted) ray.

    Only the reflected rays go on (a third of them, then fewer), compacted: a masked loop
    over every lane costs about as much as one over all of them."""
    lanes = None  # None: not yet compacted
    active = out.patch >= 0
    for _ in range(COATING_BOUNCES):
        ray, w, active, rng = coating_rays(tracer, out, active)
        throughput = throughput * w
        dr.eval(ray, active, rng, throughput)  # once: compress and gathers would rerun the BSDF
        sub = dr.compress(active)
        if dr.width(sub) == 0:
            return
        ray, rng, throughput = (dr.gather(type(x), x, sub) for x in (ray, rng, throughput))
        lanes = sub if lanes is None else dr.gather(mi.UInt32, lanes, sub)
        out = transport(tracer, ray, rng, max_bounces)
        dr.eval(tuple(out), lanes)  # a NamedTuple is no PyTree to dr.eval: its fields
        yield lanes, out, throughput
        throughput = throughput * out.throughput
        active = out.patch >= 0
        dr.eval(throughput, active)


def coating_rays(scene, out, active):
    """Rays reflected by the non-diffuse lobes (coating, gloss) of split BSDFs where the rays
    of ``out`` (a ``transport`` result) reached their patches: (ray, weight, active, rng),
    sampled with Mitsuba's own ``bsdf.sample`` under a context that masks the diffuse lobes
    out (which the split checked the BSDF honours)."""
    tri = out.tri
    slot = dr.gather(mi.Int32, scene.tri_glossy, tri, active)
    active = active & (out.patch >= 0) & (slot >= 0)
    bsdf = dr.gather(mi.BSDFPtr, scene.glossy_bsdfs, mi.UInt32(dr.maximum(slot, 0)), active)
    # The hit point from the barycentrics (o + t d carries the float32 error of t).
    b1, b2 = out.uv.x, out.uv.y
    e1 = dr.gather(mi.Vector3f, scene.tri_e1, tri, active)
    e2 = dr.gather(mi.Vector3f, scene.tri_e2, tri, active)
    p = dr.gather(mi.Point3f, scene.tri_p0, tri, active) + b1 * e1 + b2 * e2
    n = dr.normalize(dr.cross(e1, e2))  # the geometric front; a back hit has wi.z < 0
    # The lobes live in the shading frame, as Mitsuba's: on a smooth-shaded mesh a glossy
    # coating seen at grazing angles reflects elsewhere than its flat triangle would.
    ns = n if scene.shading is None else scene.shading.at(tri, out.uv, n, active)
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(tri))
    si.p, si.n, si.sh_frame = p, n, mi.Frame3f(ns)
    si.wi = si.sh_frame.to_local(-out.ray.d)
    rng = out.rng
    u1 = rng.next_float32(active)
    u2 = mi.Point2f(rng.next_float32(active), rng.next_float32(active))
    ctx = mi.BSDFContext(mi.TransportMode.Radiance, _NON_DIFFUSE)
    bs, w = bsdf.sample(ctx, si, u1, u2, active)
    wo = si.sh_frame.to_world(bs.wo)
    side = dr.select(dr.dot(wo, n) >= 0, 1.0, -1.0)
    active &= (bs.pdf > 0) & (dr.max(w) > 0)
    return mi.Ray3f(p + (side * surface_offset(p)) * n, wo), dr.select(active, w, 0.0), active, rng


def transport(scene, ray, rng, max_bounces: int = DEFAULT_MAX_BOUNCES, active=True):
    """Follow rays through the specular objects of ``scene`` (a ``TraceScene``) to the first
    diffuse patch side, sampling each object's BSDF with ``rng``."""
    check_max_bounces(max_bounces)
    n = dr.width(ray.d)
    ctx = mi.BSDFContext()  # radiance transport: form factors and eye rays both gather
    limit = dr.opaque(mi.UInt32, max_bounces)
    patch_ptr = scene.patch_shape

    def body(o, d, t, tri, uv, front, weight, patch, depth, active, rng, bad, escaped):
        ray = mi.Ray3f(o, d)
        hit = scene.scene.ray_intersect_preliminary(ray, coherent=False, active=active)
        valid = active & hit.is_valid()
        escaped = escaped | (active & ~hit.is_valid())
        on_patch = valid & (hit.shape == patch_ptr)
        tri = dr.select(on_patch, hit.prim_index, tri)
        hit_front, j = scene.sides.patch(d, tri)
        patch = dr.select(on_patch, j, patch)
        t = dr.select(on_patch, hit.t, t)
        uv = dr.select(on_patch, hit.prim_uv, uv)
        front = dr.select(on_patch, hit_front, front)
        spec = valid & ~on_patch & (depth < limit)
        si = hit.compute_surface_interaction(ray, mi.RayFlags.All, spec)
        bsdf = si.bsdf(ray)
        u1 = rng.next_float32(spec)
        u2 = mi.Point2f(rng.next_float32(spec), rng.next_float32(spec))
        bs, w = bsdf.sample(ctx, si, u1, u2, spec)
        w_max = dr.max(w)
        coloured = spec & (w_max - dr.min(w) > _GREY_TOLERANCE * w_max)
        bad = dr.select(coloured & (bad < 0), mi.Int32(hit.shape_index), bad)
        weight = dr.select(spec, weight * w, weight)
        nxt = si.spawn_ray(si.to_world(bs.wo))
        o = dr.select(spec, nxt.o, o)
        d = dr.select(spec, nxt.d, d)
        depth = dr.select(spec, depth + 1, depth)
        active = spec & (w_max > 0)
        return o, d, t, tri, uv, front, weight, patch, depth, active, rng, bad, escaped

    state = (
        mi.Point3f(ray.o),
        mi.Vector3f(ray.d),
        dr.zeros(mi.Float, n),
        dr.zeros(mi.UInt32, n),
        dr.zeros(mi.Point2f, n),
        dr.zeros(mi.Bool, n),
        dr.full(mi.Color3f, 1.0, n),
        dr.full(mi.Int32, -1, n),
        dr.zeros(mi.UInt32, n),
        mi.Bool(active) | dr.zeros(mi.Bool, n),
        rng,
        dr.full(mi.Int32, -1, n),
        dr.zeros(mi.Bool, n),
    )
    o, d, t, tri, uv, front, throughput, patch, depth, _, rng, bad, escaped = dr.while_loop(
        state, lambda *s: s[9], body, label="diffrad_mirror_world"
    )
    weight = dr.select(patch >= 0, throughput, 0.0)
    return Transported(
        patch, weight, depth, mi.Ray3f(o, d), t, tri, uv, front, bad, rng, escaped, throughput
    )
