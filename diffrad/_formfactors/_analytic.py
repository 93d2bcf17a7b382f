"""Form factors from the closed form of a point-to-polygon factor: method ``analytic``.

Stokes' theorem turns the area integral of the kernel cos(t_i) cos(t_j) / (pi r^2) over a
polygon P seen from a point x with normal n into a contour integral (Lambert's formula):

    F_{dx->P} = 1/(2 pi) sum_k gamma_k  n . (R_{k+1} x R_k) / |R_{k+1} x R_k|,

R_k = v_k - x, gamma_k = angle(R_k, R_{k+1}) and the vertices v_k wound counter-clockwise
about P's front normal. It holds for the front of P seen from x in front of P, with P entirely
in front of x's tangent plane. So for a pair (i, j) both triangles are clipped first, once per
pair, since a patch is flat: j to the half-space in front of i's plane (the source polygon
j'), and i to the half-space in front of j's plane (the receiving domain D; points of i behind
j see j's back). Then

    F_ij = 1/A_i  int_D F_{dx->j'} dA(x),

an integral of a bounded (0 <= F_{dx->j'} <= 1) function over a convex polygon, computed in
float64 with conical Gauss product rules (degree 2m - 1, m^2 points; see ``triangle_rule``).

Where the integrand is smooth. Each edge term is analytic in x except on its own segment, so
the integrand is analytic on D except near the edges of j', and at distance R from them its
Taylor series converges with radius about R. The one exception is the clip edge of j' (the
part of j' on i's plane, e.g. a common edge): x approaches it only from D's side, from which
the edge term continues analytically across it (gamma -> pi - s L / |R_a . R_b|). So the
singular set is the edges of j' other than its clip edge, and it reaches D only at the clip
edge's end points (for adjacent patches: the ends of the common edge), where the integrand
is bounded but has a direction-dependent limit.

Quadrature rule (order=None). D is split into one or two triangles (cells). For a cell of
radius r (from its centroid) whose centroid lies at distance R from the singular set, a
degree 2m - 1 Gauss-type rule has a relative error of about rho^(2m) with
rho = r / (R + sqrt(R^2 - r^2)), the inverse parameter of the Bernstein ellipse through the
singularity in the worst direction (-> r / 2R for R >> r; constants of the remainder are
dropped). A cell takes the fewest points m <= MAX_POINTS_PER_AXIS with rho^(2m) <= tol, else
it is bisected at its longest edge (which also turns slivers into well-shaped cells). So
far pairs take one point (the centroid, for rho <= tol^(1/2)), and close and adjacent pairs
are refined geometrically toward the singular set. A cell that still touches it after
``max_depth`` bisections (around the end points of a common edge) is integrated as it is:
the integrand is in [0, 1] there, so its error is at most its area, 2^-max_depth of the cell
it came from (2.3e-10 at the default 32), and a few (<= 8) such cells meet at a singular
point: about 2e-9 A_i per point, under tol x A_i F_ij for F_ij >= 2e-3. Target: relative
error ~tol (default 1e-6) on each unoccluded F_ij; measured: <= 4e-8 on Howell's cases (the
float32 scene geometry's own error), <= 1e-5 on single sliver pairs (against tol = 1e-11).
An integer ``order`` instead uses one rule of that degree per cell of D, without refinement.
The integrand is evaluated in float64 Dr.Jit kernels (one per rule size and batch).

Visibility. Per unordered pair, ``shadow_rays`` rays from stratified points of D to stratified
points of j' (both patches' front sides, each end lifted off its surface by Mitsuba's spawn
offset; Hammersley points, Cranley-Patterson rotated by a hash of the pair so that rays of
symmetric pairs do not all cross the same mesh vertices, where Embree's non-watertight
triangles can let a ray slip through); V_ij = V_ji = the fraction that is unblocked, and
F_ij = V_ij x the unoccluded integral. A pair whose rays are all unblocked gets exactly 1, so
unoccluded pairs carry no sampling noise; for partly occluded ones the fraction of segments
stands in for the kernel-weighted visibility, so rows there can exceed 1 slightly.

Candidate pairs are all unordered (i, j) with j partly in front of i's plane and i partly in
front of j's (vertices farther than ``plane_tolerance`` from the plane), found in O(n^2)
vectorised tests over chunks of rows. Both directions of a pair are integrated separately
(A_i F_ij = A_j F_ji is not imposed), so reciprocity is a check of the quadrature. Cost:
O(n^2) for the candidate test, O(P (cells x points + shadow_rays)) for P candidate pairs,
with memory O(chunk); the matrix holds up to 2 P entries.
"""

from __future__ import annotations

import math
from functools import cache

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError, OptionError
from .._core._progress import progress
from .._patches._mesh import Patches
from ._tracing import Tracer

DEFAULT_TOL = 1e-6
DEFAULT_MAX_DEPTH = 32  # longest-edge bisections: cells down to 2^-32 of the area
DEFAULT_SHADOW_RAYS = 16
MAX_POINTS_PER_AXIS = 8  # m: degree 2m - 1 = 15, 64 points per cell
CHUNK_PAIRS = 1 << 14  # unordered pairs integrated per chunk
BATCH_POINTS = 1 << 22  # integrand evaluations per kernel (memory O(batch))
CANDIDATE_BLOCK = 1 << 22  # patch-pair tests per candidate block
# Vertices within PLANE_EPS x the scene's coordinate scale of a plane count as on it: float32
# scene transforms leave about 1e-7 relative error (e.g. the common edge of two shapes).
PLANE_EPS = 1e-6


# ---------------------------------------------------------------------------------------------
# Quadrature rules


def _gauss_legendre01(m: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(m)
    return 0.5 * (x + 1.0), 0.5 * w


def _gauss_jacobi01(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss rule for int_0^1 g(u) u du (Stieltjes procedure + Golub-Welsch, exact moments)."""
    x, w = _gauss_legendre01(m + 2)  # exact for the degree <= 2m + 1 products below
    w = w * x
    alpha, beta = np.zeros(m), np.zeros(m)
    p_prev, p = np.zeros_like(x), np.ones_like(x)
    norm_prev = 1.0
    for k in range(m):
        norm = np.sum(w * p * p)
        alpha[k] = np.sum(w * x * p * p) / norm
        beta[k] = norm / norm_prev if k else norm
        p_prev, p = p, (x - alpha[k]) * p - (beta[k] if k else 0.0) * p_prev
        norm_prev = norm
    jacobi = np.diag(alpha) + np.diag(np.sqrt(beta[1:]), 1) + np.diag(np.sqrt(beta[1:]), -1)
    nodes, vectors = np.linalg.eigh(jacobi)
    return nodes, beta[0] * vectors[0] ** 2


@cache
def triangle_rule(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Conical product rule with m^2 points, exact for polynomials of degree 2m - 1.

    Collapsed coordinates x = (1 - u) A + u (1 - v) B + u v C map the unit square onto the
    triangle with Jacobian 2 area u: Gauss-Jacobi (weight u) in u, Gauss-Legendre in v.
    Returns barycentrics (m^2, 3) and weights (m^2,) summing to 1 (fractions of the area).
    """
    u, wu = _gauss_jacobi01(m)
    v, wv = _gauss_legendre01(m)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    bary = np.stack([1.0 - uu, uu * (1.0 - vv), uu * vv], axis=-1).reshape(-1, 3)
    weight = 2.0 * np.outer(wu, wv).ravel()
    return bary, weight


# ---------------------------------------------------------------------------------------------
# Geometry shared with the disk method


def patch_corners(patches: Patches) -> np.ndarray:
    """(n, 3, 3) float64 corners wound counter-clockwise about each patch's own normal (a back
    patch of a two-sided shape reverses its triangle). The closed forms of the analytic and
    disk methods integrate over one triangle per patch: merged patches are refused."""
    if patches.merged:
        raise OptionError(
            "patches", "the analytic and disk form factors integrate over one triangle per "
            f"patch, and {patches.merged_triangles} triangles are merged into patches of "
            "several: use patches 'off', or raytrace",
        )  # fmt: skip
    corners = patches.vertices[patches.faces[patches.patch_tri]].astype(np.float64)
    back = patches.patch_side < 0
    corners[back] = corners[back][:, ::-1]
    return corners


def plane_tolerance(patches: Patches) -> float:
    v = patches.vertices
    return PLANE_EPS * float(max(np.abs(v).max(), np.ptp(v, axis=0).max()))


def candidate_pairs(
    corners: np.ndarray, normal: np.ndarray, eps: float, show_progress=False, *, only=None
):
    """Unordered pairs (i < j) with j partly in front of i's plane and i partly in front of
    j's; with ``only`` (n,) bool, just the pairs with a member in it (O(|only| n) tests)."""
    n = len(corners)
    offset = np.einsum("nd,nd->n", normal, corners[:, 0])
    flat = corners.reshape(-1, 3)
    block = max(1, CANDIDATE_BLOCK // (3 * n))
    subset = np.arange(n) if only is None else np.flatnonzero(only)
    rows, cols = [], []
    starts = range(0, len(subset), block)
    for first in progress(starts, desc="candidate pairs", unit="block", disable=not show_progress):
        a = subset[first : first + block]
        # j_front[a, j]: some vertex of j lies in front of the plane of patch a;
        # i_front[a, j]: some vertex of patch a lies in front of j's plane.
        d_ij = (normal[a] @ flat.T).reshape(len(a), n, 3)
        j_front = (d_ij - offset[a, None, None]).max(axis=2) > eps
        d_ji = (normal @ corners[a].reshape(-1, 3).T).reshape(n, len(a), 3)
        i_front = (d_ji - offset[:, None, None]).max(axis=2).T > eps
        ok = j_front & i_front
        # each unordered pair once: as (i < j), or from its member in ``only``
        ok &= (np.arange(n)[None, :] > a[:, None]) | (False if only is None else ~only[None, :])
        r, c = np.nonzero(ok)
        r = a[r]
        lo, hi = np.minimum(r, c), np.maximum(r, c)
        rows.append(lo)
        cols.append(hi)
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(cols)


def clip_triangles(tri: np.ndarray, normal: np.ndarray, point: np.ndarray, eps: float):
    """Clip triangles (P, 3, 3) to the open half-space (y - point) . normal > 0.

    Vertices within ``eps`` of the plane count as on it (outside). Returns the convex polygon
    as ``poly`` (P, 4, 3) with ``count`` (P,) vertices in 0, 3 or 4 (the 4th repeats the 3rd
    when there are 3), keeping the winding, and ``clip_edge`` (P, 4) marking the polygon edge
    k -> k + 1 that lies on the plane (from the exit to the entry point; absent when unclipped).
    """
    d = ((tri - point[:, None, :]) @ normal[:, :, None])[..., 0]
    d = np.where(np.abs(d) <= eps, 0.0, d)
    inside = d > 0
    nxt = np.roll(np.arange(3), -1)
    cross = inside != inside[:, nxt]
    denom = np.where(cross, d - d[:, nxt], 1.0)
    t = np.where(cross, d / denom, 0.0)
    hit = tri + t[..., None] * (tri[:, nxt] - tri)
    # Slots v0, P0, v1, P1, v2, P2 (P_k on edge k -> k + 1), compacted in order.
    slots = np.stack([tri, hit], axis=2).reshape(-1, 6, 3)
    valid = np.stack([inside, cross], axis=2).reshape(-1, 6)
    is_hit = np.tile([False, True], 3)
    order = np.argsort(~valid, axis=1, kind="stable")[:, :4]
    count = valid.sum(axis=1)
    poly = np.take_along_axis(slots, order[..., None], axis=1)
    poly_hit = is_hit[order] & np.take_along_axis(valid, order, axis=1)
    three = count == 3
    poly[three, 3] = poly[three, 2]
    poly_hit[three, 3] = False
    # The clip edge joins two consecutive intersection points (exit -> entry).
    k = np.arange(4)
    nxt4 = np.where(k[None, :] + 1 < count[:, None], k[None, :] + 1, 0)
    clip_edge = poly_hit & np.take_along_axis(poly_hit, nxt4, axis=1)
    clip_edge &= k[None, :] < count[:, None]
    return poly, count, clip_edge


def polygon_edges(poly: np.ndarray, count: np.ndarray):
    """Edges k -> k + 1 (cyclic over ``count`` vertices) as start, end (P, 4, 3) and valid."""
    k = np.arange(4)
    nxt = np.where(k[None, :] + 1 < count[:, None], k[None, :] + 1, 0)
    end = np.take_along_axis(poly, nxt[..., None], axis=1)
    return poly, end, k[None, :] < count[:, None]


def fan_triangles(poly: np.ndarray) -> np.ndarray:
    """(P, 2, 3, 3): triangles (p0, p1, p2) and (p0, p2, p3) of a convex polygon of 3-4 vertices
    (the second is degenerate for 3)."""
    return np.stack([poly[:, [0, 1, 2]], poly[:, [0, 2, 3]]], axis=1)


def triangle_area(tri: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(
        np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]), axis=-1
    )


def hammersley(count: int) -> np.ndarray:
    """(count, 2) Hammersley points centred in their strata of the first coordinate."""
    k = np.arange(count)
    rev = np.array([int(f"{i:032b}"[::-1], 2) for i in range(count)], dtype=np.float64) / 2**32
    return np.stack([(k + 0.5) / count, np.mod(rev + 0.5 / count, 1.0)], axis=1)


class PolygonSampler:
    """Area-uniform points on P convex polygons (P, 4, 3) (3 or 4 vertices, see
    ``clip_triangles``) in Dr.Jit float64: the first unit coordinate picks one of the two fan
    triangles in proportion to its area and is rescaled, then (u, v) is warped onto it."""

    def __init__(self, poly: np.ndarray, origin: np.ndarray):
        fan = fan_triangles(poly - origin)  # (P, 2, 3, 3), in the tracer's frame
        area = triangle_area(fan)
        self.share = mi.Float64(area[:, 0] / np.maximum(area.sum(axis=1), 1e-300))
        corners = np.ascontiguousarray(fan.transpose(2, 3, 0, 1).reshape(3, 3, -1))
        self.corner = [mi.Point3d(*(mi.Float64(c) for c in corners[v])) for v in range(3)]

    def __call__(self, index, u, v):
        """Points of polygons ``index`` (UInt32) at unit-square coordinates (u, v)."""
        share = dr.gather(mi.Float64, self.share, index)
        first = u < share
        u = dr.select(
            first, u / dr.maximum(share, 1e-300), (u - share) / dr.maximum(1 - share, 1e-300)
        )
        s = dr.sqrt(1.0 - dr.clip(u, 0.0, 1.0))
        tri = index * 2 + dr.select(first, 0, 1)
        a, b, c = (dr.gather(mi.Point3d, corner, tri) for corner in self.corner)
        return s * (1.0 - v) * a + (1.0 - s) * b + s * v * c


def shadow_rays_between(x, nx, y, ny):
    """Rays x -> y (tracer frame, float64 in, float32 out), both ends lifted off their surface
    (normals nx, ny) by Mitsuba's spawn offset (1 + max|p|) RayEpsilon; the ray stops
    ShadowEpsilon short of its end."""
    eps = float(mi.math.RayEpsilon)
    o = mi.Point3f(x + (1.0 + dr.max(dr.abs(x))) * eps * nx)
    t = mi.Point3f(y + (1.0 + dr.max(dr.abs(y))) * eps * ny)
    ray = mi.Ray3f(o, mi.Vector3f(t - o))
    ray.maxt = mi.Float(1.0 - float(mi.math.ShadowEpsilon))
    return ray


# ---------------------------------------------------------------------------------------------
# The integrand and its adaptive quadrature


def point_polygon(x, normal, start, end, valid) -> np.ndarray:
    """Numpy reference of the integrand (the tests check the Dr.Jit kernel against it).

    F_{dx->P} (N,) by Lambert's formula for points x (3, N) with normals (3, N) and polygon
    edges start -> end (E, 3, N) (``valid`` (E, N)) wound counter-clockwise about P's front.
    Component-major arrays keep every numpy operation on contiguous rows."""
    total = np.zeros(x.shape[1])
    for e in range(start.shape[0]):
        ax, ay, az = start[e, 0] - x[0], start[e, 1] - x[1], start[e, 2] - x[2]
        bx, by, bz = end[e, 0] - x[0], end[e, 1] - x[1], end[e, 2] - x[2]
        cx, cy, cz = by * az - bz * ay, bz * ax - bx * az, bx * ay - by * ax  # R_{k+1} x R_k
        norm = np.sqrt(cx * cx + cy * cy + cz * cz)
        dot = ax * bx + ay * by + az * bz
        nc = normal[0] * cx + normal[1] * cy + normal[2] * cz
        # gamma / |c|; as |c| -> 0 with a . b > 0 it tends to 1 / (a . b) (and n . c -> 0).
        tiny = norm <= 1e-14 * np.abs(dot)
        safe = np.where(tiny, 1.0, norm)
        ratio = np.arctan2(norm, dot) / safe
        if np.any(tiny):
            ratio = np.where(tiny, np.where(dot > 0, 1.0 / np.where(dot > 0, dot, 1.0), 0.0), ratio)
        total += np.where(valid[e], ratio * nc, 0.0)
    return total / (2.0 * math.pi)


def _segment_distance(p, a, b) -> np.ndarray:
    """Distance (N,) from points p (N, 3) to segments a -> b (N, 3)."""
    ab = b - a
    t = ((p - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-300)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * ab, axis=1)


def points_needed(radius: np.ndarray, reach: np.ndarray, tol: float) -> np.ndarray:
    """Smallest m with rho^(2m) <= tol, rho = r / (R + sqrt(R^2 - r^2)) the inverse Bernstein
    ellipse parameter of a cell of radius r whose nearest singularity is at distance R (the
    worst case, a singularity along a diameter; -> r / 2R for R >> r). MAX_POINTS_PER_AXIS + 1
    where R <= r (the cell must be split)."""
    big = MAX_POINTS_PER_AXIS + 1
    ok = reach > radius
    safe = np.where(ok, reach, 2.0 * radius + 1.0)
    rho = radius / (safe + np.sqrt(safe * safe - radius * radius))
    with np.errstate(divide="ignore"):
        m = np.ceil(math.log(tol) / (2.0 * np.log(np.maximum(rho, 1e-300))))
    m = np.where(ok & (rho < 1.0), np.nan_to_num(m, posinf=big), big)
    return np.clip(m, 1, big).astype(np.int64)


def _lambert_jit(x, n, start, end, valid):
    """Dr.Jit float64 twin of ``point_polygon`` for one point per lane (edges as lists)."""
    total = dr.zeros(mi.Float64, dr.width(x))
    for a0, b0, ok in zip(start, end, valid, strict=True):
        a, b = a0 - x, b0 - x
        c = dr.cross(b, a)  # R_{k+1} x R_k
        norm = dr.norm(c)
        dot = dr.dot(a, b)
        tiny = norm <= 1e-14 * dr.abs(dot)
        ratio = dr.select(
            tiny,
            dr.select(dot > 0, dr.rcp(dr.select(dot > 0, dot, 1.0)), 0.0),
            dr.atan2(norm, dot) / dr.select(tiny, 1.0, norm),
        )
        total += dr.select(ok, ratio * dr.dot(n, c), 0.0)
    return total / (2.0 * dr.pi)


class _Sources:
    """Receiver normals and source-polygon edges of Q directed pairs, as Dr.Jit arrays."""

    def __init__(self, normal, start, end, valid):
        self.normal = mi.Vector3d(*normal.T)
        self.start = [mi.Point3d(*start[:, e].T) for e in range(start.shape[1])]
        self.end = [mi.Point3d(*end[:, e].T) for e in range(end.shape[1])]
        self.valid = [mi.Bool(valid[:, e]) for e in range(valid.shape[1])]

    def integrate(self, pair, tri, m: int) -> np.ndarray:
        """Integrals (C,) over cells (C, 3, 3) of F_{dx->source(pair)}, m^2 points each."""
        bary, weight = triangle_rule(m)
        block = len(weight)
        idx = dr.arange(mi.UInt32, len(tri) * block)
        cell, k = idx // block, idx % block
        corner = [dr.gather(mi.Point3d, mi.Point3d(*tri[:, v].T), cell) for v in range(3)]
        b = [dr.gather(mi.Float64, mi.Float64(bary[:, v]), k) for v in range(3)]
        x = b[0] * corner[0] + b[1] * corner[1] + b[2] * corner[2]
        q = dr.gather(mi.UInt32, mi.UInt32(pair.astype(np.uint32)), cell)
        f = _lambert_jit(
            x,
            dr.gather(mi.Vector3d, self.normal, q),
            [dr.gather(mi.Point3d, a, q) for a in self.start],
            [dr.gather(mi.Point3d, a, q) for a in self.end],
            [dr.gather(mi.Bool, a, q) for a in self.valid],
        )
        f *= dr.gather(mi.Float64, mi.Float64(weight), k)
        return np.array(dr.block_sum(f, block), dtype=np.float64) * triangle_area(tri)


def _integrate_cells(sources: _Sources, pair, tri, m, out) -> None:
    """out[pair] += integral over each cell of F_{dx->source(pair)}, m^2 points per cell."""
    for mm in np.unique(m):
        sel = np.nonzero(m == mm)[0]
        per = max(1, BATCH_POINTS // int(mm) ** 2)
        for first in range(0, len(sel), per):
            cells = sel[first : first + per]
            value = sources.integrate(pair[cells], tri[cells], int(mm))
            out += np.bincount(pair[cells], weights=value, minlength=len(out))


def _bisect(tri: np.ndarray) -> np.ndarray:
    """Split triangles (C, 3, 3) at the midpoint of their longest edge: (2C, 3, 3), each child
    keeping the parent's winding. Repeated, it makes slivers well shaped (bounded angles)."""
    edge = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # edge k: vertex k -> k + 1
    k = np.argmax(edge, axis=1)
    rot = (np.arange(3)[None, :] + k[:, None]) % 3  # rotate so the longest edge is 0 -> 1
    t = np.take_along_axis(tri, rot[..., None], axis=1)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    mid = 0.5 * (a + b)
    return np.stack([np.stack([a, mid, c], 1), np.stack([mid, b, c], 1)], 1).reshape(-1, 3, 3)


def integrate_pairs(domain, normal, source, source_clip, *, order, tol, max_depth):
    """int_D F_{dx->j'} dA(x) (Q,) for directed pairs: receiving domains ``domain`` (Q, 4, 3)
    (convex, normals (Q, 3)), source polygons ``source`` (Q, 4, 3) with counts and clip-edge
    marks ``source_clip`` = (count, clip_edge). Returns the integrals and the number of
    integrand evaluations."""
    count, clip_edge = source_clip
    start, end, valid = polygon_edges(source, count)
    singular = valid & ~clip_edge
    q_count = len(domain)
    out = np.zeros(q_count)
    sources = _Sources(normal, start, end, valid)
    fan = fan_triangles(domain).reshape(-1, 3, 3)
    pair = np.repeat(np.arange(q_count), 2)
    keep = triangle_area(fan) > 0.0
    tri, pair = fan[keep], pair[keep]
    evaluations = 0
    if order is not None:
        m = np.full(len(tri), (order + 2) // 2)  # m with 2m - 1 >= order
        _integrate_cells(sources, pair, tri, m, out)
        return out, len(tri) * int(m[0]) ** 2 if len(tri) else 0
    for depth in range(max_depth + 1):
        if len(tri) == 0:
            break
        centre = tri.mean(axis=1)
        radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
        reach = np.full(len(tri), np.inf)
        for e in range(4):
            sing = singular[pair, e]
            if np.any(sing):
                dist = _segment_distance(centre[sing], start[pair[sing], e], end[pair[sing], e])
                reach[sing] = np.minimum(reach[sing], dist)
        m = points_needed(radius, reach, tol)
        done = (m <= MAX_POINTS_PER_AXIS) | (depth == max_depth)
        m = np.minimum(m, MAX_POINTS_PER_AXIS)
        _integrate_cells(sources, pair[done], tri[done], m[done], out)
        evaluations += int(np.sum(m[done] ** 2))
        tri = _bisect(tri[~done])
        pair = np.repeat(pair[~done], 2)
    return out, evaluations


# ---------------------------------------------------------------------------------------------
# The method


def _check_int(name: str, value, minimum: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
        raise DiffradError(f"--{name.replace('_', '-')} {value}: must be an integer >= {minimum}")


def _shadow_pairing(count: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit-square points of ray origins and ends: one Hammersley set, paired by a fixed
    permutation so that the two ends' strata are decorrelated."""
    unit = hammersley(count)
    return unit, unit[np.random.default_rng(0x5EED).permutation(count)]


def pair_hash(i: np.ndarray, j: np.ndarray, lanes: int) -> np.ndarray:
    """(P, lanes) deterministic uniform numbers in [0, 1) per pair (SplitMix64 finaliser)."""
    x = (i.astype(np.uint64) << np.uint64(32)) ^ j.astype(np.uint64)
    out = []
    with np.errstate(over="ignore"):
        for lane in range(lanes):
            z = x + np.uint64(0x9E3779B97F4A7C15) * np.uint64(lane + 1)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
            out.append((z >> np.uint64(11)).astype(np.float64) / 2.0**53)
    return np.stack(out, axis=1)


def pair_visibility(tracer, i, j, x_poly, x_normal, y_poly, y_normal, rays: int) -> np.ndarray:
    """Fraction (P,) of ``rays`` segments between stratified points of the polygons x_poly and
    y_poly (P, 4, 3) that no patch blocks (exactly 1 when none is blocked).

    Both point sets are Cranley-Patterson rotated per pair (a hash of (i, j)): Embree's scene
    is not watertight, and a ray through a mesh vertex or edge can slip through the crack;
    unrotated strata of symmetric pairs would send rays through the same vertices every time.
    """
    if rays == 0:
        return np.ones(len(x_poly))
    ux, uy = _shadow_pairing(rays)
    shift = pair_hash(i, j, 4)
    idx = dr.arange(mi.UInt32, len(i) * rays)
    pair, k = idx // rays, idx % rays

    def unit(table, lane):
        base = dr.gather(mi.Float64, mi.Float64(table), k)
        u = base + dr.gather(mi.Float64, mi.Float64(shift[:, lane]), pair)
        return u - dr.floor(u)

    x = PolygonSampler(x_poly, tracer.origin)(pair, unit(ux[:, 0], 0), unit(ux[:, 1], 1))
    y = PolygonSampler(y_poly, tracer.origin)(pair, unit(uy[:, 0], 2), unit(uy[:, 1], 3))
    nx = dr.gather(mi.Vector3d, mi.Vector3d(*x_normal.T), pair)
    ny = dr.gather(mi.Vector3d, mi.Vector3d(*y_normal.T), pair)
    blocked = tracer.scene.ray_test(shadow_rays_between(x, nx, y, ny), True)
    free = dr.block_sum(dr.select(blocked, 0, 1), rays)
    return np.array(free, dtype=np.float64) / rays


def analytic(
    patches: Patches,
    *,
    order: int | None = None,
    shadow_rays: int = DEFAULT_SHADOW_RAYS,
    tol: float = DEFAULT_TOL,
    max_depth: int = DEFAULT_MAX_DEPTH,
    show_progress: bool = True,
):
    """(rows, cols, values) of F: Lambert's closed form integrated over each receiver.

    ``order=None`` picks each cell's rule from its distance-to-size ratio for a relative error
    of about ``tol`` and refines toward edges and common edges (module docstring); an integer
    ``order`` uses one fixed rule of that degree per patch, without refinement. ``shadow_rays``
    rays per pair estimate visibility (0: no visibility test, for scenes without occluders).
    """
    return analytic_entries(patches, order=order, shadow_rays=shadow_rays, tol=tol,
                            max_depth=max_depth, show_progress=show_progress)  # fmt: skip


def analytic_entries(
    patches: Patches,
    *,
    only: np.ndarray | None = None,
    order: int | None = None,
    shadow_rays: int = DEFAULT_SHADOW_RAYS,
    tol: float = DEFAULT_TOL,
    max_depth: int = DEFAULT_MAX_DEPTH,
    show_progress: bool = True,
):
    """``analytic``'s entries; with ``only`` (n,) bool, just those whose row or column is in
    it (``diffrad._formfactors._exact.exact_columns``)."""
    if order is not None:
        _check_int("order", order, 1)
    _check_int("shadow_rays", shadow_rays, 0)
    _check_int("max_depth", max_depth, 0)
    if not (isinstance(tol, float | int) and 0.0 < tol < 1.0):
        raise OptionError("tol", "must be a number in (0, 1)", tol)
    corners = patch_corners(patches)
    normal = patches.normal.astype(np.float64)
    area = patches.area.astype(np.float64)
    eps = plane_tolerance(patches)
    first_i, first_j = candidate_pairs(corners, normal, eps, show_progress=show_progress,
                                       only=only)  # fmt: skip
    tracer = Tracer(patches) if shadow_rays and len(first_i) else None
    rows, cols, values = [], [], []
    starts = range(0, len(first_i), CHUNK_PAIRS)
    for first in progress(starts, desc="form factors", unit="chunk", disable=not show_progress):
        i = first_i[first : first + CHUNK_PAIRS]
        j = first_j[first : first + CHUNK_PAIRS]
        ci, cj, ni, nj = corners[i], corners[j], normal[i], normal[j]
        # j' = j in front of i's plane; D = i in front of j's plane (and the reverse roles).
        poly_j, count_j, clip_j = clip_triangles(cj, ni, ci[:, 0], eps)
        poly_i, count_i, clip_i = clip_triangles(ci, nj, cj[:, 0], eps)
        vis = pair_visibility(tracer, i, j, poly_i, ni, poly_j, nj, shadow_rays)
        seen = vis > 0
        i, j, vis = i[seen], j[seen], vis[seen]
        poly_i, count_i, clip_i = poly_i[seen], count_i[seen], clip_i[seen]
        poly_j, count_j, clip_j = poly_j[seen], count_j[seen], clip_j[seen]
        integral, _ = integrate_pairs(
            np.concatenate([poly_i, poly_j]),
            np.concatenate([ni[seen], nj[seen]]),
            np.concatenate([poly_j, poly_i]),
            (np.concatenate([count_j, count_i]), np.concatenate([clip_j, clip_i])),
            order=order,
            tol=float(tol),
            max_depth=max_depth,
        )
        receiver = np.concatenate([i, j])
        rows.append(receiver)
        cols.append(np.concatenate([j, i]))
        values.append(np.concatenate([vis, vis]) * integral / area[receiver])
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(values)
