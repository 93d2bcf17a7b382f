"""Materials: which BSDFs radiosity models as diffuse patches and which make specular objects."""

from __future__ import annotations

import warnings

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
