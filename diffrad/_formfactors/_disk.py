"""Ray-traced form factors with source disks (Wallace, Elmquist & Haines 1989): method ``disk``.

Each patch carries ``samples`` = m^2 sample points, the centroids of the m^2 congruent
triangles of its m x m subdivision, so each point stands for exactly A/samples of its patch.
Seen from a point x of patch i, the piece of patch j around its sample point y is replaced by
a disk of area a = A_j / samples facing x, whose point-to-disk factor on the axis is exactly
a / (pi r^2 + a); tilted by the two cosines,

    dF(x, y) = a cos(t_i) cos(t_j) / (pi r^2 + a) * v(x, y),

with v(x, y) in {0, 1} from one shadow ray. This is F_{dx -> disk}, from the receiving point
to the source disk (Wallace et al. write the reciprocal F_{disk -> dx} = dA_x cos cos /
(pi r^2 + a), the factor from the source element to the receiving vertex; reciprocity
a F_{disk->dx} = dA_x F_{dx->disk} makes them the same estimate). Summed over the samples of
j it approximates F_{dx -> A_j}; averaged over the sample points x of i (the receivers) it is

    F_ij = 1/samples sum_x sum_y dF(x, y),

the fraction of the energy leaving i that reaches j: no reciprocity is needed. F_ji comes from
the same rays with the roles swapped (disk area A_i / samples), so A_i F_ij = A_j F_ji holds
up to the two disk areas in the denominators. The + a term keeps each dF <= 1 (the factor of
a disk touching the point) where the point-sample kernel 1 / r^2 is unbounded, e.g. near a
common edge; the price is a bias of relative size about a / (pi r^2), which vanishes as
samples grows. Sample points are fixed, so the method is deterministic; only the shadow
rays' ends are moved in-plane by JITTER of the sample spacing (a hash per ray), because on a
fixed grid the rays of symmetric pairs all cross the same mesh vertices and edges, where
Embree's non-watertight triangles can let a ray slip through.

Candidate pairs are those of ``analytic`` (each partly in front of the other's plane); per
pair samples^2 rays, so the cost is O(n^2 samples^2) rays with memory O(chunk).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._patches._mesh import Patches
from ._analytic import candidate_pairs, patch_corners, plane_tolerance, shadow_rays_between
from ._tracing import Tracer

DEFAULT_SAMPLES = 16
CHUNK_RAYS = 1 << 21  # shadow rays per chunk of pairs: memory O(chunk)
JITTER = 1e-3  # shadow-ray ends move in-plane by <= this fraction of the sample spacing


def grid_points(m: int) -> np.ndarray:
    """Barycentrics (m^2, 3) of the centroids of the m^2 congruent triangles of a triangle
    split m times along each edge (m (m + 1) / 2 upright, m (m - 1) / 2 inverted)."""
    points = []
    for a in range(m):
        for b in range(m - a):
            points.append((3 * a + 1, 3 * b + 1))  # upright: corners (a, b), (a+1, b), (a, b+1)
            if a + b < m - 1:
                points.append((3 * a + 2, 3 * b + 2))  # inverted: (a+1, b), (a, b+1), (a+1, b+1)
    ab = np.array(points, dtype=np.float64) / (3 * m)
    return np.stack([1.0 - ab.sum(axis=1), ab[:, 0], ab[:, 1]], axis=1)


def _jitter(key, other, normal, piece_area, lane: int):
    """In-plane offset of length <= JITTER sqrt(piece_area), hashed from (key, other)."""
    r = [
        mi.sample_tea_float32(key, other ^ (0x9E3779B9 * (lane + c) & 0xFFFFFFFF), 4)
        for c in range(3)
    ]
    v = mi.Vector3d(
        2.0 * mi.Float64(r[0]) - 1.0, 2.0 * mi.Float64(r[1]) - 1.0, 2.0 * mi.Float64(r[2]) - 1.0
    )
    v -= dr.dot(v, normal) * normal
    return JITTER * dr.sqrt(piece_area) * v / dr.sqrt(3.0)


def _disk_chunk(tracer, points, normal, area, i, j, samples):
    """F_ij and F_ji (P,) of the pairs (i, j): samples^2 rays per pair, one per (receiver,
    sample) couple, all in one Dr.Jit kernel (float64 geometry, float32 rays)."""
    block = samples * samples
    idx = dr.arange(mi.UInt32, len(i) * block)
    pair = idx // block
    s, q = (idx % block) // samples, idx % samples
    pi = dr.gather(mi.UInt32, mi.UInt32(i.astype(np.uint32)), pair)
    pj = dr.gather(mi.UInt32, mi.UInt32(j.astype(np.uint32)), pair)
    x = dr.gather(mi.Point3d, points, pi * samples + s)
    y = dr.gather(mi.Point3d, points, pj * samples + q)
    ni = dr.gather(mi.Vector3d, normal, pi)
    nj = dr.gather(mi.Vector3d, normal, pj)
    d = y - x
    r2 = dr.squared_norm(d)
    inv = dr.rsqrt(r2)
    cos_i, cos_j = dr.dot(d, ni) * inv, -dr.dot(d, nj) * inv
    facing = (cos_i > 0) & (cos_j > 0)
    a_i = dr.gather(mi.Float64, area, pi) / samples
    a_j = dr.gather(mi.Float64, area, pj) / samples
    # The shadow ray's ends move in-plane by JITTER x the sample spacing in a hashed direction
    # (Embree is not watertight: on the fixed grid, rays of symmetric pairs would all pass
    # through the same mesh vertices and edges, where they can slip through).
    x = x + _jitter(pi * samples + s, pj, ni, a_i, 0)
    y = y + _jitter(pj * samples + q, pi, nj, a_j, 3)
    blocked = tracer.scene.ray_test(shadow_rays_between(x, ni, y, nj), facing)
    kernel = dr.select(facing & ~blocked, cos_i * cos_j, 0.0)
    f_ij = dr.block_sum(a_j * kernel / (dr.pi * r2 + a_j), block) / samples
    f_ji = dr.block_sum(a_i * kernel / (dr.pi * r2 + a_i), block) / samples
    return np.array(f_ij, dtype=np.float64), np.array(f_ji, dtype=np.float64)


def disk(patches: Patches, *, samples: int = DEFAULT_SAMPLES, show_progress: bool = True):
    """(rows, cols, values) of F from ``samples`` disks per source and as many receiver points."""
    m = math.isqrt(samples) if isinstance(samples, int) and samples > 0 else 0
    if isinstance(samples, bool) or m == 0 or m * m != samples:
        raise DiffradError(
            f"--samples {samples}: must be a perfect square m^2 (m x m sub-triangles per patch)"
        )
    corners = patch_corners(patches)
    normal = patches.normal.astype(np.float64)
    first_i, first_j = candidate_pairs(
        corners, normal, plane_tolerance(patches), show_progress=show_progress
    )
    if len(first_i) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    tracer = Tracer(patches)
    # Sample points in the tracer's frame (centred on the scene), index patch * samples + s.
    points = np.einsum("sk,nkd->nsd", grid_points(m), corners - tracer.origin).reshape(-1, 3)
    points = mi.Point3d(*points.T)
    normal_d = mi.Vector3d(*normal.T)
    area = mi.Float64(patches.area.astype(np.float64))
    per_chunk = max(1, CHUNK_RAYS // (samples * samples))
    rows, cols, values = [], [], []
    starts = range(0, len(first_i), per_chunk)
    for first in progress(starts, desc="form factors", unit="chunk", disable=not show_progress):
        i = first_i[first : first + per_chunk]
        j = first_j[first : first + per_chunk]
        f_ij, f_ji = _disk_chunk(tracer, points, normal_d, area, i, j, samples)
        rows += [i, j]
        cols += [j, i]
        values += [f_ij, f_ji]
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(values)
