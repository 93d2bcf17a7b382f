"""Hierarchical radiosity (``--form-factors hierarchical``): the operator K = Push L Pull on the
device against its host twin and its transpose, the links' partition of patch pairs,
Howell's parallel plates and the furnace against independent seeds, derivatives through the
adjoint against a dense solve, and the command line."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import drjit as dr
import howell
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._hierarchy import LinkedFormFactors, _hierarchy
from diffrad._inverse._fit import fit_problem
from diffrad._inverse._mapfit import fit_maps
from diffrad._inverse._model import radiosity
from diffrad._solvers._hierarchical import HierarchicalOperator, operator_for

U64 = 2.0**-53


@pytest.fixture(scope="module")
def coarse(cornell_path):
    """The Cornell box at 840 patches with its hierarchical links."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, method="hierarchical", show_progress=False)
    return patches, ff


def _dense(ff: LinkedFormFactors) -> np.ndarray:
    """K as a dense matrix, column by column through the host product."""
    return ff.dot(np.eye(ff.n))


def test_device_product_matches_host_and_its_transpose(coarse):
    patches, ff = coarse
    assert isinstance(ff, LinkedFormFactors) and ff.info["cluster_links"] > 0
    op = HierarchicalOperator(ff, precision="float64")
    rng = np.random.default_rng(1)
    x, y = rng.random((ff.n, 3)), rng.random((ff.n, 3))
    kx = op.to_numpy(op.F(op.vector(x)))
    kty = op.to_numpy(op.F(op.vector(y), transpose=True))
    K = _dense(ff)
    # float64 sums over at most (links + levels) terms of magnitude <= max|K| max|x|.
    bound = 4 * (ff.nnz + len(ff.sizes)) * U64 * np.abs(K).sum(axis=1).max()
    assert np.abs(kx - K @ x).max() <= bound
    assert (
        np.abs(kty - K.T @ y).max() <= 4 * (ff.nnz + len(ff.sizes)) * U64 * np.abs(K).sum(0).max()
    )
    # Two stacked vectors give what each gives alone.
    both = op.to_numpy(op.F(op.Value(*np.concatenate([x, y]).T), batch=2))
    assert np.abs(both[: ff.n] - kx).max() <= bound
    assert np.abs(both[ff.n :] - K @ y).max() <= bound


def test_links_cover_each_patch_pair_at_most_once(coarse):
    """HSA91's links partition the interactions: a patch pair lies under at most one link
    (under none where the pair exchanges no light and was dropped)."""
    patches, ff = coarse
    order, _, _, nodes = _hierarchy(patches)
    first, count = nodes.first, nodes.count
    cover = np.zeros((ff.n + 1, ff.n + 1), dtype=np.int32)
    a, b = first[ff.recv], first[ff.recv] + count[ff.recv]
    c, d = first[ff.send], first[ff.send] + count[ff.send]
    # 2-D difference array: +1 on each link's block of (sorted receiver, sorted sender).
    np.add.at(cover, (a, c), 1)
    np.add.at(cover, (a, d), -1)
    np.add.at(cover, (b, c), -1)
    np.add.at(cover, (b, d), 1)
    cover = cover.cumsum(0).cumsum(1)[: ff.n, : ff.n]
    assert cover.max() == 1
    # The diagonal (a patch with itself) is never a link.
    assert np.all(np.diag(cover) == 0)


def _plates(tmp_path, c: float):
    path = tmp_path / "plates.xml"
    path.write_text(howell.scene_xml(howell.parallel_rectangles_xml(1.0, 1.0, c)))
    return diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.2)


@pytest.mark.parametrize("c", [0.5, 2.0])
def test_parallel_plates_match_howell_within_seed_spread(tmp_path, c):
    """F_12 of two parallel unit squares (Howell C-11) from 8 seeds: their mean within 4
    standard errors (seed spread / sqrt 8) of the closed form, and that error below 2%."""
    patches = _plates(tmp_path, c)
    exact = howell.parallel_rectangles(1.0, 1.0, c)
    values = []
    for seed in range(8):
        ff = diffrad.compute_form_factors(
            patches, method="hierarchical", seed=seed, show_progress=False
        )
        values.append(ff.grouped(patches)[0, 1])
    values = np.array(values)
    se = values.std(ddof=1) / math.sqrt(len(values))
    assert abs(values.mean() - exact) <= 4 * se + 1e-12
    assert se < 0.005 * exact  # the estimator is not so noisy that the test cannot fail


def test_furnace_within_seed_spread(tmp_path):
    """A closed box of rho = 0.5, E = pi: B = E / (1 - rho) = 2 pi exactly. Over 4 seeds the
    area mean of B is within 4 standard errors of it (and, per seed, every patch within 5%)."""
    path = tmp_path / "box.xml"
    path.write_text(howell.box_xml(0.5, emitting=tuple(howell.BOX_FACES), radiance=1.0))
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.4)
    exact = math.pi / (1 - 0.5)
    means = []
    for seed in range(4):
        ff = diffrad.compute_form_factors(
            patches, method="hierarchical", seed=seed, show_progress=False
        )
        sol = diffrad.solve(patches, ff, tol=1e-8, precision="float64")
        assert sol.status == "converged"
        B = sol.radiosity
        means.append(float((patches.area[:, None] * B).sum() / patches.area.sum() / 3))
        # Per patch: B_i = E + rho (K B)_i with row sums K1 = 1 +- their Monte-Carlo error.
        assert np.abs(B / exact - 1).max() < 0.05
    means = np.array(means)
    se = means.std(ddof=1) / math.sqrt(len(means))
    assert abs(means.mean() - exact) <= 4 * se + 1e-9 * exact


def test_adjoint_gradient_matches_dense_derivative(coarse):
    """d/drho and d/dE of L = w . B through RadiositySolve (tangent and adjoint solves on K)
    against the dense derivative: dL/dE = X^T w, dL/drho = (X^T w) * (K B), X = (I - rho K)^-1."""
    patches, ff = coarse
    op = HierarchicalOperator(ff, precision="float64")
    rng = np.random.default_rng(3)
    w = rng.random((ff.n, 3))
    E, rho = patches.source, patches.reflectance
    Ev, rv = op.vector(E), op.vector(rho)
    dr.enable_grad(Ev, rv)
    B = radiosity(Ev, rv, op, tol=1e-13, solver="bicgstab")
    loss = dr.sum(dr.sum(B * op.vector(w), axis=None))
    dr.backward(loss)
    gE, grho = op.to_numpy(dr.grad(Ev)), op.to_numpy(dr.grad(rv))
    K = _dense(ff)
    for c in range(3):
        A = np.eye(ff.n) - rho[:, c, None] * K
        Bc = np.linalg.solve(A, E[:, c])
        lam = np.linalg.solve(A.T, w[:, c])
        # Solves to 1e-13 relative residual, amplified by ||A^-1|| (here ~1 / (1 - 0.8)).
        kappa = np.abs(np.linalg.inv(A)).sum(axis=1).max()
        scale = np.abs(lam).max()
        assert np.abs(gE[:, c] - lam).max() <= 1e-11 * kappa * scale
        assert (
            np.abs(grho[:, c] - lam * (K @ Bc)).max()
            <= 1e-11 * kappa**2 * scale * np.abs(K @ Bc).max()
        )


def _cli(*args):
    """The installed command line, as a user runs it (a whole process)."""
    exe = str(Path(sys.executable).with_name("diffrad"))
    return subprocess.run([exe, *args], capture_output=True, text=True, check=False)


def test_cli_solves_caches_and_refuses_matrix_solvers(tmp_path, cornell_path):
    cache = str(tmp_path / "cache")
    common = ["--form-factors", "hierarchical", "--max-edge", "0.5", "--quiet", "--no-render"]
    first = _cli("solve", cornell_path, "--out", str(tmp_path / "a"), "--cache", cache, *common)
    assert first.returncode == 0, first.stderr
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    ff = report["form_factors"]
    assert ff["method"] == "hierarchical" and ff["links"] > 0 and not ff["cached"]
    assert report["solver"]["status"] == "converged"
    again = _cli("solve", cornell_path, "--out", str(tmp_path / "b"), "--cache", cache, *common)
    assert again.returncode == 0, again.stderr
    cached = json.loads((tmp_path / "b" / "report.json").read_text())
    assert cached["form_factors"]["cached"]
    a = np.load(tmp_path / "a" / "solution.npz")["radiosity"]
    b = np.load(tmp_path / "b" / "solution.npz")["radiosity"]
    # The same links: the solves differ only by float32 scatter-add order (the solve's tol is
    # 1e-6 of max B; its rounding is far below).
    assert np.abs(a - b).max() <= 1e-6 * np.abs(a).max()
    bad = _cli("solve", cornell_path, "--out", str(tmp_path / "c"), "--solver", "gauss-seidel",
               *common)  # fmt: skip
    assert bad.returncode == 2
    # One error line (besides the warning that the boxes, solids, are not left out).
    lines = [x for x in bad.stderr.strip().splitlines() if "inside solids" not in x]
    assert len(lines) == 1 and "--solver gauss-seidel" in lines[0] and "hierarchical" in lines[0]


def test_fit_over_links_recovers_a_reflectance(tmp_path, cornell_path):
    """``fit`` over hierarchical links (the matrix-free engine, adjoint solves on K^T): the
    back wall's reflectance from an image made by the same links, from the scene's value."""
    path = tmp_path / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=64))
    scene = diffrad.load_scene(str(path))
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, method="hierarchical", show_progress=False)
    problem = fit_problem(scene, patches=patches, form_factors=ff)
    rho = patches.reflectance.copy()
    rho[patches.shape == patches.shape_ids.index("back")] = [0.3, 0.45, 0.6]
    op = operator_for(ff)
    B, _ = op.solve(op.vector(patches.source), op.vector(rho), tol=1e-13, method="bicgstab")
    targets = [c.image(op.to_numpy(B)) for c in problem.cameras]
    result = fit_maps(problem, targets, reflectance=["back"])
    # A zero-residual target and 3 unknowns over ~1000 pixels: recovered up to the optimiser's
    # stopping rule (as for F in test_maps).
    np.testing.assert_allclose(result.values[0][0], [0.3, 0.45, 0.6], atol=1e-4)


def test_reflectance_one_is_warned_not_searched(coarse):
    """Links between clusters give no patch graph for the closed-enclosure search: with a
    reflectance-1 patch the check warns, naming the shape, and leaves the patches as they are."""
    import dataclasses

    from diffrad._solvers._convergence import check_convergent

    patches, ff = coarse
    rho = patches.reflectance.copy()
    back = patches.shape == patches.shape_ids.index("back")
    rho[back] = 1.0
    one = dataclasses.replace(patches, reflectance=rho)
    with pytest.warns(UserWarning, match="'back'.*hierarchical"):
        assert check_convergent(one, ff) is one
