"""A scene without form factors: one flat emitting and reflecting plate seen by a camera.

No patch sees another, so F has no entries at all. Its solves must still run (B = E + rho H
exactly) and a fit on it must work: a per-shape emission and a per-patch emission map from
the model's own image (no noise, no model error)."""

from __future__ import annotations

import numpy as np
import pytest

import diffrad
from diffrad._inverse._fit import fit, fit_problem, model_images
from diffrad._inverse._model import Solves

PLATE = """<scene version="3.0.0">
  <sensor type="perspective">
    <float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="0, 0, 3" target="0, 0, 0" up="0, 1, 0"/></transform>
    <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
    <film type="hdrfilm"><integer name="width" value="24"/><integer name="height" value="24"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="rectangle" id="plate">
    <bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.4, 0.3"/></bsdf>
    <emitter type="area"><rgb name="radiance" value="2, 1, 0.5"/></emitter>
  </shape>
</scene>
"""


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    path = tmp_path_factory.mktemp("plate") / "plate.xml"
    path.write_text(PLATE)
    return fit_problem(diffrad.load_scene(str(path)), max_edge=1.0, rays=64)


def test_a_plate_has_no_form_factors_and_solves_exactly(problem):
    assert problem.form_factors.nnz == 0
    n = problem.patches.n
    rng = np.random.default_rng(1)
    rhs, rho = rng.uniform(0.1, 1.0, (2, n, 3)), rng.uniform(0.0, 0.9, (n, 3))
    solve = Solves(problem.form_factors, tol=1e-10)
    # F = 0: (I - diag(rho) F) = I, so both solves return the right-hand side exactly (the
    # products add zeros), batched or not.
    for transpose in (False, True):
        np.testing.assert_array_equal(solve(rhs, rho, transpose=transpose), rhs)
        np.testing.assert_array_equal(solve(rhs[0], rho, transpose=transpose), rhs[0])


def test_a_plate_emission_and_its_map_are_fitted(problem):
    truth = fit(problem, model_images(problem, _result_of(problem))[1], fit_emission=["plate"],
                initial_emission={"plate": [1.0, 1.0, 1.0]})  # fmt: skip
    # The image is linear in E and exact in float64: variable projection's least squares
    # gives the scene's own E = pi L to the solves' 1e-10 and rounding.
    np.testing.assert_allclose(truth.emission("plate"), np.pi * np.array([2.0, 1.0, 0.5]),
                               rtol=1e-8)  # fmt: skip
    # A per-patch map with a different E on every front patch, fitted from a uniform start.
    patches = problem.patches
    front = np.flatnonzero(patches.patch_side > 0)
    E = np.zeros((patches.n, 3))
    E[front] = np.random.default_rng(2).uniform(0.5, 4.0, (len(front), 3))
    target = _image(problem, E)
    res = fit(problem, [target], emission_maps=["plate"], prior="none",
              initial_emission={"plate": [2.0, 2.0, 2.0]})  # fmt: skip
    # Every patch is seen by many pixels: the map is determined and L-BFGS-B reaches the
    # images to its plateau rule; 1e-6 of the image is far above float64 rounding and far
    # below a wrong map's error (the uniform start: ~0.2).
    assert res.relative_error < 1e-6
    uniform = np.zeros((patches.n, 3))
    uniform[front] = 2.0
    start = _image(problem, uniform)
    assert np.sum((start - target) ** 2) / np.sum(target**2) > 1e-2
    assert res.shape_totals(patches)[0]["unknowns"] == 3 * len(front)


def _result_of(problem):
    """A FitResult-like source of model_images: the scene's own values."""

    class Same:
        exposure = np.ones(len(problem.cameras))

        def apply(self, patches):
            return patches

        def sky(self, patches):
            return None

    return Same()


def _image(problem, E):
    from dataclasses import replace

    from diffrad._inverse._problem import patch_images

    patches = replace(problem.patches, emission=E)
    return patch_images(problem, patches, solve_tol=1e-12, method="bicgstab")[1][0]
