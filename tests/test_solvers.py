"""Radiosity solvers: the furnace identity, agreement between methods, convergence, precision
and bad options.

Error bounds used throughout (max norms over patches and channels; rho_max = max rho; every
row of F sums to at most 1 because a ray has at most one first hit):

* For any B, with residual r(B) = E + diag(rho) F B - B, the exact solution B* satisfies
  B* - B = (I - diag(rho) F)^-1 r(B), so ||B - B*|| <= ||r(B)|| / (1 - rho_max).
* Jacobi stops at B_new = step(B) once delta = ||B_new - B|| / max E <= tol. In exact
  arithmetic r(B_new) = diag(rho) F (B_new - B), so ||r(B_new)|| <= rho_max tol max E. Block
  Gauss-Seidel gives the same: a patch's residual only involves the change of the blocks
  not yet updated when it was, times rho F. In floating point each update adds at most
  gamma_{m+5} (max E + max B), gamma_k = k u / (1 - k u), u the unit roundoff: m products
  and m - 1 additions over a row of at most m entries, the products by rho and the sum with
  E, and the rounding of F, rho and E to the working precision (all terms are >= 0).
"""

from __future__ import annotations

from pathlib import Path

import howell  # tests/howell.py
import numpy as np
import pytest

import diffrad
import diffrad._solvers._direct

U32 = 2.0**-24  # unit roundoff of float32
U64 = 2.0**-53
UNIT_ROUNDOFF = {"float32": U32, "float64": U64}


def _gamma(k: int, u: float) -> float:
    assert k * u < 1
    return k * u / (1 - k * u)


# ---------------------------------------------------------------------------------------------
# Scenes and bounds


def _box(tmp_path: Path, rho: float, radiance: float | None) -> str:
    """A closed box of six inward-facing rectangles, each diffuse rho, each emitting
    ``radiance`` (none if None)."""
    lit = () if radiance is None else tuple(howell.BOX_FACES)
    path = tmp_path / "box.xml"
    path.write_text(howell.box_xml(rho, lit, 1.0 if radiance is None else radiance))
    return str(path)


def _max_row_entries(ff: diffrad.FormFactors) -> int:
    return int(np.diff(ff.indptr).max())


def _residual(patches: diffrad.Patches, ff: diffrad.FormFactors, B: np.ndarray) -> float:
    """||E + diag(rho) F B - B||_inf, evaluated by the test itself in float64."""
    r = patches.emission + patches.reflectance * (ff.to_dense() @ B) - B
    return float(np.abs(r).max())


def _eval_slack(patches, ff, B) -> float:
    """Float64 rounding of ``_residual``: a dense product over n terms plus 3 operations."""
    return _gamma(ff.n + 3, U64) * (patches.emission.max() + np.abs(B).max())


def _a_posteriori(patches, ff, B) -> float:
    """Rigorous bound on ||B - B*||_inf from B's own residual (module docstring)."""
    rho_max = patches.reflectance.max()
    return (_residual(patches, ff, B) + _eval_slack(patches, ff, B)) / (1 - rho_max)


def _iterative_residual_bound(patches, ff, B, tol: float, precision: str) -> float:
    """A priori bound on ||r(B)||_inf for a converged Jacobi or Gauss-Seidel result B:
    rho_max tol max E (the stopping test, whose own subtraction and max E are rounded: a
    factor 1 + 3u) plus one update's rounding (module docstring)."""
    u = UNIT_ROUNDOFF[precision]
    e_max, b_max = patches.emission.max(), np.abs(B).max()
    rounding = _gamma(_max_row_entries(ff) + 5, u) * (e_max + b_max)
    return patches.reflectance.max() * tol * e_max * (1 + 3 * u) + rounding


@pytest.fixture(scope="module")
def cornell(cornell_path):
    """The Cornell box at a coarse max_edge (210 patches)."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=1.0)
    ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
    assert 100 <= patches.n <= 1000
    # The contraction argument needs rows summing to at most 1 and rho < 1.
    assert np.all(ff.row_sums() <= 1.0) and patches.reflectance.max() < 1.0
    return patches, ff


# ---------------------------------------------------------------------------------------------
# 1. Furnace: closed box, uniform rho and E


@pytest.fixture(scope="module", params=[0.5, 0.9], ids=["rho0.5", "rho0.9"])
def furnace(request, tmp_path_factory):
    rho = request.param
    path = _box(tmp_path_factory.mktemp("furnace"), rho, radiance=1.0)
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=0.75)
    ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
    return patches, ff


@pytest.mark.parametrize(
    ("method", "precision"),
    [
        ("jacobi", "float32"),
        ("jacobi", "float64"),
        ("gauss-seidel", "float32"),
        ("gauss-seidel", "float64"),
        ("direct", "float64"),
        ("bicgstab", "float32"),
        ("bicgstab", "float64"),
    ],
)
def test_furnace(furnace, method, precision):
    patches, ff = furnace
    rho = patches.reflectance[0, 0]
    E = patches.emission[0, 0]
    # Uniform rho and E (pi L) on every patch, exactly: constants evaluated per patch.
    np.testing.assert_array_equal(patches.reflectance, rho)
    np.testing.assert_array_equal(patches.emission, E)
    assert E == pytest.approx(np.pi, rel=U32)  # L = 1 in float32
    c = E / (1 - rho)

    # If every row of F sums to 1, B = c 1 solves B = E + rho F B exactly, whatever the
    # (noisy) F. Rays lost to float32 cracks (see test_formfactors) leave delta_i = 1 - sum_j
    # F_ij > 0 and lower B* by d = (I - rho F)^-1 rho c delta >= 0, so that
    # d_i <= rho c (delta_i + rho max(delta) / (1 - rho)). delta is exact (dyadic values).
    delta = 1.0 - ff.row_sums()
    assert delta.min() >= 0.0
    leak = rho * c * (delta + rho * delta.max() / (1 - rho))
    # Lost rays are float32 rounding at triangle edges: in expectation at most
    # mu = 2 rays / min(A) ulp (total edge length) (derived in test_formfactors); Poisson.
    tri = patches.vertices[patches.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * ff.rays / patches.area.min() * ulp * edges
    assert delta.sum() * ff.rays <= mu + 5 * np.sqrt(mu)

    sol = diffrad.solve(patches, ff, method=method, tol=1e-6, precision=precision)
    assert sol.status == "converged"
    B = sol.radiosity
    # ||B - B*|| from B's own residual, which must meet the solver's a priori bound.
    error = _a_posteriori(patches, ff, B)
    if method == "direct":
        # A float64 solve must be accurate to better than float32 resolution of B.
        assert error <= U32 * c
    elif method == "bicgstab":
        # It stops on its true residual, evaluated in float64 (also after float32 iterations):
        # <= tol max E, plus that evaluation's rounding gamma_{m+3} (max E + 2 max B) in u64.
        m = _max_row_entries(ff)
        assert sol.residual <= 1e-6
        slack = _gamma(m + 3, U64) * (patches.emission.max() + 2 * np.abs(B).max())
        assert _residual(patches, ff, B) <= 1e-6 * E + slack + _eval_slack(patches, ff, B)
    else:
        bound = _iterative_residual_bound(patches, ff, B, 1e-6, precision)
        assert _residual(patches, ff, B) <= bound + _eval_slack(patches, ff, B)
    assert np.all(B <= c + error), (B.max(), c, error)
    assert np.all(B >= c - leak[:, None] - error), (B.min(), c, error, leak.max())


# ---------------------------------------------------------------------------------------------
# 2. Jacobi, Gauss-Seidel and direct agree


def test_methods_agree_on_cornell_box(cornell):
    patches, ff = cornell
    tol = 1e-6
    methods = ("jacobi", "gauss-seidel", "direct")  # the bounds below are these methods'
    solutions = {m: diffrad.solve(patches, ff, method=m, tol=tol) for m in methods}
    errors = {}
    for method, sol in solutions.items():
        assert sol.status == "converged", method
        B = sol.radiosity
        r = _residual(patches, ff, B)
        # The reported residual is the same quantity relative to max E, both in float64.
        slack = _eval_slack(patches, ff, B)
        e_max = patches.emission.max()
        assert abs(sol.residual - r / e_max) <= 2 * slack / e_max, method
        # ||B - B*|| from B's own residual, which must meet the solver's a priori bound: for
        # Jacobi and Gauss-Seidel rho_max tol max E plus float32 rounding, which puts B within
        # (that bound) / (1 - rho_max) of B*.
        errors[method] = _a_posteriori(patches, ff, B)
        if method == "direct":
            # A float64 solve must be accurate to better than float32 resolution of B.
            assert errors[method] <= U32 * np.abs(B).max()
        else:
            assert r <= _iterative_residual_bound(patches, ff, B, tol, "float32") + slack, method
    for a in methods:
        for b in methods:
            diff = np.abs(solutions[a].radiosity - solutions[b].radiosity).max()
            # Both are within their error bound of the same B*.
            assert diff <= errors[a] + errors[b], (a, b, diff, errors[a], errors[b])


# ---------------------------------------------------------------------------------------------
# 3. Jacobi's stopping quantity contracts


@pytest.mark.parametrize(("precision", "tol"), [("float32", 1e-6), ("float64", 1e-12)])
def test_jacobi_history_contracts(cornell, precision, tol):
    patches, ff = cornell
    sol = diffrad.solve(patches, ff, method="jacobi", tol=tol, precision=precision)
    h = np.array(sol.history)
    assert sol.status == "converged"
    assert len(h) == sol.iterations >= 2
    assert h[-1] <= tol < h[-2]  # it stops at the first iterate that meets tol
    rho_max = patches.reflectance.max()
    e_max = patches.emission.max()
    u = UNIT_ROUNDOFF[precision]
    # B_{k+1} - B_k = rho F (B_k - B_{k-1}) + (rounding of two updates), so
    # h_k <= rho_max h_{k-1} + 2 eps, eps = gamma_{m+5} (max E + max B) / max E, where the
    # stopping test's own rounding (subtraction, max E) makes each h relatively 3u off: a
    # factor (1 + 3u) / (1 - 3u) <= 1 + 7u between two of them.
    eps = _gamma(_max_row_entries(ff) + 5, u) * (e_max + np.abs(sol.radiosity).max()) / e_max
    slack = 2 * eps * (1 + 7 * u)
    # h_0 = ||rho F E + rounding|| / max E <= rho_max + eps.
    assert h[0] <= rho_max * (1 + 7 * u) + slack
    assert np.all(h[1:] <= rho_max * (1 + 7 * u) * h[:-1] + slack), h
    # Above the rounding floor that implies a strict decrease: h_k < h_{k-1} whenever
    # h_{k-1} (1 - rho_max (1 + 7u)) > slack.
    floor = slack / (1 - rho_max * (1 + 7 * u))
    above = h[:-1] > floor
    assert np.all(h[1:][above] < h[:-1][above]), h
    if precision == "float64":
        # The floor (~5e-13 here) is below tol, which every h before the last exceeds: the
        # history decreases strictly throughout.
        assert floor < tol
        assert np.all(above)


# ---------------------------------------------------------------------------------------------
# 4. No emission, bad options, the direct size limit


@pytest.mark.parametrize("method", diffrad.METHODS)
def test_no_emission_gives_zero(tmp_path, method):
    patches = diffrad.make_patches(diffrad.load_scene(_box(tmp_path, 0.5, None)), max_edge=2.0)
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    assert not np.any(patches.emission)
    sol = diffrad.solve(patches, ff, method=method)
    assert sol.status == "no_emission"
    assert sol.converged
    assert sol.iterations == 0
    assert sol.radiosity.shape == (patches.n, 3)
    np.testing.assert_array_equal(sol.radiosity, 0.0)


@pytest.fixture(scope="module")
def small_box(tmp_path_factory):
    path = _box(tmp_path_factory.mktemp("small"), 0.5, radiance=1.0)
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=2.0)
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    return patches, ff


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"method": "sor"}, "solver"),
        ({"method": "Jacobi"}, "solver"),
        ({"tol": 0.0}, "tol"),
        ({"tol": -1e-6}, "tol"),
        ({"tol": float("nan")}, "tol"),
        ({"max_iter": 0}, "max_iter"),
        ({"max_iter": -5}, "max_iter"),
        ({"max_iter": 10.0}, "max_iter"),
        ({"precision": "float16"}, "precision"),
        ({"method": "gauss-seidel", "precision": "half"}, "precision"),
    ],
)
def test_bad_options_raise(small_box, options, match):
    patches, ff = small_box
    with pytest.raises(diffrad.DiffradError, match=match):
        diffrad.solve(patches, ff, **options)


def test_form_factors_of_another_scene_raise(small_box, furnace):
    patches, _ = small_box
    _, other = furnace
    assert other.n != patches.n
    with pytest.raises(diffrad.DiffradError, match="patches"):
        diffrad.solve(patches, other)


def test_direct_size_limit(small_box, monkeypatch):
    patches, ff = small_box
    monkeypatch.setattr(diffrad._solvers._direct, "DIRECT_MAX_PATCHES", patches.n)
    assert diffrad.solve(patches, ff, method="direct").status == "converged"  # at the limit
    monkeypatch.setattr(diffrad._solvers._direct, "DIRECT_MAX_PATCHES", patches.n - 1)
    with pytest.raises(diffrad.DiffradError, match="direct"):
        diffrad.solve(patches, ff, method="direct")
    # The iterative solvers have no such limit.
    assert diffrad.solve(patches, ff, method="jacobi").status == "converged"


# ---------------------------------------------------------------------------------------------
# 5. float32 against float64


@pytest.mark.parametrize("method", ["jacobi", "gauss-seidel"])
def test_float32_matches_float64(cornell, method):
    patches, ff = cornell
    tol32, tol64 = 1e-6, 1e-12
    s32 = diffrad.solve(patches, ff, method=method, tol=tol32, precision="float32")
    s64 = diffrad.solve(patches, ff, method=method, tol=tol64, precision="float64")
    assert s32.status == s64.status == "converged"
    rho_max = patches.reflectance.max()
    b32 = _iterative_residual_bound(patches, ff, s32.radiosity, tol32, "float32")
    b64 = _iterative_residual_bound(patches, ff, s64.radiosity, tol64, "float64")
    # float64 really runs in float64: its residual is far below anything float32 can reach
    # (float32 rounding of B alone leaves a residual of order u32 max B).
    r32 = _residual(patches, ff, s32.radiosity)
    r64 = _residual(patches, ff, s64.radiosity)
    assert r32 <= b32 + _eval_slack(patches, ff, s32.radiosity)
    assert r64 <= b64 + _eval_slack(patches, ff, s64.radiosity)
    assert b64 < U32 * patches.emission.max()
    # Each is within (its residual bound) / (1 - rho_max) of B*. The float32 rounding term,
    # one update's gamma_{m+5}, enters once, not once per iteration: the iteration contracts
    # earlier rounding errors by rho_max per sweep: sum rho^k = 1 / (1 - rho_max), which is
    # also below (iterations x one update's rounding) here.
    assert 1 / (1 - rho_max) <= s32.iterations
    bound = (b32 + b64) / (1 - rho_max)
    diff = np.abs(s32.radiosity - s64.radiosity).max()
    assert diff <= bound, (diff, bound)
    # The same from the residuals actually reached (tighter, as rigorous).
    tight = _a_posteriori(patches, ff, s32.radiosity) + _a_posteriori(patches, ff, s64.radiosity)
    assert diff <= tight, (diff, tight)


@pytest.mark.slow
def test_solve_of_37m_entries_does_not_crash(tmp_path, cornell_path):
    """The Cornell box at 13,440 patches x 8192 rays has 37,087,229 entries of F; its first
    float64 product crashed the LLVM backend (exit 139) until F's entries were padded to a
    multiple of ``_operator.PAD`` (a partial last vector: Dr.Jit's masked-tail failures)."""
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("diffrad"))
    run = subprocess.run(
        [exe, "solve", cornell_path, "--out", str(tmp_path / "o"), "--max-edge", "0.125",
         "--rays", "8192", "--no-render", "--quiet", "--no-cache"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
