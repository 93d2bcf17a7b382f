"""Materials: which BSDFs radiosity models as diffuse patches, which are split into a diffuse
lobe for the patches and the rest for the eye pass, and which make specular objects."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError, OptionWarning

_DIFFUSE_CLASSES = ("SmoothDiffuse", "TwoSidedBRDF")


class Material(NamedTuple):
    """How a shape's BSDF is modelled."""

    twosided: bool
    approximated: bool  # a non-diffuse BSDF replaced by its albedo (--approximate-bsdf)
    specular: bool  # no diffuse lobe: a specular object, no patches
    split: bool  # a diffuse lobe and others: patches of that lobe, the rest in the eye pass


# Samples of the split check: the diffuse and the other lobes' albedos must add up to the
# whole BSDF's. Standard error of a sum of weights in [0, ~2] over 4096 pairs: <= 0.016.
_SPLIT_SAMPLES = 4096
_SPLIT_SLACK = 0.05


def _splits(bsdf) -> bool:
    """Whether the BSDF honours a lobe mask when sampled, so that its diffuse lobe can be
    taken apart from the rest: the parts must add up to the whole. Mitsuba's ``principled``
    samples every lobe whatever the mask (its parts add up to more), ``mask`` samples
    nothing once its null lobe is masked out (its parts add up to less)."""
    si = dr.zeros(mi.SurfaceInteraction3f, 1)
    si.n = mi.Normal3f(0.0, 0.0, 1.0)
    si.sh_frame = mi.Frame3f(si.n)
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = mi.Vector3f(0.0, 0.0, 1.0)
    diffuse = int(mi.BSDFFlags.Diffuse)
    parts = [
        float(np.mean(np.array(albedo(bsdf, si, samples=_SPLIT_SAMPLES, type_mask=m)[0])))
        for m in (int(mi.BSDFFlags.All), diffuse, int(mi.BSDFFlags.All) & ~diffuse)
    ]
    return abs(parts[1] + parts[2] - parts[0]) <= _SPLIT_SLACK


def classify_bsdf(sid: str, bsdf, approximate: bool, splits: dict | None = None) -> Material:
    """A diffuse BSDF makes patches; one with a diffuse lobe and others (plastic, rough
    plastic, a blend of diffuse and metal, ...) is split: its diffuse lobe makes
    patches and the eye pass traces the rest; one without a diffuse lobe makes a specular
    object. ``approximate`` replaces every non-diffuse BSDF by its albedo instead.
    ``splits``: the split test's answers by BSDF, kept across the shapes of one scene (many
    shapes share a BSDF: the staircase's 337 split shapes hold 6)."""
    if bsdf is None:
        raise DiffradError(f"shape {sid!r}: has no BSDF")
    flags = int(bsdf.flags())
    diffuse_only = int(
        mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
    )
    twosided = bool(flags & int(mi.BSDFFlags.BackSide))
    has_diffuse = bool(flags & int(mi.BSDFFlags.DiffuseReflection))
    is_diffuse = bsdf.class_name() in _DIFFUSE_CLASSES and flags & ~diffuse_only == 0
    if is_diffuse and has_diffuse:
        return Material(twosided, False, False, False)
    if approximate:
        warnings.warn(
            f"shape {sid!r}: BSDF {bsdf.class_name()} approximated by its diffuse albedo",
            stacklevel=3,
        )
        return Material(twosided, True, False, False)
    if has_diffuse:
        if splits is None:
            splits = {}
        if id(bsdf) not in splits:  # the BSDF is kept beside its answer: its id stays its own
            splits[id(bsdf)] = (bsdf, _splits(bsdf))
        if splits[id(bsdf)][1]:
            return Material(twosided, False, False, True)
        warnings.warn(OptionWarning(
            "approximate_bsdf", f"shape {sid!r}: BSDF {bsdf.class_name()} ignores lobe masks, "
            "so its diffuse lobe cannot be split off; it is traced as a specular object (or "
            "approximate its BSDF by its diffuse albedo)"), stacklevel=3)  # fmt: skip
    return Material(twosided, False, True, False)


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
