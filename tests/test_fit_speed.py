"""The default fit (variable projection, no JAX) and the faster camera weights.

Scene: the Cornell box at a 32 x 32 film and 8 spp, 840 patches (max_edge 0.5), 256
form-factor rays: these tests check the solver against its own model, not the model's
accuracy.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import howell
import numpy as np
import pytest
import scipy.optimize

import diffrad
from diffrad._core._imageio import write_exr
from diffrad._inverse._fit import fit, fit_problem, patch_images
from diffrad._render._camera import camera_weights

ROOT = Path(__file__).resolve().parent.parent
FIT = dict(fit_emission=["light"], fit_reflectance=["red-wall"])
# A start far from the truth, E = (57.8, 43.9, 21.2) W/m^2 and rho = (0.570, 0.043, 0.044).
START = dict(
    initial_emission={"light": [8 * np.pi] * 3},
    initial_reflectance={"red-wall": [0.3] * 3},
)


@pytest.fixture(scope="module")
def small(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("fit_speed") / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=8))
    return str(path)


@pytest.fixture(scope="module")
def problem(small):
    return fit_problem(diffrad.load_scene(small), max_edge=0.5, rays=256)


@pytest.fixture(scope="module")
def truth(problem):
    return howell.light_and_red_wall(problem.patches)


def _target(problem):
    return patch_images(problem, problem.patches, solve_tol=1e-13, method="bicgstab")[1][0]


def test_exact_recovery_in_few_solves(problem, truth):
    """A target in the model's range, from the wrong start: the solves' precision (1e-10
    relative, amplified by the conditioning) leaves ~1e-9; Gauss-Newton on a zero residual
    converges quadratically, so a handful of iterations, two batched solves each."""
    res = fit(problem, [_target(problem)], **FIT, **START)
    assert res.solver == "variable-projection" and res.converged, res.status
    E, rho = truth
    np.testing.assert_allclose(res.emission("light"), E, rtol=1e-7)
    np.testing.assert_allclose(res.reflectance("red-wall"), rho, rtol=1e-7)
    assert res.iterations <= 8 and res.solves <= 2 * res.iterations + 1
    assert res.history[-1].loss_accepted <= res.history[0].loss
    assert max(max(p.uncertainty) for p in res.parameters) < 1e-6  # s^2 ~ residual^2 ~ 0


def test_emission_only_is_one_solve(problem, truth):
    """For fixed reflectances the image is linear in E: one solve and least squares, exact
    up to the solve (1e-10), from any start."""
    res = fit(problem, [_target(problem)], fit_emission=["light"],
              initial_emission={"light": [1.0, 100.0, 0.5]})  # fmt: skip
    assert res.converged and res.solves == 1
    np.testing.assert_allclose(res.emission("light"), truth[0], rtol=1e-8)


def test_emission_of_a_dark_shape_is_exactly_zero(problem, truth):
    """Non-negative least squares: the back wall emits nothing in the target, so its
    emission lies on the bound E = 0 (exp(u) of the optimistix solvers cannot reach it);
    the light is recovered as before."""
    res = fit(problem, [_target(problem)], fit_emission=["light", "back"],
              fit_reflectance=["red-wall"], **START)  # fmt: skip
    assert res.converged
    # The zero residual fixes E_back to the solves' precision relative to the light's.
    assert np.all(np.abs(res.emission("back")) <= 1e-8 * truth[0].max())
    np.testing.assert_allclose(res.emission("light"), truth[0], rtol=1e-7)
    np.testing.assert_allclose(res.reflectance("red-wall"), truth[1], rtol=1e-7)


def test_a_reflectance_on_its_bound_stays_there(problem, truth):
    """A red wall with no green reflectance at all: Gauss-Newton pushes green below 0 and
    the bound holds it at 0 (the active set: no step halvings spent against the bound, so
    two solves per iteration), up to the solves' precision (1e-10 of rho ~ 0.5: 1e-9
    absolute is ample); red and blue are recovered as from any zero-residual target."""
    patches = problem.patches
    red = patches.shape == patches.shape_ids.index("red-wall")
    rho = patches.reflectance.copy()
    rho[red, 1] = 0.0
    dark = dataclasses.replace(patches, reflectance=rho)
    target = patch_images(problem, dark, solve_tol=1e-13, method="bicgstab")[1][0]
    res = fit(problem, [target], **FIT, **START)
    assert res.converged
    fitted = res.reflectance("red-wall")
    assert 0.0 <= fitted[1] <= 1e-9
    assert res.solves <= 2 * res.iterations + 1
    np.testing.assert_allclose(fitted[[0, 2]], truth[1][[0, 2]], rtol=1e-7)
    np.testing.assert_allclose(res.emission("light"), truth[0], rtol=1e-7)


def test_noisy_target_matches_an_independent_least_squares(problem):
    """With a residual (1% Gaussian noise on the target) the fit is the minimiser of the
    weighted squared error, compared with scipy's least_squares (finite differences, its
    own stopping rules, no variable projection) on the same forward model. The variable
    projection stops when its step is <= 1e-3 sigma; the reference's finite-difference
    Jacobian (relative error ~1e-6) moves its stopping point by ~1e-6 sqrt(dof) sigma =
    6e-5 sigma; 0.01 sigma (sigma: the fit's own Gauss-Newton standard errors) bounds both."""
    clean = _target(problem)
    rng = np.random.default_rng(3)
    target = clean * (1 + 0.01 * rng.standard_normal(clean.shape))
    res = fit(problem, [target], **FIT, **START)
    assert res.converged
    theta = np.concatenate([res.emission("light"), res.reflectance("red-wall")])
    sigma = np.concatenate([p.uncertainty for p in res.parameters])

    patches = problem.patches
    light = (patches.shape == patches.shape_ids.index("light")) & (patches.patch_side > 0)
    red = patches.shape == patches.shape_ids.index("red-wall")

    def residual(x):
        E, rho = patches.emission.copy(), patches.reflectance.copy()
        E[light], rho[red] = x[:3], x[3:]
        p = dataclasses.replace(patches, emission=E, reflectance=rho)
        img = patch_images(problem, p, solve_tol=1e-13, method="bicgstab")[1][0]
        return (img - target).ravel()

    ref = scipy.optimize.least_squares(residual, theta * 1.02, x_scale=theta, xtol=1e-14,
                                       ftol=1e-15, gtol=1e-15, diff_step=1e-6)  # fmt: skip
    assert np.all(np.abs(theta - ref.x) <= 0.01 * sigma), (theta - ref.x) / sigma


def test_camera_weights_rows_are_normalised_and_reproducible(problem, small):
    """The grouped construction (samples sorted by origin and triangle, summed per group,
    merged per (pixel, slot)): a rebuild gives the same P (images of random radiosities
    equal to float64 rounding of sums of ~8 x 25 terms, 1e-12 relative), and the weights
    of a pixel whose every sample shows a patch sum to 1/pi (the film divides by the filter
    weight), up to the float32 barycentrics' rounding (3 x 2^-24 per sample: 1e-6 is
    ample). The box is open towards the camera, so pixels near the border see the sky
    partly (through the Gaussian's tails too): the centre is checked, and nowhere more
    than 1. Its agreement with ``diffrad.render`` itself is
    tests/test_fit.py::test_camera_weights_reproduce_render."""
    scene = diffrad.load_scene(small)
    cam = problem.cameras[0]
    again = camera_weights(problem.patches, scene.mi_scene, spp=cam.spp, seed=cam.seed)
    assert again.nnz == cam.nnz
    rng = np.random.default_rng(0)
    for _ in range(3):
        B = rng.random((problem.patches.n, 3))
        np.testing.assert_allclose(again.image(B), cam.image(B), rtol=1e-12, atol=1e-15)
    row = again.image(np.ones((problem.patches.n, 3)))[..., 0] * np.pi
    centre = row[8:24, 8:24]  # well inside the box's opening, filter footprint included
    assert np.all(np.abs(centre - 1) <= 1e-6) and np.all(row <= 1 + 1e-6)


def test_the_default_cli_fit_imports_no_jax(tmp_path, small, problem):
    """``diffrad fit`` at its default solver never imports JAX (its import and first
    compilation cost more than the whole fit)."""
    target = tmp_path / "target.exr"
    write_exr(str(target), _target(problem).astype(np.float32))
    code = (
        "import sys\n"
        "from diffrad._cli import main\n"
        f"code = main(['fit', {small!r}, '--target', {str(target)!r}, '--fit', "
        "'emission:light', '--fit', 'reflectance:red-wall', '--max-edge', '0.5', "
        f"'--rays', '256', '--out', {str(tmp_path / 'out')!r}, '--quiet', '--no-cache'])\n"
        "assert code == 0\n"
        "bad = [m for m in ('jax', 'optimistix', 'equinox') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-P", "-c", code], env=env, capture_output=True,
                          text=True)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
