"""The angular shape of a split BSDF's diffuse lobe (``_render._gloss`` has the why).

A plastic's diffuse lobe is rho_d / pi g(mu_i) g(mu_o): reciprocal, and separable for
Mitsuba's plastics (light enters and leaves through the coating with weights 1 - F), with
g(mu) = a(mu) / (2 int_0^1 a(mu) mu dmu) its directional albedo over its cosine-weighted
mean. Patches take the lobe's mean albedo rho_d, as if their light came evenly from all
directions; where light is traced to a split patch (form-factor rays, its direct light)
each sample is weighted by g of its direction (``LobeShapes``), so a box lit at grazing
angles from a ceiling lamp takes what the lobe lets in. Its exitance is then B, and its
radiance B g(mu_o) / pi: a form-factor ray that reaches a split patch weighs g of the
angle it sees it at (``LobeShapes.seen``), as the eye pass's rays do.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .._patches._mesh import Patches

TABLE = 32  # cos(theta_o) strata of the directional albedo table
TABLE_SAMPLES = 4096  # BSDF samples per stratum: standard error <= 0.5 / 64 of a(mu)


def diffuse_shape(bsdf, *, seed: int = 0) -> np.ndarray:
    """(TABLE,) g at mu = (k + 0.5) / TABLE: the diffuse lobe's directional albedo over its
    cosine-weighted mean (module docstring); Mitsuba's ``bsdf.sample`` with only the diffuse
    lobes enabled, at a surface point of texture coordinate (0.5, 0.5), one front side."""
    mu = (np.arange(TABLE) + 0.5) / TABLE
    n = TABLE * TABLE_SAMPLES
    lane = dr.arange(mi.UInt32, n)
    m = mi.Float(np.repeat(mu, TABLE_SAMPLES).astype(np.float32))
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0.0, 0.0, 1.0)
    si.sh_frame = mi.Frame3f(si.n)
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = mi.Vector3f(dr.sqrt(dr.maximum(1.0 - m * m, 0.0)), 0.0, m)
    rng = mi.PCG32()
    rng.seed(mi.sample_tea_64(mi.UInt32(seed), lane), mi.UInt64(lane))
    ctx = mi.BSDFContext(mi.TransportMode.Radiance, int(mi.BSDFFlags.Diffuse))
    bs, w = bsdf.sample(ctx, si, rng.next_float32(), mi.Point2f(rng.next_float32(),
                                                                rng.next_float32()))  # fmt: skip
    ok = (bs.pdf > 0) & (mi.Frame3f.cos_theta(bs.wo) > 0)
    w = dr.select(ok & dr.all(dr.isfinite(w)), dr.mean(w), 0.0)  # channel mean
    a = np.array(w, dtype=np.float64).reshape(TABLE, TABLE_SAMPLES).mean(axis=1)
    mean = float(np.sum(a * 2.0 * mu) / TABLE)  # 2 int a mu dmu, midpoint rule
    return a / mean if mean > 0 else np.ones(TABLE)


class LobeShapes:
    """g(mu) per patch of a split shape (1 elsewhere), interpolated in mu over the ``TABLE``
    strata. ``flat_emitters``: 1 on split shapes that emit too, for what a patch sends out
    (an area light emits uniformly, and its E dominates); what a patch takes in (form-factor
    and light rays) has the lobe's shape whatever it emits, so the form factors do not
    depend on the emission (which a fit changes and the cache key does not hold)."""

    def __init__(self, patches: Patches, *, flat_emitters: bool = False):
        emitted = np.bincount(patches.shape, patches.emission.sum(axis=1),
                              len(patches.shape_ids))  # fmt: skip
        # One table per distinct BSDF: a real scene's split shapes share a few (the
        # staircase's 337 share 6), and each table is a kernel of its own.
        flat = [flat_emitters and emitted[k] > 0 for k, _ in patches.glossy]
        shaped = {id(b): b for (_, b), f in zip(patches.glossy, flat, strict=True) if not f}
        of_bsdf = {key: diffuse_shape(b) for key, b in shaped.items()}
        tables = [np.ones(TABLE) if f else of_bsdf[id(b)]
                  for (_, b), f in zip(patches.glossy, flat, strict=True)]  # fmt: skip
        slot = np.full(len(patches.shape_ids), -1)
        slot[[k for k, _ in patches.glossy]] = np.arange(len(patches.glossy))
        self.table = mi.Float(np.concatenate(tables).astype(np.float32))
        self.patch_slot = mi.Int32(slot[patches.shape].astype(np.int32))
        self.tri_slot = mi.Int32(slot[patches.tri_shape].astype(np.int32))

    def of_patch(self, patch, mu, active=True):
        """g(mu) of patches ``patch`` (UInt32) for light at cosine ``mu``."""
        return self.at(dr.gather(mi.Int32, self.patch_slot, patch, active), mu, active)

    def of_triangle(self, tri, mu, active=True):
        """g(mu) where a ray at cosine ``mu`` meets triangle ``tri`` (UInt32)."""
        return self.at(dr.gather(mi.Int32, self.tri_slot, tri, active), mu, active)

    def seen(self, trace, tri, uv, active=True):
        """d -> g(mu) where rays meet triangles ``tri`` of ``trace`` (a ``TraceScene`` of
        split BSDFs) at barycentrics ``uv``, mu against the shading normal there: the lobe's
        shape on the way out, towards a ray that sees the point. The normal is found once for
        every direction asked of it."""
        on = active & (dr.gather(mi.Int32, self.tri_slot, tri, active) >= 0)
        e1 = dr.gather(mi.Vector3f, trace.tri_e1, tri, on)
        e2 = dr.gather(mi.Vector3f, trace.tri_e2, tri, on)
        n = dr.normalize(dr.cross(e1, e2))
        if trace.shading is not None:
            n = trace.shading.at(tri, uv, n, on)
        return lambda d: self.of_triangle(tri, dr.abs(dr.dot(n, d)), on)

    def at(self, slot, mu, active=True):
        """g(mu) of glossy slot ``slot`` (Int32, -1: not split, 1)."""
        # A NaN mu (a direction of an inactive sample) is no lobe: dr.clip keeps it, and a
        # NaN converts to UInt32 0x80000000 on AVX2, a gather 8 GiB off the table.
        on = active & (slot >= 0) & ~dr.isnan(mu)
        x = dr.clip(dr.select(on, mu, 0.0), 0.0, 1.0) * TABLE - 0.5
        i = mi.UInt32(dr.clip(dr.floor(x), 0, TABLE - 2))
        t = dr.clip(x - mi.Float(i), 0.0, 1.0)
        base = mi.UInt32(dr.maximum(slot, 0)) * TABLE + i
        g0 = dr.gather(mi.Float, self.table, base, on)
        g1 = dr.gather(mi.Float, self.table, base + 1, on)
        return dr.select(on, g0 + t * (g1 - g0), 1.0)


def lobe_shapes(patches: Patches) -> LobeShapes | None:
    """``LobeShapes`` of ``patches``, or None where no BSDF was split."""
    return LobeShapes(patches) if patches.glossy else None
