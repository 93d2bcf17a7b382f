"""Form factors against closed forms (Howell's catalogue C-11 and C-14), closure, reciprocity,
determinism and bad input.

Statistics used throughout. A shape-level estimate F_GH = sum_{i in G} w_i F_iH, with
w_i = A_i / A_G, averages independent per-patch estimates (each patch's ray set is rotated
by its own random offsets). Each per-patch estimate uses ``rays`` stratified rays, and we take
its variance to be at most the binomial p_i (1 - p_i) / rays of independent sampling, which
stratification does not exceed. Then

    Var(F_GH) <= sum_i w_i^2 p_i (1 - p_i) / rays
              <= max_i w_i * sum_i w_i p_i (1 - p_i) / rays
              <= max_i w_i * F (1 - F) / rays            (Jensen: p (1 - p) is concave)

so F_GH has a standard error of at most sqrt(F (1 - F) / N) with N = rays / max_i w_i
(N = total rays of G when G's patches have equal areas). Tests assert within Z = 5 standard
errors: a correct implementation fails one comparison with probability < 6e-7.

Ray origins are lifted off their patch along its normal by OFFSET_ULPS float32 ulps of the
patch's largest coordinate (in the tracer's frame, centred on the scene), so rays effectively
leave a copy of the patch displaced by at most eps = ``_origin_offset``. The closed-form
tests bound this systematic shift with the closed form itself.
"""

from __future__ import annotations

import math
from pathlib import Path

import howell  # tests/howell.py
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._tracing import OFFSET_ULPS

Z = 5.0  # standard errors allowed per Monte-Carlo comparison (two-sided p < 6e-7)


# ---------------------------------------------------------------------------------------------
# Scene helpers


def _rect(
    sid: str,
    *,
    scale=(1.0, 1.0),
    rotate=(),
    translate=(0.0, 0.0, 0.0),
    reflectance: float = 0.5,
    twosided: bool = False,
) -> str:
    """A Mitsuba rectangle ([-1, 1]^2 in local xy, front +z) with a one-sided diffuse BSDF.
    Transforms apply in order: scale, then each (axis, angle) rotation, then translate."""
    rot = "".join(f'<rotate {axis}="1" angle="{angle}"/>' for axis, angle in rotate)
    tx, ty, tz = translate
    bsdf = f'<bsdf type="diffuse"><rgb name="reflectance" value="{reflectance!r}"/></bsdf>'
    if twosided:
        bsdf = f'<bsdf type="twosided">{bsdf}</bsdf>'
    return (
        f'<shape type="rectangle" id="{sid}"><transform name="to_world">'
        f'<scale x="{scale[0]!r}" y="{scale[1]!r}" z="1"/>{rot}'
        f'<translate x="{tx!r}" y="{ty!r}" z="{tz!r}"/></transform>{bsdf}</shape>'
    )


def _write(tmp_path: Path, *shapes: str) -> str:
    path = tmp_path / "scene.xml"
    path.write_text('<scene version="3.0.0">' + "".join(shapes) + "</scene>")
    return str(path)


def _patches(path: str, max_edge: float) -> diffrad.Patches:
    return diffrad.make_patches(diffrad.load_scene(path), max_edge=max_edge)


def _effective_rays(patches: diffrad.Patches, shape: int, rays: int) -> float:
    """N = rays / max_i (A_i / A_G) over the patches i of shape G (see the module docstring)."""
    area = patches.area[patches.shape == shape]
    return rays / (area.max() / area.sum())


def _binomial_se(f_lo: float, f_hi: float, n: float) -> float:
    """Largest sqrt(F (1 - F) / n) for F in [f_lo, f_hi] (p (1 - p) peaks at 1/2)."""
    lo, hi = sorted((f_lo, f_hi))
    p = 0.5 if lo <= 0.5 <= hi else (lo if abs(lo - 0.5) < abs(hi - 0.5) else hi)
    return math.sqrt(p * (1.0 - p) / n)


def _origin_offset(patches: diffrad.Patches) -> float:
    """Largest lift of a ray origin off its patch: OFFSET_ULPS float32 ulps of the largest
    vertex coordinate in the tracer's frame, centred on the bounding box of the vertices."""
    v = patches.vertices
    extent = np.float32(np.abs(v - 0.5 * (v.min(axis=0) + v.max(axis=0))).max())
    return float(OFFSET_ULPS * np.spacing(extent))


def _distance_to_interval(x: float, lo: float, hi: float) -> float:
    lo, hi = sorted((lo, hi))
    return max(lo - x, 0.0, x - hi)


# ---------------------------------------------------------------------------------------------
# Closed forms: tests/howell.py (Howell, A Catalog of Radiation Heat Transfer Configuration
# Factors). F from shape "1" to shape "2" of its scene builders.


def test_closed_forms_match_tabulated_values():
    # Howell tabulates both to 4 decimals: C-11 at X = Y = 1 is 0.1998, C-14 at W = H = 1 is
    # 0.2000. Half a unit in the last digit: 5e-5.
    assert howell.parallel_rectangles(1.0, 1.0, 1.0) == pytest.approx(0.1998, abs=5e-5)
    assert howell.perpendicular_rectangles(1.0, 1.0, 1.0) == pytest.approx(0.2000, abs=5e-5)
    # Identities of the closed forms, exact up to float64 rounding of O(10) operations on O(1)
    # values: 1e-12 relative. C-11 depends on X = a/c and Y = b/c only, symmetrically.
    f = howell.parallel_rectangles(0.3, 7.0, 1.0)
    assert howell.parallel_rectangles(7.0, 0.3, 1.0) == pytest.approx(f, rel=1e-12)
    assert howell.parallel_rectangles(0.6, 14.0, 2.0) == pytest.approx(f, rel=1e-12)
    # Reciprocity between the two plates of C-14: A_1 F_12 = A_2 F_21, i.e. w F(w, h) = h F(h, w).
    f14 = howell.perpendicular_rectangles
    assert 0.7 * f14(0.7, 3.0, 1.0) == pytest.approx(3.0 * f14(3.0, 0.7, 1.0), rel=1e-12)


# ---------------------------------------------------------------------------------------------
# 1. C-11: parallel opposed rectangles

C11_RAYS = 1 << 15  # per patch; each plate has 32 equal patches, so N = 2^20 rays per plate


@pytest.mark.parametrize(
    ("x", "y"),
    [(0.05, 0.05), (1.0, 1.0), (0.5, 2.0), (20.0, 0.05), (20.0, 20.0)],
    ids=["tiny", "square", "oblong", "strips", "huge"],
)
def test_parallel_rectangles_match_howell_c11(tmp_path, x, y):
    c = 1.0
    a, b = x * c, y * c
    path = _write(tmp_path, howell.parallel_rectangles_xml(a, b, c))
    # Diagonal / 4 (and a hair): each of the two triangles is split twice -> 32 equal patches.
    patches = _patches(path, max_edge=1.0001 * math.hypot(a, b) / 4)
    one, two = patches.shape_ids.index("1"), patches.shape_ids.index("2")
    # The plates face each other: plate 1 (z = 0) faces up, plate 2 (z = c) faces down.
    assert np.all(patches.normal[patches.shape == one] @ [0, 0, 1] > 0.999)
    assert np.all(patches.normal[patches.shape == two] @ [0, 0, 1] < -0.999)
    z2 = patches.centroid[patches.shape == two][:, 2]
    assert z2 == pytest.approx(c, rel=1e-6)  # float32 transforms: 1e-6 relative

    ff = diffrad.compute_form_factors(patches, rays=C11_RAYS, seed=3, show_progress=False)
    estimate = ff.grouped(patches)[one, two]

    # Rays of plate 1 start eps' <= eps above it, so the plates are effectively c - eps' apart;
    # F grows as the distance shrinks: the truth for this estimator lies in [F(c), F(c - eps)].
    eps = _origin_offset(patches)
    f_lo = howell.parallel_rectangles(a, b, c)
    f_hi = howell.parallel_rectangles(a, b, c - eps)
    se = _binomial_se(f_lo, f_hi, _effective_rays(patches, one, C11_RAYS))
    assert _distance_to_interval(estimate, f_lo, f_hi) <= Z * se, (estimate, f_lo, f_hi, se)


@pytest.mark.parametrize("twosided", [False, True], ids=["one-sided", "two-sided"])
def test_back_of_a_plate(tmp_path, twosided):
    # Two 2 x 2 plates 2 apart, both facing +z: the lower one's rays reach the upper one's back.
    path = _write(
        tmp_path,
        _rect("lower"),
        _rect("upper", translate=(0, 0, 2.0), twosided=twosided),
    )
    patches = _patches(path, max_edge=1.0)
    lower = np.count_nonzero(patches.shape == 0)
    # A two-sided plate has a patch per side of each triangle.
    assert np.count_nonzero(patches.shape == 1) == (2 * lower if twosided else lower)
    ff = diffrad.compute_form_factors(patches, rays=C11_RAYS, seed=2, show_progress=False)
    F = ff.grouped(patches)
    # The upper plate's front rays go up and escape: exactly nothing.
    upper_front = (patches.shape == 1) & (patches.patch_side > 0)
    assert ff.row_sums()[upper_front].max() == 0.0
    if not twosided:
        # One-sided: the back absorbs, so the lower plate's rays reach nothing, exactly.
        assert ff.nnz == 0
        return
    # Two-sided: the back patches receive F of C-11 (2 x 2 plates 2 apart: X = Y = 1), with the
    # origin-offset interval as in test_parallel_rectangles_match_howell_c11.
    eps = _origin_offset(patches)
    f_lo, f_hi = howell.parallel_rectangles(2, 2, 2), howell.parallel_rectangles(2, 2, 2 - eps)
    se = _binomial_se(f_lo, f_hi, _effective_rays(patches, 0, C11_RAYS))
    assert _distance_to_interval(F[0, 1], f_lo, f_hi) <= Z * se, (F[0, 1], f_lo, se)
    back = (patches.shape == 1) & (patches.patch_side < 0)
    assert np.all(patches.normal[back] @ [0, 0, 1] < -0.999)
    # Every hit of the lower plate's rays is a back patch of the upper plate.
    from_lower = patches.shape[ff.rows] == 0
    assert np.all(np.isin(ff.indices[from_lower], np.flatnonzero(back)))


# ---------------------------------------------------------------------------------------------
# 2. C-14: perpendicular rectangles with a common edge

C14_RAYS = 1 << 15


@pytest.mark.parametrize(
    ("w", "h"),
    [(1.0, 1.0), (0.1, 2.0), (2.0, 0.1), (5.0, 5.0), (0.05, 0.05)],
    ids=["square", "narrow-floor", "low-wall", "large", "thin"],
)
def test_perpendicular_rectangles_match_howell_c14(tmp_path, w, h):
    length = 1.0  # the common edge, along y at x = z = 0
    path = _write(tmp_path, howell.perpendicular_rectangles_xml(w, h, length))
    patches = _patches(path, max_edge=1.0001 * math.hypot(max(w, h), length) / 4)
    one, two = patches.shape_ids.index("1"), patches.shape_ids.index("2")
    # Plate 1 lies in z = 0 facing +z, plate 2 in x = 0 facing +x, z in [0, h]: they share
    # the edge x = z = 0 and face each other.
    assert np.all(patches.normal[patches.shape == one] @ [0, 0, 1] > 0.999)
    assert np.all(patches.normal[patches.shape == two] @ [1, 0, 0] > 0.999)
    v2 = patches.vertices[patches.faces[patches.patch_tri[patches.shape == two]]]
    assert v2[..., 2].min() == pytest.approx(0.0, abs=1e-6)  # float32 transform: 1e-6
    assert v2[..., 2].max() == pytest.approx(h, rel=1e-6)
    assert np.abs(v2[..., 0]).max() <= 1e-6

    ff = diffrad.compute_form_factors(patches, rays=C14_RAYS, seed=5, show_progress=False)
    estimate = ff.grouped(patches)[one, two]

    # Rays of plate 1 start eps' <= eps above it and only see plate 2 above that height: a
    # common-edge pair of height h - eps'. F grows with h: the truth for this estimator lies
    # in [F(w, h - eps), F(w, h)].
    eps = _origin_offset(patches)
    f_hi = howell.perpendicular_rectangles(w, h, length)
    f_lo = howell.perpendicular_rectangles(w, h - eps, length)
    se = _binomial_se(f_lo, f_hi, _effective_rays(patches, one, C14_RAYS))
    assert _distance_to_interval(estimate, f_lo, f_hi) <= Z * se, (estimate, f_lo, f_hi, se)


# ---------------------------------------------------------------------------------------------
# 3. Closure: in a closed box every ray hits a front

# Inward-facing faces of the cube [-1, 1]^3: (rotation, translation). Rotating +z by 180 about x
# gives -z, by +-90 about y gives +-x, by -+90 about x gives +-y.
_BOX_FACES = {
    "bottom": ([], (0, 0, -1)),
    "top": ([("x", 180)], (0, 0, 1)),
    "left": ([("y", 90)], (-1, 0, 0)),
    "right": ([("y", -90)], (1, 0, 0)),
    "front": ([("x", -90)], (0, -1, 0)),
    "back": ([("x", 90)], (0, 1, 0)),
}
BOX_RAYS = 1024


def _box_scene(tmp_path: Path, kind: str) -> str:
    if kind == "six-rectangles":
        shapes = [_rect(name, rotate=r, translate=t) for name, (r, t) in _BOX_FACES.items()]
        return _write(tmp_path, *shapes)
    return _write(
        tmp_path,
        '<shape type="cube" id="cube"><boolean name="flip_normals" value="true"/>'
        '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf></shape>',
    )


@pytest.mark.parametrize("kind", ["six-rectangles", "flipped-cube"])
def test_closed_box_rows_sum_to_one(tmp_path, kind):
    patches = _patches(_box_scene(tmp_path, kind), max_edge=0.3)
    # Every patch faces the inside of the box (its normal points towards the centre).
    assert np.all(np.einsum("ij,ij->i", patches.normal, -patches.centroid) > 0)
    ff = diffrad.compute_form_factors(patches, rays=BOX_RAYS, seed=0, show_progress=False)

    assert ff.rays == BOX_RAYS
    counts = ff.values * BOX_RAYS  # values are counts / 1024: exact in float64
    np.testing.assert_array_equal(counts, np.rint(counts))
    hits = np.bincount(ff.rows, weights=counts, minlength=ff.n)
    # Exact bookkeeping: a ray has one first hit, so no row has more hits than rays, and each
    # CSR row lists a patch at most once, in increasing order.
    assert hits.max() <= BOX_RAYS
    same_row = ff.rows[1:] == ff.rows[:-1]
    assert np.all(np.diff(ff.indices.astype(np.int64))[same_row] > 0)
    # row_sums() adds dyadic values counts / 1024 of at most 1024 terms: exact in float64.
    np.testing.assert_array_equal(ff.row_sums(), hits / BOX_RAYS)
    if kind == "six-rectangles":
        # A ray leaving a flat face never hits that face again: exactly zero.
        np.testing.assert_array_equal(np.diag(ff.grouped(patches)), 0.0)

    # Every ray should hit a front. A ray can only get lost through float32 rounding at a
    # triangle edge: Mitsuba's Embree scene is not watertight (RTC_SCENE_FLAG_NONE), leaving
    # cracks about one ulp wide along shared edges, and a ray origin within an ulp of a patch
    # edge can round onto the adjacent wall. Both need the ray to come within one float32 ulp
    # u of an edge, at a point of the surfaces where ray ends have density at most
    # rays / min(A_i) (the density is uniform in a closed box of equal patches: reciprocity
    # makes sum_i A_i F_ij = A_j). So the expected number of lost rays is at most
    # mu = 2 mechanisms * rays / min(A_i) * u * (total edge length), and the count is Poisson.
    tri = patches.vertices[patches.faces]
    edge_length = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * BOX_RAYS / patches.area.min() * ulp * edge_length
    lost = ff.n * BOX_RAYS - int(hits.sum())
    assert lost <= mu + Z * math.sqrt(mu), (lost, mu)


def test_row_sums_of_patches_that_see_nothing(tmp_path):
    # Two plates facing away from each other: every ray escapes, every row is empty. (An
    # np.add.reduceat over indptr raised IndexError here, on trailing empty rows.)
    path = _write(
        tmp_path,
        _rect("up", translate=(0, 0, 1)),
        _rect("down", rotate=[("x", 180)], translate=(0, 0, -1)),
    )
    patches = _patches(path, max_edge=1.0)
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    assert ff.nnz == 0  # both plates face away: nothing can be hit
    np.testing.assert_array_equal(ff.row_sums(), np.zeros(patches.n))


# ---------------------------------------------------------------------------------------------
# 4. Reciprocity at shape level on the Cornell box

CORNELL_RAYS = 4096


def test_cornell_box_reciprocity(cornell_path):
    patches = _patches(cornell_path, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=CORNELL_RAYS, seed=1, show_progress=False)
    F = ff.grouped(patches)
    g = len(patches.shape_ids)
    area = np.bincount(patches.shape, weights=patches.area, minlength=g)
    # Rows are means over the kept rays (those not buried under the boxes): A' F_ab, with A'
    # the exposed area, is sum_i A_i (hits of b) / rays, so each ray of a is still one
    # Bernoulli trial of probability A' F_ab / A_a, as below.
    exposed = np.bincount(patches.shape, weights=ff.exposed_area(patches), minlength=g)
    assert exposed[patches.shape_ids.index("floor")] < area[patches.shape_ids.index("floor")]
    n_eff = np.array([_effective_rays(patches, s, CORNELL_RAYS) for s in range(g)])
    # The box is open at the front: rays escape, so rows sum to at most 1, up to the rounding
    # of (count / kept rays) and of the row's sum: 1 ulp per entry.
    assert np.all(ff.row_sums() <= 1.0 + np.diff(ff.indptr) * 2.0**-52)

    checked, smallest_se = 0, math.inf
    for a in range(g):
        for b in range(a + 1, g):
            ab, ba = exposed[a] * F[a, b], exposed[b] * F[b, a]
            # Under reciprocity both estimate the same exchange area; pool them to estimate
            # the true F_ab and F_ba for the standard errors of the two independent estimates.
            pooled = 0.5 * (ab + ba)
            p_ab, p_ba = pooled / area[a], pooled / area[b]
            var = area[a] ** 2 * p_ab * (1 - p_ab) / n_eff[a]
            var += area[b] ** 2 * p_ba * (1 - p_ba) / n_eff[b]
            # Z standard errors per pair, 28 pairs: a false alarm has probability < 2e-5.
            assert abs(ab - ba) <= Z * math.sqrt(var), (
                patches.shape_ids[a],
                patches.shape_ids[b],
                ab,
                ba,
                math.sqrt(var),
            )
            if pooled > 0:
                checked += 1
                smallest_se = min(smallest_se, math.sqrt(var))
    # The test must compare real exchanges: the walls, floor, ceiling, light and boxes see
    # each other in most pairs (the light and the ceiling, both facing down, do not).
    assert checked >= 20
    # Lifting the ray origins by eps changes an exchange area by about eps times the length of
    # the edges that bound what is seen (a perimeter, <= 8 for the 2 x 2 walls): a bias below
    # a tenth of every standard error used above, negligible against Z of them.
    assert 8 * _origin_offset(patches) < 0.1 * smallest_se


# ---------------------------------------------------------------------------------------------
# 5. Determinism


def test_same_seed_same_form_factors(cornell_path):
    patches = _patches(cornell_path, max_edge=1.0)
    first = diffrad.compute_form_factors(patches, rays=256, seed=7, show_progress=False)
    again = diffrad.compute_form_factors(patches, rays=256, seed=7, show_progress=False)
    other = diffrad.compute_form_factors(patches, rays=256, seed=8, show_progress=False)
    for name in ("indptr", "indices", "values"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert (first.seed, other.seed) == (7, 8)
    # A different seed rotates every patch's point sets differently: with about 200 patches of 256
    # rays, equal counts everywhere would be a broken seed.
    assert not np.array_equal(first.to_dense(), other.to_dense())


# ---------------------------------------------------------------------------------------------
# 6. Bad input


@pytest.mark.parametrize("rays", [0, -1, -1024, 1.5, 1024.0, "1024", None, True])
def test_bad_ray_count_raises(tmp_path, rays):
    patches = _patches(_write(tmp_path, _rect("plate")), max_edge=2.0)
    with pytest.raises(diffrad.DiffradError, match="rays"):
        diffrad.compute_form_factors(patches, rays=rays, show_progress=False)


@pytest.mark.parametrize("seed", [-1, 2**32, 1.5])
def test_bad_seed_raises(tmp_path, seed):
    patches = _patches(_write(tmp_path, _rect("plate")), max_edge=2.0)
    with pytest.raises(diffrad.DiffradError, match="seed"):
        diffrad.compute_form_factors(patches, rays=16, seed=seed, show_progress=False)


def test_no_ray_leaks_through_the_seams_of_a_closed_box(tmp_path):
    """Six rectangles that only meet at their edges: Embree alone lets about one ray in 10^6
    slip through such a seam (measured: a row short by 1/256 at 3072 patches x 256 rays, a
    1.3% loss of B in a furnace of rho = 0.9999). Over 6 M rays ~6 would leak (P(none) ~
    e^-6); with the second try of ``Tracer.first_hit`` every row of F sums to 1 exactly."""
    import howell

    path = tmp_path / "box.xml"
    path.write_text(howell.box_xml(0.5))
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.25)
    rays = 2048
    assert patches.n * rays >= 6e6
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    assert np.array_equal(ff.row_sums(), np.ones(patches.n))
