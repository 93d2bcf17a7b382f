"""Fitting strategies over the forward model, and ``fit``, which picks one from the problem.

The model image of sensor k is P_k B(E, rho) (``_model``), B the radiosity solution of the
source E + rho H (H: the direct light of non-area emitters); the loss is
0.5 * sum_k sum_pixels w_k (P_k B - target_k)^2 (w_k: the mask, 1 by default).

* **variable-projection** (per-shape values; no JAX). Radiosity never mixes colour
  channels, so each channel c is its own problem in (E_c, rho_c), and for fixed rho the
  image is linear in the fitted emissions: P B = sum_j E_j P b_j + P b_0, b_j = A^-1 m_j
  (m_j: the front patches of emitter j), b_0 = A^-1 (E_fixed + rho H), A = I - diag(rho) F.
  Each iteration solves (one batched BiCGSTAB, warm-started) for b_0 and the b_j, takes E_c
  from non-negative least squares on those columns (exact: the start of E plays no part),
  then makes a Gauss-Newton step in rho_c on the projected problem (Kaufman: the rho columns
  of the Jacobian, P A^-1 (n_i (F B + H)), one more batched solve, less their components
  along the active emission columns), backtracked per channel, rho in [0, RHO_MAX] (a
  reflectance on a bound that the step pushes outwards is held there). A channel stops when
  its step is within atol + rtol |rho|, or STEP_SIGMAS of the Gauss-Newton standard errors,
  or (a target in the model's range) below the solves' own precision.
* **levenberg-marquardt**, **gauss-newton**, **bfgs**: optimistix on the JAX bridge
  (``_jax``), constrained by reparameterisation: E = exp(u) and
  rho = (1 + v / sqrt(1 + v^2)) / 2, an algebraic sigmoid whose slope decays like |v|^-3,
  so an overshooting step cannot strand rho on a flat plateau (the logistic's did, at 1e-82).
* **l-bfgs-b** (``_mapfit``): maps, texel grids, exposures, gathered views, hierarchical
  links; matrix-free on adjoint gradients.

``default_solver`` is the policy: variable projection where it applies, else L-BFGS-B.
Uncertainty of the per-shape strategies: Cov = s^2 (J^T J)^-1 at the optimum, J = d residual
/ d theta, s^2 = sum r^2 / (m - p): the 1-sigma error if the residuals were independent noise
of equal variance (a lower bound where they are model error).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._core._errors import DiffradError
from .._formfactors._compute import compute_form_factors
from .._formfactors._direct import compute_direct_light
from .._formfactors._matrix import FormFactors
from .._formfactors._raytrace import DEFAULT_RAYS
from .._patches._mesh import Patches, make_patches
from .._render._camera import camera_weights
from .._render._gather_camera import gather_camera
from .._scene._load import Scene
from ._mapfit import DEFAULT_MAX_ITER as MAP_MAX_ITER
from ._mapfit import DEFAULT_SOLVE_TOL as MAP_SOLVE_TOL
from ._mapfit import fit_maps
from ._model import RHO_MAX, ForwardModel  # (a reflectance stays in [0, RHO_MAX])
from ._problem import (
    DEFAULT_SOLVE_TOL,
    FitProblem,
    FitResult,
    FitStep,
    check_masks,
    check_targets,
    unknowns,
)
from ._problem import model_images as model_images  # (re-exported: the images of a fit)
from ._problem import patch_images as patch_images
from ._shapes import shape_map
from ._unknowns import QUANTITIES

PER_SHAPE = ("variable-projection", "levenberg-marquardt", "gauss-newton", "bfgs")
SOLVERS = (*PER_SHAPE, "l-bfgs-b")
BACKTRACKS = 8  # step halvings per channel before a step counts as no longer descending
# A channel has converged when its Gauss-Newton step is within this many of its parameters'
# 1 sigma (Mahalanobis norm): further steps move the fit by much less than its uncertainty.
STEP_SIGMAS = 1e-3
TANGENT_TOL = 1e-8  # relative tolerance of the reflectance tangents' solves
SOLVE_FLOOR = 100.0  # residuals and steps < this x solve_tol |target| are the solves' noise
DEFAULT_RTOL = 1e-9
DEFAULT_ATOL = 1e-9
DEFAULT_MAX_STEPS = 100
RHO_CLIP = 1e-6  # an initial rho is clipped to [RHO_CLIP, 1 - RHO_CLIP]
# Diagonal of the Gauss-Newton Hessian in the optimiser's scaled variables at the start.
# Levenberg-Marquardt starts with damping lambda = 1 and lowers it only after steps whose
# actual reduction is >= 99 % of the predicted one, which a problem with non-zero residuals
# rarely gives: at h = 1 every step is halved. At h = 1e4 it starts as Gauss-Newton and
# damps itself when steps fail. BFGS starts from the identity as inverse Hessian: h = 1
# makes its first step (minus the gradient) a Newton step.
START_CURVATURE = {"levenberg-marquardt": 1e4, "gauss-newton": 1e4, "bfgs": 1.0}


def fit_problem(
    scene: Scene,
    *,
    max_edge: float | None = None,
    rays: int = DEFAULT_RAYS,
    seed: int = 0,
    spp: int | None = None,
    smooth: bool = True,
    patches: Patches | None = None,
    form_factors: FormFactors | None = None,
    final_gather: int = 0,
    emitters=(),
    show_progress: bool = False,
) -> FitProblem:
    """Patches, form factors and camera weights of every sensor of ``scene``; with
    ``final_gather`` N > 0 the gathered view of each (N rays per camera sample) instead,
    ``emitters`` naming the shapes whose emission a fit may make non-zero."""
    sensors = scene.sensors
    if not sensors:
        raise DiffradError(f"{scene.path}: the scene has no sensor to fit images of")
    if patches is None:
        patches = make_patches(scene, max_edge=max_edge)
    if patches.lights and patches.irradiance is None:  # point, spot, sun, sky: traced once
        patches = compute_direct_light(patches, seed=seed, show_progress=show_progress)
    if form_factors is None:
        form_factors = compute_form_factors(
            patches, rays=rays, seed=seed, show_progress=show_progress
        )
    if form_factors.n != patches.n:
        raise DiffradError(
            f"form factors are for {form_factors.n} patches, the scene has {patches.n}"
        )
    area = {s.emitter.id(): s.id for s in scene.shapes if s.emitter is not None and s.emitter.id()}
    if final_gather:
        fitted = tuple(emitters)
        emit = shape_map(patches, fitted, front_only=True).mask if fitted else None
        gathers = tuple(
            gather_camera(patches, scene.mi_scene, sensor=k, spp=spp, rays=final_gather,
                          seed=seed, emitters=emit, show_progress=show_progress)
            for k in range(len(sensors))
        )  # fmt: skip
        return FitProblem(patches, form_factors, tuple(g.flat for g in gathers), gathers, area)
    cams = tuple(
        camera_weights(patches, scene.mi_scene, sensor=k, spp=spp, smooth=smooth, seed=seed)
        for k in range(len(sensors))
    )
    return FitProblem(patches, form_factors, cams, (), area)


def default_solver(problem: FitProblem, *, maps: bool = False, exposure: str = "fixed") -> str:
    """The strategy for a problem: variable projection for per-shape values in the plain view
    over F as a matrix (exact least squares in E, Gauss-Newton in rho: a handful of solves);
    L-BFGS-B for maps, free exposures, gathered views and hierarchical links."""
    if maps or exposure == "free" or problem.gathers:
        return "l-bfgs-b"
    return "variable-projection" if isinstance(problem.form_factors, FormFactors) else "l-bfgs-b"


def fit(
    problem: FitProblem | Scene,
    targets,
    *,
    fit_emission=(),
    fit_reflectance=(),
    fit_emitters=(),
    emission_maps=(),
    reflectance_maps=(),
    solver: str | None = None,
    mask=None,
    initial_emission: dict | None = None,
    initial_reflectance: dict | None = None,
    exposure: str = "fixed",
    prior: str = "auto",
    prior_weight: float | None = None,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    max_steps: int | None = None,
    solve_tol: float | None = None,
    seed: int = 0,
    show_progress: bool = False,
) -> FitResult:
    """Fit per-shape emission (``fit_emission``: shape ids) and reflectance
    (``fit_reflectance``), emission / reflectance maps (``emission_maps``,
    ``reflectance_maps``: ``fit_maps``), the RGB strengths of emitters (``fit_emitters``:
    emitter ids; a factor on the scene's radiance) and exposures so that the model images
    match ``targets`` (one (H, W, 3) linear image per sensor, in sensor order).

    ``problem``: a ``FitProblem`` (see ``fit_problem``) or a ``Scene`` (then built with the
    defaults). ``mask``: None, an (H, W) weight image for all sensors, or one per sensor
    (0 excludes a pixel). Initial values default to the scene's (per-shape area means);
    ``initial_emission`` / ``initial_reflectance`` map shape ids to RGB values.
    ``solver``: one of SOLVERS (module docstring), None for ``default_solver``'s choice.
    """
    if solver is not None and solver not in SOLVERS:
        raise DiffradError(f"--solver {solver!r}: choose one of {', '.join(SOLVERS)}")
    if isinstance(problem, Scene):
        problem = fit_problem(problem)
    if not isinstance(problem, FitProblem):
        raise DiffradError("fit: the first argument must be a FitProblem or a Scene")
    maps = bool(len(tuple(emission_maps)) or len(tuple(reflectance_maps)))
    choice = default_solver(problem, maps=maps, exposure=exposure)
    solver = choice if solver is None else solver
    if solver == "l-bfgs-b":
        return fit_maps(problem, targets, emission=fit_emission, reflectance=fit_reflectance,
                        emission_maps=emission_maps, reflectance_maps=reflectance_maps,
                        emitters=fit_emitters, mask=mask, exposure=exposure, prior=prior,
                        prior_weight=prior_weight,
                        initial_emission=initial_emission, initial_reflectance=initial_reflectance,
                        max_iter=max_steps or MAP_MAX_ITER, solve_tol=solve_tol or MAP_SOLVE_TOL,
                        seed=seed, show_progress=show_progress)  # fmt: skip
    if choice == "l-bfgs-b":
        raise DiffradError(
            f"--solver {solver}: this fit (maps, free exposures, gathered views or "
            "hierarchical form factors) is for l-bfgs-b"
        )
    blocks, initial = unknowns(
        problem,
        emission=fit_emission,
        reflectance=fit_reflectance,
        emitters=fit_emitters,
        initial_emission=initial_emission,
        initial_reflectance=initial_reflectance,
        scalars=True,  # (variable projection fits them; the others take no emitters)
    )
    targets, masks = check_targets(problem, targets), check_masks(problem, mask)
    emitters = [b.shape_ids[0] for b in blocks if b.quantity == "emitter"]
    if emitters and solver != "variable-projection":
        raise DiffradError(
            f"--fit emitter:{emitters[0]}: emitters' strengths are fitted by "
            "variable-projection or l-bfgs-b"
        )
    max_steps = DEFAULT_MAX_STEPS if max_steps is None else max_steps
    solve_tol = DEFAULT_SOLVE_TOL if solve_tol is None else solve_tol
    for name, v in (("rtol", rtol), ("atol", atol), ("solve_tol", solve_tol)):
        if not (v > 0 and math.isfinite(v)):
            raise DiffradError(f"{name} {v}: must be a positive number")
    if not (isinstance(max_steps, int) and max_steps > 0):
        raise DiffradError(f"max_steps {max_steps}: must be a positive integer")
    initial = [_start(problem.patches, b, x) for b, x in zip(blocks, initial, strict=True)]
    strategy = _fit_projected if solver == "variable-projection" else _fit_optimistix
    return strategy(problem, targets, masks, blocks, initial, solver=solver, rtol=rtol,
                    atol=atol, max_steps=max_steps, solve_tol=solve_tol)  # fmt: skip


def _start(patches, block, init: np.ndarray) -> np.ndarray:
    """A per-shape block's start inside the strategies' domain (E > 0 for exp(u), rho
    strictly inside (0, 1) for the sigmoid)."""
    if block.quantity == "emission":
        top = float(patches.emission.max())
        return np.maximum(init, 1e-3 * top if top > 0 else 1.0)  # exp(u) cannot start at 0
    if block.quantity == "emitter":
        return init
    if np.any(init >= 1):
        raise DiffradError("initial reflectance must lie in [0, 1)")
    return np.clip(init, RHO_CLIP, 1 - RHO_CLIP)


def _gauss_newton_sigma(JtJ: np.ndarray, s2: float) -> np.ndarray:
    """Gauss-Newton standard errors sqrt(diag(s2 (J^T J)^+)) of the parameters the data
    see (a non-zero diagonal of J^T J); inf for the others."""
    sigma = np.full(len(JtJ), np.inf)
    visible = np.diag(JtJ) > 0
    if np.any(visible):
        cov = s2 * np.linalg.pinv(JtJ[np.ix_(visible, visible)])
        sigma[visible] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return sigma


# ---------------------------------------------------------------------------------------------
# Variable projection (the default: no JAX)


def _nnls_columns(Phi: np.ndarray, y: np.ndarray):
    """argmin_{e >= 0} ||Phi e - y|| for a tall Phi (m, J), through its QR factor (J x J):
    the same minimiser, at J^2 instead of m J cost per active-set step."""
    import scipy.optimize

    J = Phi.shape[1]
    if J == 0:
        return np.zeros(0)
    Q, R = np.linalg.qr(Phi)
    if J == 1:  # the common case: one light, a projection clipped at 0
        d = float(R[0, 0])
        return np.array([max(float(Q[:, 0] @ y) / d, 0.0)]) if d != 0 else np.zeros(1)
    e, _ = scipy.optimize.nnls(R, Q.T @ y)
    return e


def _tied_columns(Phi: np.ndarray, tied: np.ndarray) -> np.ndarray:
    """(3 m, 3 u + t) the columns of (m, J, 3) ``Phi`` over the rows of all channels
    (channel-major): an untied group's three, one per channel (zero on the others' rows),
    then a tied group's one, its channels' columns stacked (channel c of it is value x)."""
    m, u = Phi.shape[0], int((~tied).sum())
    free = np.zeros((3, m, u, 3))
    free[np.arange(3), :, :, np.arange(3)] = Phi[:, ~tied].transpose(2, 0, 1)
    return np.concatenate([free.reshape(3 * m, 3 * u),
                           Phi[:, tied].transpose(2, 0, 1).reshape(3 * m, -1)], axis=1)  # fmt: skip


def _nnls_tied(Phi: np.ndarray, y: np.ndarray, tied: np.ndarray) -> np.ndarray:
    """(J, 3) argmin_{e >= 0} sum_c ||Phi_c e_c - y_c|| with e_c the same in every channel
    for the ``tied`` groups (J,): one least squares over the channels' rows."""
    x = _nnls_columns(_tied_columns(Phi, tied), y.T.ravel())
    u = int((~tied).sum())
    e = np.zeros((len(tied), 3))
    e[~tied] = x[: 3 * u].reshape(u, 3)
    e[tied] = x[3 * u :, None]
    return e


def _joint_step(
    Phi: np.ndarray, e: np.ndarray, Jr: np.ndarray, r: np.ndarray, tied: np.ndarray, rho: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The Gauss-Newton step (nr, 3) of every channel's reflectances at once, where ``tied``
    groups couple the channels (one value for all three): the reflectance tangents
    ``Jr`` (pixels, nr, 3), block-diagonal over the channels, with the active linear columns
    of all channels (``_tied_columns``) projected out (Kaufman), against the residual rows
    of all channels. A reflectance on a bound that the step pushes outwards is held there,
    as in the per-channel step. Also returns the projected J (3 pixels, 3 nr)."""
    nr = Jr.shape[1]
    J = _tied_columns(Jr, np.zeros(nr, bool))  # block-diagonal: columns (i, c) as rho.ravel()
    on = np.concatenate([(e[~tied] > 0).ravel(), e[tied, 0] > 0])  # _tied_columns' order
    active = _tied_columns(Phi, tied)[:, on]
    if active.shape[1]:
        Q, _ = np.linalg.qr(active)
        J = J - Q @ (Q.T @ J)
    rows = r.T.ravel()
    step = -np.linalg.lstsq(J, rows, rcond=None)[0]
    flat = rho.ravel()
    held = ((flat <= 0) & (step < 0)) | ((flat >= RHO_MAX) & (step > 0))
    if np.any(held):
        step[:] = 0.0
        if not np.all(held):
            step[~held] = -np.linalg.lstsq(J[:, ~held], rows, rcond=None)[0]
    return step.reshape(nr, 3), J


def _fit_projected(problem, targets, masks, blocks, initial, *, solver, rtol, atol,
                   max_steps, solve_tol) -> FitResult:  # fmt: skip
    """The variable-projection fit (module docstring) over the forward model: its columns
    in the linear unknowns (``ForwardModel.columns``: emissions, and emitters' strengths,
    whose columns are the images of rho H_l, plus the sky the cameras see for an
    environment) and its tangents in the reflectances (``ForwardModel.jvp``)."""
    t0 = time.perf_counter()
    free = np.zeros(len(targets), bool)  # (exposures: fixed)
    model = ForwardModel(problem, blocks, ("none",) * len(blocks), targets, masks, free, 1.0,
                         solve_tol, np.random.default_rng(0))  # fmt: skip
    y_all = np.concatenate([t for _, t, _ in model.data])  # all sensors' weighted rows
    linear = [b.quantity != "reflectance" for b in blocks]
    ne = sum(b.groups for b, lin in zip(blocks, linear, strict=True) if lin)
    nr = sum(b.groups for b in blocks) - ne  # (at most one per-shape reflectance block)
    r0 = next((x for x, lin in zip(initial, linear, strict=True) if not lin), np.zeros((0, 3)))
    solve = model.solve
    # Linear groups of one value for all channels (a sunsky's parts): they join the channels'
    # least squares into one, and stay out of the per-channel projections of the rho steps.
    tied = np.concatenate(
        [
            np.zeros(b.groups, bool) if b.scalar is None else b.scalar
            for b, lin in zip(blocks, linear, strict=True)
            if lin
        ]
        or [[]]
    )
    tied = tied.astype(bool)

    def values(e, rho):  # the blocks' values of the linear ones' e and the reflectances
        cut = np.cumsum([0] + [b.groups for b, lin in zip(blocks, linear, strict=True) if lin])
        parts = iter(np.split(e, cut[1:-1]))
        return [next(parts) if lin else rho for lin in linear]

    def columns(rho):
        """Emission columns (pixels, ne, 3) and the fixed part's rows (pixels, 3) at rho."""
        cols = model.columns(values(np.zeros((ne, 3)), rho))
        return np.concatenate([J for _, J in cols]), np.concatenate([c for c, _ in cols])

    def project(Phi, base):
        """Per channel: optimal emission (ne, 3) and residual rows (pixels, 3)."""
        e = np.zeros((ne, 3))
        r = base - y_all
        if tied.any():
            e[:] = _nnls_tied(Phi, y_all - base, tied)
        for c in range(3):
            if not tied.any():
                e[:, c] = _nnls_columns(Phi[:, :, c], y_all[:, c] - base[:, c])
            r[:, c] += Phi[:, :, c] @ e[:, c]
        return e, r

    def tangents(e, rho):
        """d image / d rho_i (pixels, nr, 3) at the last columns' solutions: every channel in
        one tangent (the channels are independent systems)."""
        x = values(e, rho)
        E, rho_patches = model.sources(x)
        B = model.X[0] + np.einsum("jnc,jc->nc", model.X[1:], e)
        z = np.concatenate([v.ravel() for v in x])
        start = 3 * sum(b.groups for b in blocks[: linear.index(False)])  # rho's place in z
        dz = np.zeros((nr, z.size))
        dz[:, start : start + 3 * nr] = np.kron(np.eye(nr), np.ones(3))  # rho_i's 3 channels
        Jr = model.jvp(z, dz, state=(E, rho_patches, B), tol=tangent_tol)
        return np.concatenate(Jr, axis=1).transpose(1, 0, 2)

    rho = r0.copy()
    Phi, base = columns(rho)
    e, r = project(Phi, base)
    loss = 0.5 * np.sum(r * r, axis=0)  # per channel
    history = [FitStep(1, float(loss.sum()), float(loss.sum()), solve.solves)]
    # The tangents only steer: an error eps in J moves the point where the steps vanish by
    # ~eps |r| / |J|, i.e. by eps sqrt(dof) sigma: 5e-6 sigma at eps = 1e-8 and 2e5 pixel
    # values, far below STEP_SIGMAS. The residual itself comes from the primal solves (solve_tol).
    tangent_tol = max(solve_tol, TANGENT_TOL)
    status, iterations = "max_steps", 0
    Jr = np.zeros((len(y_all), nr, 3))
    current = False  # Jr belongs to the current parameters
    done = np.full(3, nr == 0)  # emission only: the least squares above is the whole fit
    dof = max(r[:, 0].size - ne - nr, 1)
    dof_all = max(r.size - 3 * (ne + nr) + 2 * int(tied.sum()), 1)  # all channels' rows
    y_norm = np.linalg.norm(y_all, axis=0)

    def settled(Js: float, loss_c: float, dof_c: int, step_c, rho_c, y_c: float) -> bool:
        """Converged once the step is within atol + rtol |rho|; or within STEP_SIGMAS of
        the parameters' own 1 sigma: with s^2 = 2 loss / dof, step^T J^T J step / s^2 =
        dof |J step|^2 / (2 loss) (J: the projected columns, Js = |J step|); or, where the
        target lies in the model's range to the solves' precision (|r| and |J step| within
        SOLVE_FLOOR x solve_tol |target|), once losses compare only rounding. Per channel,
        or over all channels at once (their losses, rows and norms summed)."""
        steps_in_sigma2 = dof_c * Js**2 / max(2.0 * loss_c, np.finfo(float).tiny)
        tiny = np.all(np.abs(step_c) <= atol + rtol * np.abs(rho_c))
        level = SOLVE_FLOOR * solve_tol * y_c
        floor = Js <= level and math.sqrt(2.0 * loss_c) <= level
        return bool(tiny or floor or steps_in_sigma2 <= STEP_SIGMAS**2)

    while not np.all(done) and iterations < max_steps:
        iterations += 1
        Jr = tangents(e, rho)  # (pixels, nr, 3): d image / d rho_i
        current = True
        step = np.zeros((nr, 3))
        if tied.any():  # channels coupled by the tied groups: one step and one test for all
            step, J = _joint_step(Phi, e, Jr, r, tied, rho)
            done[:] = settled(float(np.linalg.norm(J @ step.ravel())), float(loss.sum()),
                              dof_all, step, rho, float(np.linalg.norm(y_norm)))  # fmt: skip
        for c in np.flatnonzero(~done) if not tied.any() else ():
            J = Jr[:, :, c]
            active = Phi[:, :, c][:, (e[:, c] > 0) & ~tied]
            if active.shape[1]:  # Kaufman: the rho columns' part outside the emission ones
                Q, _ = np.linalg.qr(active)
                J = J - Q @ (Q.T @ J)
            step[:, c] = -np.linalg.lstsq(J, r[:, c], rcond=None)[0]
            # A reflectance on a bound that the step pushes outwards stays there; the others
            # take the step of the problem without it (an active set, as the NNLS's).
            held = ((rho[:, c] <= 0) & (step[:, c] < 0)) | (
                (rho[:, c] >= RHO_MAX) & (step[:, c] > 0)
            )
            if np.any(held):
                step[:, c] = 0.0
                if not np.all(held):
                    free = ~held
                    step[free, c] = -np.linalg.lstsq(J[:, free], r[:, c], rcond=None)[0]
            done[c] = settled(float(np.linalg.norm(J @ step[:, c])), loss[c], dof,
                              step[:, c], rho[:, c], y_norm[c])  # fmt: skip
        moving = ~done
        if not np.any(moving):
            break
        # Backtracking per channel: a channel whose step does not lower its loss halves it;
        # after BACKTRACKS halvings it is at a minimum to the solves' precision.
        alpha = np.where(moving, 1.0, 0.0)
        accepted = np.zeros(3, dtype=bool)
        for _ in range(BACKTRACKS):
            trial = np.clip(rho + alpha * step, 0.0, RHO_MAX)
            Phi_t, base_t = columns(trial)
            e_t, r_t = project(Phi_t, base_t)
            loss_t = 0.5 * np.sum(r_t * r_t, axis=0)
            accepted = moving & (loss_t < loss)
            if tied.any():  # the channels' losses are one loss: accepted all or none
                accepted = moving & (loss_t.sum() < loss.sum())
            history.append(FitStep(len(history) + 1, float(loss_t.sum()),
                                   float(np.where(accepted, loss_t, loss).sum()),
                                   solve.solves))  # fmt: skip
            if np.all(accepted | ~moving):
                break
            alpha = np.where(accepted | ~moving, alpha, 0.5 * alpha)
        done |= moving & ~accepted
        current = not np.any(accepted)
        keep = np.where(accepted, 1.0, 0.0)[None, :]
        rho = keep * trial + (1 - keep) * rho
        if np.all(accepted | ~moving):
            Phi, base, e, r, loss = Phi_t, base_t, e_t, r_t, loss_t
        else:
            # A channel found no descent: it keeps its old values, solved once more so
            # that every column belongs to the accepted parameters.
            Phi, base = columns(rho)
            e, r = project(Phi, base)
            loss = 0.5 * np.sum(r * r, axis=0)
    if np.all(done):
        status = "converged"

    # Gauss-Newton covariance in the physical parameters, per channel (independent systems):
    # J = [Phi_c, Jr_c] at the optimum (Jr from the last iteration: at these parameters
    # unless the last iteration moved them).
    if nr and not current:
        Jr = tangents(e, rho)
    m_res = r.size
    p = 3 * (ne + nr) - 2 * int(tied.sum())
    rss = float(np.sum(r * r))
    s2 = rss / max(m_res - p, 1)
    sigma_e, sigma_r = np.full((ne, 3), np.inf), np.full((nr, 3), np.inf)
    if tied.any():  # one system over the channels, the tied columns summed over them
        J = _tied_columns(np.concatenate([Phi, Jr], axis=1), np.r_[tied, np.zeros(nr, bool)])
        sig = _gauss_newton_sigma(J.T @ J, s2)
        u = 3 * int((~tied).sum())  # (the untied emissions', the reflectances', the tied)
        sigma_e[~tied] = sig[:u].reshape(-1, 3)
        sigma_r[:] = sig[u : u + 3 * nr].reshape(-1, 3)
        sigma_e[tied] = sig[u + 3 * nr :, None]
    for c in range(3 if not tied.any() else 0):
        J = np.concatenate([Phi[:, :, c], Jr[:, :, c]], axis=1)
        sig = _gauss_newton_sigma(J.T @ J, s2)
        sigma_e[:, c], sigma_r[:, c] = sig[:ne], sig[ne:]
    return FitResult(blocks, tuple(values(e, rho)), tuple(initial),
                     tuple(values(sigma_e, sigma_r)), np.ones(len(targets)), free,
                     status=status, solver=solver, iterations=iterations, solves=solve.solves,
                     seconds=time.perf_counter() - t0, loss=0.5 * rss, residuals=m_res,
                     residual_variance=s2, history=tuple(history),
                     relative_error=rss / max(float(np.sum(y_all**2)), np.finfo(float).tiny),
                     solve_iterations=solve.iterations)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# optimistix on the JAX bridge (module-level residuals: repeated fits reuse the compiled optimiser)


def _physical(z, scale):
    """(E, rho) from the optimiser's variables z = (u, v) / scale: E = exp(u) and
    rho = (1 + v / sqrt(1 + v^2)) / 2."""
    import jax

    v = z["v"] * scale["v"]
    return jax.numpy.exp(z["u"] * scale["u"]), 0.5 + 0.5 * v / jax.numpy.sqrt(1.0 + v * v)


def _weighted_residual(model, data, emission, reflectance):
    import jax.numpy as jnp

    images = model.images(emission, reflectance)
    parts = []
    for img, (sel, sqrt_w, target) in zip(images, data, strict=True):
        parts.append((sqrt_w[:, None] * (img.reshape(-1, 3)[sel] - target)).ravel())
    return jnp.concatenate(parts)


def _residual(z, args):
    model, data, scale = args
    return _weighted_residual(model, data, *_physical(z, scale))


def _loss(z, args):
    import jax.numpy as jnp

    r = _residual(z, args)
    return 0.5 * jnp.sum(r * r)


def _residual_jacobian(theta, model, data, ne: int):
    """Weighted residual and its Jacobian with respect to the physical parameters."""
    import jax

    def residual_phys(th):
        return _weighted_residual(model, data, th[:ne].reshape(-1, 3), th[ne:].reshape(-1, 3))

    return residual_phys(theta), jax.jacfwd(residual_phys)(theta)


def _fit_optimistix(problem, targets, masks, blocks, initial, *, solver, rtol, atol,
                    max_steps, solve_tol) -> FitResult:  # fmt: skip
    """The optimistix fits on the JAX bridge (module docstring)."""
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from ._jax import JaxModel

    start = {b.quantity: (b.shape_ids, x) for b, x in zip(blocks, initial, strict=True)}
    (e_ids, e0), (r_ids, r0) = (start.get(q, ((), np.zeros((0, 3)))) for q in QUANTITIES)
    model = JaxModel(problem, e_ids, r_ids, targets, tol=solve_tol)
    solve = model.model.solve
    data = []
    for t, m in zip(targets, masks, strict=True):
        sel = np.flatnonzero(m.ravel() > 0)
        rows = (sel.astype(np.int32), np.sqrt(m.ravel()[sel]), t.reshape(-1, 3)[sel])
        data.append(tuple(jnp.asarray(a) for a in rows))
    data = tuple(data)
    m_res = 3 * sum(int(d[0].shape[0]) for d in data)
    history: list[FitStep] = []

    def record(loss, loss_accepted):
        history.append(FitStep(len(history) + 1, float(loss), float(loss_accepted), solve.solves))

    def verbose(**kw):  # optimistix's per-step hook; logs through a host callback
        jax.debug.callback(record, kw["loss_this_step"][1], kw["loss_last_accepted_step"][1])

    t0 = time.perf_counter()
    # Variables scaled by the Gauss-Newton curvature at the start: z = (u, v) / s with
    # s_i = sqrt(h) / ||J_i|| (J_i: the residual's derivative along u_i or v_i) makes the
    # Hessian's diagonal h (START_CURVATURE).
    x = 2.0 * r0 - 1.0
    u0, v0 = np.log(e0), x / np.sqrt(1.0 - x * x)
    theta0 = jnp.asarray(np.concatenate([e0.ravel(), r0.ravel()]))
    _, J0 = _residual_jacobian(theta0, model, data, e0.size)
    chain = np.concatenate([e0.ravel(), (0.5 / (1 + v0 * v0) ** 1.5).ravel()])  # dtheta/d(u,v)
    norm = np.linalg.norm(np.asarray(J0) * chain, axis=0)
    root_h = math.sqrt(START_CURVATURE[solver])
    s_all = np.where(norm > 0, root_h / np.where(norm > 0, norm, 1.0), 1.0)
    scale = {"u": jnp.asarray(s_all[: e0.size].reshape(-1, 3)),
             "v": jnp.asarray(s_all[e0.size :].reshape(-1, 3))}  # fmt: skip
    z0 = {"u": jnp.asarray(u0) / scale["u"], "v": jnp.asarray(v0) / scale["v"]}
    kind = {"levenberg-marquardt": optx.LevenbergMarquardt, "gauss-newton": optx.GaussNewton}
    opt = kind.get(solver, optx.BFGS)(rtol=rtol, atol=atol, verbose=verbose)
    run = (optx.minimise, _loss) if solver == "bfgs" else (optx.least_squares, _residual)
    sol = run[0](run[1], opt, z0, (model, data, scale), max_steps=max_steps, throw=False)
    z = jax.block_until_ready(sol.value)
    ends = ((optx.RESULTS.successful, "converged"),
            (optx.RESULTS.nonlinear_max_steps_reached, "max_steps"))  # fmt: skip
    status = next((v for k, v in ends if bool(sol.result == k)), optx.RESULTS[sol.result])

    # Gauss-Newton covariance in the physical parameters.
    e_hat, r_hat = (np.asarray(a, dtype=np.float64) for a in _physical(z, scale))
    theta = jnp.concatenate([jnp.asarray(e_hat).ravel(), jnp.asarray(r_hat).ravel()])
    r, J = (np.asarray(a) for a in _residual_jacobian(theta, model, data, e_hat.size))
    rss = float(r @ r)
    s2 = rss / max(m_res - 3 * len(e_hat) - 3 * len(r_hat), 1)
    sigma = np.split(_gauss_newton_sigma(J.T @ J, s2).reshape(-1, 3), [len(e_hat)])
    norm = sum(float(np.sum(m[..., None] * t * t)) for t, m in zip(targets, masks, strict=True))
    pick = [QUANTITIES.index(b.quantity) for b in blocks]
    return FitResult(blocks, tuple((e_hat, r_hat)[k] for k in pick), tuple(initial),
                     tuple(sigma[k] for k in pick), np.ones(len(targets)),
                     np.zeros(len(targets), dtype=bool), status=status, solver=solver,
                     iterations=int(sol.stats["num_steps"]), solves=solve.solves,
                     seconds=time.perf_counter() - t0, loss=0.5 * rss, residuals=m_res,
                     residual_variance=s2, relative_error=rss / max(norm, np.finfo(float).tiny),
                     history=tuple(history),
                     solve_iterations=solve.iterations)  # fmt: skip
