"""Closed-form columns for some patches in a ray-traced F: what a fit of their emission needs.

A ray-traced row i estimates F_ij as the share of patch i's N cosine rays that land on j, so
F_ij of a small, distant patch j rests on a handful of rays. Summed over many j that noise
averages out, but a fit that solves for each patch's emission (an emission map) sees every
column of F on its own: a column whose rays happen to be 3% too many makes that patch look 3%
brighter in every image, and the fit, seeing the same images, gives it 3% less emission and
its neighbours more (measured on the panel room: 3.6% rms per ceiling patch at 1024 rays,
enough to move 10% of the power between panels).

``exact_columns`` replaces every entry whose row or column is in a set S (the fitted
emitters) with Lambert's closed form (``_analytic``: exact where nothing occludes, shadow
rays where something may) and keeps the rays' entries between patches outside S. Each part
is unbiased for its own entries, so the merged F is too; the rows of patches outside S now
sum to 1 only in expectation, as before. Cost: the analytic method on |S| n pairs instead of
n^2 / 2. Mirror-world transport (light between patches through mirrors and glass) is in the
rays' entries only, so a scene with specular objects keeps its rays (``exact_columns``
refuses it: the caller keeps the ray-traced F and says so).
"""

from __future__ import annotations

import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from .._patches._solids import SHARE_POINTS, exposed_share
from ._analytic import DEFAULT_SHADOW_RAYS, analytic_entries
from ._matrix import MIN_RAYS_SHARE, FormFactors

# |S| x n pair tests at most (the panel room: 512 x 3312 = 1.7e6, 12.7 s); beyond it the
# closed form's cost grows past the rays' and callers keep the rays (``within_budget``).
MAX_PAIRS = 1 << 24


def within_budget(only: np.ndarray) -> bool:
    """Whether the closed form for the patches of ``only`` stays within MAX_PAIRS tests."""
    return int(np.count_nonzero(only)) * len(only) <= MAX_PAIRS


def exact_columns(
    ff: FormFactors,
    patches: Patches,
    only: np.ndarray,
    *,
    shadow_rays: int = DEFAULT_SHADOW_RAYS,
    show_progress: bool = False,
) -> FormFactors:
    """``ff`` with the entries of the rows and columns of ``only`` ((n,) bool) in closed form
    (module docstring); ``options["exact_columns"]`` counts them."""
    only = np.asarray(only, dtype=bool)
    if only.shape != (patches.n,):
        raise DiffradError(f"exact columns: a mask of shape {only.shape}, expected ({patches.n},)")
    if ff.n != patches.n:
        raise DiffradError(f"form factors are for {ff.n} patches, the scene has {patches.n}")
    if patches.specular or ff.channels != 1:
        raise DiffradError(
            "exact columns: the scene has specular objects, whose light between patches only "
            "the rays carry"
        )
    if not only.any():
        return ff
    rows = ff.rows
    keep = ~(only[rows] | only[ff.indices])
    r, c, v = analytic_entries(patches, only=only, shadow_rays=shadow_rays,
                               show_progress=show_progress)  # fmt: skip
    share = ff.exposed_share
    if share is not None:
        # The rays' rows are means over the exposed areas, the closed form's over the whole
        # patch (its buried points see no light): divided by the exposed share, found without
        # rays, so that the columns stay free of ray noise. The rows of S are closed-form
        # throughout: theirs is the share the solvers' exposed areas take.
        fixed = exposed_share(patches, floor=MIN_RAYS_SHARE)
        v = np.where(fixed[r] > MIN_RAYS_SHARE / SHARE_POINTS, v / fixed[r], 0.0)  # buried
        share = np.where(only, fixed, share)
    options = {**ff.options, "exact_columns": int(only.sum()), "exact_shadow_rays": shadow_rays}
    return FormFactors.from_entries(
        ff.n,
        np.concatenate([rows[keep], r]),
        np.concatenate([ff.indices[keep].astype(np.int64), c]),
        np.concatenate([ff.values[keep], v]),
        method=ff.method,
        options=options,
        exposed_share=share,
    )
