"""Deterministic form-factor methods: ``hemicube``, ``hemisphere`` (Nusselt's analogue on a
cosine grid) and ``single_plane``, against Howell's closed forms and exact references.

Error model, and where every tolerance comes from. A method estimates F_GH (shape G to shape
H) as sum_i w_i F^_{x_i -> H} over sample points x_i of G's patches (the centroids, or
``grid``^2 points per patch for ``hemisphere``, each at its spawn offset), w_i = A_i / A_G /
(points per patch). Its error against the true F_GH splits in two, each bounded on its own:

* Spatial: F~_GH = sum_i w_i F_{x_i -> H}, the exact form factor *from the sample points*,
  differs from F_GH because a few points sample G: centroid point sampling, O((s / d)^2) for
  patches of size s at distance d. It is a property of the patch layout, and Lambert's
  contour formula gives it exactly (``_reference``): H's outline, clipped to the directions
  the method samples, summed edge by edge, exact up to float64 rounding.
* Angular: F^_{x -> H} - F_{x -> H} at one point is the method's own discretisation, cells
  counting whole for what their centres see. ``Method.bound`` bounds it: an O(h) aliasing
  term from H's outline projected on the cells plus O(h^2) corner terms (derived in
  ``_column_bound`` and ``_hemisphere_bound``), and a cell-quadrature term Q = sum over cells
  |w_c - F_cell| (the delta form factors are not the cells' exact form factors, F_cell, which
  Lambert gives; Q = 0 for the cosine grid, whose strata carry exactly 1/N each).

So a closed-form comparison asserts |F^_GH - F_Howell| <= angular bound + |F~_GH - F_Howell|,
both terms computed for the very patches and points the method used. The bounds are worst
cases: measured errors are typically 5 to 1000 times smaller (aliasing of rotated grids cancels).
Each comparison also checks the implementation exactly: with H convex and unoccluded, the
item buffer can be computed in float64 (``_Reference.expected``), and the rays through
Mitsuba must reproduce it up to cells whose centre is within float32 rounding of H's outline.
The issue's target, the hemicube at resolution 256 within 1 % on Howell's cases, is the slow
``test_hemicube_256_within_one_percent`` (see TARGET_CASES for where it is out of reach).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import howell  # tests/howell.py
import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._compute import FORM_FACTOR_METHODS
from diffrad._formfactors._hemicube import _weighted_rows, delta_form_factors, tangent_frames
from diffrad._formfactors._hemisphere import cosine_directions, triangle_grid
from diffrad._formfactors._single_plane import (
    DEFAULT_EXTENT,
    covered_fraction,
    plane_cells,
    single_plane,
)

FORM_FACTOR_METHODS.setdefault("single_plane", single_plane)  # the tests' own name

# Bounds on |grad f| of the delta-form-factor density f (per unit face area), used to bound
# how much f changes across a cell (diameter sqrt(2) h). Top face and plane:
# f = 1 / (pi (1 + r^2)^2), |grad f| = 4 r / (pi (1 + r^2)^3) <= 1.035 / pi (at r^2 = 1/5).
# Side faces: f = z / (pi R^4), R^2 = 1 + y^2 + z^2: |df/dz| = |1 + y^2 - 3 z^2| / (pi R^6)
# <= 1 / pi and |df/dy| = 4 |y| z / (pi R^6) <= 0.3 / pi. So |grad f| <= 1.1 / pi everywhere.
GRAD_F = 1.1 / math.pi


# ---------------------------------------------------------------------------------------------
# Geometry helpers


def _patches(tmp_path, body: str, max_edge: float, tess_edge: float | None = None):
    """Patches of a scene body; disks are tessellated for ``tess_edge`` (default: the
    coarsest, 32 segments)."""
    path = tmp_path / "scene.xml"
    path.write_text(howell.scene_xml(body))
    scene = diffrad.load_scene(str(path), max_edge=tess_edge or 1e9)
    return diffrad.make_patches(scene, max_edge=max_edge)


def _outline(patches: diffrad.Patches, shape: int) -> np.ndarray:
    """The boundary loop (V, 3) of a one-sided shape, in its front winding, with collinear
    vertices (midpoints left on the boundary by subdivision) removed."""
    tris = patches.faces[patches.patch_tri[patches.shape == shape]]
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    inner = set(map(tuple, edges))
    nxt = {int(a): int(b) for a, b in edges if (b, a) not in inner}
    loop = [next(iter(nxt))]
    while nxt[loop[-1]] != loop[0]:
        loop.append(nxt[loop[-1]])
    assert len(loop) == len(nxt), "the shape's outline is not a single loop"
    v = patches.vertices[loop]
    prev, after = np.roll(v, 1, axis=0), np.roll(v, -1, axis=0)
    bend = np.linalg.norm(np.cross(v - prev, after - v), axis=1)
    scale = np.linalg.norm(v - prev, axis=1) * np.linalg.norm(after - v, axis=1)
    return v[bend > 1e-9 * scale]


@dataclass
class _Samples:
    """The sample points of shape G's patches as the method casts from them."""

    points: np.ndarray  # (P, 3) world, at the spawn offset
    frames: np.ndarray  # (P, 3, 3) rows s, t, n
    weights: np.ndarray  # (P,) sum to 1: A_i / A_G / points per patch
    scale: float  # 1 + max |p| over the scene in the tracer's frame (float32 ulps scale)


def _samples(patches: diffrad.Patches, shape: int, bary: np.ndarray) -> _Samples:
    idx = np.flatnonzero(patches.shape == shape)
    tri = patches.vertices[patches.faces[patches.patch_tri[idx]]]
    p = np.einsum("mk,ikd->imd", bary, tri)
    # Mitsuba's spawn offset (1 + max |p|) * RayEpsilon along the normal, p in the tracer's
    # frame (centred on the scene's bounding box), as Tracer and spawn_ray compute it.
    v = patches.vertices
    local = p - 0.5 * (v.min(axis=0) + v.max(axis=0))
    eps = (1.0 + np.abs(local.astype(np.float32)).max(axis=2)) * float(mi.math.RayEpsilon)
    n = patches.normal[idx]
    p = p + eps[..., None] * n[:, None, :]
    s, t, nn = tangent_frames(patches)
    frames = np.stack([s[idx], t[idx], nn[idx]], axis=1)
    w = patches.area[idx] / patches.area[idx].sum()
    m = len(bary)
    scale = 1.0 + float(np.abs(v - 0.5 * (v.min(axis=0) + v.max(axis=0))).max())
    return _Samples(
        p.reshape(-1, 3), np.repeat(frames, m, axis=0), np.repeat(w / m, m, axis=0), scale
    )


# ---------------------------------------------------------------------------------------------
# Exact form factors from a point (Lambert's contour formula) and clipping


def _lambert(poly: np.ndarray) -> float:
    """F from a differential area at the origin with normal +z to the polygon ``poly`` (V, 3),
    which lies in z >= 0: (1 / 2 pi) sum_k gamma_k n . (r_k x r_k+1) / |r_k x r_k+1|."""
    if len(poly) < 3:
        return 0.0
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = np.cross(a, b)
    norm = np.linalg.norm(cross, axis=1)
    ok = norm > 0
    angle = np.arctan2(norm[ok], np.einsum("ij,ij->i", a[ok], b[ok]))
    return abs(float(np.sum(angle * cross[ok, 2] / norm[ok]))) / (2.0 * math.pi)


def _lambert_many(polys: np.ndarray) -> np.ndarray:
    """_lambert of K polygons (K, V, 3) at once."""
    a, b = polys, np.roll(polys, -1, axis=1)
    cross = np.cross(a, b)
    norm = np.linalg.norm(cross, axis=2)
    angle = np.arctan2(norm, np.einsum("kvd,kvd->kv", a, b))
    safe = np.where(norm > 0, norm, 1.0)
    return np.abs(np.sum(angle * cross[..., 2] / safe, axis=1)) / (2.0 * math.pi)


def _clip(poly: np.ndarray, original: np.ndarray, m: np.ndarray):
    """Sutherland-Hodgman: the part of ``poly`` with m . r >= 0 (a plane through the origin).
    ``original[k]`` says whether edge k (vertex k to k + 1) is part of an edge of H; edges
    made by the clip lie on the boundary of what the method samples."""
    out, flags = [], []
    d = poly @ m
    for k in range(len(poly)):
        j = (k + 1) % len(poly)
        if d[k] >= 0:
            out.append(poly[k])
            flags.append(bool(original[k]))
        if (d[k] >= 0) != (d[j] >= 0):
            tau = d[k] / (d[k] - d[j])
            out.append(poly[k] + tau * (poly[j] - poly[k]))
            flags.append(bool(original[k]) if d[k] < 0 else False)
    return np.array(out).reshape(-1, 3), np.array(flags, dtype=bool)


# ---------------------------------------------------------------------------------------------
# The methods' angular discretisation


def _column_bound(chains: list[np.ndarray], h: float, density, limits) -> float:
    """Bound on the aliasing error on one planar face with cells of size h (cell quadrature
    aside: that is Q), for a region whose boundary on the face is the polylines ``chains``
    (each (m + 1, 2), in face coordinates, consecutive along H's outline) plus parts along
    cell edges (face edges, the horizon, the plane's border), which are exact.

    Derivation. With w_c = F_cell + q_c (F_cell the cell's exact form factor), the error is
    sum_{c in R} q_c (at most Q) plus E = sum_c [centre in R] F_cell - integral_R f, to which
    only cells cut by the boundary contribute. Take columns of cells along Y (then rows; the
    smaller bound counts). In a column, counting whole cells by their centres on the line
    X = x_c (1) snaps each end of an interval of R on that line to a cell edge, a strip of
    height <= h/2 and width h: (h^2 / 2) f per end, i.e. (h/2) * integral of f |dX| along the
    chains, with the Riemann sum off by (h^2 / 2) f per end of an X-monotone run; and (2)
    replaces the boundary y_e(x) across the column by y_e(x_c): the area between them cancels
    for a straight piece up to the change of f, h^2 / 8 |grad f| |dY| (1 + |slope|) per piece
    (or at most (h/2) f |dY|: the whole area between them), plus h^2 / 8 f |change of slope|
    at a vertex (or at most (h/2) times the f-weighted variation V of Y of the pieces within h
    of it). A chain ends on the face's border ``limits`` ((X0, X1), (Y0, Y1)) where the
    boundary goes on along it: along X = const (a column edge) nothing is lost; along
    Y = const it is a vertex to slope 0. f is bounded over a cell by f + sqrt(2) h |grad f|
    and along a piece's part in one column by f + h |grad f| |dY / dX| more.
    """
    if not chains:
        return 0.0
    return min(_column_bound_along(chains, h, density, limits, ax) for ax in (0, 1))


def _column_bound_along(chains, h: float, density, limits, ax: int) -> float:
    """``_column_bound`` with columns across axis ``ax`` (0: columns at X = const)."""
    lam = (np.arange(32) + 0.5) / 32
    other = 1 - ax
    seg = np.concatenate([np.concatenate([c[:-1], c[1:]], axis=1) for c in chains])
    a0, a1, o0, o1 = seg[:, ax], seg[:, 2 + ax], seg[:, other], seg[:, 2 + other]
    da, do = np.abs(a1 - a0), np.abs(o1 - o0)
    x = seg[:, None, 0] + lam * (seg[:, None, 2] - seg[:, None, 0])
    y = seg[:, None, 1] + lam * (seg[:, None, 3] - seg[:, None, 1])
    f_b = density(x, y).mean(axis=1) + math.sqrt(2) * h * GRAD_F
    main = 0.5 * h * np.sum(f_b * da) + 0.5 * h * h * GRAD_F * np.sum(do)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(da > 0, do / da, np.inf)
    curv = np.sum(np.minimum(h * h / 8 * GRAD_F * do * (1 + slope), 0.5 * h * f_b * do))
    # f-weighted variation of Y within h of X = k, from the pieces sampled at lam (each sample
    # stands for 1/32 of its piece; the window is widened by one sample step).
    xs = a0[:, None] + lam * (a1 - a0)[:, None]
    sample_step = da[:, None] / len(lam) + np.zeros_like(xs)
    fdy = f_b[:, None] * do[:, None] / len(lam) + np.zeros_like(xs)

    def variation(k: np.ndarray) -> np.ndarray:
        near = np.abs(xs.ravel()[None, :] - k[:, None]) <= h + sample_step.ravel()[None, :]
        return near @ fdy.ravel()

    def f_near(q: np.ndarray) -> np.ndarray:
        """Largest f within a cell of the points q (K, 2)."""
        return density(q[:, 0], q[:, 1]) + GRAD_F * math.sqrt(2) * h

    along = np.array(limits[ax])  # the border lines X = const (for columns at X = const)
    across = np.array(limits[other])
    ends, end_steps, inner, jumps, run_ends = [], [], [], [], []
    for c in chains:
        d = np.diff(c, axis=0)
        closed = len(c) > 2 and np.allclose(c[0], c[-1], rtol=0, atol=1e-12)
        if not closed:
            ends += [c[0], c[-1]]
            end_steps += [d[0], d[-1]]
        k = np.arange(0 if closed else 1, len(c) - 1)
        s_in, s_out = d[k - 1], d[k]  # d[-1] is the closing piece when k == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            jump = np.abs(s_out[:, other] / s_out[:, ax] - s_in[:, other] / s_in[:, ax])
        inner.append(c[k])
        jumps.append(np.where((s_in[:, ax] != 0) & (s_out[:, ax] != 0), jump, np.inf))
        # Ends of X-monotone runs: where the travel in X reverses, and the chain's ends.
        step = np.sign(d[:, ax])
        nz = np.flatnonzero(step)
        turns = nz[1:][step[nz[1:]] != step[nz[:-1]]]
        run_ends += [c[0], c[-1], *c[turns]]
    inner, jumps = np.concatenate(inner), np.concatenate(jumps)
    kinks = np.sum(np.minimum(f_near(inner) * h * h / 8 * jumps, 0.5 * h * variation(inner[:, ax])))
    if ends:
        q, dq = np.array(ends), np.array(end_steps)
        on_along = np.min(np.abs(q[:, ax, None] - along), axis=1) < 1e-9
        on_across = np.min(np.abs(q[:, other, None] - across), axis=1) < 1e-9
        vary = 0.5 * h * variation(q[:, ax])
        with np.errstate(divide="ignore", invalid="ignore"):
            to_flat = f_near(q) * h * h / 8 * np.abs(dq[:, other] / dq[:, ax])
        vary = np.where(on_across & ~on_along & (dq[:, ax] != 0), np.minimum(vary, to_flat), vary)
        kinks += np.sum(np.where(on_along & ~on_across, 0.0, vary))
    runs = np.sum(f_near(np.array(run_ends)))
    return main + curv + kinks + h * h / 2 * runs


def _top_density(x, y):
    return 1.0 / (math.pi * (1.0 + x * x + y * y) ** 2)


def _side_density(x, y):  # y is the height above the base plane
    return y / (math.pi * (1.0 + x * x + y * y) ** 2)


def _hemicube_face(d: np.ndarray) -> np.ndarray:
    """0 top, 1 +x, 2 -x, 3 +y, 4 -y: the face each local direction d (..., 3) passes through."""
    ax, ay, z = np.abs(d[..., 0]), np.abs(d[..., 1]), d[..., 2]
    side = np.where(ax >= ay, np.where(d[..., 0] >= 0, 1, 2), np.where(d[..., 1] >= 0, 3, 4))
    return np.where(z >= np.maximum(ax, ay), 0, side)


def _on_face(d: np.ndarray, face) -> np.ndarray:
    """Coordinates (X, Y) of local directions d (..., 3) on their faces (...,): on the top
    (x / z, y / z), on a side (along / depth, z / depth), Y the height above the base."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    face = np.asarray(face)
    depth = np.choose(face, [z, x, -x, y, -y])
    along = np.choose(face, [x, y, y, x, x])
    height = np.where(face == 0, y, z)
    return np.stack([along / depth, height / depth], axis=-1)


def _chains(poly: np.ndarray, original: np.ndarray, face_of, coords, split) -> dict[int, list]:
    """H's outline (the ``original`` edges of ``poly``) as polylines on each face, in order
    along the outline: cut where an edge crosses to another face and where a clip edge
    interrupts it. ``split(a, b)`` gives each edge's crossing parameters (E, S), sorted,
    with 0 and 1 and NaN padding; ``face_of(d)`` names the face of directions d and
    ``coords(d, face)`` gives their coordinates there."""
    a, b = poly, np.roll(poly, -1, axis=0)
    taus = split(a, b)
    t0, t1 = taus[:, :-1], taus[:, 1:]
    with np.errstate(invalid="ignore"):
        valid = (t1 - t0 > 1e-12) & original[:, None]
    edge, _ = np.nonzero(valid)  # sub-segments in order along the outline
    if len(edge) == 0:
        return {}
    p0 = a[edge] + t0[valid][:, None] * (b - a)[edge]
    p1 = a[edge] + t1[valid][:, None] * (b - a)[edge]
    face = face_of(0.5 * (p0 + p1))
    q0, q1 = coords(p0, face), coords(p1, face)
    start = np.ones(len(edge), dtype=bool)
    start[1:] = (face[1:] != face[:-1]) | (edge[1:] - edge[:-1] > 1)
    bounds = list(np.flatnonzero(start)) + [len(edge)]
    pieces = [
        (int(face[i]), np.concatenate([q0[i : i + 1], q1[i:j]]))
        for i, j in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    if len(pieces) > 1 and original.all() and pieces[0][0] == pieces[-1][0]:
        # The outline runs on without a break from its last edge into its first.
        first = pieces.pop(0)
        pieces[-1] = (first[0], np.concatenate([pieces[-1][1], first[1][1:]]))
    chains: dict[int, list] = {}
    for f, c in pieces:
        chains.setdefault(f, []).append(c)
    return chains


def _hemicube_split(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Parameters t where the edges a + t (b - a) cross z = +-x, z = +-y or x = +-y (the
    hemicube's face boundaries seen from its centre), with 0 and 1, sorted, NaN-padded."""
    ts = [np.zeros(len(a)), np.ones(len(a))]
    for i, j, sgn in [(2, 0, -1), (2, 0, 1), (2, 1, -1), (2, 1, 1), (0, 1, -1), (0, 1, 1)]:
        ga, gb = a[:, i] + sgn * a[:, j], b[:, i] + sgn * b[:, j]
        with np.errstate(divide="ignore", invalid="ignore"):
            ts.append(np.where((ga > 0) != (gb > 0), ga / (ga - gb), np.nan))
    return np.sort(np.stack(ts, axis=1), axis=1)


def _hemicube_bound(poly: np.ndarray, original: np.ndarray, resolution: int) -> float:
    """Aliasing bound at one point for the hemicube, h = 2 / resolution on every face (a
    straight edge projects to a straight segment on each plane face)."""
    h = 2.0 / resolution
    chains = _chains(poly, original, _hemicube_face, _on_face, _hemicube_split)
    total = 0.0
    for face, cs in chains.items():
        if face == 0:
            total += _column_bound(cs, h, _top_density, ((-1.0, 1.0), (-1.0, 1.0)))
        else:
            total += _column_bound(cs, h, _side_density, ((-1.0, 1.0), (0.0, 1.0)))
    return total


def _plane_bound(poly, original, resolution: int, extent: float) -> float:
    """Aliasing bound at one point for the single plane, h = 2 extent / resolution."""
    chains = _chains(
        poly,
        original,
        lambda d: np.zeros(len(d), dtype=int),
        lambda d, face: d[:, :2] / d[:, 2:],
        lambda a, b: np.stack([np.zeros(len(a)), np.ones(len(a))], axis=1),
    )
    e = (-extent, extent)
    return _column_bound(chains.get(0, []), 2.0 * extent / resolution, _top_density, (e, e))


def _cosine_to_square(d: np.ndarray) -> np.ndarray:
    """Inverse of Mitsuba's square_to_cosine_hemisphere (concentric map), in float64."""
    x, y = d[..., 0], d[..., 1]
    quadrant = np.abs(x) < np.abs(y)
    r_sign = np.where(quadrant, y, x)
    r = np.copysign(np.hypot(x, y), r_sign)
    phi = np.arctan2(y * np.sign(r_sign), x * np.sign(r_sign))
    t = 4.0 / math.pi * phi
    t = np.where(quadrant, 2.0 - t, t) * r
    a = np.where(quadrant, t, r)
    b = np.where(quadrant, r, t)
    return np.stack([0.5 * (a + 1.0), 0.5 * (b + 1.0)], axis=-1)


def _hemisphere_bound(poly, original, resolution: int, samples: int = 512) -> float:
    """Aliasing bound at one point for the cosine grid. The warp is measure preserving, so a
    stratum of side h = 1 / resolution carries exactly its area h^2 of F: density 1, no
    quadrature term. Edges of H pull back to curves in the square, so the midpoint rule in X
    is not exact: bound it by the column argument of ``_column_bound`` without the straight-
    edge saving, (h/2) integral (|du| + |dv|), plus h^2 per u-monotone piece."""
    h = 1.0 / resolution
    a = poly[original]
    b = np.roll(poly, -1, axis=0)[original]
    if len(a) == 0:
        return 0.0
    lam = np.linspace(0.0, 1.0, samples)
    d = a[:, None, :] + lam[None, :, None] * (b - a)[:, None, :]
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    q = _cosine_to_square(d)
    dq = np.diff(q, axis=1)
    main = 0.5 * h * np.sum(np.abs(dq))
    du = np.sign(dq[..., 0])
    turns = np.sum((du[:, 1:] * du[:, :-1]) < 0)
    return main + h * h * (len(a) + turns)


@dataclass
class Method:
    name: str
    options: dict
    bary: np.ndarray = field(default_factory=lambda: np.full((1, 3), 1.0 / 3.0))

    @property
    def extent(self) -> float:
        return self.options.get("extent", DEFAULT_EXTENT)

    def clip_planes(self) -> list[np.ndarray]:
        if self.name == "single_plane":
            e = self.extent
            return [
                np.array(v, dtype=float) for v in ([-1, 0, e], [1, 0, e], [0, -1, e], [0, 1, e])
            ]
        return [np.array([0.0, 0.0, 1.0])]

    def bound(self, poly, original) -> float:
        res = self.options["resolution"]
        if self.name == "hemicube":
            return _hemicube_bound(poly, original, res)
        if self.name == "single_plane":
            return _plane_bound(poly, original, res, self.extent)
        return _hemisphere_bound(poly, original, res)

    def quadrature(self) -> float:
        """Q = sum over cells |w_c - F_cell|: the delta form factors' own error."""
        if self.name == "hemisphere":
            return 0.0  # each stratum is exactly 1 / resolution^2 of F (measure preserving)
        return _cell_quadrature(self.name, self.options["resolution"], self.extent)


_QUAD_CACHE: dict = {}


def _cell_polygons(name: str, resolution: int, extent: float) -> np.ndarray:
    """(K, 4, 3) corners of the cells, in the order of ``delta_form_factors``/``plane_cells``."""
    if name == "single_plane":
        h = 2.0 * extent / resolution
        u = -extent + np.arange(resolution) * h
        x, y = (g.ravel() for g in np.meshgrid(u, u, indexing="ij"))
        one = np.ones_like(x)
        return np.stack(
            [
                np.stack(c, axis=1)
                for c in ((x, y, one), (x + h, y, one), (x + h, y + h, one), (x, y + h, one))
            ],
            axis=1,
        )
    h = 2.0 / resolution
    u = -1.0 + np.arange(resolution) * h
    x, y = (g.ravel() for g in np.meshgrid(u, u, indexing="ij"))
    one = np.ones_like(x)
    top = np.stack(
        [
            np.stack(c, axis=1)
            for c in ((x, y, one), (x + h, y, one), (x + h, y + h, one), (x, y + h, one))
        ],
        axis=1,
    )
    zc = np.arange(resolution // 2) * h
    a, z = (g.ravel() for g in np.meshgrid(u, zc, indexing="ij"))
    one = np.ones_like(a)
    quad = ((a, z), (a + h, z), (a + h, z + h), (a, z + h))
    faces = [
        np.stack([np.stack([one, p, q], axis=1) for p, q in quad], axis=1),
        np.stack([np.stack([-one, p, q], axis=1) for p, q in quad], axis=1),
        np.stack([np.stack([p, one, q], axis=1) for p, q in quad], axis=1),
        np.stack([np.stack([p, -one, q], axis=1) for p, q in quad], axis=1),
    ]
    return np.concatenate([top, *faces])


def _cell_quadrature(name: str, resolution: int, extent: float) -> float:
    key = (name, resolution, extent)
    if key not in _QUAD_CACHE:
        exact = _lambert_many(_cell_polygons(name, resolution, extent))
        if name == "single_plane":
            _, w = plane_cells(resolution, extent)
            w = w * covered_fraction(extent) / w.sum()
        else:
            _, w = delta_form_factors(resolution)
            w = w / w.sum()
        _QUAD_CACHE[key] = float(np.abs(w - exact).sum())
    return _QUAD_CACHE[key]


def _cell_directions(method: Method) -> tuple[np.ndarray, np.ndarray]:
    """(local cell-centre directions (K, 3), normalised weights (K,)) as the method uses them."""
    res = method.options["resolution"]
    if method.name == "hemicube":
        d, w = delta_form_factors(res)
        return d, w / w.sum()
    if method.name == "single_plane":
        d, w = plane_cells(res, method.extent)
        return d, w * covered_fraction(method.extent) / w.sum()
    d = cosine_directions(res)
    return d, np.full(len(d), 1.0 / len(d))


@dataclass
class _Reference:
    exact: float  # F of H from the method's sample points, exactly (Lambert)
    bound: float  # bound on the method's angular error (aliasing + cell quadrature)
    expected: float  # what the method must return: cells whose centre sees H, in float64
    ambiguous: float  # weight of cells whose centre is within float32 rounding of H's outline


def _reference(
    method: Method, samples: _Samples, outline: np.ndarray, classify: bool = True
) -> _Reference:
    """All sums are sum_i w_i (...) over the sample points, as the method weights them.

    ``expected`` classifies every cell centre of every sample point against H's outline in
    float64 (H is convex, so a direction is inside iff it is on the inner side of every
    edge's great circle): the item buffer the method must reproduce, H being unoccluded.
    A centre within delta of an edge's great circle may go either way in float32: delta =
    1e-5 rad for the float32 directions and frames (~1e-7 each), plus 1e-5 (1 + |p|) / dist
    for the float32 positions (ulp ~1.2e-7 |p|, p in the tracer's frame) seen from the
    distance dist of the edge. Both are ~100 float32 ulps: generous, and still so thin that
    ``ambiguous`` is zero or a few cells.
    """
    exact = bound = expected = ambiguous = 0.0
    planes = method.clip_planes()
    directions, weights = _cell_directions(method)
    for x, frame, w in zip(samples.points, samples.frames, samples.weights, strict=True):
        poly = (outline - x) @ frame.T  # in the point's (s, t, n) frame
        original = np.ones(len(poly), dtype=bool)
        for m in planes:
            poly, original = _clip(poly, original, m)
            if len(poly) == 0:
                break
        if len(poly) < 3:
            continue
        exact += w * _lambert(poly)
        bound += w * method.bound(poly, original)
        if not classify:
            continue
        c = np.cross(poly, np.roll(poly, -1, axis=0))
        c_norm = np.linalg.norm(c, axis=1)
        keep = c_norm > 0
        c = c[keep] / c_norm[keep, None]
        if np.sum(c @ poly.mean(axis=0)) < 0:
            c = -c
        edge = np.roll(poly, -1, axis=0)[keep] - poly[keep]
        dist = np.linalg.norm(np.cross(poly[keep], edge), axis=1) / np.linalg.norm(edge, axis=1)
        delta = 1e-5 + 1e-5 * samples.scale / dist
        # Only directions in the smallest cap around the mean vertex direction that holds
        # all vertices can be inside or near H (a cap under a hemisphere is convex), with
        # 1e-3 to spare for delta; the others are outside by more than delta.
        unit = poly / np.linalg.norm(poly, axis=1)[:, None]
        mean = unit.sum(axis=0) / np.linalg.norm(unit.sum(axis=0))
        cos_cap = float(np.min(unit @ mean))
        near = slice(None) if cos_cap <= 0 else directions @ mean >= cos_cap - 1e-3
        margin = (directions[near] @ c.T) / delta  # (K, E), in units of each edge's delta
        inside = np.all(margin > 0, axis=1)
        expected += w * float(weights[near][inside].sum())
        ambiguous += w * float(weights[near][np.abs(margin.min(axis=1)) < 1].sum())
    return _Reference(exact, bound + method.quadrature(), expected, ambiguous)


# ---------------------------------------------------------------------------------------------
# Methods under test, at the settings the fast tests use

HEMICUBE = Method("hemicube", {"resolution": 64})
HEMISPHERE = Method("hemisphere", {"resolution": 64, "grid": 2}, triangle_grid(2))
SINGLE_PLANE = Method("single_plane", {"resolution": 128, "extent": 10.0})
METHODS = [HEMICUBE, HEMISPHERE, SINGLE_PLANE]
METHOD_IDS = [m.name for m in METHODS]


def _estimate(method: Method, patches, g: int, h: int) -> float:
    ff = diffrad.compute_form_factors(
        patches, method=method.name, show_progress=False, **method.options
    )
    return float(ff.grouped(patches)[g, h])


def _check_closed_form(method: Method, patches, g: int, h: int, closed: float) -> _Reference:
    """The two assertions every closed-form comparison makes; returns the reference."""
    est = _estimate(method, patches, g, h)
    ref = _reference(method, _samples(patches, g, method.bary), _outline(patches, h))
    # 1. The implementation: Mitsuba's rays reproduce the item buffer computed in float64,
    # up to cells whose centre lies within float32 rounding of H's outline (``_reference``);
    # 1e-12 for float64 summation of the O(1e5) weights.
    assert abs(est - ref.expected) <= ref.ambiguous + 1e-12, (est, ref)
    # 2. The method: angular discretisation (bound) plus the spatial sampling error (exact).
    spatial = abs(ref.exact - closed)
    assert abs(est - closed) <= ref.bound + spatial, (est, closed, ref)
    return ref


# ---------------------------------------------------------------------------------------------
# 1. The angular discretisations on their own


def _midpoint_bound(centres: np.ndarray, h: float, top: bool) -> float:
    """sum over cells of a bound on |cell integral of f - h^2 f(centre)|.

    Taylor's theorem with the integral remainder about the centre: the linear term integrates
    to zero over the cell, and the rest is at most h^4 / 24 (sup |f_xx| + sup |f_yy|) +
    h^4 / 16 sup |f_xy| (the integrals of dx^2 / 2 and |dx dy| over the cell). Top face and
    plane, f = 1 / (pi (1 + t)^2), t = x^2 + y^2: |f_xx| + |f_yy| <= (8 / (1 + t)^3 +
    24 t / (1 + t)^4) / pi, which decreases in t (its derivative is -96 t / (1 + t)^5), so
    its sup over a cell is at the cell's point nearest the centre; |f_xy| <= 12 t / (pi
    (1 + t)^4) <= 1.27 / pi (at t = 1/3). Side faces, f = z / (pi R^4): |f_yy| + |f_zz| <=
    (16 z / R^6 + 24 z (y^2 + z^2) / R^8) / pi <= 5.4 / pi (8 / pi is used) and |f_yz| <=
    (4 |y| / R^6 + 24 |y| z^2 / R^8) / pi <= 1.22 / pi. 1.3 / pi bounds both mixed terms.
    """
    mixed = len(centres) * h**4 / 16 * 1.3 / math.pi
    if not top:
        return len(centres) * h**4 / 24 * 8 / math.pi + mixed
    near = np.maximum(np.abs(centres) - h / 2, 0.0)
    t = (near**2).sum(axis=1)
    pure = np.sum(h**4 / 24 * (8 / (1 + t) ** 3 + 24 * t / (1 + t) ** 4) / math.pi)
    return float(pure) + mixed


@pytest.mark.parametrize("resolution", [16, 64, 128])
def test_delta_form_factors_sum_to_one_up_to_quadrature(resolution):
    d, w = delta_form_factors(resolution)
    k = resolution * resolution
    assert len(w) == 3 * k  # a full top face and four half side faces
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    assert np.all(d[:, 2] > 0) and np.all(w > 0)
    # The cells' exact form factors (Lambert) partition the hemisphere: they sum to 1 up to
    # float64 rounding of 3 resolution^2 O(1) terms.
    exact = _lambert_many(_cell_polygons("hemicube", resolution, 1.0))
    assert abs(exact.sum() - 1.0) <= 1e-12 * len(exact)
    # Each delta form factor is the midpoint rule for its cell's exact form factor.
    h = 2.0 / resolution
    bound = _midpoint_bound(d[:k] / d[:k, 2:], h, top=True) + _midpoint_bound(d[k:], h, False)
    assert np.abs(w - exact).sum() <= bound
    # So the sum is 1 within that bound, and the error is O(h^2): the composite midpoint
    # rule of a function smooth on each face errs by C h^2 + O(h^4) (Euler-Maclaurin), so
    # C = (sum - 1) / h^2 is the same at every resolution up to a relative O(h^2), ~(2/16)^2
    # = 1.6 % at the coarsest if the h^4 coefficient is of the h^2 one's size: 2 % allowed.
    c = (w.sum() - 1.0) / h**2
    c64 = (delta_form_factors(64)[1].sum() - 1.0) / (2.0 / 64) ** 2
    assert c == pytest.approx(c64, rel=0.02)


def test_hemicube_cells_tile_the_faces():
    d, _ = delta_form_factors(8)
    top = d[:64] / d[:64, 2:]
    # Top cell centres: the 8 x 8 grid of centres of [-1, 1]^2, each once.
    u = -1 + (np.arange(8) + 0.5) / 4
    grid = np.stack([g.ravel() for g in np.meshgrid(u, u, indexing="ij")], axis=1)
    np.testing.assert_allclose(top[:, :2], grid, atol=1e-12)
    sides = d[64:]
    # Side cells: 4 faces x 8 x 4; on its face (largest |x| or |y| = 1) each centre has
    # height in (0, 1): z / max(|x|, |y|) = (j + 1/2) / 4.
    height = sides[:, 2] / np.maximum(np.abs(sides[:, 0]), np.abs(sides[:, 1]))
    np.testing.assert_allclose(np.sort(np.unique(np.round(height, 12))), (np.arange(4) + 0.5) / 4)
    assert len(sides) == 4 * 8 * 4


def test_cosine_directions_are_warped_stratum_centres():
    res = 32
    d = cosine_directions(res)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-6)  # float32 warp
    assert np.all(d[:, 2] > 0)
    # Pulling them back through the inverse warp (``_cosine_to_square``, used by the
    # aliasing bound) gives the stratum centres, to float32 precision (~1e-7).
    u = (np.arange(res) + 0.5) / res
    x, y = np.meshgrid(u, u, indexing="ij")
    np.testing.assert_allclose(_cosine_to_square(d), np.stack([x.ravel(), y.ravel()], 1), atol=1e-6)


def test_triangle_grid_points():
    for g in (1, 2, 3, 5):
        b = triangle_grid(g)
        assert len(b) == g * g
        np.testing.assert_allclose(b.sum(axis=1), 1.0, rtol=1e-15)
        assert np.all(b > 0)  # strictly inside: no point on an edge
        # Equal-area sub-triangles: their centroids average to the triangle's centroid.
        np.testing.assert_allclose(b.mean(axis=0), 1.0 / 3.0, rtol=1e-12)
        assert len(np.unique(np.round(b, 12), axis=0)) == g * g
    np.testing.assert_allclose(triangle_grid(1), np.full((1, 3), 1.0 / 3.0), rtol=1e-15)


def test_grid_two_samples_like_centroids_of_a_twice_finer_mesh():
    # The hemisphere's grid = 2 points on a patch are the centroids of the four triangles of
    # its midpoint subdivision (what halving max_edge does to it): the same sample points,
    # exactly, up to float64 rounding.
    import trimesh.remesh

    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.2], [0.3, 0.8, -0.1]])
    v, f = trimesh.remesh.subdivide(tri, np.array([[0, 1, 2]]))
    centroids = v[f].mean(axis=1)
    points = triangle_grid(2) @ tri
    np.testing.assert_allclose(
        points[np.lexsort(points.T)], centroids[np.lexsort(centroids.T)], rtol=0, atol=1e-15
    )


def test_tangent_frames_are_rotated_orthonormal_bases(tmp_path):
    patches = _patches(tmp_path, howell.coaxial_disks_xml(1.0, 1.0, 1.0), 0.5)
    s, t, n = tangent_frames(patches)
    for a, b in ((s, t), (t, n), (n, s)):
        np.testing.assert_allclose(np.einsum("ij,ij->i", a, b), 0.0, atol=1e-12)
    for a in (s, t):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.cross(s, t), n, atol=1e-12)  # right-handed, n = patch normal
    np.testing.assert_array_equal(n, patches.normal)
    # Both disks' normals (+z and -z) are covered, and patches with the same normal get
    # different grid angles: the golden-angle sequence has no two equal angles.
    up = np.flatnonzero(patches.normal[:, 2] > 0)
    angle = np.arctan2(s[up, 1], s[up, 0])
    assert len(np.unique(np.round(angle, 9))) == len(up)


def test_weighted_rows_dense_and_sorted_agree():
    # Both ways of summing the weights of each (row, hit patch), on rows with misses (-1),
    # a row that misses everything and a row that hits one patch only; each entry is a sum
    # of the same weights in the same ray order, so they agree to float64 rounding.
    rng = np.random.default_rng(1)
    hits = rng.integers(-1, 7, size=(5, 300)).astype(np.int32)
    hits[1] = -1
    hits[3] = 4
    weights = rng.random(300)
    dense = _weighted_rows(hits, weights, 7, dense=True)
    rows = _weighted_rows(hits, weights, 7, dense=False)
    for a, b in zip(dense[:2], rows[:2], strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(dense[2], rows[2], rtol=1e-14)
    expected = np.zeros((5, 7))
    for i in range(5):
        for k in range(300):
            if hits[i, k] >= 0:
                expected[i, hits[i, k]] += weights[k]
    r, c = np.nonzero(expected)
    np.testing.assert_array_equal(dense[0], r)
    np.testing.assert_array_equal(dense[1], c)
    np.testing.assert_allclose(dense[2], expected[r, c], rtol=1e-14)


def test_single_plane_covered_fraction():
    for e in (0.5, 1.0, 5.0, 10.0, 20.0):
        # The closed form is the exact form factor of the square [-e, e]^2 at unit height.
        square = np.array([[-e, -e, 1.0], [e, -e, 1.0], [e, e, 1.0], [-e, e, 1.0]])
        assert covered_fraction(e) == pytest.approx(_lambert(square), rel=1e-12)
        # It lies between the inscribed and the circumscribed disk, R^2 / (1 + R^2).
        assert e * e / (1 + e * e) < covered_fraction(e) < 2 * e * e / (1 + 2 * e * e)
    # missed = (1/2 + 1/pi) / e^2 + O(e^-4): at e = 20 the O(e^-4) term is ~1/400 of it.
    assert (1 - covered_fraction(20.0)) * 400 == pytest.approx(0.5 + 1 / math.pi, rel=0.01)
    # The plane's delta form factors integrate it by the midpoint rule, cell by cell.
    for res, e in ((64, 1.0), (128, 10.0)):
        d, w = plane_cells(res, e)
        exact = _lambert_many(_cell_polygons("single_plane", res, e))
        assert abs(exact.sum() - covered_fraction(e)) <= 1e-12 * len(exact)
        bound = _midpoint_bound(d[:, :2] / d[:, 2:], 2 * e / res, top=True)
        assert np.abs(w - exact).sum() <= bound


# ---------------------------------------------------------------------------------------------
# 2. Howell's closed forms (F from shape "1" to shape "2")


def _element_to_rectangle_xml(a: float, b: float, c: float, s: float = 0.01) -> str:
    """B-3: an s x s element at the origin facing +z (it stands for the differential element:
    its two centroids are s/6 off the origin, symmetrically, so the point-sampling error is
    O((s / c)^2) ~ 1e-4 relative), under the corner of an a x b rectangle at z = c facing
    -z."""
    element = (
        f'<shape type="rectangle" id="1"><bsdf type="diffuse"/><transform name="to_world">'
        f'<scale x="{s / 2}" y="{s / 2}"/></transform></shape>'
    )
    rect = (
        f'<shape type="rectangle" id="2"><bsdf type="diffuse"/><transform name="to_world">'
        f'<scale x="{a / 2}" y="{b / 2}"/><rotate x="1" angle="180"/>'
        f'<translate x="{a / 2}" y="{b / 2}" z="{c}"/></transform></shape>'
    )
    return element + rect


def _c11(a, b):
    return howell.parallel_rectangles_xml(a, b, 1.0), howell.parallel_rectangles(a, b, 1.0)


def _c14(w, h):
    return howell.perpendicular_rectangles_xml(w, h, 1.0), howell.perpendicular_rectangles(
        w, h, 1.0
    )


def _c41(r1, r2):
    return howell.coaxial_disks_xml(r1, r2, 1.0), howell.coaxial_disks(r1, r2, 1.0)


def _b3(a, b):
    return _element_to_rectangle_xml(a, b, 1.0), howell.element_to_rectangle(a, b, 1.0)


# (id, geometry + closed form, max_edge). The distance (C-11, C-41, B-3) or the common edge
# (C-14) is 1; plates range from 0.05 to 20 of it. Patches are coarse (a rectangle's
# triangles are split twice; a disk keeps the coarsest tessellation, 32 segments and 3 rings,
# 160 triangles, whose longest edge is < 0.4 r): the spatial error is computed exactly, so
# coarse patches test the angular discretisation as well as fine ones do. "slow": the disks'
# 160 sample points each make the float64 reference slow (seconds); two disk cases stay fast.
HOWELL_CASES = [
    ("C11-tiny", _c11(0.05, 0.05), 1.0001 * math.hypot(0.05, 0.05) / 4),
    ("C11-square", _c11(1.0, 1.0), 1.0001 * math.hypot(1.0, 1.0) / 4),
    ("C11-huge", _c11(20.0, 20.0), 1.0001 * math.hypot(20.0, 20.0) / 4),
    ("C11-strips", _c11(20.0, 0.05), 1.0001 * math.hypot(20.0, 0.05) / 4),
    ("C14-square", _c14(1.0, 1.0), 1.0001 * math.hypot(1.0, 1.0) / 4),
    ("C14-thin", _c14(0.05, 0.05), 1.0001 * math.hypot(0.05, 1.0) / 4),
    ("C14-wide", _c14(20.0, 20.0), 1.0001 * math.hypot(20.0, 1.0) / 4),
    ("C14-low-wall", _c14(2.0, 0.05), 1.0001 * math.hypot(2.0, 1.0) / 4),
    ("C41-small", _c41(0.05, 0.05), 0.4 * 0.05, "slow"),
    ("C41-equal", _c41(1.0, 1.0), 0.4 * 1.0),
    ("C41-large", _c41(20.0, 20.0), 0.4 * 20.0, "slow"),
    ("C41-unequal", _c41(0.5, 2.0), 0.4 * 2.0),
    ("B3-small", _b3(0.05, 0.05), 0.1),
    ("B3-square", _b3(1.0, 1.0), 2.0),
    ("B3-large", _b3(20.0, 20.0), 40.0),
    ("B3-strip", _b3(20.0, 0.05), 40.0),
]


@pytest.mark.parametrize("method", METHODS, ids=METHOD_IDS)
@pytest.mark.parametrize(
    ("body", "max_edge"),
    [
        pytest.param(*c[1:3], id=c[0], marks=[pytest.mark.slow] if c[3:] == ("slow",) else [])
        for c in HOWELL_CASES
    ],
)
def test_matches_howell(tmp_path, method, body, max_edge):
    xml, closed = body
    patches = _patches(tmp_path, xml, max_edge)
    assert patches.shape_ids == ("1", "2")
    _check_closed_form(method, patches, 0, 1, closed)


# ---------------------------------------------------------------------------------------------
# 3. Closed box: rows sum to the method's total weight


def _box_xml(half: float, prefix: str) -> str:
    """Six one-sided rectangles facing the inside of the cube [-half, half]^3."""
    faces = {
        "bottom": ([], (0, 0, -1)),
        "top": ([("x", 180)], (0, 0, 1)),
        "left": ([("y", 90)], (-1, 0, 0)),
        "right": ([("y", -90)], (1, 0, 0)),
        "front": ([("x", -90)], (0, -1, 0)),
        "back": ([("x", 90)], (0, 1, 0)),
    }
    out = ""
    for name, (rot, (x, y, z)) in faces.items():
        r = "".join(f'<rotate {a}="1" angle="{g}"/>' for a, g in rot)
        out += (
            f'<shape type="rectangle" id="{prefix}{name}"><bsdf type="diffuse"/>'
            f'<transform name="to_world"><scale value="{half}"/>{r}'
            f'<translate x="{x * half}" y="{y * half}" z="{z * half}"/></transform></shape>'
        )
    return out


@pytest.mark.parametrize("method", METHODS, ids=METHOD_IDS)
def test_closed_box_rows_sum_to_the_total_weight(tmp_path, method):
    # An inner box, and around it a slightly larger one that catches the rays slipping
    # through float32 cracks along the inner box's triangle edges (Mitsuba's Embree scene is
    # not watertight): without it a few rows lose a ray or two. A ray would have to slip
    # through a crack of each box to be lost: ~1e-7 squared per ray.
    patches = _patches(tmp_path, _box_xml(1.0, "in-") + _box_xml(1.01, "out-"), 1.5)
    inner = np.flatnonzero(np.char.startswith(np.array(patches.shape_ids), "in-"))
    rows = np.flatnonzero(np.isin(patches.shape, inner))
    assert len(rows) == 6 * 8
    assert np.all(np.einsum("ij,ij->i", patches.normal[rows], -patches.centroid[rows]) > 0)
    ff = diffrad.compute_form_factors(
        patches, method=method.name, show_progress=False, **method.options
    )
    # Every ray from the inner box hits a front, so each row is the method's total weight:
    # 1 for the hemicube (normalised delta form factors) and the cosine grid, covered(e) for
    # the single plane. Exact up to float64 summation of <= 3 * 64^2 terms <= 1: 1e-12.
    total = covered_fraction(method.extent) if method.name == "single_plane" else 1.0
    np.testing.assert_allclose(ff.row_sums()[rows], total, rtol=0, atol=1e-12)
    # A flat face never sees itself; the catcher gets what the cracks let through.
    grouped = ff.grouped(patches)
    np.testing.assert_array_equal(np.diag(grouped)[inner], 0.0)
    # And the same call again gives the same matrix: no seeds, nothing random.
    again = diffrad.compute_form_factors(
        patches, method=method.name, show_progress=False, **method.options
    )
    np.testing.assert_array_equal(ff.values, again.values)
    np.testing.assert_array_equal(ff.indices, again.indices)


# ---------------------------------------------------------------------------------------------
# 4. Reciprocity at shape level, and a tiny patch beside a large one

# (id, geometry + closed form F_12, closed form F_21, max_edge)
RECIPROCITY_CASES = [
    ("C14-unequal", _c14(0.5, 2.0), howell.perpendicular_rectangles(2.0, 0.5, 1.0), 0.6),
    ("C41-unequal", _c41(0.5, 2.0), howell.coaxial_disks(2.0, 0.5, 1.0), 2.0001),
]


@pytest.mark.parametrize("method", METHODS, ids=METHOD_IDS)
@pytest.mark.parametrize(
    ("body", "closed_21", "max_edge"),
    [c[1:] for c in RECIPROCITY_CASES],
    ids=[c[0] for c in RECIPROCITY_CASES],
)
def test_reciprocity(tmp_path, method, body, closed_21, max_edge):
    (xml, closed_12) = body
    patches = _patches(tmp_path, xml, max_edge)
    ff = diffrad.compute_form_factors(
        patches, method=method.name, show_progress=False, **method.options
    )
    grouped = ff.grouped(patches)
    area = np.bincount(patches.shape, weights=patches.area)
    # Each side's error is bounded as in the closed-form tests (angular bound + exact spatial
    # error), so A_1 F_12 - A_2 F_21 is bounded by the area-weighted sum of the two, plus
    # |A_1 F_12 - A_2 F_21| of the closed forms with the patches' areas: zero for rectangles
    # up to float64 rounding, the polygon-versus-disk area difference for the disks.
    tol = abs(area[0] * closed_12 - area[1] * closed_21) + 1e-12
    for g, h, closed in ((0, 1, closed_12), (1, 0, closed_21)):
        ref = _reference(method, _samples(patches, g, method.bary), _outline(patches, h))
        assert abs(grouped[g, h] - ref.expected) <= ref.ambiguous + 1e-12
        tol += area[g] * (ref.bound + abs(ref.exact - closed))
    assert abs(area[0] * grouped[0, 1] - area[1] * grouped[1, 0]) <= tol


def _gauss_legendre_square(corner, size: float, n: int):
    """n x n Gauss-Legendre points and weights (summing to 1) on the square [0, size]^2 at
    ``corner`` in the plane z = 0."""
    x, w = np.polynomial.legendre.leggauss(n)
    u = corner[0] + 0.5 * size * (x + 1)
    v = corner[1] + 0.5 * size * (x + 1)
    pu, pv = np.meshgrid(u, v, indexing="ij")
    return np.stack([pu.ravel(), pv.ravel(), np.zeros(n * n)], axis=1), np.outer(w, w).ravel() / 4


@pytest.mark.parametrize("method", METHODS, ids=METHOD_IDS)
def test_tiny_patch_beside_a_large_one(tmp_path, method):
    # A 0.02 x 0.02 floor patch at x in [0.04, 0.06], y in [0.49, 0.51], facing +z, beside a
    # 1 x 1 wall x = 0, y, z in [0, 1], facing +x; each shape is two triangles (two patches).
    s, x0 = 0.02, 0.04
    tiny = (
        f'<shape type="rectangle" id="1"><bsdf type="diffuse"/><transform name="to_world">'
        f'<scale value="{s / 2}"/><translate x="{x0 + s / 2}" y="0.5"/></transform></shape>'
    )
    wall = (
        '<shape type="rectangle" id="2"><bsdf type="diffuse"/><transform name="to_world">'
        '<scale value="0.5"/><rotate y="1" angle="90"/><translate y="0.5" z="0.5"/>'
        "</transform></shape>"
    )
    patches = _patches(tmp_path, tiny + wall, 1.5)
    assert patches.n == 4
    # The exact F from the tiny patch to the wall: Lambert's formula integrated over the tiny
    # patch by Gauss-Legendre (an analytic integrand: the wall's edges are >= 2 patch sizes
    # away). 8^2 and 16^2 points agree to 1e-10, so 16^2 is exact for our purposes.
    outline = _outline(patches, 1)
    corner = np.array([x0, 0.5 - s / 2])
    f_gl = []
    for n in (8, 16):
        pts, w = _gauss_legendre_square(corner, s, n)
        f_gl.append(sum(wk * _lambert(outline - p) for p, wk in zip(pts, w, strict=True)))
    assert abs(f_gl[0] - f_gl[1]) <= 1e-10
    area = np.bincount(patches.shape, weights=patches.area)
    f_tw = f_gl[1]
    f_wt = area[0] * f_tw / area[1]  # reciprocity
    ff = diffrad.compute_form_factors(
        patches, method=method.name, show_progress=False, **method.options
    )
    grouped = ff.grouped(patches)
    for g, h, exact in ((0, 1, f_tw), (1, 0, f_wt)):
        ref = _reference(method, _samples(patches, g, method.bary), _outline(patches, h))
        assert abs(grouped[g, h] - ref.expected) <= ref.ambiguous + 1e-12
        assert abs(grouped[g, h] - exact) <= ref.bound + abs(ref.exact - exact)
    # The known failure this case shows: the wall's row samples the wall at (a few) points
    # far from the tiny patch, while the tiny patch sits at the wall's foot, where the point
    # form factor to it is largest. The exact F from the wall's sample points is off by far
    # more than any angular error: point sampling, not the cells, breaks reciprocity here.
    wall_ref = _reference(method, _samples(patches, 1, method.bary), _outline(patches, 0))
    assert abs(wall_ref.exact - f_wt) > 0.5 * f_wt


@pytest.mark.parametrize(
    ("name", "options", "match"),
    [
        ("hemicube", {"resolution": 0}, "resolution"),
        ("hemicube", {"resolution": 7}, "even"),
        ("hemicube", {"resolution": 64.0}, "resolution"),
        ("hemicube", {"resolution": True}, "resolution"),
        ("hemisphere", {"resolution": -1}, "resolution"),
        ("hemisphere", {"grid": 0}, "grid"),
        ("hemisphere", {"grid": 1.5}, "grid"),
        ("single_plane", {"resolution": 0}, "resolution"),
        ("single_plane", {"extent": 0.0}, "extent"),
        ("single_plane", {"extent": -1.0}, "extent"),
        ("single_plane", {"extent": math.inf}, "extent"),
        ("single_plane", {"extent": math.nan}, "extent"),
    ],
)
def test_bad_options_raise(tmp_path, name, options, match):
    patches = _patches(tmp_path, howell.parallel_rectangles_xml(1.0, 1.0, 1.0), 2.0)
    with pytest.raises(diffrad.DiffradError, match=match):
        diffrad.compute_form_factors(patches, method=name, show_progress=False, **options)


# ---------------------------------------------------------------------------------------------
# 5. The target: the hemicube at resolution 256 within 1 % on Howell's cases

# (id, geometry + closed form, max_edge, tessellation edge, what is asserted). Patches fine
# enough that the centroid point-sampling error (exact, by Lambert) is well below 1 %: 0.03 %
# (C11-tiny), 0.18 % (C11-square), 0.54 % (C11-huge), 0.39 % (C11-strips), 0.16 %
# (C14-square), 0.31 % (C14-thin), -0.61 % (C41-small: mostly the 32-gon's smaller area),
# 0.008 % (C41-equal), -0.11 % (C41-unequal), 0.001 to 0.1 % (B-3). "howell": the
# hemicube's own error and its total error against Howell are within 1 %. Measured at
# resolution 256: total errors -0.05 % (C11-tiny), +0.17, +0.54, +0.41, -0.18 (C14-square),
# +0.31, -0.57 (C41-small), +0.006, -0.11, +0.018 (B3-square), +0.006 %; the hemicube's own
# share of them is at most 0.08 %.
#
# "angular": 1 % against Howell is out of reach because of the patches, not the hemicube.
# Subdivision by max_edge shrinks a patch in both directions, and these need patches much
# smaller than a short length all over a long plate: C14-wide (W = H = 20: two 20 x 1 plates)
# still has a -1.5 % centroid error with 4096 patches (2^5 parts per edge), C14-low-wall (a
# 2 x 1 floor, a 0.05-high wall) -5.7 % with 2560; each would need ~10^5 patches, 2 * 10^10
# rays at resolution 256. C41-large (disks of radius 20, 1 apart): +2.8 % with the coarsest
# disks (320 patches), +0.98 % with 1530, +0.26 % only with 6262 (1.2 * 10^9 rays). Only the
# hemicube's own error (against the exact F from the same centroids) is held to 1 % there.
#
# "bound": out of reach for the hemicube itself. A single element (B-3: two centroids, no
# averaging over many patches) seeing a target 0.05 wide at distance 1 sees it across
# 0.05 / (2 / 256) = 6.4 cells, so one row of cells more or less is 1/6.4 of F; the rotated
# grid keeps the error far below that worst case, but not below 1 %: measured +1.28 %
# (B3-small) and +1.10 % (B3-strip) at 256, +1.29 % / -0.22 % at 512, < 0.02 % at 1024.
# Only the derived bound is asserted there.
TARGET_CASES = [
    ("C11-tiny", _c11(0.05, 0.05), 1.0001 * math.hypot(0.05, 0.05) / 4, None, "howell"),
    ("C11-square", _c11(1.0, 1.0), 1.0001 * math.hypot(1.0, 1.0) / 8, None, "howell"),
    ("C11-huge", _c11(20.0, 20.0), 1.0001 * math.hypot(20.0, 20.0) / 16, None, "howell"),
    ("C11-strips", _c11(20.0, 0.05), 1.0001 * math.hypot(20.0, 0.05) / 16, None, "howell"),
    ("C14-square", _c14(1.0, 1.0), 1.0001 * math.hypot(1.0, 1.0) / 4, None, "howell"),
    ("C14-thin", _c14(0.05, 0.05), 1.0001 * math.hypot(0.05, 1.0) / 16, None, "howell"),
    ("C14-wide", _c14(20.0, 20.0), 1.0001 * math.hypot(20.0, 1.0) / 4, None, "angular"),
    ("C14-low-wall", _c14(2.0, 0.05), 1.0001 * math.hypot(2.0, 1.0) / 4, None, "angular"),
    ("C41-small", _c41(0.05, 0.05), 0.4 * 0.05, None, "howell"),
    ("C41-equal", _c41(1.0, 1.0), 0.4 * 1.0, None, "howell"),
    ("C41-large", _c41(20.0, 20.0), 0.4 * 20.0, None, "angular"),
    ("C41-unequal", _c41(0.5, 2.0), 0.4 * 2.0, None, "howell"),
    ("B3-small", _b3(0.05, 0.05), 0.1, None, "bound"),
    ("B3-square", _b3(1.0, 1.0), 2.0, None, "howell"),
    ("B3-large", _b3(20.0, 20.0), 40.0, None, "howell"),
    ("B3-strip", _b3(20.0, 0.05), 40.0, None, "bound"),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("body", "max_edge", "tess_edge", "target"),
    [c[1:] for c in TARGET_CASES],
    ids=[c[0] for c in TARGET_CASES],
)
def test_hemicube_256_within_one_percent(tmp_path, body, max_edge, tess_edge, target):
    xml, closed = body
    method = Method("hemicube", {"resolution": 256})
    patches = _patches(tmp_path, xml, max_edge, tess_edge)
    est = _estimate(method, patches, 0, 1)
    ref = _reference(method, _samples(patches, 0, method.bary), _outline(patches, 1), False)
    # The derived bound on the angular error holds (as in the fast tests) ...
    assert abs(est - ref.exact) <= ref.bound
    # ... and the target: the hemicube's own error is within 1 % of F, and so is the
    # total error against Howell where the patches allow it (see TARGET_CASES).
    if target in ("howell", "angular"):
        assert abs(est - ref.exact) <= 0.01 * closed, (est, ref.exact, closed)
    if target == "howell":
        assert abs(est - closed) <= 0.01 * closed, (est, ref.exact, closed)
