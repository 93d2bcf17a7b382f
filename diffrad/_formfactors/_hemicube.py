"""Form factors by the hemicube (Cohen & Greenberg 1985): method ``hemicube``.

A unit hemicube sits at each patch's centroid, its top face (z = 1, x, y in [-1, 1]) divided
into ``resolution`` x ``resolution`` cells and each of its four half side faces
(z in [0, 1]) into ``resolution`` x ``resolution / 2``. A cell with centre q carries the delta
form factor of the differential area at the centroid to the cell,

    top face:   dF = dA / (pi (1 + x^2 + y^2)^2)
    side face:  dF = z dA / (pi (1 + y^2 + z^2)^2)     (y along the face, z the height),

and F_ij is the sum of the delta form factors of the cells through which patch j's front is
the first thing seen (the item buffer).

Visibility by ray casting, not rasterisation. The item buffer is filled by casting one ray
through each cell centre with Mitsuba (``Tracer``): the same exact first-hit visibility, the
same Embree BVH and the same front/back rule as the other methods, and it runs on CUDA
unchanged. Rasterising the five faces would need a separate GL pipeline with its own near
plane, depth precision and clipping, and would see the scene differently from the other
methods. A ray starts at the centroid lifted off the patch by Mitsuba's spawn offset, exactly
like the ``raytrace`` method's rays.

Known errors.

* Aliasing, O(1/resolution): a cell counts wholly for the patch its centre sees. At one
  centroid the error is at most about (h / 2) * integral of dF/dA |dx| along the outline of
  patch j projected on the faces (h = 2 / resolution the cell size; x across the columns or
  the rows, whichever gives less): a strip half a cell wide along the outline, plus O(h^2)
  per corner (tests/test_ff_hemicube.py derives the full bound). For a 1 x 1 plate at
  distance 1 that worst case is ~1 % of F at resolution 256, and a patch smaller than a cell
  can be missed or counted as a whole cell. Each patch's hemicube is turned about its normal
  by its own angle (golden-angle sequence over the patch index), so cell grids are not
  aligned with the scene's edges and aliasing errors of different patches do not add up
  coherently: measured on Howell's C-11 (two 1 x 1 plates 1 apart, 128 patches each), the
  error against the exact F from the same centroids is +2.6e-4, +1.1e-4, -2e-5 of F at
  resolution 64, 128, 256, for worst-case bounds of 4.6, 2.0 and 0.9 %.
* Point sampling: F_ij is F from the differential area at the centroid of i, not the mean
  over patch i. The centroid rule is exact for F varying linearly over the patch; the error is
  O((s / d)^2) for a patch of size s at distance d from j: poor for large patches close
  together (neighbours sharing an edge), fine for s << d. On the C-11 case above it is
  +0.65 % with 32 patches per plate, +0.18 % with 128, +0.06 % with 512: the plates must be
  subdivided finely (``max_edge``) before the hemicube's resolution matters.
* Quadrature: a delta form factor is the integrand at the cell centre times the cell area,
  not the cell's exact form factor, so they sum to 1 over the hemicube only up to O(h^2):
  1 + 0.542 / resolution^2 (``delta_form_factors``). ``hemicube`` divides them by their sum,
  a change of F by that same O(h^2), so that every row sums to at most 1 (to exactly 1 where
  every cell sees a front, as in a closed scene): the solvers rely on rows <= 1.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._patches._mesh import Patches
from ._tracing import Tracer

DEFAULT_RESOLUTION = 128
CHUNK_RAYS = 1 << 22  # rays traced per kernel: bounds memory at O(chunk), not O(n * rays)
_GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)


def check_resolution(name: str, resolution, *, even: bool = False) -> int:
    """A positive integer (even where a face is split in halves), or a DiffradError."""
    ok = isinstance(resolution, int) and not isinstance(resolution, bool) and resolution > 0
    if not ok or (even and resolution % 2):
        kind = "a positive even integer" if even else "a positive integer"
        raise DiffradError(f"{name} resolution {resolution!r}: must be {kind}")
    return resolution


def tangent_frames(patches: Patches) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, t, n), each (n, 3) float64: the orthonormal frame (s, t, n) of every patch.

    n is the patch normal. (s, t) is Duff et al.'s branchless basis of n turned about n by
    2 pi frac((i + 1/2) * golden ratio) for patch i: deterministic, and different patches'
    cell grids are not aligned with each other or with the scene's axes.
    """
    n = np.asarray(patches.normal, dtype=np.float64)
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    s0 = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    t0 = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    angle = 2.0 * math.pi * np.mod((np.arange(len(n)) + 0.5) * _GOLDEN, 1.0)
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return c * s0 + s * t0, c * t0 - s * s0, n


def delta_form_factors(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(directions (K, 3) unit, local frame; delta form factors (K,)) of the hemicube cells.

    K = resolution^2 (top) + 4 * resolution * resolution / 2 (sides) = 3 resolution^2.
    """
    res = check_resolution("hemicube", resolution, even=True)
    h = 2.0 / res
    u = -1.0 + (np.arange(res) + 0.5) * h  # cell centres along a full edge
    z = (np.arange(res // 2) + 0.5) * h  # cell centres along a half edge, above the base
    x, y = np.meshgrid(u, u, indexing="ij")
    top = np.stack([x.ravel(), y.ravel(), np.ones(res * res)], axis=1)
    w_top = h * h / (math.pi * (1.0 + x.ravel() ** 2 + y.ravel() ** 2) ** 2)
    a, zz = (g.ravel() for g in np.meshgrid(u, z, indexing="ij"))
    w_side = h * h * zz / (math.pi * (1.0 + a * a + zz * zz) ** 2)
    one = np.ones_like(a)
    sides = [
        np.stack([one, a, zz], axis=1),  # face x = +1
        np.stack([-one, a, zz], axis=1),  # face x = -1
        np.stack([a, one, zz], axis=1),  # face y = +1
        np.stack([a, -one, zz], axis=1),  # face y = -1
    ]
    d = np.concatenate([top, *sides])
    w = np.concatenate([w_top] + [w_side] * 4)
    return d / np.linalg.norm(d, axis=1)[:, None], w


def _weighted_rows(hits: np.ndarray, weights: np.ndarray, n: int, dense: bool | None = None):
    """(row, col, sum of weights) of each non-zero, from rows of hit patch ids (-1 = miss) and
    the weight of each column of ``hits``. ``dense`` (default: when the table is at most
    twice the size of ``hits``) sums into a rows x (n + 1) table by np.bincount, O(rays);
    otherwise each row is sorted, O(rays log rays). Both sum each entry in ray order."""
    rows, per = hits.shape
    if dense is None:
        dense = rows * (n + 1) <= 2 * hits.size
    w = np.broadcast_to(weights, hits.shape)
    if dense:
        key = (np.arange(rows)[:, None] * (n + 1) + (hits + 1)).ravel()
        table = np.bincount(key, weights=w.ravel(), minlength=rows * (n + 1))
        table = table.reshape(rows, n + 1)[:, 1:]  # column 0 counted the misses
        r, c = np.nonzero(table)
        return r, c, table[r, c]
    order = np.argsort(hits, axis=1, kind="stable")
    s = np.take_along_axis(hits, order, axis=1).ravel()
    w = np.take_along_axis(w, order, axis=1).ravel()
    row = np.repeat(np.arange(rows), per)
    start = np.ones(len(s), dtype=bool)
    start[1:] = (s[1:] != s[:-1]) | (row[1:] != row[:-1])
    pos = np.flatnonzero(start)
    sums = np.add.reduceat(w, pos)
    keep = s[pos] >= 0
    return row[pos][keep], s[pos][keep], sums[keep]


def trace_directions(
    patches: Patches,
    directions: np.ndarray,
    weights: np.ndarray,
    *,
    points: np.ndarray | None = None,
    desc: str,
    show_progress: bool = True,
):
    """(rows, cols, values) of F from a fixed table of directions, the same for every patch.

    ``directions`` (K, 3) are in each patch's ``tangent_frames`` frame, ``weights`` (K,) the
    share of F each carries. ``points`` (M, 3) are barycentric sample points on each patch
    (default: the centroid); every point casts every direction, with weight weights / M.
    """
    tracer = Tracer(patches)
    n = patches.n
    if points is None:
        points = np.full((1, 3), 1.0 / 3.0)
    k_dirs, m_points = len(directions), len(points)
    per = k_dirs * m_points  # rays per patch
    ray_weight = np.tile(np.asarray(weights, dtype=np.float64) / m_points, m_points)
    table = mi.Vector3f(*np.asarray(directions, dtype=np.float32).T)
    bary = mi.Point2f(*np.asarray(points[:, 1:], dtype=np.float32).T)
    s, t, _ = tangent_frames(patches)
    frame_s = mi.Vector3f(*s.T.astype(np.float32))
    frame_t = mi.Vector3f(*t.T.astype(np.float32))
    per_chunk = max(1, CHUNK_RAYS // per)
    rows, cols, values = [], [], []
    starts = range(0, n, per_chunk)
    for first in progress(starts, desc=desc, unit="chunk", disable=not show_progress):
        count = min(per_chunk, n - first)
        idx = dr.arange(mi.UInt32, count * per)
        patch = mi.UInt32(first) + idx // per
        r = idx % per
        b = dr.gather(mi.Point2f, bary, r // k_dirs)
        local = dr.gather(mi.Vector3f, table, r % k_dirs)
        normal = dr.gather(mi.Normal3f, tracer.normal, patch)
        d = (
            dr.gather(mi.Vector3f, frame_s, patch) * local.x
            + dr.gather(mi.Vector3f, frame_t, patch) * local.y
            + mi.Vector3f(normal) * local.z
        )
        si = dr.zeros(mi.SurfaceInteraction3f, count * per)
        si.p = (
            dr.gather(mi.Point3f, tracer.p0, patch)
            + b.x * dr.gather(mi.Vector3f, tracer.e1, patch)
            + b.y * dr.gather(mi.Vector3f, tracer.e2, patch)
        )
        si.n = normal
        hit = tracer.first_hit(si.spawn_ray(d))
        hits = np.array(hit, dtype=np.int32).reshape(count, per)
        rr, cc, vv = _weighted_rows(hits, ray_weight, n)
        rows.append(rr + first)
        cols.append(cc)
        values.append(vv)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(values)


def hemicube(patches: Patches, *, resolution: int = DEFAULT_RESOLUTION, show_progress=True):
    """(rows, cols, values) of F from a ``resolution`` hemicube at each patch's centroid."""
    directions, weights = delta_form_factors(resolution)
    return trace_directions(
        patches,
        directions,
        weights / weights.sum(),  # rows <= 1 exactly (see the module docstring)
        desc="form factors (hemicube)",
        show_progress=show_progress,
    )
