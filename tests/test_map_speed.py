"""What makes large map fits cheaper without changing them (issue 29): the data Hessian's
probe estimate of a linear model is made once per fit and is a fresh one's to rounding."""

from __future__ import annotations

import howell
import numpy as np
import pytest

import diffrad
from diffrad._inverse import _model
from diffrad._inverse._fit import fit_problem
from diffrad._inverse._model import ForwardModel
from diffrad._inverse._unknowns import make_block


@pytest.fixture(scope="module")
def problem(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("speed") / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=4))
    return fit_problem(diffrad.load_scene(str(path)), max_edge=0.5, rays=128)


def _model_of(problem, blocks, exposure_free=False):
    p = problem.patches
    cam = problem.cameras[0]
    target = cam.image(np.full((p.n, 3), 0.5))
    return ForwardModel(problem, blocks, ("none",) * len(blocks), [target],
                        [np.ones(cam.shape)], np.full(1, exposure_free), 1.0, 1e-12,
                        np.random.default_rng(0))  # fmt: skip


def _z(model, scale):
    p = model.patches
    values = [b.mean(p.emission if b.quantity == "emission" else p.reflectance, p) * scale
              for b in model.blocks]  # fmt: skip
    return model.join(values, np.ones(1))


def test_a_linear_models_curvature_is_made_once(problem, monkeypatch):
    monkeypatch.setattr(_model, "EXPLICIT_MAX", 0)  # matrix-free: the probes' estimate
    p = problem.patches
    blocks = (make_block(p, "emission", ["light", "back"], per_patch=True),)
    model = _model_of(problem, blocks)
    assert model.explicit is None
    first = model.curvature(_z(model, 0.8))
    solves = model.solves
    again = model.curvature(_z(model, 1.7))  # another z: the same J, no solve
    assert model.solves == solves
    fresh = _model_of(problem, blocks).curvature(_z(model, 1.7))
    # The same probes through the same solve from no start. A fresh estimate differs from
    # it by rounding only (Dr.Jit's parallel scatter-adds sum in no fixed order: measured
    # 2e-16 relative), which could at worst move BiCGSTAB's last iteration: within its
    # tolerance 1e-12. 1e-10 is far above both, and far below the estimate's own probe
    # error (sqrt(2 / 32) = 25%) that a wrong z's J would show.
    np.testing.assert_array_equal(again, first)
    np.testing.assert_allclose(again, fresh, rtol=1e-10, atol=0)
    assert np.all(first[: 3 * blocks[0].groups] >= 0) and np.any(first > 0)


@pytest.mark.parametrize("case", ["reflectance", "exposure"])
def test_curvature_is_made_again_where_j_depends_on_z(problem, monkeypatch, case):
    """A fitted reflectance or a free exposure makes J depend on z: no reuse."""
    monkeypatch.setattr(_model, "EXPLICIT_MAX", 0)
    p = problem.patches
    blocks = (make_block(p, "emission", ["light"], per_patch=True),)
    if case == "reflectance":
        blocks += (make_block(p, "reflectance", ["back"], per_patch=True),)
    model = _model_of(problem, blocks, exposure_free=case == "exposure")
    a = model.curvature(_z(model, 0.8))
    solves = model.solves
    b = model.curvature(_z(model, 1.7))
    assert model.solves > solves
    assert not np.array_equal(a, b)  # (it does change with z here)
