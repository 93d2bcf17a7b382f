"""How large a run will be, before it subdivides or traces anything: the patch count that
``make_patches`` will make (the subdivision's count exactly, but where an edge is h 2^k to
the last bits, which rounding may split once more: midpoint splitting makes a triangle whose
longest edge is L > h into 4^k triangles, k = ceil(log2(L / h)), each edge halved per level;
merging to a budget about) and a peak-memory model of the stages that follow, so that a run
that would not fit the machine's memory is refused in one line instead of running out after
minutes.

The memory model, peak resident bytes = BASE + patches x (PER_PATCH + PER_PATCH_RAY x rays),
is fitted to whole ``diffrad solve --no-render`` processes of the Cornell box at 16,512 to
264,192 patches with 32 and 256 rays and of two other scenes, error estimate included
(docs/benchmarks/memory_estimate.md); it covers the flat form-factor methods that store F by
rays, and it overestimates the others and runs without the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._scene._load import Scene
from ._mesh import _drop_degenerate, _total_area, budget_edge, check_budget, merge_target

BASE_BYTES = 256 << 20  # the interpreter, Mitsuba, Dr.Jit and the scene
# Geometry, materials, the subdivision's temporaries, the error estimate's coarse mesh and
# per-patch terms; F's entries and the tracer's wavefront per ray, the error estimate's
# replica F traced while F is kept.
PER_PATCH_BYTES = 1900
PER_PATCH_RAY_BYTES = 60


@dataclass(frozen=True)
class RunEstimate:
    """``triangles``: patch sides after subdivision (two-sided shapes twice); ``patches``
    after merging; ``rays`` per patch; the modelled peak memory in bytes."""

    triangles: int
    patches: int
    rays: int
    peak_bytes: int


def subdivided_triangles(scene: Scene, max_edge: float) -> int:
    """Triangles (both sides of two-sided shapes) that subdividing to ``max_edge`` makes."""
    total = 0.0  # float: an absurd max_edge must not overflow an integer count
    for shape in scene.shapes:
        faces, _ = _drop_degenerate(shape.vertices, shape.faces)  # as make_patches drops them
        tri = shape.vertices[faces]
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
        ratio = np.maximum(longest / max_edge, 1.0)
        levels = np.ceil(np.log2(ratio))
        total += float(np.sum(4.0**levels)) * (2 if shape.twosided else 1)
    return int(min(total, 2**62))


def estimate_run(scene: Scene, *, max_edge: float | None, budget, rays) -> RunEstimate:
    """The patches ``make_patches(scene, max_edge=max_edge, budget=budget)`` will make and the
    peak memory of tracing ``rays`` per patch (``rays`` may be a function of the patch
    count, as ray budgets are)."""
    budget = check_budget(budget)
    max_edge = budget_edge(scene, max_edge, budget)
    if max_edge is None:
        max_edge = scene.default_max_edge
    triangles = subdivided_triangles(scene, max_edge)
    target = merge_target(scene, budget, triangles)
    # Merging makes clusters of at most the target area: about the budget's count.
    patches = triangles if target is None else min(triangles, round(_total_area(scene) / target))
    per_patch = rays(patches) if callable(rays) else int(rays)
    peak = BASE_BYTES + triangles * PER_PATCH_BYTES + patches * per_patch * PER_PATCH_RAY_BYTES
    return RunEstimate(triangles, patches, per_patch, int(peak))
