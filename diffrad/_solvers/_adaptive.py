"""Where adaptive refinement splits patches (``diffrad solve --refine K``).

After a solve, a patch is marked for splitting (``_patches._refine.split_patches``) where the
solution needs more elements than the mesh gives it:

* **radiosity gradient**: it and an edge neighbour of the same shape and side differ by more
  than ``gradient`` of their mean radiosity (floored at ``FLOOR`` of the scene's mean, so
  that dark corners are not refined for noise), in any colour channel: contact lines and
  the penumbrae of indirect light show up here;
* **shadow boundary**: of ``SHADOW_RAYS`` shadow rays from stratified points on the patch to
  points on the area lights (chosen by emitted power), some are blocked and some are not:
  the patch straddles a shadow edge of direct light, whatever the solution says.

A patch is split only while it is larger than ``MIN_FRACTION`` of the scene's mean patch
area at the start (``min_area``), so refinement ends.
"""

from __future__ import annotations

import numbers

import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._analytic import shadow_rays_between
from .._formfactors._tracing import TraceScene
from .._patches._mesh import Patches

DEFAULT_GRADIENT = 0.25  # relative jump of B between neighbours that marks both
FLOOR = 0.1  # of the scene's mean radiosity: the least B a jump is measured against
SHADOW_RAYS = 16  # shadow rays per patch to the area lights
MIN_FRACTION = 1.0 / 64  # patches are split down to this fraction of the mean start area


def _edge_neighbours(patches: Patches) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) patch pairs on the same side of triangles that share an edge."""
    f = patches.faces
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(f)), 3)
    key = edges[:, 0] * (len(patches.vertices) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner = key[order], owner[order]
    pair = np.flatnonzero(key[1:] == key[:-1])
    t1, t2 = owner[pair], owner[pair + 1]
    same = patches.tri_shape[t1] == patches.tri_shape[t2]
    t1, t2 = t1[same], t2[same]
    i = np.concatenate([patches.tri_front[t1], patches.tri_back[t1]])
    j = np.concatenate([patches.tri_front[t2], patches.tri_back[t2]])
    ok = (i >= 0) & (j >= 0) & (i != j)
    return i[ok], j[ok]


def gradient_marks(patches: Patches, radiosity: np.ndarray, gradient: float) -> np.ndarray:
    """(n,) bool: patches whose radiosity jumps to an edge neighbour's by more than
    ``gradient`` of the pair's mean (floored)."""
    i, j = _edge_neighbours(patches)
    dark = patches.emission.max(axis=1) == 0
    area = patches.area[dark]
    mean = (area[:, None] * radiosity[dark]).sum(0) / max(area.sum(), 1e-300)
    floor = FLOOR * mean
    level = np.maximum(0.5 * (radiosity[i] + radiosity[j]), floor)
    jump = np.any(np.abs(radiosity[i] - radiosity[j]) > gradient * level, axis=1)
    marks = np.zeros(patches.n, dtype=bool)
    marks[i[jump]] = True
    marks[j[jump]] = True
    return marks


def shadow_marks(patches: Patches, *, seed: int = 0) -> np.ndarray:
    """(n,) bool: patches that see the area lights partly (some shadow rays blocked, some
    not): they straddle a shadow boundary of direct light."""
    power = patches.area * patches.emission.sum(axis=1)
    lights = np.flatnonzero(power > 0)
    marks = np.zeros(patches.n, dtype=bool)
    if len(lights) == 0:
        return marks
    rng = np.random.default_rng(seed)
    receivers = np.flatnonzero(power == 0)
    m = SHADOW_RAYS
    count = len(receivers) * m
    patch = np.repeat(receivers, m)
    # Stratified in the first coordinate (which triangle of a merged patch, or along the
    # square-root warp), uniform in the others; light points by emitted power.
    strata = (np.tile(np.arange(m), len(receivers)) + rng.random(count)) / m
    u = np.stack([strata, rng.random(count), rng.random(count)], axis=1)
    x = patches.sample_points(patch, u)
    cdf = np.cumsum(power[lights]) / power[lights].sum()
    light = lights[np.minimum(np.searchsorted(cdf, rng.random(count)), len(lights) - 1)]
    y = patches.sample_points(light, rng.random((count, 3)))
    nx, ny = patches.normal[patch], patches.normal[light]
    d = y - x
    facing = (np.einsum("ij,ij->i", d, nx) > 0) & (np.einsum("ij,ij->i", d, ny) < 0)
    tracer = TraceScene(
        patches, 0.5 * (patches.vertices.min(axis=0) + patches.vertices.max(axis=0))
    )
    o = tracer.origin
    ray = shadow_rays_between(
        mi.Point3d(*(x - o).T), mi.Vector3d(*nx.T), mi.Point3d(*(y - o).T), mi.Vector3d(*ny.T)
    )
    blocked = np.array(tracer.scene.ray_test(ray, mi.Bool(facing)), dtype=bool)
    seen = facing & ~blocked
    hidden = facing & blocked
    # Per receiver: any ray seeing the light and any blocked one.
    any_seen = np.bincount(patch, seen, patches.n) > 0
    any_hidden = np.bincount(patch, hidden, patches.n) > 0
    marks[any_seen & any_hidden] = True
    return marks


def refinement_marks(
    patches: Patches,
    radiosity: np.ndarray,
    *,
    min_area: float,
    gradient: float = DEFAULT_GRADIENT,
    seed: int = 0,
    shadow: np.ndarray | None = None,
) -> np.ndarray:
    """(n,) bool: the patches to split (module docstring), larger than ``min_area``;
    ``shadow``: the shadow-boundary marks when already traced (``--area-lights sampled``'s
    shadow rays), else ``shadow_marks``."""
    # |B_i - B_j| <= B_i + B_j (B >= 0): a jump of 2 or more of the mean is never exceeded.
    if not (isinstance(gradient, numbers.Real) and 0 < gradient < 2):
        raise DiffradError(f"gradient {gradient!r}: must be a number in (0, 2)")
    if shadow is None:
        shadow = shadow_marks(patches, seed=seed)
    marks = gradient_marks(patches, radiosity, gradient) | shadow
    return marks & (patches.area > min_area)


def min_area_for(patches: Patches) -> float:
    """The smallest area refinement splits: ``MIN_FRACTION`` of the mean start area."""
    return MIN_FRACTION * float(patches.area.mean())
