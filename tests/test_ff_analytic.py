"""Form factors by Lambert's closed form (``analytic``) and by Wallace's source disks (``disk``)
against Howell's closed forms (C-11, C-14, C-41, B-3), reciprocity, closure and occlusion.

Tolerances used throughout.

* ``analytic`` is deterministic: its error is quadrature error plus the geometry's.
  - Quadrature: the rule targets a relative error of tol = 1e-6 per cell (rho^(2m) <= tol,
    rho from the cell's size and its distance to the integrand's singular set, constants of
    the Taylor remainder dropped); per pair those constants cost up to ~10x (slivers): ~1e-5.
  - Depth limit: cells left touching a singular point after 32 bisections add at most their
    area (the integrand is in [0, 1]), 2^-32 of the cell they came from (at most a patch),
    <= 8 cells per singular point, 2 points per adjacent pair: <= 4e-9 x A_patch per pair.
    For a plate's A F: <= 4e-9 x (adjacent pairs, <= 16 here) x max A_patch / (A F), < 1e-5
    in every configuration below (worst, C-14 low wall: A F = 0.023, A_patch = 2.5: 6.4e-6).
  - Geometry: Mitsuba applies shape transforms in float32, so each vertex coordinate carries
    <= 2 ulp = 2.4e-7 relative error; F depends on the two plate sizes and the distance with
    |d ln F / d ln x| <= 1, 1, 2 (F ~ size^2 / distance^2 at worst), so the geometry moves F
    by <= 4 x 2.4e-7 ~ 1e-6 relative.
  The tests assert the issue's target, RTOL = 1e-4, 5x above the sum of the worst cases.
* Visibility: in an unoccluded scene every shadow ray is free, so V = 1 exactly and the
  shadow rays change nothing (checked bit for bit).
* ``disk``: a centroid rule on m x m sub-triangles plus the disk's regularisation; its
  tolerance is derived per test from the kernel's second derivatives (see there).
"""

from __future__ import annotations

import math
from pathlib import Path

import howell  # tests/howell.py
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._analytic import (
    PolygonSampler,
    _lambert_jit,
    clip_triangles,
    point_polygon,
    triangle_rule,
)
from diffrad._formfactors._disk import grid_points

RTOL = 1e-4  # the target for ``analytic`` on unoccluded closed forms (see above)


# ---------------------------------------------------------------------------------------------
# Helpers


def _patches(tmp_path: Path, body: str, max_edge: float) -> diffrad.Patches:
    path = tmp_path / "scene.xml"
    path.write_text(howell.scene_xml(body))
    return diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=max_edge)


def _grouped(patches, method="analytic", **options) -> np.ndarray:
    ff = diffrad.compute_form_factors(patches, method=method, show_progress=False, **options)
    return ff.grouped(patches)


def _rect_xml(sid: str, scale, translate, rotate=()) -> str:
    rot = "".join(f'<rotate {axis}="1" angle="{angle}"/>' for axis, angle in rotate)
    return (
        f'<shape type="rectangle" id="{sid}"><bsdf type="diffuse"/><transform name="to_world">'
        f'<scale x="{scale[0]!r}" y="{scale[1]!r}"/>{rot}'
        f'<translate x="{translate[0]!r}" y="{translate[1]!r}" z="{translate[2]!r}"/>'
        "</transform></shape>"
    )


def _adjacent_pairs(patches, a: int, b: int) -> int:
    """Patch pairs of shapes a and b (C-14 plates) touching along a piece of the common edge
    x = z = 0 of positive length (vertices on it within 1e-6: float32 transforms)."""
    corners = patches.vertices[patches.faces[patches.patch_tri]]
    on_edge = (np.abs(corners[..., 0]) < 1e-6) & (np.abs(corners[..., 2]) < 1e-6)
    y = np.where(on_edge, corners[..., 1], np.nan)
    touching = on_edge.sum(axis=1) >= 2
    lo, hi = (
        np.nanmin(np.where(touching[:, None], y, 0.0), 1),
        np.nanmax(np.where(touching[:, None], y, 0.0), 1),
    )
    ia = np.nonzero(touching & (patches.shape == a))[0]
    ib = np.nonzero(touching & (patches.shape == b))[0]
    overlap = np.minimum(hi[ia, None], hi[None, ib]) - np.maximum(lo[ia, None], lo[None, ib])
    return int(np.count_nonzero(overlap > 1e-6))


# ---------------------------------------------------------------------------------------------
# Building blocks


@pytest.mark.parametrize("m", range(1, 9))
def test_triangle_rule_has_degree_2m_minus_1(m):
    bary, weight = triangle_rule(m)
    assert bary.shape == (m * m, 3) and np.all(bary >= 0) and np.all(weight > 0)
    x, y = bary[:, 1], bary[:, 2]  # the unit triangle (0,0), (1,0), (0,1), area 1/2
    worst = 0.0
    for i in range(2 * m):
        for j in range(2 * m - i):
            exact = math.factorial(i) * math.factorial(j) / math.factorial(i + j + 2)
            worst = max(worst, abs(0.5 * np.sum(weight * x**i * y**j) - exact))
    # Exact up to float64 rounding of m^2 terms of size <= 1: 1e-14.
    assert worst <= 1e-14
    # ... and not of degree 2m (so the stated order is the rule's true one): the error on
    # x^(2m) stands far (100x) above that rounding level.
    i = 2 * m
    exact = math.factorial(i) / math.factorial(i + 2)
    assert abs(0.5 * np.sum(weight * x**i) - exact) > 1e-12


@pytest.mark.parametrize("a", [0.05, 1.0, 20.0])
@pytest.mark.parametrize("b", [0.05, 20.0])
def test_point_to_rectangle_matches_howell_b3(a, b):
    c = 1.0
    # Element at the origin facing +z; rectangle [0, a] x [0, b] at z = c facing -z, wound
    # counter-clockwise about -z.
    v = np.array([[0, 0, c], [0, b, c], [a, b, c], [a, 0, c]], dtype=np.float64)
    start, end = v[:, :, None], np.roll(v, -1, axis=0)[:, :, None]  # (E, 3, N=1)
    x, n = np.zeros((3, 1)), np.array([[0.0], [0.0], [1.0]])
    f = point_polygon(x, n, start, end, np.ones((4, 1), dtype=bool))[0]
    exact = howell.element_to_rectangle(a, b, c)
    # Two closed forms of the same quantity in float64: they differ by rounding only; the
    # edge terms cancel down to F, losing at most a factor c / min(a, b) = 20: 1e-12.
    assert f == pytest.approx(exact, rel=1e-12)
    import mitsuba as mi

    jit = _lambert_jit(
        mi.Point3d(0.0, 0.0, 0.0),
        mi.Vector3d(0.0, 0.0, 1.0),
        [mi.Point3d(*map(float, p)) for p in v],
        [mi.Point3d(*map(float, p)) for p in np.roll(v, -1, axis=0)],
        [mi.Bool(True)] * 4,
    )
    assert float(jit[0]) == pytest.approx(exact, rel=1e-12)  # the same formula in Dr.Jit


def test_integrand_kernels_agree():
    # The Dr.Jit kernel and the numpy reference on random points and (not necessarily
    # visible) quadrilaterals: the same float64 formula; Dr.Jit's atan2 and numpy's may differ
    # by a few ulp, and the edge terms (<= pi each) cancel to F: 1e-12 absolute.
    import mitsuba as mi

    rng = np.random.default_rng(2)
    count = 1000
    x = rng.normal(size=(3, count))
    n = rng.normal(size=(3, count))
    n /= np.linalg.norm(n, axis=0)
    start = rng.normal(size=(4, 3, count)) * 2
    end = np.roll(start, -1, axis=0)
    valid = rng.random((4, count)) < 0.9
    ref = point_polygon(x, n, start, end, valid)
    jit = _lambert_jit(
        mi.Point3d(*x),
        mi.Vector3d(*n),
        [mi.Point3d(*start[e]) for e in range(4)],
        [mi.Point3d(*end[e]) for e in range(4)],
        [mi.Bool(valid[e]) for e in range(4)],
    )
    np.testing.assert_allclose(np.array(jit, dtype=np.float64), ref, rtol=0, atol=1e-12)


def test_clipping_and_polygon_sampling():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(500, 3, 3))
    normal = rng.normal(size=(500, 3))
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    point = rng.normal(size=(500, 3)) * 0.3
    poly, count, clip_edge = clip_triangles(tri, normal, point, 0.0)
    some = count > 0
    assert set(np.unique(count)) <= {0, 3, 4}
    d = ((poly - point[:, None]) @ normal[:, :, None])[..., 0]
    assert np.all(d[some] >= -1e-12)  # clipped polygons lie in front (float64 rounding)
    # Exactly one clip edge where the plane cuts the triangle, none where it does not.
    side = ((tri - point[:, None]) @ normal[:, :, None])[..., 0] > 0
    cut = side.any(axis=1) & ~side.all(axis=1)
    np.testing.assert_array_equal(clip_edge.sum(axis=1), cut.astype(int))
    # Samples fall in front of the plane, with the polygon's centroid as mean: 1024
    # stratified points per polygon, a mean within << 0.05 of the polygon's size.
    import drjit as dr
    import mitsuba as mi

    q = poly[some]
    count_s = 1024
    u = np.tile((np.arange(count_s) + 0.5) / count_s, len(q))
    v = rng.random(len(u))
    index = dr.arange(mi.UInt32, len(u)) // count_s
    pts = PolygonSampler(q, np.zeros(3))(index, mi.Float64(u), mi.Float64(v))
    pts = np.array(pts, dtype=np.float64).T.reshape(len(q), count_s, 3)
    fan = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1)
    area = 0.5 * np.linalg.norm(
        np.cross(fan[:, :, 1] - fan[:, :, 0], fan[:, :, 2] - fan[:, :, 0]), axis=-1
    )
    centroid = (area[..., None] * fan.mean(axis=2)).sum(axis=1) / area.sum(axis=1)[:, None]
    size = np.linalg.norm(q - q.mean(axis=1, keepdims=True), axis=2).max(axis=1)
    err = np.linalg.norm(pts.mean(axis=1) - centroid, axis=1) / size
    assert err.max() < 0.05
    d = ((pts - point[some][:, None]) @ normal[some][:, :, None])[..., 0]
    assert np.all(d >= -1e-12)
    # ... and inside it: on the inner side of every edge within the polygon's plane.
    e0, e1 = fan[:, 0, 1] - fan[:, 0, 0], fan[:, 0, 2] - fan[:, 0, 0]
    plane_n = np.cross(e0, e1)
    start, end = q, q[:, [1, 2, 3, 0]]  # with 3 vertices the edge 2 -> 3 is degenerate
    for k in range(4):
        edge_n = np.cross(plane_n, end[:, k] - start[:, k])  # points inward (ccw polygon)
        side = ((pts - start[:, k, None]) * edge_n[:, None]).sum(axis=2)
        scale = np.linalg.norm(edge_n, axis=1)[:, None] * size[:, None]
        assert np.all(side >= -1e-12 * scale)


def test_grid_points_are_the_centroids_of_equal_sub_triangles():
    for m in (1, 2, 3, 4):
        g = grid_points(m)
        assert g.shape == (m * m, 3) and np.all(g > 0)
        np.testing.assert_allclose(g.sum(axis=1), 1.0, rtol=0, atol=1e-15)
        # The centroid rule on m^2 equal pieces integrates linear functions exactly.
        np.testing.assert_allclose(g.mean(axis=0), 1.0 / 3.0, rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Howell's closed forms: analytic


@pytest.mark.parametrize(
    ("a", "b"),
    [(0.05, 0.05), (1.0, 1.0), (20.0, 20.0), (0.05, 20.0), (0.5, 2.0)],
    ids=["tiny", "square", "huge", "strips", "oblong"],
)
def test_analytic_parallel_rectangles_c11(tmp_path, a, b):
    c = 1.0
    patches = _patches(tmp_path, howell.parallel_rectangles_xml(a, b, c), math.hypot(a, b) / 2)
    F = _grouped(patches, shadow_rays=16)
    exact = howell.parallel_rectangles(a, b, c)
    assert F[0, 1] == pytest.approx(exact, rel=RTOL)
    assert F[1, 0] == pytest.approx(exact, rel=RTOL)  # equal plates: F_21 = F_12


@pytest.mark.parametrize(
    ("w", "h"),
    [(1.0, 1.0), (0.05, 0.05), (20.0, 20.0), (0.05, 20.0), (20.0, 0.05), (0.3, 2.0)],
    ids=["square", "thin", "large", "narrow-floor", "low-wall", "unequal"],
)
def test_analytic_perpendicular_rectangles_c14_with_adjacent_patches(tmp_path, w, h):
    length = 1.0
    body = howell.perpendicular_rectangles_xml(w, h, length)
    patches = _patches(tmp_path, body, 1.0001 * math.hypot(max(w, h), length) / 2)
    # Patches of the two plates meet along the common edge: adjacent pairs are present.
    assert _adjacent_pairs(patches, 0, 1) >= 2
    F = _grouped(patches, shadow_rays=16)
    assert F[0, 1] == pytest.approx(howell.perpendicular_rectangles(w, h, length), rel=RTOL)
    assert F[1, 0] == pytest.approx(howell.perpendicular_rectangles(h, w, length), rel=RTOL)


@pytest.mark.parametrize(
    ("kind", "a", "b"),
    [("c11", 0.05, 0.05), ("c11", 20.0, 20.0), ("c11", 0.05, 20.0)]
    + [("c14", 0.05, 0.05), ("c14", 20.0, 20.0), ("c14", 0.05, 20.0), ("c14", 20.0, 0.05)],
)
def test_analytic_converges_to_the_geometry_floor(tmp_path, kind, a, b):
    # At tol = 1e-10 and 48 bisections what is left: the float32 geometry (<= 1e-6, module
    # docstring), the cells at the depth limit (as there, with 2^-48: <= 1e-10) and the
    # quadrature (~10 tol = 1e-9): 2e-6 in all.
    if kind == "c11":
        body, exact = howell.parallel_rectangles_xml(a, b, 1.0), howell.parallel_rectangles(a, b, 1)
    else:
        body = howell.perpendicular_rectangles_xml(a, b, 1.0)
        exact = howell.perpendicular_rectangles(a, b, 1.0)
    patches = _patches(
        tmp_path, body, 1.0001 * math.hypot(max(a, b), 1.0 if kind == "c14" else min(a, b)) / 4
    )
    F = _grouped(patches, shadow_rays=0, tol=1e-10, max_depth=48)
    assert F[0, 1] == pytest.approx(exact, rel=2e-6)


def test_analytic_tiny_strip_beside_a_large_plate(tmp_path):
    # C-14 with a strip 1000x narrower than the plate it stands on: a tiny patch beside a
    # large one, adjacent along the common edge (sliver patches, aspect ratio ~ 250).
    w, h, length = 1.0, 1e-3, 1.0
    patches = _patches(tmp_path, howell.perpendicular_rectangles_xml(w, h, length), 0.5)
    assert _adjacent_pairs(patches, 0, 1) >= 2
    ff = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    assert np.all(np.isfinite(ff.values)) and ff.values.min() > 0
    F = ff.grouped(patches)
    assert F[0, 1] == pytest.approx(howell.perpendicular_rectangles(w, h, length), rel=RTOL)
    assert F[1, 0] == pytest.approx(howell.perpendicular_rectangles(h, w, length), rel=RTOL)


@pytest.mark.parametrize("a", [0.05, 1.0, 20.0])
def test_analytic_tiny_patch_facing_a_rectangle_b3(tmp_path, a):
    # A square of side s = 1e-3 c centred under a corner of an a x a rectangle at height c.
    c, s = 1.0, 1e-3
    body = _rect_xml("tiny", (s / 2, s / 2), (0.0, 0.0, 0.0)) + _rect_xml(
        "rect", (a / 2, a / 2), (a / 2, a / 2, c), rotate=[("x", 180)]
    )
    patches = _patches(tmp_path, body, 1.0001 * math.sqrt(2) * max(a, s))
    ff = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    F = ff.grouped(patches)

    # Reference: F_{dA->rect}(u, v) by superposing B-3 over the corners (signs by quadrant),
    # averaged over the tiny square with a 6 x 6 Gauss rule: F varies on the scale c, so the
    # rule's error is ~ (s / c)^12, and rounding of O(10) float64 terms 1e-15.
    def b3(x, y):
        return (
            math.copysign(1, x)
            * math.copysign(1, y)
            * (howell.element_to_rectangle(abs(x), abs(y), c) if x and y else 0.0)
        )

    def f_point(u, v):
        return b3(a - u, a - v) - b3(-u, a - v) - b3(a - u, -v) + b3(-u, -v)

    g, w = np.polynomial.legendre.leggauss(6)
    ref = (
        sum(
            wi * wj * f_point(0.5 * s * gi, 0.5 * s * gj)
            for gi, wi in zip(g, w, strict=True)
            for gj, wj in zip(g, w, strict=True)
        )
        / 4.0
    )
    assert F[0, 1] == pytest.approx(ref, rel=RTOL)
    # The reverse direction is integrated independently over the large rectangle: reciprocity
    # holds to the sum of both relative errors.
    area = np.bincount(patches.shape, weights=patches.area)
    assert area[1] * F[1, 0] == pytest.approx(area[0] * F[0, 1], rel=2 * RTOL)


def test_analytic_back_patches_of_a_two_sided_plate(tmp_path):
    # C-11 with the top plate two-sided and facing away (+z): the bottom plate sees only the
    # top's back patches, whose flipped normals need reversed winding in the closed form.
    a, c = 1.0, 1.0
    top = (
        '<shape type="rectangle" id="2"><bsdf type="twosided"><bsdf type="diffuse"/></bsdf>'
        f'<transform name="to_world"><scale x="{a / 2}" y="{a / 2}"/><translate z="{c}"/>'
        "</transform></shape>"
    )
    body = _rect_xml("1", (a / 2, a / 2), (0.0, 0.0, 0.0)) + top
    patches = _patches(tmp_path, body, 0.75)
    ff = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    back = (patches.shape == 1) & (patches.patch_side < 0)
    assert np.all(patches.normal[back] @ [0, 0, 1] < -0.999)
    dense = ff.to_dense()
    bottom = patches.shape == 0
    assert np.all(dense[np.ix_(bottom, (patches.shape == 1) & ~back)] == 0.0)  # fronts face away
    F = ff.grouped(patches)
    assert F[0, 1] == pytest.approx(howell.parallel_rectangles(a, a, c), rel=RTOL)
    assert F[1, 0] == pytest.approx(howell.parallel_rectangles(a, a, c) / 2, rel=RTOL)  # A_2 = 2a^2


def _disk_polygon(patches, shape: int) -> np.ndarray:
    """The boundary of a tessellated disk: its outer ring of vertices, counter-clockwise
    about +z."""
    v = np.unique(
        patches.vertices[patches.faces[patches.tri_shape == shape]].reshape(-1, 3), axis=0
    )
    centre = v.mean(axis=0)
    radius = np.linalg.norm(v[:, :2] - centre[:2], axis=1)
    ring = v[radius > 0.999 * radius.max()]
    return ring[np.argsort(np.arctan2(ring[:, 1] - centre[1], ring[:, 0] - centre[0]))]


def _contour_form_factor(p1: np.ndarray, p2: np.ndarray, seg: float) -> float:
    """A_1 F_12 of two parallel facing polygons, both wound counter-clockwise about +z (p1
    facing +z below p2), by Stokes' theorem applied twice: -1/(2 pi) oint oint ln r dr1 . dr2.
    Each edge is cut into pieces no longer than ``seg`` with 12 Gauss points each."""
    g, w = np.polynomial.legendre.leggauss(12)

    def nodes(poly):
        xs, ds = [], []
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            k = max(1, math.ceil(np.linalg.norm(b - a) / seg))
            for q in range(k):
                s, e = a + (b - a) * q / k, a + (b - a) * (q + 1) / k
                xs.append(s + 0.5 * (g + 1)[:, None] * (e - s))
                ds.append(0.5 * w[:, None] * (e - s))
        return np.concatenate(xs), np.concatenate(ds)

    x1, d1 = nodes(p1)
    x2, d2 = nodes(p2)
    total = 0.0
    for c in range(0, len(x1), 256):
        r = np.linalg.norm(x1[c : c + 256, None] - x2[None], axis=2)
        total += np.sum(np.log(r) * (d1[c : c + 256] @ d2.T))
    return -total / (2 * math.pi)


def test_contour_reference_matches_c11():
    # The reference used for C-41 reproduces C-11. Separated contours: ln r is analytic on
    # pieces no longer than half the distance, and 12 Gauss points leave < 1e-12; rounding
    # of the cancelling sum loses up to (perimeter^2 ln r) / (A F) ~ 1e3 x 1e-16: 1e-10.
    for a, b, c in [(1.0, 1.0, 1.0), (0.3, 2.0, 1.0), (20.0, 20.0, 1.0), (0.05, 0.05, 1.0)]:
        p1 = np.array([[0, 0, 0], [a, 0, 0], [a, b, 0], [0, b, 0]], dtype=np.float64)
        value = _contour_form_factor(p1, p1 + [0, 0, c], 0.5 * c) / (a * b)
        assert value == pytest.approx(howell.parallel_rectangles(a, b, c), rel=1e-9)


@pytest.mark.parametrize("r", [0.05, 1.0, 20.0])
def test_analytic_coaxial_disks_c41(tmp_path, r):
    h = 1.0
    patches = _patches(tmp_path, howell.coaxial_disks_xml(r, r, h), 1.0001 * r)
    F = _grouped(patches, shadow_rays=16)
    p1, p2 = _disk_polygon(patches, 0), _disk_polygon(patches, 1)
    n_sides = len(p1)
    assert n_sides == len(p2) >= 32
    area1 = patches.area[patches.shape == 0].sum()
    # diffrad inscribes an n-gon in each disk. 1) Exact reference: the polygons' own form
    # factor by the double contour integral (to ~1e-10, see above).
    ref = _contour_form_factor(p1, p2, 0.5 * h) / area1
    assert F[0, 1] == pytest.approx(ref, rel=RTOL)
    # 2) A rigorous bracket from C-41 alone: the kernel is positive, so A_1 F_12 grows with
    # both surfaces, and each n-gon lies between its inscribed disk (radius r cos(pi / n))
    # and its circumscribed one (radius r).
    ri = r * math.cos(math.pi / n_sides)
    lo = math.pi * ri**2 * howell.coaxial_disks(ri, ri, h)
    hi = math.pi * r**2 * howell.coaxial_disks(r, r, h)
    assert lo * (1 - RTOL) <= area1 * F[0, 1] <= hi * (1 + RTOL)


def test_low_order_rule_fails_the_target(tmp_path):
    # The comparisons above can fail: one fixed degree-3 rule per patch, without refinement
    # toward the common edge, misses C-14 by more than RTOL.
    patches = _patches(tmp_path, howell.perpendicular_rectangles_xml(1, 1, 1), 1.0001 * 0.7072)
    F = _grouped(patches, shadow_rays=0, order=3)
    assert abs(F[0, 1] / howell.perpendicular_rectangles(1, 1, 1) - 1) > RTOL


# ---------------------------------------------------------------------------------------------
# Closure, reciprocity, occlusion

_BOX_FACES = {
    "bottom": ([], (0, 0, -1)),
    "top": ([("x", 180)], (0, 0, 1)),
    "left": ([("y", 90)], (-1, 0, 0)),
    "right": ([("y", -90)], (1, 0, 0)),
    "front": ([("x", -90)], (0, -1, 0)),
    "back": ([("x", 90)], (0, 1, 0)),
}


def test_analytic_closed_box_rows_sum_to_one(tmp_path):
    body = "".join(_rect_xml(k, (1, 1), t, rotate=r) for k, (r, t) in _BOX_FACES.items())
    patches = _patches(tmp_path, body, 1.5)  # 8 patches per face, many adjacent across edges
    ff = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    # A convex enclosure: every pair of non-coplanar patches sees each other unoccluded, so
    # each row sums to 1; with each F_ij within RTOL relative, the sum is within RTOL of 1.
    np.testing.assert_allclose(ff.row_sums(), 1.0, rtol=0, atol=RTOL)
    # Coplanar patches never exchange energy.
    np.testing.assert_array_equal(np.diag(ff.grouped(patches)), 0.0)
    # Reciprocity per patch pair: A_i F_ij and A_j F_ji are integrated independently, each
    # within RTOL.
    dense = patches.area[:, None] * ff.to_dense()
    np.testing.assert_allclose(dense, dense.T, rtol=2 * RTOL, atol=0)


def test_analytic_reciprocity_of_unequal_patches(tmp_path):
    body = howell.perpendicular_rectangles_xml(0.3, 2.0, 1.0)
    patches = _patches(tmp_path, body, 0.55)
    assert np.ptp(patches.area) > 0.1 * patches.area.max()  # areas differ
    ff = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    dense = patches.area[:, None] * ff.to_dense()
    np.testing.assert_allclose(dense, dense.T, rtol=2 * RTOL, atol=0)
    assert np.all(ff.row_sums() <= 1.0)


# A thick slab between two plates: every segment between them crosses two of its faces.
# Embree's scene is not watertight, and a ray can slip through a crack about one float32 ulp
# wide along a triangle edge (see test_formfactors.py): with ~1e-7 of the rays hitting one
# per face crossed, a single sheet would let about one of 1e6 rays through, two faces ~1e-14.
_SLAB = (
    '<shape type="cube" id="slab"><bsdf type="diffuse"/><transform name="to_world">'
    '<scale x="1.5" y="1.5" z="0.25"/><translate z="1"/></transform></shape>'
)


def test_analytic_occlusion(tmp_path):
    plates = howell.parallel_rectangles_xml(1.0, 1.0, 2.0)
    clear = _patches(tmp_path, plates, 0.75)
    f_clear = diffrad.compute_form_factors(clear, method="analytic", show_progress=False).to_dense()
    # The slab blocks every segment between the plates: every shadow ray, so V = 0 exactly.
    F = _grouped(_patches(tmp_path, plates + _SLAB, 0.75))
    assert F[0, 1] == 0.0 and F[1, 0] == 0.0
    # Each plate now sees the slab's near face (C-11-like, 1 x 1 to 3 x 3 at distance 0.75).
    assert F[0, 2] > 0 and F[1, 2] > 0
    # A plate off to the side (outside every segment between the plates) blocks nothing: the
    # plates' form factors are bit for bit those of the clear scene.
    side = _rect_xml("side", (0.5, 0.5), (3.0, 0.0, 1.0), rotate=[("y", 90)])
    aside = _patches(tmp_path, plates + side, 0.75)
    f_aside = diffrad.compute_form_factors(aside, method="analytic", show_progress=False).to_dense()
    n = clear.n
    np.testing.assert_array_equal(f_aside[:n, :n], f_clear)


def test_analytic_sees_fronts_only(tmp_path):
    # A one-sided sheet facing +z between the plates: the bottom plate (facing +z) sees its
    # back, which absorbs (F = 0); the top plate (facing -z) sees its front.
    plates = howell.parallel_rectangles_xml(1.0, 1.0, 2.0)
    sheet = _rect_xml("sheet", (1.5, 1.5), (0.0, 0.0, 1.0))
    F = _grouped(_patches(tmp_path, plates + sheet, 0.75))
    assert F[0, 2] == 0.0 and F[1, 2] > 0


def test_shadow_rays_change_nothing_without_occluders(tmp_path):
    patches = _patches(tmp_path, howell.perpendicular_rectangles_xml(1, 1, 1), 0.75)
    a = diffrad.compute_form_factors(
        patches, method="analytic", shadow_rays=16, show_progress=False
    )
    b = diffrad.compute_form_factors(patches, method="analytic", shadow_rays=0, show_progress=False)
    np.testing.assert_array_equal(a.values, b.values)
    assert a.options["shadow_rays"] == 16 and a.method == "analytic"


# ---------------------------------------------------------------------------------------------
# Wallace's disk method


def _disk_bound(patches, c: float, m: int) -> float:
    """Leading-order relative error of ``disk`` for parallel plates at distance c.

    The kernel K = c^2 / (pi r^4) has a Hessian (in either plate's coordinates) of norm at most
    4.17 K / c^2 (max over t = rho^2 / c^2 of (20 t - 4) / (1 + t)^2 and 4 / (1 + t)). A
    centroid rule on a triangle errs by half the Hessian contracted with the second moment,
    <= (1/2) |H| (l1^2 + l2^2 + l3^2) / 36 for a sub-triangle with edges l_k = L_k / m; the two
    plates add. The disk term a / (pi r^2 + a) = (a / pi r^2) (1 - a / (pi r^2) + ...) biases
    by at most a / (pi c^2). Twice the sum covers the neglected higher-order terms.
    """
    corners = patches.vertices[patches.faces[patches.patch_tri]]
    edges2 = (np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2) ** 2).sum(axis=1)
    moment = edges2.max() / (36 * m * m)
    a = patches.area.max() / (m * m)
    return 2 * (2 * 0.5 * 4.17 * moment / c**2 + a / (math.pi * c**2))


@pytest.mark.parametrize("x", [0.05, 1.0])
@pytest.mark.parametrize("samples", [16, 64])
def test_disk_parallel_rectangles_c11(tmp_path, x, samples):
    c = 1.0
    patches = _patches(tmp_path, howell.parallel_rectangles_xml(x, x, c), 1.0001 * x * 0.7072)
    F = _grouped(patches, method="disk", samples=samples)
    bound = _disk_bound(patches, c, math.isqrt(samples))
    assert bound < 0.05  # the bound is informative here
    assert F[0, 1] == pytest.approx(howell.parallel_rectangles(x, x, c), rel=bound)


def test_disk_adjacent_plates_converge_at_first_order(tmp_path):
    # C-14 with patches adjacent along the common edge: the kernel is singular there, the
    # disk term keeps each sample finite (<= 1 / samples), and the centroid rule converges at
    # first order in the sample spacing h ~ 1 / sqrt(samples): error = C h + O(h^2 log h), so
    # quadrupling the samples halves the error, up to the next term's relative size ~h.
    patches = _patches(tmp_path, howell.perpendicular_rectangles_xml(1, 1, 1), 1.0001 * 0.7072)
    exact = howell.perpendicular_rectangles(1, 1, 1)
    errors = []
    for samples in (16, 64, 256):
        ff = diffrad.compute_form_factors(
            patches, method="disk", samples=samples, show_progress=False
        )
        assert np.all(np.isfinite(ff.values)) and np.all(ff.row_sums() <= 1.0)
        errors.append(abs(ff.grouped(patches)[0, 1] / exact - 1))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 1.5) & (ratios < 2.5)), errors


def test_disk_reciprocity(tmp_path):
    patches = _patches(tmp_path, howell.perpendicular_rectangles_xml(0.3, 2.0, 1.0), 0.55)
    samples = 16
    ff = diffrad.compute_form_factors(patches, method="disk", samples=samples, show_progress=False)
    dense = ff.to_dense()
    i, j = np.nonzero(dense)
    ai, aj = patches.area[i], patches.area[j]
    # A_i F_ij and A_j F_ji are the same sums over the same rays but for the disk areas
    # a_j = A_j / S and a_i = A_i / S in the denominators pi r^2 + a: their ratio lies between
    # min(A_i, A_j) / max(A_i, A_j) and its inverse (float64 rounding: 1e-12).
    ratio = (ai * dense[i, j]) / (aj * dense[j, i])
    lo, hi = np.minimum(ai, aj) / np.maximum(ai, aj), np.maximum(ai, aj) / np.minimum(ai, aj)
    assert np.all(ratio >= lo * (1 - 1e-12)) and np.all(ratio <= hi * (1 + 1e-12))
    same = ai == aj
    np.testing.assert_allclose(ratio[same], 1.0, rtol=1e-12)


def test_disk_occlusion(tmp_path):
    plates = howell.parallel_rectangles_xml(1.0, 1.0, 2.0)
    F = _grouped(_patches(tmp_path, plates + _SLAB, 0.75), method="disk", samples=16)
    assert F[0, 1] == 0.0 and F[1, 0] == 0.0 and F[0, 2] > 0 and F[1, 2] > 0


# ---------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    ("method", "options", "match"),
    [
        ("analytic", {"order": 0}, "order"),
        ("analytic", {"shadow_rays": -1}, "shadow-rays"),
        ("analytic", {"tol": 0.0}, "tol"),
        ("analytic", {"max_depth": 1.5}, "max-depth"),
        ("disk", {"samples": 15}, "samples"),
        ("disk", {"samples": 0}, "samples"),
    ],
)
def test_bad_options_raise(tmp_path, method, options, match):
    patches = _patches(tmp_path, howell.parallel_rectangles_xml(1, 1, 1), 2.0)
    with pytest.raises(diffrad.DiffradError, match=match):
        diffrad.compute_form_factors(patches, method=method, show_progress=False, **options)
