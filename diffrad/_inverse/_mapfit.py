"""The L-BFGS-B strategy: maps, per-shape values and exposures, matrix-free.

scipy's L-BFGS-B minimises ``_model.ForwardModel.objective`` (its gradient one adjoint
solve per evaluation, or products with the explicit Jacobian of a linear problem) by
projected quasi-Newton steps inside the bounds E >= 0, 0 <= rho <= RHO_MAX, s > 0
(non-negativity is a bound, so a panel that is off can be exactly 0, which a
log-parameterisation cannot reach), Jacobi-preconditioned, each solve warm-started from the
previous evaluation's solution.

The prior weight, when not given, is chosen by hold-out validation along a continuation
path: one selected pixel in HOLDOUT (a fixed random subset) is left out, lambda runs down
from lambda_0 (``path_weights``) by factors of 10, each fit warm-started from the last,
until the held-out error has risen twice; the largest lambda whose held-out error is within
one standard error of the least (the one-standard-error rule of cross-validation) is
refitted on all pixels. Unlike the discrepancy principle this needs no noise level, and it
is not fooled by model error (radiosity against the path tracer that made the targets),
which no lambda can fit away (docs/benchmarks/inverse_maps.md). The path's fits only rank
held-out errors, which differ meaningfully by their standard error (a few % of themselves):
an image solved to a relative residual tol moves a relative squared error e by about
2 tol / sqrt(e) of itself (1e-4 at tol 1e-6, e 1e-3), so the path's solves stop at
PATH_SOLVE_TOL, fewer BiCGSTAB iterations than the final fit's solve_tol
(docs/benchmarks/map_10k.md).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from ._model import RHO_MAX, ForwardModel
from ._problem import (
    FitProblem,
    FitResult,
    FitStep,
    check_masks,
    check_targets,
    model_images,
    unknowns,
)
from ._unknowns import PRIORS, prior_kind

DEFAULT_SOLVE_TOL = 1e-8  # relative residual of each BiCGSTAB solve (float64)
DEFAULT_MAX_ITER = 500  # L-BFGS-B iterations of the final fit
PATH_MAX_ITER = 30  # ... of each fit along the prior-weight path
PATH_STAGES = 9  # prior weights lambda_0 * 10^-k, k < PATH_STAGES
PATH_SOLVE_TOL = 1e-6  # the path's solves (module docstring); never tighter than solve_tol
SMOOTH_START = 1e3  # lambda_0 of a smooth prior, over the curvature-balance weight
WINDOW, PLATEAU = 10, 1e-4  # stop when f fell by < 0.01% of itself over 10 iterations
EXPOSURES = ("fixed", "free")


def _plateau(history: list[float]) -> bool:
    """The objective fell by no more than PLATEAU of itself over the last WINDOW iterations."""
    return len(history) > WINDOW and history[-WINDOW - 1] - history[-1] <= PLATEAU * abs(
        history[-1]
    )


def minimise(model, z0, weight, subset, max_iter, desc, show_progress):
    """L-BFGS-B from z0 in the variables w = d z (Jacobi-preconditioned: d = the
    square root of the objective Hessian's diagonal, so every unknown moves the
    objective alike), until the objective falls by less than PLATEAU of itself over
    WINDOW iterations (``plateau``) or max_iter."""
    h = model.curvature(z0) + weight * model.prior_diagonal()
    positive = h[h > 0]
    floor = 1e-6 * float(np.median(positive)) if positive.size else 1.0
    d = np.sqrt(np.maximum(h, floor))
    bounds = model.bounds()
    history: list[float] = []
    steps: list[FitStep] = []  # the objective is the loss, relative (module docstring)
    bar = progress(range(max_iter), desc=desc, unit="it", disable=not show_progress)

    def fun(w):
        f, g = model.objective(w / d, weight, subset)
        return f, g / d

    def callback(intermediate_result):
        history.append(float(intermediate_result.fun))
        steps.append(FitStep(len(history), history[-1], history[-1], model.solves))
        bar.update(1)
        bar.set_postfix_str(f"f {history[-1]:.3e}", refresh=False)
        if _plateau(history):
            raise StopIteration

    import scipy.optimize

    res = scipy.optimize.minimize(
        fun,
        z0 * d,
        jac=True,
        method="L-BFGS-B",
        bounds=scipy.optimize.Bounds(bounds.lb * d, bounds.ub * d),
        callback=callback,
        options={"maxiter": max_iter, "ftol": 0.0, "gtol": 1e-12, "maxcor": 20},
    )
    bar.close()
    plateau = _plateau(history)
    # A line search that can no longer descend ("ABNORMAL") once the images match to
    # the solves' precision (relative error sqrt(2 f) <= 100 tol) has converged too.
    precise = math.sqrt(2.0 * max(float(res.fun), 0.0)) <= 100.0 * model.solve_tol
    status = "converged" if (res.success or plateau or precise) else (
        "max_iter" if res.nit >= max_iter else str(res.message)
    )  # fmt: skip
    return res.x / d, status, int(res.nit), steps


def path_weights(model, z) -> list[float]:
    """The continuation path of prior weights, from lambda_0 where the prior outweighs
    the data: for smooth maps, SMOOTH_START times the weight at which the Laplacian's
    median diagonal equals the data Hessian's (curvatures balance on the median unknown;
    many unknowns are seen by few pixels, so balance there smooths too little to start
    from); for sparse maps, the smallest weight at which all-zero maps are optimal,
    max_i (-df/dz_i) / a_i (the lasso's lambda_max); for total variation, the weight at
    which its subgradient (at most sum_j l_ij per unknown) can cancel every unknown's data
    gradient; the largest where several are fitted."""
    kinds = np.concatenate(
        [np.full(3 * b.groups, kind) for b, kind in zip(model.blocks, model.kinds, strict=True)]
        + [np.full(int(model.exposure_free.sum()), "none")]
    )
    lam0 = np.finfo(float).tiny
    if np.any(kinds == "smooth"):
        m = kinds == "smooth"
        h, lap = model.curvature(z)[m], model.prior_diagonal()[m]
        balance = float(np.median(h[h > 0])) / float(np.median(lap[lap > 0]))
        lam0 = max(lam0, SMOOTH_START * balance)
    if np.any(kinds == "tv"):
        # The weight at which TV's subgradient (at most sum_j l_ij per unknown, where
        # neighbours are equal) can cancel the data gradient of every unknown: from
        # there a constant map is (nearly) stationary.
        m = kinds == "tv"
        _, g = model.objective(z, 0.0, "train")
        reach = np.concatenate([
            np.repeat(np.bincount(e[0], e[2], b.groups) + np.bincount(e[1], e[2], b.groups), 3)
            if e is not None else np.zeros(3 * b.groups)
            for b, e in zip(model.blocks, model.edges, strict=True)
        ] + [np.zeros(int(model.exposure_free.sum()))])  # fmt: skip
        ok = m & (reach > 0)
        if ok.any():
            lam0 = max(lam0, float(np.max(np.abs(g[ok]) / reach[ok])))
    if np.any(kinds == "sparse"):
        m = kinds == "sparse"
        zero = np.where(m, 0.0, z)
        _, g = model.objective(zero, 0.0, "train")
        _, a = model.prior(zero)
        lam0 = max(lam0, float(np.max(-g[m] / a[m])))
    return [lam0 * 10.0**-k for k in range(PATH_STAGES)]


def _emission_scale(problem: FitProblem, values) -> float:
    top = max(
        [float(np.max(v)) for v in values if v.size] + [float(problem.patches.emission.max())]
    )
    return top if top > 0 else 1.0


def fit_maps(
    problem: FitProblem,
    targets,
    *,
    emission=(),
    reflectance=(),
    emission_maps=(),
    reflectance_maps=(),
    emitters=(),
    mask=None,
    exposure: str = "fixed",
    prior: str = "auto",
    prior_weight: float | None = None,
    initial_emission: dict | None = None,
    initial_reflectance: dict | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    solve_tol: float = DEFAULT_SOLVE_TOL,
    uncertainty: bool = True,
    seed: int = 0,
    show_progress: bool = False,
) -> FitResult:
    """Fit emission / reflectance per shape (``emission``, ``reflectance``: shape ids) and
    per patch (``emission_maps``, ``reflectance_maps``: shape ids, or a mapping of shape id
    to a texel grid (columns, rows) whose cells are the unknowns, or None for one per
    triangle), emitters' RGB strengths (``emitters``: ids, ``_unknowns.emitter_block``) and
    with ``exposure="free"`` one exposure scale per target, to ``targets`` (one (H, W, 3)
    linear image per sensor).

    ``prior``: "auto" (sparse emission maps, smooth reflectance maps), "smooth", "sparse"
    or "none"; ``prior_weight`` None chooses it by hold-out validation. Initial values: the
    scene's (``initial_*`` map shape ids to RGB).
    """
    if not isinstance(problem, FitProblem):
        raise DiffradError("fit_maps: the first argument must be a FitProblem")
    if prior not in PRIORS:
        raise DiffradError(f"prior {prior!r}: choose one of {', '.join(PRIORS)}")
    if exposure not in EXPOSURES:
        raise DiffradError(f"exposure {exposure!r}: choose one of {', '.join(EXPOSURES)}")
    if prior_weight is not None and not (prior_weight >= 0 and math.isfinite(prior_weight)):
        raise DiffradError(f"prior_weight {prior_weight}: must be a finite number >= 0")
    if not (isinstance(max_iter, int) and max_iter > 0):
        raise DiffradError(f"max_iter {max_iter}: must be a positive integer")
    blocks, initial = unknowns(
        problem,
        emission=emission,
        reflectance=reflectance,
        emission_maps=emission_maps,
        reflectance_maps=reflectance_maps,
        emitters=emitters,
        initial_emission=initial_emission,
        initial_reflectance=initial_reflectance,
    )
    targets, masks = check_targets(problem, targets), check_masks(problem, mask)
    patches = problem.patches
    notes = []
    k_targets = len(targets)
    exposure_free = np.full(k_targets, exposure == "free")
    if exposure == "free":
        fitted = np.zeros(patches.n, dtype=bool)
        for b in blocks:
            if b.quantity == "emission":
                fitted[b.entry_patch] = True
        fixed_light = (
            np.any(patches.emission[~fitted] > 0)
            or (patches.irradiance is not None and np.any(patches.irradiance > 0))
            or any(c.background is not None for c in problem.cameras)
        )
        if not fixed_light:
            exposure_free[0] = False
            notes.append(
                "every light of the scene is fitted, so the images fix emission only up to "
                "a common scale: target 0's exposure is held at 1"
            )

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    initial = [
        np.clip(x, 0.0, RHO_MAX) if b.quantity == "reflectance" else x
        for b, x in zip(blocks, initial, strict=True)
    ]
    e_ref = _emission_scale(
        problem, [x for b, x in zip(blocks, initial, strict=True) if b.quantity == "emission"]
    )
    kinds = tuple(prior_kind(b, prior) for b in blocks)
    model = ForwardModel(
        problem, blocks, kinds, targets, masks, exposure_free, e_ref, solve_tol, rng
    )
    z = model.join(initial, np.ones(k_targets))
    for b, kind, lap in zip(blocks, kinds, model.laplacians, strict=True):
        if kind == "smooth" and lap.nnz == 0:
            notes.append(
                f"{b.label} of {', '.join(b.shape_ids)}: no two of its triangles share an edge, "
                "so the smooth prior has nothing to act on"
            )
    has_prior = any(k != "none" for k in model.kinds)
    path: list[dict] = []
    chosen = prior_weight is None and has_prior
    if not has_prior:
        weight = 0.0
    elif prior_weight is not None:
        weight = float(prior_weight)
    else:  # hold-out validation along a continuation path, warm-started
        if model.explicit is None:  # (an explicit J is made once, at solve_tol: no solves)
            model.solve.tol = max(solve_tol, PATH_SOLVE_TOL)
        fits, rises, best = [], 0, math.inf
        for lam in path_weights(model, z):
            z, stage, nit, _ = minimise(
                model, z, lam, "train", PATH_MAX_ITER, f"prior {lam:.1e}", show_progress
            )
            values, s = model.split(z)
            train, held, _, se = model.errors(*model.solution(values), s)
            path.append({"weight": lam, "train_error": train, "holdout_error": held,
                         "holdout_se": se, "iterations": nit, "status": stage})  # fmt: skip
            fits.append(z.copy())
            rises = 0 if held < best else rises + 1
            best = min(best, held)
            if rises == 2:
                break
        # The one-standard-error rule: the largest weight whose held-out error is within one
        # standard error of the least (smaller weights fit the held-out pixels no better
        # than their noise can tell).
        k_best = int(np.argmin([p["holdout_error"] for p in path]))
        limit = path[k_best]["holdout_error"] + path[k_best]["holdout_se"]
        k = next(i for i, p in enumerate(path) if p["holdout_error"] <= limit)
        weight, z = path[k]["weight"], fits[k]
        model.solve.tol = solve_tol
        if any(p["status"] != "converged" for p in path[: k + 1]):
            notes.append(
                f"fits along the prior-weight path stop after {PATH_MAX_ITER} iterations; "
                "some did not converge, so the held-out errors that chose the weight are "
                "of unconverged fits"
            )

    z, status, nit, history = minimise(model, z, weight, "all", max_iter, "fit", show_progress)
    values, s = model.split(z)
    rel = model.errors(*model.solution(values), s)[2]
    kind, sigma = (
        model.uncertainty(z, weight, seed)
        if uncertainty
        else ("none", [np.full(x.shape, np.nan) for x in values])
    )
    loss = 0.5 * float(rel) * model.norm
    residuals = int(sum(3 * len(t) for (_, t, _) in model.data))
    return FitResult(blocks, tuple(values), tuple(initial), tuple(sigma), s, exposure_free,
                     status=str(status), solver="l-bfgs-b", iterations=nit, solves=model.solves,
                     seconds=time.perf_counter() - t0, loss=loss, residuals=residuals,
                     residual_variance=2.0 * loss / max(residuals - len(z), 1),
                     relative_error=float(rel), history=tuple(history), uncertainty_kind=kind,
                     evaluations=model.evaluations,
                     prior=",".join(sorted(set(model.kinds) - {"none"})) or "none",
                     prior_weight=weight, prior_chosen=chosen, prior_path=tuple(path),
                     notes=tuple(notes))  # fmt: skip


map_images = model_images  # (the images of any fit: ``_problem``)
