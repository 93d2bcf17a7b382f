"""Krylov solvers (cg on the symmetrised F, bicgstab on F as stored and on its transpose), the
``auto`` rule, iteration limits derived from the scene, the CLI's exit code for a solve that
misses --tol, the adjoint by bicgstab, and the JAX compilation cache.

Bounds (max norms over patches and channels; M = diag(rho) F, A = I - M):

* for any B with residual r = S - A B, B - B* = A^-1 r, so ||B - B*|| <= ||A^-1|| ||r||;
  ||A^-1||_inf is computed densely here (small scenes), or is 1 / (1 - rho) in a closed box
  of uniform rho, whose rows of F sum to exactly 1;
* the stopping rule of both Krylov solvers is ||r|| <= tol max|S|, r evaluated in float64:
  its rounding is at most gamma_{m+3} (max S + 2 max B) (m entries per row, all terms >= 0).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import drjit as dr
import howell  # tests/howell.py
import numpy as np
import pytest

import diffrad
import diffrad._solvers._solve as solve_module
from diffrad._cli import main
from diffrad._inverse._model import radiosity
from diffrad._solvers._operator import PAD, RadiosityOperator
from diffrad._solvers._solve import (
    choose_method,
    contraction,
    iteration_limit,
    jacobi_sweeps,
    symmetrised_residual,
)

U32, U64 = 2.0**-24, 2.0**-53
TOL = 1e-6  # the default --tol


def _gamma(k: int, u: float = U64) -> float:
    return k * u / (1 - k * u)


def _cube(tmp_path, rho: float, rays: int = 256, max_edge: float = 1.0, seed: int = 0):
    """A cube with inward normals, uniform rho, every face emitting L = 1 (E = pi): every ray
    from inside hits a front face, so rows of F sum to exactly 1 and B* = E / (1 - rho)."""
    path = tmp_path / f"cube_{rho}.xml"
    path.write_text(
        '<scene version="3.0.0"><shape type="cube" id="box"><boolean name="flip_normals" '
        f'value="true"/><bsdf type="diffuse"><rgb name="reflectance" value="{rho}"/></bsdf>'
        '<emitter type="area"><rgb name="radiance" value="1.0"/></emitter></shape></scene>'
    )
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=max_edge)
    ff = diffrad.compute_form_factors(patches, rays=rays, seed=seed, show_progress=False)
    return patches, ff


def _room(tmp_path, rhos: dict, lit: tuple[str, ...]):
    """A closed box of six inward rectangles with their own reflectance; ``lit`` faces emit."""
    path = tmp_path / "room.xml"
    path.write_text(howell.box_xml(rhos, lit))
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.75)
    ff = diffrad.compute_form_factors(patches, rays=256, seed=0, show_progress=False)
    return patches, ff


def _dense_sym(patches, ff) -> np.ndarray:
    """F~ = A^-1 (A F + (A F)^T) / 2, dense (A the exposed areas: ``FormFactors``)."""
    F, a = ff.to_dense(), ff.exposed_area(patches)
    return 0.5 * (F + (a[None, :] * F.T) / a[:, None])


def _inverse_norm(F, rho) -> float:
    """||(I - diag(rho) F)^-1||_inf, the largest over channels, from the dense inverse."""
    n = F.shape[0]
    return max(
        np.abs(np.linalg.inv(np.eye(n) - rho[:, c, None] * F)).sum(axis=1).max() for c in range(3)
    )


def _residual(F, patches, B) -> float:
    """max|S - (I - rho F) B| in float64 (dense)."""
    return float(np.abs(patches.source - B + patches.reflectance * (F @ B)).max())


def _direct(F, patches) -> np.ndarray:
    n = F.shape[0]
    return np.stack(
        [
            np.linalg.solve(np.eye(n) - patches.reflectance[:, c, None] * F, patches.source[:, c])
            for c in range(3)
        ],
        axis=1,
    )


def _lu_slack(F, patches, B) -> float:
    """Float64 rounding of a dense residual (n terms per row)."""
    return _gamma(F.shape[0] + 3) * (patches.source.max() + 2 * np.abs(B).max())


@pytest.fixture(scope="module")
def cornell(cornell_path):
    """The Cornell box at 210 patches (RGB: coloured walls)."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=1.0)
    ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
    assert not diffrad._solvers._solution.is_grey(patches)
    return patches, ff


# ---------------------------------------------------------------------------------------------
# 1. The furnace at the defaults


@pytest.mark.parametrize("rho", [0.8, 0.999, 0.9999])
def test_furnace_at_the_defaults(tmp_path, rho):
    patches, ff = _cube(tmp_path, rho)
    assert np.all(ff.row_sums() == 1.0)  # closed: every ray hits; F values are k / 256
    sol = diffrad.solve(patches, ff)  # the defaults: auto, tol 1e-6, float32, derived limit
    assert sol.method == "auto: bicgstab"  # ln(1e-6) / ln(rho) = 62 .. 138,000 sweeps > 40
    assert sol.status == "converged" and sol.channels == 1  # grey
    assert sol.residual <= TOL
    # B* = E / (1 - rho) exactly (rho as Mitsuba stores it). ||A^-1||_inf = 1 / (1 - rho), so
    # ||B - B*|| <= (tol max S + rounding of r) / (1 - rho) = tol B* + 3 gamma max B / (1 - rho).
    exact = patches.emission / (1 - patches.reflectance)
    m = int(np.diff(ff.indptr).max())
    bound = TOL + 3 * _gamma(m + 3) / (1 - rho)
    assert np.abs(sol.radiosity / exact - 1).max() <= bound  # the target: 1%
    # The residual reported is the one the test recomputes on the host.
    r = np.abs(patches.source - sol.radiosity + patches.reflectance * ff.dot(sol.radiosity))
    assert abs(r.max() / patches.source.max() - sol.residual) <= 3 * _gamma(m + 3) / (1 - rho)


def test_furnace_float64_and_jacobi_limit_from_the_estimate(tmp_path):
    patches, ff = _cube(tmp_path, 0.99)
    q = contraction(patches, ff)
    assert q == pytest.approx(float(np.float32(0.99)), abs=0)  # rows sum to 1: q = rho
    # Jacobi needs ceil(ln tol / ln rho) = 1375 sweeps here (test_stability): more than the old
    # fixed default of 1000; the derived limit covers it.
    need = math.ceil(math.log(TOL) / math.log(q))
    assert need > 1000
    assert need < iteration_limit("jacobi", q, TOL)
    sol = diffrad.solve(patches, ff, method="jacobi", precision="float64")
    assert sol.status == "converged" and abs(sol.iterations - need) <= 1
    krylov = diffrad.solve(patches, ff, precision="float64")
    assert krylov.status == "converged" and isinstance(krylov, diffrad.KrylovSolution)
    # r0 = rho F S is an eigenvector of F (rows sum to 1): one iteration, exact to rounding.
    assert krylov.iterations == 1
    np.testing.assert_allclose(krylov.radiosity, sol.radiosity, rtol=TOL / (1 - 0.99))


def test_auto_rule(tmp_path, cornell):
    low, ff_low = _cube(tmp_path, 0.5, rays=64)
    # ln(1e-6) / ln(0.5) = 19.9 <= AUTO_JACOBI_SWEEPS = 40: jacobi; 62 at 0.8: bicgstab.
    assert jacobi_sweeps(contraction(low, ff_low), TOL) <= solve_module.AUTO_JACOBI_SWEEPS
    assert choose_method(low, ff_low, TOL) == "jacobi"
    sol = diffrad.solve(low, ff_low)
    assert sol.method == "auto: jacobi" and sol.status == "converged"
    patches, ff = cornell
    assert choose_method(patches, ff, TOL) == "bicgstab"  # q = 0.886: 114 sweeps guaranteed
    # A looser tol makes Jacobi's bound small: ln(1e-2) / ln(0.886) = 38.
    assert choose_method(patches, ff, 1e-2) == "jacobi"


def test_auto_refines_a_jacobi_result_that_float32_rounding_left_above_tol(tmp_path):
    # rho = 0.1: ln(1e-10) / ln(0.1) = 10 sweeps, so auto picks Jacobi. In float32 its update
    # reaches 0 at a fixed point while the residual of B stays at float32 rounding of B, up to
    # (1 - rho) u32 B* / S = 6e-8 (here 3.4e-9: B* happens to lie near a float32 number) > tol;
    # auto hands B to bicgstab, which refines it to the float64 residual asked for.
    patches, ff = _cube(tmp_path, 0.1, rays=64)
    tol = 1e-10
    assert choose_method(patches, ff, tol) == "jacobi"
    jacobi = diffrad.solve(patches, ff, method="jacobi", tol=tol)
    assert jacobi.status == "converged" and jacobi.residual > tol  # the premise
    sol = diffrad.solve(patches, ff, tol=tol)
    assert sol.method == "auto: jacobi + bicgstab" and sol.status == "converged"
    assert sol.residual <= tol and sol.iterations > jacobi.iterations
    exact = patches.emission / (1 - patches.reflectance)  # rows sum to 1: B* exactly
    m = int(np.diff(ff.indptr).max())
    assert np.abs(sol.radiosity / exact - 1).max() <= tol + 3 * _gamma(m + 3) / (1 - 0.1)


# ---------------------------------------------------------------------------------------------
# 2. Agreement with a dense solve of the system each one solves


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("method", ["bicgstab", "cg"])
def test_krylov_matches_dense_solve(cornell, method, precision):
    patches, ff = cornell
    sol = diffrad.solve(patches, ff, method=method, precision=precision)
    assert sol.method == method and sol.status == "converged" and sol.channels == 3
    F = _dense_sym(patches, ff) if method == "cg" else ff.to_dense()
    assert sol.system == ("symmetrised" if method == "cg" else "stored")
    ref = _direct(F, patches)
    B = sol.radiosity
    s_max = patches.source.max()
    # The stopping rule, recomputed here: the residual of the system solved <= tol max S.
    r = _residual(F, patches, B)
    assert r <= TOL * s_max + _lu_slack(F, patches, B)
    assert abs(sol.system_residual - r / s_max) <= 2 * _lu_slack(F, patches, B) / s_max
    # Both within ||A^-1|| x their residual of the same B*.
    bound = _inverse_norm(F, patches.reflectance) * (
        r + _residual(F, patches, ref) + 2 * _lu_slack(F, patches, ref)
    )
    assert np.abs(B - ref).max() <= bound
    assert bound <= 2e-5 * ref.max()  # i.e. the tol, not a loose bound
    if method == "cg":
        # The host's sparse evaluation of the symmetrised residual agrees with the dense one;
        # against the stored F the symmetrised solution is off by F's Monte-Carlo noise.
        slack = 2 * _lu_slack(F, patches, B) / s_max
        assert abs(symmetrised_residual(patches, ff, B) - r / s_max) <= slack
        stored = _residual(ff.to_dense(), patches, B) / s_max
        assert abs(sol.residual - stored) <= slack
        assert sol.residual > 100 * TOL


def test_cg_differs_from_the_stored_system_by_monte_carlo_noise(cornell, cornell_path):
    """F~ - F = (F' - F) / 2 with F' = A^-1 F^T A, an estimate of F from the other patches'
    rays, so B~ - B ~ (B' - B) / 2, and B' - B is distributed like the difference of two
    seeds' solutions: E||B~ - B||^2 ~ E||B_1 - B_0||^2 / 4 (equal variances of F and F'; the
    light's small patches make F' noisier than F there). Asserted: at most the seed-to-seed
    difference (RMS over patches and channels), and clearly non-zero."""
    patches, ff = cornell
    ff1 = diffrad.compute_form_factors(patches, rays=1024, seed=1, show_progress=False)
    b_cg = diffrad.solve(patches, ff, method="cg", precision="float64").radiosity
    b0 = diffrad.solve(patches, ff, method="bicgstab", precision="float64").radiosity
    b1 = diffrad.solve(patches, ff1, method="bicgstab", precision="float64").radiosity
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    seeds = rms(b1 - b0)
    sym = rms(b_cg - b0)
    assert 0.1 * seeds <= sym <= seeds, (sym, seeds)


@pytest.mark.parametrize("method", ["cg", "bicgstab"])
def test_reflectance_zero_and_one(tmp_path, method):
    # rho = 0 on the floor (absorbs: the system is convergent), rho = 1 on the top and a wall.
    rhos = {"bottom": 0.0, "top": 1.0, "left": 1.0, "right": 0.5, "front": 0.9, "back": 0.7}
    patches, ff = _room(tmp_path, rhos, lit=("top", "bottom"))
    assert patches.reflectance.max() == 1.0
    q = contraction(patches, ff)
    assert q < 1  # estimated by ||M^k||^(1/k) (||M||_inf alone is ~1 on the top)
    F = _dense_sym(patches, ff) if method == "cg" else ff.to_dense()
    if method == "cg":  # SPD exactly when the largest eigenvalue of diag(rho) F~ is < 1
        keep = patches.reflectance[:, 0] > 0
        a = np.sqrt(patches.area[keep])
        sym = (a[:, None] * patches.reflectance[keep, :1] * F[np.ix_(keep, keep)]) / a[None, :]
        assert np.linalg.eigvalsh(0.5 * (sym + sym.T)).max() < 1
    sol = diffrad.solve(patches, ff, method=method)
    assert sol.status == "converged"
    ref = _direct(F, patches)
    bound = _inverse_norm(F, patches.reflectance) * (
        _residual(F, patches, sol.radiosity) + _residual(F, patches, ref)
    ) + 2 * _lu_slack(F, patches, ref)
    assert np.abs(sol.radiosity - ref).max() <= bound
    if method == "cg":  # rho = 0: eliminated, B = S exactly (never updated)
        floor = patches.reflectance[:, 0] == 0
        np.testing.assert_array_equal(sol.radiosity[floor], patches.source[floor])


def test_cg_reports_an_indefinite_symmetrised_system(tmp_path):
    # Symmetrising keeps the area-weighted mean row sum at exactly 1 in a closed box but
    # scatters the row sums, so the largest eigenvalue of F~ exceeds 1 (Rayleigh quotient of
    # the constant vector is 1): with rho = 0.9999 the symmetrised system is indefinite.
    patches, ff = _cube(tmp_path, 0.9999, rays=64)
    rho = float(patches.reflectance[0, 0])
    a = np.sqrt(patches.area)
    sym = a[:, None] * _dense_sym(patches, ff) / a[None, :]
    assert rho * np.linalg.eigvalsh(0.5 * (sym + sym.T)).max() > 1  # the premise
    sol = diffrad.solve(patches, ff, method="cg")
    assert sol.status == "indefinite" and not sol.converged
    # bicgstab on the stored F, whose rows sum to 1, has no such problem.
    assert diffrad.solve(patches, ff).status == "converged"


def test_symmetrised_operator(cornell):
    patches, ff = cornell
    op = RadiosityOperator(ff, precision="float64", area=ff.exposed_area(patches))
    # F's entries twice, then zero entries up to a multiple of PAD (no partial vector).
    assert op.system == "symmetrised" and op.nnz == 2 * ff.nnz + (-2 * ff.nnz) % PAD
    rng = np.random.default_rng(3)
    x = rng.random((patches.n, 3))
    Fx = op.to_numpy(op.F(op.vector(x)))
    expect = _dense_sym(patches, ff) @ x
    # Scatter-adds of <= 2 m float64 terms per row.
    m = 2 * int(np.diff(ff.indptr).max())
    assert np.abs(Fx - expect).max() <= _gamma(m) * np.abs(expect).max()
    # A F~ is symmetric: y . A F~ x = x . A F~ y.
    y = rng.random((patches.n, 3))
    Fy = op.to_numpy(op.F(op.vector(y)))
    a = ff.exposed_area(patches)[:, None]
    lhs, rhs = np.sum(y * a * Fx), np.sum(x * a * Fy)
    assert abs(lhs - rhs) <= 4 * _gamma(m + patches.n) * abs(lhs)
    with pytest.raises(diffrad.DiffradError, match="cg only"):
        op.solve(op.vector(x), op.vector(patches.reflectance))


def test_frames_callback_sees_krylov_iterates(cornell):
    patches, ff = cornell
    seen = []
    sol = diffrad.solve(
        patches, ff, method="bicgstab", frames=2, callback=lambda k, b: seen.append((k, b))
    )
    assert [k for k, _ in seen] == list(range(2, sol.iterations + 1, 2))
    assert all(b.shape == (patches.n, 3) for _, b in seen)


def test_stagnation_instead_of_an_unreachable_tol(cornell):
    # 1e-300 is below float64 rounding of the residual (~1e-17 here): the refinement checks
    # stop improving and the solve ends long before its limit of ~2,900 iterations. Unless
    # the float64 residual comes out exactly 0 (an exact float64 solution, which some F of
    # these rays reach, seed 0's among them): that one has converged at any tol.
    patches, ff = cornell
    stagnated = 0
    for seed in (0, 1):
        if seed != ff.seed:
            ff = diffrad.compute_form_factors(patches, rays=ff.rays, seed=seed,
                                              show_progress=False)  # fmt: skip
        q = contraction(patches, ff)
        sol = diffrad.solve(patches, ff, tol=1e-300)
        if sol.residual == 0.0:
            assert sol.status == "converged"
        else:
            assert sol.status == "stagnated" and not sol.converged
            stagnated += 1
        assert sol.iterations < iteration_limit("bicgstab", q, 1e-300) / 2
        assert sol.residual < 1e-14  # float64 level, from float32 iterations
    assert stagnated  # the stagnation path was taken


# ---------------------------------------------------------------------------------------------
# 3. The adjoint and the tangent by bicgstab


def _np(x):
    return np.asarray(x.numpy(), dtype=np.float64).T


def _A3(op, a):
    return op.Array3(*np.asarray(a, dtype=np.float64).T)


def _grad(op, w, E, rho, solver, tol=1e-12):
    E_, rho_ = _A3(op, E), _A3(op, rho)
    dr.enable_grad(E_, rho_)
    B = radiosity(E_, rho_, op, tol=tol, solver=solver)
    wd = _A3(op, w)
    dr.backward(dr.sum(wd.x * B.x + wd.y * B.y + wd.z * B.z))
    return _np(dr.grad(E_)), _np(dr.grad(rho_)), _np(dr.detach(B))


def test_adjoint_by_bicgstab_matches_the_jacobi_adjoint(cornell):
    """gE = lam solves (I - rho F)^T lam = w; each is within ||A^-T||_1 ||w - A^T lam||_1 of
    lam* (||A^-T||_1 = ||A^-1||_inf, dense), and grho = lam * (F B)."""
    patches, ff = cornell
    op = RadiosityOperator(ff, precision="float64")
    w = np.random.default_rng(7).random((patches.n, 3))
    E, rho = patches.emission, patches.reflectance
    gE_b, grho_b, B_b = _grad(op, w, E, rho, "bicgstab")
    gE_j, grho_j, B_j = _grad(op, w, E, rho, "jacobi")
    F = ff.to_dense()
    K = _inverse_norm(F, rho)

    def res_T(lam):
        return np.abs(w - lam + F.T @ (rho * lam)).sum()

    d_lam = K * (res_T(gE_b) + res_T(gE_j))
    assert np.abs(gE_b - gE_j).sum() <= d_lam
    assert d_lam <= 1e-9 * np.abs(gE_j).sum()
    d_B = K * (_residual(F, patches, B_b) + _residual(F, patches, B_j))
    bound = d_lam * np.abs(F @ B_j).max() + np.abs(gE_b).sum() * d_B
    assert np.abs(grho_b - grho_j).sum() <= bound
    # The transposed solve itself, batched: two right-hand sides, each to its own tol.
    g = np.stack([w, w[::-1]])
    x, stats = op.solve(
        op.Array3(*g.reshape(-1, 3).T), _A3(op, rho), transpose=True, tol=1e-10, batch=2,
        method="bicgstab",
    )  # fmt: skip
    assert stats.method == "bicgstab" and stats.converged and stats.transpose
    x = _np(x).reshape(2, patches.n, 3)
    for k in range(2):
        r = np.abs(g[k] - x[k] + F.T @ (rho * x[k])).max() / np.abs(g[k]).max()
        assert r <= 1e-10 + _gamma(patches.n + 3) * np.abs(x[k]).max() / np.abs(g[k]).max()


def test_tangent_by_bicgstab_matches_central_difference(cornell):
    """Forward mode along dE: B is linear in E, so the central difference has no truncation
    error; each solve is within ||A^-1|| ||r|| of exact."""
    patches, ff = cornell
    op = RadiosityOperator(ff, precision="float64")
    E, rho = patches.emission, patches.reflectance
    dE = np.random.default_rng(5).uniform(-1, 1, E.shape) * E.max()
    E_, rho_ = _A3(op, E), _A3(op, rho)
    dr.enable_grad(E_)
    B = radiosity(E_, rho_, op, tol=1e-12, solver="bicgstab")
    dr.set_grad(E_, _A3(op, dE))
    tangent = _np(dr.forward_to(B))
    eps = 1e-3
    F = ff.to_dense()
    sols = []
    for sign in (1, -1):
        b, stats = op.solve(_A3(op, E + sign * eps * dE), rho_, tol=1e-12, method="bicgstab")
        assert stats.converged
        sols.append(_np(b))
    fd = (sols[0] - sols[1]) / (2 * eps)
    K = _inverse_norm(F, rho)

    def res(src, b):
        return np.abs(src - b + rho * (F @ b)).max()

    err = K * (
        res(dE, tangent) + (res(E + eps * dE, sols[0]) + res(E - eps * dE, sols[1])) / (2 * eps)
    )
    assert np.abs(fd - tangent).max() <= err
    assert err <= 1e-6 * np.abs(tangent).max()


def test_jax_bridge_by_bicgstab(cornell):
    import jax
    import jax.numpy as jnp

    from diffrad._inverse._jax import JaxRadiosity, setup

    setup()  # float64 in JAX before any array is made
    patches, ff = cornell
    w = jnp.asarray(np.random.default_rng(2).random((patches.n, 3)))
    E, rho = jnp.asarray(patches.emission), jnp.asarray(patches.reflectance)
    grads = {}
    for solver in ("jacobi", "bicgstab"):
        model = JaxRadiosity(ff, tol=1e-12, solver=solver)
        grads[solver] = np.asarray(jax.grad(lambda e: jnp.sum(w * model(e, rho)))(E))  # noqa: B023
        assert {s.method for s in model.solves} == {solver}
        assert any(s.transpose for s in model.solves)  # the adjoint went through it
    F = ff.to_dense()
    rh = patches.reflectance
    K = _inverse_norm(F, rh)
    wn = np.asarray(w)
    res = {k: np.abs(wn - g + F.T @ (rh * g)).sum() for k, g in grads.items()}
    assert np.abs(grads["bicgstab"] - grads["jacobi"]).sum() <= K * sum(res.values())
    # Each solved the transposed system to its tol (1e-12 of max|w| per channel: the l1 norm
    # of the residual is at most 3 n times that).
    for g, r in res.items():
        assert r <= 3 * patches.n * 1e-12 * np.abs(wn).max() * (1 + 1e-3), g
    with pytest.raises(diffrad.DiffradError, match="solver"):
        JaxRadiosity(ff, solver="gmres")


# ---------------------------------------------------------------------------------------------
# 4. The command line: exit codes


def _solve_cli(capsys, tmp_path, scene, *extra):
    code = main(["solve", scene, "--out", str(tmp_path / "out"), "--max-edge", "1",
                 "--rays", "256", "--no-render", "--quiet", "--cache", str(tmp_path / "c"),
                 "--overwrite", *extra])  # fmt: skip
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_unconverged_default_exits_3(tmp_path, capsys, monkeypatch, cornell_path):
    # A derived limit of one iteration: the Cornell box needs six.
    monkeypatch.setitem(solve_module.LIMIT_CAP, "bicgstab", 1)
    code, _, err = _solve_cli(capsys, tmp_path, cornell_path)
    assert code == 3
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("diffrad: auto: bicgstab stopped at the iteration limit")
    assert "relative residual" in lines[0] and "> --tol 1e-06" in lines[0]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["solver"]["status"] == "max_iter" and report["solver"]["iterations"] == 1
    assert f"{report['solver']['residual']:.3g}" in lines[0]


def test_cli_explicit_max_iter_warns_and_exits_0(tmp_path, capsys, cornell_path):
    code, out, err = _solve_cli(capsys, tmp_path, cornell_path, "--max-iter", "1")
    assert code == 0
    assert "warning: auto: bicgstab stopped at --max-iter 1 after 1 iterations" in err
    assert "> --tol 1e-06" in err
    code, out, err = _solve_cli(capsys, tmp_path, cornell_path)  # the default converges
    assert code == 0 and "residual" in out and "warning" not in err


def test_cli_jacobi_whose_residual_misses_tol_exits_3(tmp_path, capsys):
    # Jacobi's update meets --tol 1e-10 (see the test above) but its residual does not.
    patches, ff = _cube(tmp_path, 0.1, rays=64)
    scene = str(tmp_path / "cube_0.1.xml")
    code, _, err = _solve_cli(capsys, tmp_path, scene, "--solver", "jacobi", "--tol", "1e-10",
                              "--rays", "64")  # fmt: skip
    assert code == 3
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "its update met --tol" in lines[0] and "> --tol 1e-10" in lines[0]
    code, _, err = _solve_cli(capsys, tmp_path, scene, "--tol", "1e-10", "--rays", "64")
    assert code == 0, err  # auto: jacobi + bicgstab


def test_cli_solver_choices(tmp_path, capsys, cornell_path):
    code, out, err = _solve_cli(capsys, tmp_path, cornell_path, "--solver", "cg", "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["solver"]["method"] == "cg" and report["solver"]["status"] == "converged"
    code, _, err = _solve_cli(capsys, tmp_path, cornell_path, "--solver", "gmres")
    assert code == 2 and "invalid choice" in err


# ---------------------------------------------------------------------------------------------
# 5. The JAX compilation cache


def test_jax_cache_dir_follows_xdg_and_can_be_switched_off(monkeypatch, tmp_path):
    from diffrad._inverse._jax import jax_cache_dir

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("DIFFRAD_JAX_CACHE", raising=False)
    assert jax_cache_dir() == os.path.join(str(tmp_path), "diffrad", "jax")
    monkeypatch.setenv("DIFFRAD_JAX_CACHE", "0")
    assert jax_cache_dir() is None


_JAX_CHILD = """
import jax, jax.numpy as jnp
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
from diffrad._inverse._jax import setup
setup()
jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 2.0))(jnp.arange(7.0)).block_until_ready()
print(len(hits))
"""


def test_second_process_hits_the_jax_cache(tmp_path):
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    env.pop("DIFFRAD_JAX_CACHE", None)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)

    def child():
        out = subprocess.run([sys.executable, "-c", _JAX_CHILD], env=env, capture_output=True,
                             text=True, check=True)  # fmt: skip
        return int(out.stdout.split()[-1])

    assert child() == 0  # cold: compiled and written
    cache = tmp_path / "diffrad" / "jax"
    assert any(cache.iterdir())
    assert child() >= 1  # warm: read back instead of compiled
