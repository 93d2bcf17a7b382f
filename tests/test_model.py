"""The forward model's Jacobian products (``_model.ForwardModel``): the JVP (one tangent
solve) against central differences of the images, and against the VJP (the objective's
adjoint gradient) through <r, J v> = <J^T r, v>, in the plain and the gathered view.

Scene: the Cornell box at a 32 x 32 film and 4 spp, 840 patches, 128 form-factor rays, as
``test_maps`` (the derivatives are checked against the model itself)."""

from __future__ import annotations

import howell
import numpy as np
import pytest

import diffrad
from diffrad._inverse._fit import fit_problem
from diffrad._inverse._model import ForwardModel
from diffrad._inverse._unknowns import make_block

TOL = 1e-13  # the solves' relative residual


@pytest.fixture(scope="module")
def small(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("model") / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=4))
    return str(path)


def _model(problem):
    p = problem.patches
    blocks = (
        make_block(p, "emission", ["light"], per_patch=True),
        make_block(p, "reflectance", ["red-wall"], per_patch=True),
        make_block(p, "reflectance", ["small-box"], per_patch=False),
    )
    # Targets: the scene's own images, darkened, so the residual is not 0.
    targets = [0.7 * c.image(diffrad.solve(p, problem.form_factors).radiosity)
               for c in problem.cameras]  # fmt: skip
    masks = [np.ones(c.shape) for c in problem.cameras]
    model = ForwardModel(problem, blocks, ("none",) * 3, targets, masks, np.ones(1, bool),
                         float(p.emission.max()), TOL, np.random.default_rng(0))  # fmt: skip
    values = [b.mean(p.emission if b.quantity == "emission" else p.reflectance, p) * 0.8
              for b in blocks]  # fmt: skip
    return model, model.join(values, np.array([1.3]))


@pytest.mark.parametrize("final_gather", [0, 4])
def test_jvp_is_the_transpose_of_the_vjp(small, final_gather):
    """sum_k <r_k, (J v)_k> / norm = grad f . v for the data term f = 1/2 sum ||r||^2 / norm
    (prior weight 0, all pixels): both exact up to the solves' 1e-13 residual, amplified by
    the conditioning (||A^-1|| < 1 / (1 - rho_max) ~ 10) and the sums' rounding: 1e-9."""
    problem = fit_problem(diffrad.load_scene(small), max_edge=0.5, rays=128,
                          final_gather=final_gather, emitters=["light"])  # fmt: skip
    model, z = _model(problem)
    _, g = model.objective(z, 0.0, "all")
    values, s = model.split(z)
    images = model.images(*model.solution(values), s)
    residuals = [img - t for img, (_, t, _) in zip(images, model.data, strict=True)]
    rng = np.random.default_rng(1)
    for _ in range(2):
        v = rng.normal(size=z.shape)
        jv = model.jvp(z, v)
        lhs = sum(float(np.sum(r * d)) for r, d in zip(residuals, jv, strict=True)) / model.norm
        assert abs(lhs - g @ v) <= 1e-9 * max(abs(lhs), abs(g @ v)), (lhs, g @ v)


def test_jvp_matches_central_differences(small):
    """(image(z + h v) - image(z - h v)) / 2 h: error O(h^2) (the images are bilinear in E and
    rho through the solve: ~1e-10 relative at h = 1e-5) plus the solves' 1e-13 residual over
    h (1e-8): 1e-6 of the largest entry leaves a margin of 100."""
    problem = fit_problem(diffrad.load_scene(small), max_edge=0.5, rays=128)
    model, z = _model(problem)
    v = np.random.default_rng(2).normal(size=z.shape)
    h = 1e-5

    def images(x):
        values, s = model.split(x)
        return model.images(*model.solution(values), s)

    fd = [(a - b) / (2 * h) for a, b in zip(images(z + h * v), images(z - h * v), strict=True)]
    for d, j in zip(fd, model.jvp(z, v), strict=True):
        np.testing.assert_allclose(j, d, rtol=0, atol=1e-6 * np.abs(d).max())
