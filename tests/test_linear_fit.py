"""Map fits whose images are linear in non-negative unknowns (issue 29): the map-fit engine
(L-BFGS-B on the quadratic objective) reaches the optimum that scipy's NNLS finds on the
explicit Jacobian, with no prior and with the sparse prior's linear term, and a prior-weight
path whose solves stop at PATH_SOLVE_TOL chooses the weight the full-precision path does."""

from __future__ import annotations

from dataclasses import replace

import howell
import numpy as np
import pytest
import scipy.optimize

import diffrad
from diffrad._inverse import _mapfit, _model
from diffrad._inverse._fit import fit_problem
from diffrad._inverse._mapfit import PLATEAU, fit_maps
from diffrad._inverse._model import ForwardModel
from diffrad._inverse._problem import check_masks, check_targets, unknowns
from diffrad._inverse._unknowns import make_block, prior_kind
from diffrad._solvers._operator import RadiosityOperator


@pytest.fixture(scope="module")
def problem(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("linear") / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=4))
    return fit_problem(diffrad.load_scene(str(path)), max_edge=0.5, rays=128)


def _targets(problem):
    """The light with every other triangle dark, rendered, with 5% noise per pixel: a map
    whose non-negative least-squares fit has unknowns on their bound."""
    p = problem.patches
    block = make_block(p, "emission", ["light"], per_patch=True)
    E = p.emission.copy()
    dark = block.entry_patch[block.entry_group % 2 == 1]
    E[dark] = 0.0
    op = RadiosityOperator(problem.form_factors)
    truth = replace(p, emission=E)
    B, _ = op.solve(op.vector(truth.source), op.vector(p.reflectance), tol=1e-13,
                    method="bicgstab")  # fmt: skip
    images = [c.image(op.to_numpy(B)) for c in problem.cameras]
    rng = np.random.default_rng(5)
    return [t * (1 + 0.05 * rng.normal(size=t.shape)) for t in images]


def _forward_model(problem, targets, *, prior="none"):
    """The ForwardModel that fit_maps builds for the light's map (the same unit e_ref)."""
    blocks, initial = unknowns(problem, emission_maps=["light"])
    kinds = tuple(prior_kind(b, prior) for b in blocks)
    e_ref = _mapfit._emission_scale(
        problem, [x for b, x in zip(blocks, initial, strict=True) if b.quantity == "emission"]
    )
    k = len(problem.cameras)
    return ForwardModel(problem, blocks, kinds, check_targets(problem, targets),
                        check_masks(problem, None), np.zeros(k, bool), e_ref, 1e-8,
                        np.random.default_rng(0))  # fmt: skip


def _nnls_optimum(model, weight):
    """The exact minimiser of the model's objective at prior ``weight`` over all pixels, in
    z, from scipy's NNLS on the explicit Jacobian per channel. The sparse prior's linear
    term weight * a . z is a shift of the target: with J of full column rank,
    1/2 |J z - y|^2 / N + weight a . z = 1/2 |J z - y'|^2 / N + const, y' = y - N weight J
    (J^T J)^-1 a."""
    assert model.explicit is not None and len(model.blocks) == 1
    block, kind = model.blocks[0], model.kinds[0]
    a = block.group_area / block.group_area.sum() / 3.0 if kind == "sparse" else None
    z = np.zeros((block.groups, 3))
    for c in range(3):
        J = np.concatenate([Jk[:, :, c] for _, Jk in model.explicit])
        y = np.concatenate([t[:, c] - ck[:, c] for (ck, _), (_, t, _) in
                            zip(model.explicit, model.data, strict=True)])  # fmt: skip
        if a is not None:
            y = y - model.norm * weight * J @ np.linalg.solve(J.T @ J, a)
        z[:, c], _ = scipy.optimize.nnls(J, y)
    return z.ravel()


@pytest.mark.parametrize("prior, weight", [("none", 0.0), ("sparse", 1e-4), ("sparse", 1e-3)])
def test_fit_reaches_the_nnls_optimum(problem, prior, weight):
    targets = _targets(problem)
    model = _forward_model(problem, targets, prior=prior)
    z_opt = _nnls_optimum(model, weight)
    assert np.any(z_opt == 0) and np.any(z_opt > 0)  # bounds active and inactive
    result = fit_maps(problem, targets, emission_maps=["light"], prior=prior,
                      prior_weight=weight, uncertainty=False)  # fmt: skip
    assert result.converged, result.status
    f_fit = model.objective(model.join(list(result.values), np.ones(1)), weight, "all")[0]
    f_opt = model.objective(z_opt, weight, "all")[0]
    # NNLS is exact (an active-set method, to rounding), so no fit goes below it. The fit
    # stops once f fell by < PLATEAU f over 10 iterations; with no more unknowns (24) than
    # its curvature pairs (20) span a few times over, L-BFGS-B on a quadratic converges
    # superlinearly once its active set is settled, so what it has left is below what it
    # made over those 10 iterations.
    assert f_opt <= f_fit * (1 + 1e-12)
    assert f_fit - f_opt <= PLATEAU * f_fit, (f_fit, f_opt)


def test_path_at_its_solve_tolerance_chooses_the_weight_of_the_precise_path(problem, monkeypatch):
    """PATH_SOLVE_TOL moves a held-out error e by ~2 tol / sqrt(e) of itself (_mapfit's
    docstring), far below the standard error that the one-standard-error rule compares, so
    the path at it chooses the stage the path at full precision does. The stages capped at
    PATH_MAX_ITER follow other L-BFGS-B trajectories (as from any rounding), so only the
    stages that converged in both are compared: each at the map's unique optimum (J has
    full column rank) up to the stopping rule. Matrix-free (no explicit J), as the maps
    the tolerance is for."""
    monkeypatch.setattr(_model, "EXPLICIT_MAX", 0)
    tol = _mapfit.PATH_SOLVE_TOL
    targets = _targets(problem)
    loose = fit_maps(problem, targets, emission_maps=["light"], uncertainty=False)
    monkeypatch.setattr(_mapfit, "PATH_SOLVE_TOL", _mapfit.DEFAULT_SOLVE_TOL)
    precise = fit_maps(problem, targets, emission_maps=["light"], uncertainty=False)
    assert loose.prior_chosen and precise.prior_chosen
    weights = [[p["weight"] for p in r.prior_path] for r in (loose, precise)]
    assert weights[0].index(loose.prior_weight) == weights[1].index(precise.prior_weight)
    # lambda_0 comes from one adjoint solve: its relative error is about the solve's relative
    # residual times 1 / (1 - max rho), the norm of (I - rho F)^-1 where F's rows sum to <= 1.
    amplification = 1.0 / (1.0 - float(problem.patches.reflectance.max()))
    k = min(len(w) for w in weights)
    np.testing.assert_allclose(weights[0][:k], weights[1][:k], rtol=tol * amplification)
    both = [(a, b) for a, b in zip(loose.prior_path, precise.prior_path, strict=False)
            if a["status"] == b["status"] == "converged" and a["weight"] < 1.0]  # fmt: skip
    assert len(both) >= 2
    for a, b in both:
        assert abs(a["holdout_error"] - b["holdout_error"]) <= 0.1 * b["holdout_se"]
