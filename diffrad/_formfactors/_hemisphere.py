"""Form factors by Nusselt's analogue on a deterministic grid: method ``hemisphere``.

Nusselt: F from a differential area to patch j is the area of j projected onto the unit
hemisphere and then orthogonally onto the base disk, over pi. The cosine-weighted hemisphere
warp (Mitsuba's ``square_to_cosine_hemisphere``, Shirley-Chiu concentric disk lifted to the
hemisphere) carries the uniform measure of the unit square to exactly that projected measure,
so a region of the square of area a maps to directions of form factor a. The
``resolution`` x ``resolution`` stratum centres of the square therefore give directions that
each carry weight 1 / resolution^2 *exactly* (no cell quadrature error, unlike the hemicube's
delta form factors), and F_ij is the fraction of them whose first hit is the front of j. No
random numbers: the result is a deterministic function of the geometry.

Sample points. Every direction is cast from each of ``grid``^2 points of the patch, the
centroids of the patch cut into grid^2 congruent triangles (grid parts per edge): exactly the
centroids of a mesh ``grid`` times finer. Each point has weight 1 / grid^2 and is lifted off
the patch by Mitsuba's spawn offset. ``grid = 1`` is the centroid: cheapest, but F is then
the differential-area F at the centroid, off by O((s / d)^2) for a patch of size s at
distance d. With grid = g this drops to O((s / (g d))^2), at g^2 times the rays. The default
g = 2 (4 points, 4096 rays per patch at the default resolution) quarters the point-sampling
error. Measured on Howell's C-11 (two 1 x 1 plates 1 apart, F = 0.1998), the exact F from
the sample points is off by +12.5 % (g = 1), +2.7 % (g = 2), +0.65 % (g = 4) with one patch
per triangle, and by +2.7 % / +0.65 % / +0.18 % with 8 patches per plate.

Aliasing, O(1/resolution): a stratum counts wholly for what its centre sees, so the error at
one point is at most about (h / 2) * (|du| + |dv|) integrated along the outline of patch j
pulled back into the square, h = 1 / resolution, plus O(h^2) per monotone piece
(tests/test_ff_hemicube.py). The grid is turned about each patch's normal by that patch's own
angle (``tangent_frames``) so grids of different patches do not alias coherently. Measured on
C-11 with 128 patches per plate and g = 2, against the exact F from the same points: +0.64 %,
-0.18 %, +0.15 % of F at resolution 16, 32, 64 (worst-case bounds 51, 21, 10 %); the
hemicube does better per ray there (+0.03 % with 12288 rays at its resolution 64). Row sums
are at most 1 (exactly 1 where every ray hits a front).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from ._hemicube import check_resolution, trace_directions

DEFAULT_RESOLUTION = 32
DEFAULT_GRID = 2


def cosine_directions(resolution: int) -> np.ndarray:
    """(resolution^2, 3) local directions: stratum centres of the square, cosine-warped."""
    res = check_resolution("hemisphere", resolution)
    u = (np.arange(res) + 0.5) / res
    x, y = np.meshgrid(u, u, indexing="ij")
    sample = mi.Point2f(x.ravel().astype(np.float32), y.ravel().astype(np.float32))
    d = mi.warp.square_to_cosine_hemisphere(sample)
    d = np.array(dr.normalize(d), dtype=np.float64).reshape(3, -1).T
    return d


def triangle_grid(grid: int) -> np.ndarray:
    """(grid^2, 3) barycentrics of the centroids of a triangle's grid^2 congruent sub-triangles."""
    i, j = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    i, j = i.ravel(), j.ravel()
    up = i + j <= grid - 1  # upward sub-triangles (i, j), (i + 1, j), (i, j + 1)
    down = i + j <= grid - 2  # downward ones (i + 1, j), (i, j + 1), (i + 1, j + 1)
    b1 = np.concatenate([(i[up] + 1 / 3) / grid, (i[down] + 2 / 3) / grid])
    b2 = np.concatenate([(j[up] + 1 / 3) / grid, (j[down] + 2 / 3) / grid])
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


def hemisphere(
    patches: Patches,
    *,
    resolution: int = DEFAULT_RESOLUTION,
    grid: int = DEFAULT_GRID,
    show_progress=True,
):
    """(rows, cols, values) of F from ``resolution``^2 cosine-grid directions cast from
    ``grid``^2 points of each patch."""
    directions = cosine_directions(resolution)
    if not (isinstance(grid, int) and not isinstance(grid, bool) and grid > 0):
        raise DiffradError(f"hemisphere grid {grid!r}: must be a positive integer")
    weights = np.full(len(directions), 1.0 / len(directions))
    return trace_directions(
        patches,
        directions,
        weights,
        points=triangle_grid(grid),
        desc="form factors (hemisphere)",
        show_progress=show_progress,
    )
