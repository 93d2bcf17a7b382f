"""Materials: which BSDFs radiosity models as diffuse patches and which make specular objects."""

from __future__ import annotations

import warnings

import drjit as dr
import mitsuba as mi

from .._core._errors import DiffradError

_DIFFUSE_CLASSES = ("SmoothDiffuse", "TwoSidedBRDF")


def classify_bsdf(sid: str, bsdf, approximate: bool) -> tuple[bool, bool, bool]:
    """(twosided, approximated, specular): a non-diffuse BSDF makes a specular object unless
    ``approximate`` replaces it by its diffuse albedo."""
    if bsdf is None:
        raise DiffradError(f"shape {sid!r}: has no BSDF")
    flags = int(bsdf.flags())
    diffuse_only = int(
        mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
    )
    twosided = bool(flags & int(mi.BSDFFlags.BackSide))
    is_diffuse = (
        bsdf.class_name() in _DIFFUSE_CLASSES
        and flags & ~diffuse_only == 0
        and flags & int(mi.BSDFFlags.DiffuseReflection)
    )
    if is_diffuse:
        return twosided, False, False
    if not approximate:
        return twosided, False, True
    warnings.warn(
        f"shape {sid!r}: BSDF {bsdf.class_name()} approximated by its diffuse albedo",
        stacklevel=3,
    )
    return twosided, True, False


def albedo(
    bsdf, si, *, samples: int, seed: int = 0, type_mask=mi.BSDFFlags.All, period: int | None = None
):
    """Hemispherical reflectance of ``bsdf`` at each surface interaction of ``si``: the
    fraction of light arriving diffusely (cosine-distributed) on the side of ``si.wi`` that the
    lobes in ``type_mask`` scatter back to that side. ``si.wi`` only gives the side (the sign
    of its local z); ``si`` needs what the BSDF reads (``sh_frame``, ``uv``, ...).

    Returns ``(value, error)``, two ``mi.Color3f`` of ``dr.width(si)``: an unbiased
    Monte-Carlo estimate of E_{wi ~ cos} E_{wo ~ bsdf.sample}[f cos / pdf] from ``samples``
    (wi, wo) pairs per interaction, and its standard error sd(weight) / sqrt(samples) from the
    sample variance (inf for one sample). Zero for a Lambertian sampled by cosine (the weight
    is rho exactly) and for a smooth mirror at fixed wi. Transmitted samples (wo on the far
    side) and failed ones count 0: transmission is not reflectance. One Dr.Jit kernel for all
    interactions and samples. Sample weights may exceed 1 (plastic, principled); the mean
    exceeds 1 only for a BSDF that is not energy-conserving (principled with sheen).

    Random numbers are independent per interaction, or with ``period`` the same for
    interactions i and i + period: common random numbers, so a spatially uniform BSDF gets
    one value on every patch and its error is one offset instead of patch-to-patch noise.
    """
    if not (isinstance(samples, int) and samples > 0):
        raise DiffradError(f"albedo samples {samples!r}: must be a positive integer")
    width = dr.width(si)
    lane = dr.arange(mi.UInt32, width * samples)
    entry = lane // samples
    si = dr.gather(type(si), si, entry)
    # One PCG32 stream per lane, seeded like Mitsuba's independent sampler.
    stream = lane if period is None else (entry % period) * samples + lane % samples
    rng = mi.PCG32()
    rng.seed(mi.sample_tea_64(mi.UInt32(seed), stream), mi.UInt64(stream))
    side = dr.select(mi.Frame3f.cos_theta(si.wi) < 0, -1.0, 1.0)
    wi = mi.warp.square_to_cosine_hemisphere(mi.Point2f(rng.next_float32(), rng.next_float32()))
    si.wi = mi.Vector3f(wi.x, wi.y, side * wi.z)
    ctx = mi.BSDFContext(mi.TransportMode.Radiance, int(type_mask))
    u1 = rng.next_float32()
    u2 = mi.Point2f(rng.next_float32(), rng.next_float32())
    bs, weight = bsdf.sample(ctx, si, u1, u2)
    reflected = (bs.pdf > 0) & (side * mi.Frame3f.cos_theta(bs.wo) > 0)
    weight = dr.select(reflected & dr.all(dr.isfinite(weight)), weight, 0.0)
    # Sums of w and w^2 per interaction in float64 (a float32 sum of many samples adds
    # O(samples * 2^-24) error), scattered in the sampling kernel itself: no lane is stored.
    sums = [dr.zeros(mi.Float64, width) for _ in range(6)]
    for c in range(3):
        w = mi.Float64(weight[c])
        dr.scatter_add(sums[c], w, entry)
        dr.scatter_add(sums[3 + c], w * w, entry)
    dr.eval(sums)
    value, error = [], []
    for c in range(3):
        mean = sums[c] / samples
        var = dr.maximum(sums[3 + c] / samples - mean * mean, 0.0)
        value.append(mi.Float(mean))
        # sd / sqrt(samples), sd from the unbiased sample variance samples / (samples - 1) var.
        sem = dr.sqrt(var / (samples - 1)) if samples > 1 else dr.full(mi.Float64, dr.inf, width)
        error.append(mi.Float(sem))
    return mi.Color3f(*value), mi.Color3f(*error)
