"""Fits at patch resolution: emission and reflectance maps, per-shape values and an exposure
per target, matrix-free.

The model image of target k is s_k (P_k B + bg_k), with B the solution of
(I - diag(rho) F) B = E + rho H (``diffrad._render._camera``: P, bg; ``_unknowns``: which
patches E and rho come from), s_k the target's exposure (1 unless fitted); with gather
cameras, P_k B is the gathered view's W L (``_views``, ``diffrad._render._gather_camera``),
whose pullback adds direct parts to df/dE and df/drho. The objective is

    f(x) = 1/2 sum_k ||sqrt(w_k) (s_k (P_k B + bg_k) - t_k)||^2 / sum_k ||sqrt(w_k) t_k||^2
           + lambda * sum_(map blocks) R(x)

(the data term is a relative squared error, so lambda has no units; R: ``_unknowns``).
Its gradient takes one adjoint solve per evaluation, never a Jacobian:

    y = (I - diag(rho) F)^-T sum_k s_k P_k^T r_k,   df/dE = y,   df/drho = y (F B + H),
    df/ds_k = r_k . (P_k B + bg_k),

and scipy's L-BFGS-B takes projected quasi-Newton steps inside the bounds E >= 0,
0 <= rho <= RHO_MAX, s > 0 (non-negativity is a bound, so a panel that is off can be
exactly 0, which a log-parameterisation cannot reach). Every solve is a float64 BiCGSTAB of
``RadiosityOperator`` (the adjoint on F's sorted transpose), warm-started from the previous
evaluation's solution.

The prior weight, when not given, is chosen by hold-out validation along a continuation
path: one selected pixel in HOLDOUT (a fixed random subset) is left out, lambda runs down
from lambda_0 (``path_weights``) by factors of 10, each fit warm-started from the last,
until the held-out error has risen twice; the largest lambda whose held-out error is within
one standard error of the least (the one-standard-error rule of cross-validation) is
refitted on all pixels. Unlike the discrepancy principle this needs no noise level, and it
is not fooled by model error (radiosity against the path tracer that made the targets),
which no lambda can fit away. (The excess over the least, measured pixel by pixel, has a
far smaller standard error; a rule on it chose weights about 100x weaker, which recovered
a pane wall better and a large reflectance map worse: docs/benchmarks/inverse_maps.md.)

Linear problems: where every fitted quantity is an emission, the images are affine in the
unknowns, image_k = s_k (c_k + J_k z). With at most EXPLICIT_MAX groups J_k is built once,
from one batched solve of one right-hand side per group (a column's three channels are
independent), and the objective and its gradient are then products with it: no solve per
evaluation, and the same function (the model is exactly linear; the solves' tolerance
apart).

Uncertainty: with that explicit Jacobian, marginal 1-sigma errors s sqrt((H^-1)_ii),
H = J^T J + (prior Hessian); they include what unknowns trade off between them (two panels
that light the same wall). Otherwise conditional 1-sigma errors s / sqrt(H_ii), H the
Gauss-Newton Hessian of the objective (data and prior), s^2 the residual variance: the error
of one unknown with the others held at their fitted values, a lower bound on its marginal
error. diag(J^T J) comes from PROBES random sign vectors u in pixel space,
E[(J^T u)_i^2] = sum_p J_pi^2, in one batched adjoint solve (relative error sqrt(2 / PROBES)
of the variance: 25%, 12% of sigma).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._patches._mesh import Patches
from .._solvers._hierarchical import operator_for
from ._fit import FitProblem, _check_masks, _check_targets, patch_images
from ._unknowns import (
    PRIORS,
    Block,
    adjacency,
    apply_blocks,
    make_block,
    prior_kind,
    smoothness_matrix,
    total_variation,
)
from ._views import full_image, views

RHO_MAX = 0.999  # upper bound of a fitted reflectance: [0, 1) with margin for the solve
EXPOSURE_MIN = 1e-9
DEFAULT_SOLVE_TOL = 1e-8  # relative residual of each BiCGSTAB solve (float64)
DEFAULT_MAX_ITER = 500  # L-BFGS-B iterations of the final fit
PATH_MAX_ITER = 30  # ... of each fit along the prior-weight path
PATH_STAGES = 9  # prior weights lambda_0 * 10^-k, k < PATH_STAGES
SMOOTH_START = 1e3  # lambda_0 of a smooth prior, over the curvature-balance weight
HOLDOUT = 8  # one pixel in HOLDOUT is held out to choose the prior weight
PROBES = 32
EXPLICIT_MAX = 256  # emission groups up to which J is explicit (objective, marginal sigma)
EXPLICIT_BYTES = 2**30  # ... and whose explicit J takes at most this much memory
WINDOW, PLATEAU = 10, 1e-4  # stop when f fell by < 0.01% of itself over 10 iterations
EXPOSURES = ("fixed", "free")
TV_DELTA = 1e-3  # the total variation's smoothing, in the unknowns' units (E / e_ref, rho)


@dataclass(frozen=True, eq=False)
class MapFitResult:
    """Fitted values per block (``values[b]``: (G_b, 3)), exposures, and how the fit went."""

    blocks: tuple[Block, ...]
    values: tuple[np.ndarray, ...]
    initial: tuple[np.ndarray, ...]
    uncertainty: tuple[np.ndarray, ...]  # 1 sigma (see module docstring)
    exposure: np.ndarray  # (K,) per target
    exposure_fitted: np.ndarray  # (K,) bool
    prior: str
    prior_weight: float
    prior_chosen: bool  # by hold-out validation (else given)
    prior_path: tuple[dict, ...]  # lambda, training and held-out relative error per stage
    status: str  # "converged" or "max_iter" (or scipy's message)
    iterations: int
    evaluations: int
    solves: int
    seconds: float
    relative_error: float  # sum w (model - t)^2 / sum w t^2 over all selected pixels
    residuals: int  # selected pixels x 3
    history: tuple[float, ...]  # objective per iteration of the final fit
    notes: tuple[str, ...]
    uncertainty_kind: str = "conditional"  # "marginal", "conditional" or "none"

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def apply(self, patches: Patches) -> Patches:
        """``patches`` with the fitted emission and reflectance."""
        E, rho = apply_blocks(patches, self.blocks, self.values)
        return replace(patches, emission=E, reflectance=rho)

    def shape_totals(self, patches: Patches) -> list[dict]:
        """Per fitted shape: emitted power sum E A (W, RGB) or mean reflectance, fitted and
        initial."""
        out = []
        for b, x, x0 in zip(self.blocks, self.values, self.initial, strict=True):
            for k, sid in enumerate(b.shape_ids):
                g = b.group_shape == k
                a = b.group_area[g]
                if b.quantity == "emission":
                    row = {
                        "power": (a[:, None] * x[g]).sum(0),
                        "initial": (a[:, None] * x0[g]).sum(0),
                    }
                else:
                    w = a[:, None] / a.sum()
                    row = {"mean": (w * x[g]).sum(0), "initial": (w * x0[g]).sum(0)}
                out.append(
                    {
                        "shape": sid,
                        "quantity": b.label,
                        "unknowns": int(3 * g.sum()),
                        "area": float(a.sum()),
                    }  # fmt: skip
                    | {k2: [float(v) for v in val] for k2, val in row.items()}
                )
        return out

    def as_dict(self, patches: Patches) -> dict:
        return {
            "engine": "l-bfgs-b (matrix-free, adjoint gradients)",
            "status": self.status,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "solves": self.solves,
            "seconds": self.seconds,
            "relative_error": self.relative_error,
            "residuals": self.residuals,
            "unknowns": int(sum(3 * b.groups for b in self.blocks) + self.exposure_fitted.sum()),
            "prior": self.prior,
            "prior_weight": self.prior_weight,
            "prior_weight_rule": "hold-out validation" if self.prior_chosen else "given",
            "prior_path": list(self.prior_path),
            "uncertainty": self.uncertainty_kind,
            "exposure": [float(s) for s in self.exposure],
            "exposure_fitted": [bool(f) for f in self.exposure_fitted],
            "shapes": self.shape_totals(patches),
            "history": list(self.history),
            "notes": list(self.notes),
        }


class _Model:
    """The objective and its adjoint gradient over the variables z (blocks' values, emission
    divided by ``e_ref``, then the free exposures)."""

    def __init__(self, problem, blocks, kinds, targets, masks, exposure_free, e_ref, solve_tol,
                 rng):  # fmt: skip
        patches = problem.patches
        self.patches, self.blocks = patches, blocks
        self.op = operator_for(problem.form_factors, precision="float64")
        self.solve_tol = solve_tol
        self.H = patches.irradiance if patches.irradiance is not None else np.zeros((patches.n, 3))
        self.data = []  # per target: (view, its selected target pixels, train mask)
        norm = norm_train = 0.0
        for view in views(problem, targets, masks, self.H):
            tk = view.target
            train = rng.integers(0, HOLDOUT, len(tk)) != 0
            self.data.append((view, tk, train))
            norm += float(np.sum(tk * tk))
            norm_train += float(np.sum(tk[train] ** 2))
        if not norm_train > 0 or norm_train == norm:
            raise DiffradError(
                "the targets are black where the mask selects pixels, or too few pixels are "
                f"selected to hold one in {HOLDOUT} out"
            )
        self.norm = norm
        # Each subset's data term is relative to its own targets, so that a prior weight
        # chosen on the training pixels means the same on all of them.
        self.norms = {"all": norm, "train": norm_train}
        self.exposure_free = exposure_free
        self.sizes = [3 * b.groups for b in blocks]
        self.e_ref = e_ref  # emission's unit in the variables z
        self.laplacians = [smoothness_matrix(patches, b) for b in blocks]
        self.kinds = tuple(kinds)  # the prior on each block: smooth, sparse, tv or none
        self.edges = [adjacency(patches, b)[:3] if k == "tv" else None
                      for b, k in zip(blocks, self.kinds, strict=True)]  # fmt: skip
        self.B = self.y = None  # the last solution and adjoint: the next solves' start
        self.solves = 0
        self.evaluations = 0
        self.explicit = self._explicit_jacobian() if self._linear() else None

    # -- explicit Jacobian of a linear problem ------------------------------------------

    def _linear(self) -> bool:
        groups = sum(b.groups for b in self.blocks)
        pixels = sum(len(t) for (_, t, _) in self.data)
        return (
            all(b.quantity == "emission" for b in self.blocks)
            and groups <= EXPLICIT_MAX
            and pixels * groups * 3 * 8 <= EXPLICIT_BYTES
        )

    def _explicit_jacobian(self):
        """(c_k, J_k) per target: the view of the emission the blocks do not fit (their
        patches at 0) and, (pixels, groups, 3), of each group's unit emission in z's units
        (less the view of none); the images are s_k (c_k + J_k z)."""
        n = self.patches.n
        rho = self.patches.reflectance
        E0 = self.patches.emission
        for b in self.blocks:
            E0 = b.scatter(E0, np.zeros((b.groups, 3)))
        unit = np.concatenate([b.matrix(n).toarray().T for b in self.blocks])  # (groups, n)
        groups = len(unit)
        rhs = np.concatenate([(E0 + rho * self.H)[None], np.repeat(unit[:, :, None], 3, 2)])
        B = self._solve(rhs, rho, batch=groups + 1)  # (1 + groups, n, 3)
        zero = np.zeros((n, 3))
        out = []
        for view, _, _ in self.data:
            none = view.image(zero, rho, zero)
            columns = [view.image(unit[g][:, None] * np.ones(3), rho, B[1 + g]) - none
                       for g in range(groups)]  # fmt: skip
            out.append((view.image(E0, rho, B[0]), np.stack(columns, axis=1) * self.e_ref))
        return out

    def _explicit_images(self, z) -> list[np.ndarray]:
        """Per target, c_k + J_k z: its image before the exposure, from the explicit J."""
        x = z[: sum(self.sizes)].reshape(-1, 3)
        return [c + np.einsum("pgc,gc->pc", J, x) for c, J in self.explicit]

    def _explicit_objective(self, z, weight, subset):
        """``objective`` through the explicit Jacobian: products, no solves."""
        size = sum(self.sizes)
        s = self.split(z)[1]
        self.evaluations += 1
        loss, grad = 0.0, np.zeros_like(z)
        ds = np.zeros(len(self.data))
        for k, ((_, t, train), sk, (_, J), base) in enumerate(
            zip(self.data, s, self.explicit, self._explicit_images(z), strict=True)
        ):
            r = sk * base - t
            if subset == "train":
                r = r * train[:, None]
            loss += 0.5 * float(np.sum(r * r))
            grad[:size] += sk * np.einsum("pgc,pc->gc", J, r).ravel()
            ds[k] = float(np.sum(r * base))
        norm = self.norms[subset]
        loss, grad = loss / norm, grad / norm
        grad[size:] = ds[self.exposure_free] / norm
        if weight > 0:
            rv, rg = self.prior(z)
            loss, grad = loss + weight * rv, grad + weight * rg
        return loss, grad

    # -- variables ----------------------------------------------------------------------

    def split(self, z):
        out, k = [], 0
        for b, size in zip(self.blocks, self.sizes, strict=True):
            x = z[k : k + size].reshape(-1, 3)
            out.append(x * self.e_ref if b.quantity == "emission" else x)
            k += size
        s = np.ones(len(self.data))
        s[self.exposure_free] = z[k:]
        return out, s

    def join(self, values, exposure):
        parts = [
            (x / self.e_ref if b.quantity == "emission" else x).ravel()
            for b, x in zip(self.blocks, values, strict=True)
        ]
        return np.concatenate(parts + [exposure[self.exposure_free]])

    def bounds(self):
        lo, hi = [], []
        for b, size in zip(self.blocks, self.sizes, strict=True):
            lo.append(np.zeros(size))
            hi.append(np.full(size, np.inf if b.quantity == "emission" else RHO_MAX))
        ne = int(self.exposure_free.sum())
        lo.append(np.full(ne, EXPOSURE_MIN))
        hi.append(np.full(ne, np.inf))
        import scipy.optimize  # here: ~0.2 s of import that a per-shape fit never needs

        return scipy.optimize.Bounds(np.concatenate(lo), np.concatenate(hi))

    # -- solves -------------------------------------------------------------------------

    def _solve(self, rhs, rho, *, transpose=False, batch=1, x0=None):
        op = self.op
        x, stats = op.solve(
            op.Value(*rhs.reshape(-1, 3).T),
            op.Value(*rho.T),
            transpose=transpose,
            tol=self.solve_tol,
            batch=batch,
            method="bicgstab",
            x0=None if x0 is None else op.Value(*x0.T),
        )
        self.solves += 1
        if not stats.converged:
            raise DiffradError(
                f"a radiosity solve of the fit did not converge (residual {stats.delta:.1e} "
                f"> {self.solve_tol:g})"
            )
        return np.asarray(x.numpy(), dtype=np.float64).T.reshape(rhs.shape)

    def solution(self, values):
        E, rho = apply_blocks(self.patches, self.blocks, values)
        B = self._solve(E + rho * self.H, rho, x0=self.B)
        return E, rho, B

    def _reflected(self, B):
        """F B + H, what d rho multiplies in the tangent source (None without a fitted
        reflectance: one sparse product per evaluation saved)."""
        if not any(b.quantity == "reflectance" for b in self.blocks):
            return None
        return self.op.to_numpy(self.op.F(self.op.vector(B))) + self.H

    # -- objective ----------------------------------------------------------------------

    def images(self, E, rho, B, s):
        return [sk * v.image(E, rho, B) for (v, _, _), sk in zip(self.data, s, strict=True)]

    def errors(self, E, rho, B, s):
        """(training, held-out, all) relative squared errors, and the held-out error's
        standard error (over its pixels: sqrt(N) std(r_p^2) / sum t^2)."""
        tr = ho = 0.0
        tn = hn = 0.0
        held = []
        for img, (_, t, train) in zip(self.images(E, rho, B, s), self.data, strict=True):
            r2, t2 = ((img - t) ** 2).sum(1), (t * t).sum(1)
            tr, ho = tr + r2[train].sum(), ho + r2[~train].sum()
            tn, hn = tn + t2[train].sum(), hn + t2[~train].sum()
            held.append(r2[~train])
        tiny = np.finfo(float).tiny
        held = np.concatenate(held)
        se = math.sqrt(len(held)) * float(np.std(held)) / max(hn, tiny) if len(held) else 0.0
        return tr / max(tn, tiny), ho / max(hn, tiny), (tr + ho) / max(tn + hn, tiny), se

    def prior(self, z):
        """(R, dR/dz) over the map blocks, each with its own kind (``self.kinds``)."""
        value, grad, k = 0.0, np.zeros_like(z), 0
        for b, size, lap, kind, edges in zip(self.blocks, self.sizes, self.laplacians,
                                             self.kinds, self.edges, strict=True):  # fmt: skip
            if kind != "none":
                x = z[k : k + size].reshape(-1, 3)
                if kind == "tv":
                    v, g = total_variation(x, edges, TV_DELTA)
                    value += v
                elif kind == "smooth":
                    g = lap @ x
                    value += 0.5 * float(np.sum(x * g))
                else:  # sparse: area-weighted L1 of non-negative unknowns
                    a = (b.group_area / b.group_area.sum())[:, None] / 3.0
                    g = np.broadcast_to(a, x.shape)
                    value += float(np.sum(a * x))
                grad[k : k + size] = g.ravel()
            k += size
        return value, grad

    def objective(self, z, weight, subset):
        """f(z) and its gradient; ``subset``: "train" or "all" pixels."""
        if self.explicit is not None:
            return self._explicit_objective(z, weight, subset)
        values, s = self.split(z)
        E, rho, B = self.solution(values)
        self.B = B
        self.evaluations += 1
        loss = 0.0
        ds = np.zeros(len(self.data))
        residuals = []
        for k, ((view, t, train), sk) in enumerate(zip(self.data, s, strict=True)):
            base = view.image(E, rho, B)
            r = sk * base - t
            if subset == "train":
                r = r * train[:, None]
            loss += 0.5 * float(np.sum(r * r))
            residuals.append(sk * r)
            ds[k] = float(np.sum(r * base))
        norm = self.norms[subset]
        loss, ds = loss / norm, ds / norm
        dE, drho, g = self._pull([r / norm for r in residuals], rho)
        y = self._solve(g, rho, transpose=True, x0=self.y)
        self.y = y
        dE, drho = y + dE, self._through_rho(y, B) + drho
        parts = []
        for b in self.blocks:
            if b.quantity == "emission":
                parts.append((b.gather(dE) * self.e_ref).ravel())
            else:
                parts.append(b.gather(drho).ravel())
        grad = np.concatenate(parts + [ds[self.exposure_free]])
        if weight > 0:
            rv, rg = self.prior(z)
            loss, grad = loss + weight * rv, grad + weight * rg
        return loss, grad

    def _pull(self, residuals, rho):
        """Sum over the targets of each view's (dE, drho, dB) of r . image, (n, 3 k)."""
        total = [0.0, 0.0, 0.0]
        for (view, _, _), r in zip(self.data, residuals, strict=True):
            for i, part in enumerate(view.pull(r, rho)):
                if part is not None:
                    total[i] = total[i] + part
        shape = (self.patches.n, residuals[0].shape[1])
        return [np.zeros(shape) if isinstance(t, float) else t for t in total]

    def _through_rho(self, y, B):
        """y (F B + H): the adjoint's part of d/d rho (0 without a fitted reflectance)."""
        fb = self._reflected(B)
        return (
            0.0
            if fb is None
            else y * (fb if y.shape[1] == 3 else np.tile(fb, (1, y.shape[1] // 3)))
        )

    def minimise(self, z0, weight, subset, max_iter, desc, show_progress):
        """L-BFGS-B from z0 in the variables w = d z (Jacobi-preconditioned: d = the
        square root of the objective Hessian's diagonal, so every unknown moves the
        objective alike), until the objective falls by less than PLATEAU of itself over
        WINDOW iterations (``plateau``) or max_iter."""
        h = self.curvature(z0) + weight * self.prior_diagonal()
        positive = h[h > 0]
        floor = 1e-6 * float(np.median(positive)) if positive.size else 1.0
        d = np.sqrt(np.maximum(h, floor))
        bounds = self.bounds()
        history: list[float] = []
        bar = progress(range(max_iter), desc=desc, unit="it", disable=not show_progress)

        def fun(w):
            f, g = self.objective(w / d, weight, subset)
            return f, g / d

        def callback(intermediate_result):
            history.append(float(intermediate_result.fun))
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
        precise = math.sqrt(2.0 * max(float(res.fun), 0.0)) <= 100.0 * self.solve_tol
        status = "converged" if (res.success or plateau or precise) else (
            "max_iter" if res.nit >= max_iter else str(res.message)
        )  # fmt: skip
        return res.x / d, status, int(res.nit), history

    # -- curvature and uncertainty ------------------------------------------------------

    def curvature(self, z, seed: int = 0) -> np.ndarray:
        """Diagonal of the data term's Gauss-Newton Hessian J^T J / norm in the variables z,
        by PROBES random sign vectors (module docstring), or exactly from an explicit
        Jacobian; exposures exactly."""
        values, s = self.split(z)
        if self.explicit is not None:
            diag = [sum(sk * sk * np.einsum("pgc,pgc->gc", J, J).ravel()
                        for sk, (_, J) in zip(s, self.explicit, strict=True))]  # fmt: skip
            for k, base in enumerate(self._explicit_images(z)):
                if self.exposure_free[k]:
                    diag.append([float(np.sum(base * base))])
            return np.concatenate(diag) / self.norm
        E, rho, B = self.solution(values)
        rng = np.random.default_rng(seed)
        probes = []
        base = []
        for (view, t, _), sk in zip(self.data, s, strict=True):
            base.append(float(np.sum(view.image(E, rho, B) ** 2)))  # also sets the view's state
            probes.append(sk * rng.choice([-1.0, 1.0], size=(len(t), PROBES * 3)))
        dE, drho, g = self._pull(probes, rho)  # (n, probe x RGB)
        g = g.reshape(-1, PROBES, 3).transpose(1, 0, 2)
        y = self._solve(g, rho, transpose=True, batch=PROBES)  # (PROBES, n, 3)
        y = y.transpose(1, 0, 2).reshape(self.patches.n, -1)
        dE, drho = y + dE, self._through_rho(y, B) + drho
        parts = []
        for b in self.blocks:
            v = dE * self.e_ref if b.quantity == "emission" else drho
            jt = b.gather(v)  # (G, PROBES x 3)
            parts.append((jt.reshape(b.groups, PROBES, 3) ** 2).mean(axis=1).ravel())
        parts.append(np.asarray(base)[self.exposure_free])
        return np.concatenate(parts) / self.norm

    def path_weights(self, z) -> list[float]:
        """The continuation path of prior weights, from lambda_0 where the prior outweighs
        the data: for smooth maps, SMOOTH_START times the weight at which the Laplacian's
        median diagonal equals the data Hessian's (curvatures balance on the median unknown;
        many unknowns are seen by few pixels, so balance there smooths too little to start
        from); for sparse maps, the smallest weight at which all-zero maps are optimal,
        max_i (-df/dz_i) / a_i (the lasso's lambda_max); for total variation, the weight at
        which its subgradient (at most sum_j l_ij per unknown) can cancel every unknown's data
        gradient; the largest where several are fitted."""
        kinds = np.concatenate(
            [np.full(3 * b.groups, kind) for b, kind in zip(self.blocks, self.kinds, strict=True)]
            + [np.full(int(self.exposure_free.sum()), "none")]
        )
        lam0 = np.finfo(float).tiny
        if np.any(kinds == "smooth"):
            m = kinds == "smooth"
            h, lap = self.curvature(z)[m], self.prior_diagonal()[m]
            balance = float(np.median(h[h > 0])) / float(np.median(lap[lap > 0]))
            lam0 = max(lam0, SMOOTH_START * balance)
        if np.any(kinds == "tv"):
            # The weight at which TV's subgradient (at most sum_j l_ij per unknown, where
            # neighbours are equal) can cancel the data gradient of every unknown: from
            # there a constant map is (nearly) stationary.
            m = kinds == "tv"
            _, g = self.objective(z, 0.0, "train")
            reach = np.concatenate([
                np.repeat(np.bincount(e[0], e[2], b.groups) + np.bincount(e[1], e[2], b.groups), 3)
                if e is not None else np.zeros(3 * b.groups)
                for b, e in zip(self.blocks, self.edges, strict=True)
            ] + [np.zeros(int(self.exposure_free.sum()))])  # fmt: skip
            ok = m & (reach > 0)
            if ok.any():
                lam0 = max(lam0, float(np.max(np.abs(g[ok]) / reach[ok])))
        if np.any(kinds == "sparse"):
            m = kinds == "sparse"
            zero = np.where(m, 0.0, z)
            _, g = self.objective(zero, 0.0, "train")
            _, a = self.prior(zero)
            lam0 = max(lam0, float(np.max(-g[m] / a[m])))
        return [lam0 * 10.0**-k for k in range(PATH_STAGES)]

    def prior_diagonal(self) -> np.ndarray:
        """Diagonal of the prior's Hessian in z (the smoothness Laplacian's; L1 has none)."""
        parts = []
        for b, lap, kind in zip(self.blocks, self.laplacians, self.kinds, strict=True):
            diag = lap.diagonal() if kind == "smooth" else np.zeros(b.groups)
            parts.append(np.repeat(diag, 3))
        parts.append(np.zeros(int(self.exposure_free.sum())))
        return np.concatenate(parts)

    def uncertainty(self, z, weight, seed):
        """(kind, 1 sigma of every block's unknowns) in physical units (module docstring):
        marginal, sigma^2 = s^2 (H^-1)_ii, where the images are linear in few unknowns;
        else conditional, sigma^2 = s^2 / H_ii; H = J^T J + norm * weight * (prior
        Hessian)."""
        values, s = self.split(z)
        E, rho, B = self.solution(values)
        m = sum(3 * len(t) for (_, t, _) in self.data)
        p = len(z)
        r2 = sum(
            float(np.sum((img - t) ** 2))
            for img, (_, t, _) in zip(self.images(E, rho, B, s), self.data, strict=True)
        )
        s2 = r2 / max(m - p, 1)  # residual variance per weighted pixel value
        if self.explicit is not None:
            h = self.gauss_newton(z, s)
            h = h + self.norm * weight * self.prior_hessian()
            variance = np.diag(np.linalg.pinv(h, hermitian=True))
            return "marginal", self.split(np.sqrt(s2 * np.maximum(variance, 0.0)))[0]
        h = self.norm * (self.curvature(z, seed) + weight * self.prior_diagonal())
        with np.errstate(divide="ignore"):
            sigma_z = np.where(h > 0, np.sqrt(s2 / np.where(h > 0, h, 1.0)), np.inf)
        return "conditional", self.split(sigma_z)[0]

    def gauss_newton(self, z, s) -> np.ndarray:
        """J^T J in the variables z, from the explicit Jacobian (``_explicit_jacobian``);
        the exposures' columns are the unscaled images."""
        groups = sum(b.groups for b in self.blocks)
        p = len(z)
        jtj = np.zeros((p, p))
        k_exposure = groups * 3
        free = np.flatnonzero(self.exposure_free)
        for k, (sk, (_, J), base) in enumerate(
            zip(s, self.explicit, self._explicit_images(z), strict=True)
        ):
            img = J * sk  # (pixels, groups, 3)
            for c in range(3):  # channels are independent: J is block diagonal in them
                idx = np.arange(groups) * 3 + c
                jtj[np.ix_(idx, idx)] += img[:, :, c].T @ img[:, :, c]
            if self.exposure_free[k]:
                e = k_exposure + int(np.searchsorted(free, k))  # (base: d image_k / d s_k)
                cross = np.einsum("pgc,pc->gc", img, base).ravel()
                jtj[e, : groups * 3] += cross
                jtj[: groups * 3, e] += cross
                jtj[e, e] += float(np.sum(base * base))
        return jtj

    def prior_hessian(self) -> np.ndarray:
        """The prior's Hessian in z, dense (smooth: the Laplacian in each channel; the L1
        and smoothed TV priors are taken as flat)."""
        p = sum(self.sizes) + int(self.exposure_free.sum())
        out, k = np.zeros((p, p)), 0
        for size, lap, kind in zip(self.sizes, self.laplacians, self.kinds, strict=True):
            if kind == "smooth":
                out[k : k + size, k : k + size] = np.kron(lap.toarray(), np.eye(3))
            k += size
        return out


def _plateau(history: list[float]) -> bool:
    """The objective fell by no more than PLATEAU of itself over the last WINDOW iterations."""
    return len(history) > WINDOW and history[-WINDOW - 1] - history[-1] <= PLATEAU * abs(
        history[-1]
    )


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
) -> MapFitResult:
    """Fit emission / reflectance per shape (``emission``, ``reflectance``: shape ids) and
    per patch (``emission_maps``, ``reflectance_maps``: shape ids, or a mapping of shape id
    to a texel grid (columns, rows) whose cells are the unknowns, or None for one per
    triangle), and with ``exposure="free"`` one exposure scale per target, to ``targets``
    (one (H, W, 3) linear image per sensor).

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
    patches = problem.patches
    specs = [
        ("emission", emission, False),
        ("emission", emission_maps, True),
        ("reflectance", reflectance, False),
        ("reflectance", reflectance_maps, True),
    ]
    blocks = tuple(
        make_block(patches, q, ids, per_patch=pp, grids=ids if isinstance(ids, Mapping) else None)
        for q, ids, pp in specs
        if len(tuple(ids))
    )
    if not blocks:
        raise DiffradError("nothing to fit: give emission / reflectance shape ids or maps")
    for q in ("emission", "reflectance"):
        seen = [s for b in blocks if b.quantity == q for s in b.shape_ids]
        twice = sorted({s for s in seen if seen.count(s) > 1})
        if twice:
            raise DiffradError(f"{q} of shape(s) {', '.join(twice)} fitted twice (map and value)")
    targets = _check_targets(problem, targets)
    masks = _check_masks(problem, mask)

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
    initial = []
    for b in blocks:
        values = patches.emission if b.quantity == "emission" else patches.reflectance
        x = b.mean(values, patches)
        given = initial_emission if b.quantity == "emission" else initial_reflectance
        for sid, v in (given or {}).items():
            if sid in b.shape_ids:
                x[b.group_shape == b.shape_ids.index(sid)] = np.broadcast_to(
                    np.asarray(v, dtype=np.float64), (3,)
                )
        if b.quantity == "reflectance":
            x = np.clip(x, 0.0, RHO_MAX)
        elif np.any(x < 0):
            raise DiffradError("initial emission must be >= 0")
        initial.append(x)
    e_ref = _emission_scale(
        problem, [x for b, x in zip(blocks, initial, strict=True) if b.quantity == "emission"]
    )
    kinds = tuple(prior_kind(b, prior) for b in blocks)
    model = _Model(problem, blocks, kinds, targets, masks, exposure_free, e_ref, solve_tol, rng)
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
        fits, rises, best = [], 0, math.inf
        for lam in model.path_weights(z):
            z, stage, nit, _ = model.minimise(
                z, lam, "train", PATH_MAX_ITER, f"prior {lam:.1e}", show_progress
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
        if any(p["status"] != "converged" for p in path[: k + 1]):
            notes.append(
                f"fits along the prior-weight path stop after {PATH_MAX_ITER} iterations; "
                "some did not converge, so the held-out errors that chose the weight are "
                "of unconverged fits"
            )

    z, status, nit, history = model.minimise(z, weight, "all", max_iter, "fit", show_progress)
    values, s = model.split(z)
    rel = model.errors(*model.solution(values), s)[2]
    kind, sigma = (
        model.uncertainty(z, weight, seed)
        if uncertainty
        else ("none", [np.full(x.shape, np.nan) for x in values])
    )
    return MapFitResult(
        blocks=blocks,
        values=tuple(values),
        initial=tuple(initial),
        uncertainty=tuple(sigma),
        uncertainty_kind=kind,
        exposure=s,
        exposure_fitted=exposure_free,
        prior=",".join(sorted(set(model.kinds) - {"none"})) or "none",
        prior_weight=weight,
        prior_chosen=chosen,
        prior_path=tuple(path),
        status=str(status),
        iterations=nit,
        evaluations=model.evaluations,
        solves=model.solves,
        seconds=time.perf_counter() - t0,
        relative_error=float(rel),
        residuals=int(sum(3 * len(t) for (_, t, _) in model.data)),
        history=tuple(history),
        notes=tuple(notes),
    )


def map_images(problem: FitProblem, result: MapFitResult, *, solve_tol: float = DEFAULT_SOLVE_TOL):
    """(radiosity (n, 3), [image per sensor, exposure applied]) of a map fit, in the fit's
    own camera model (gathered where the problem has gather cameras)."""
    patches = result.apply(problem.patches)
    radiosity, images = patch_images(problem, patches, solve_tol=solve_tol, method="bicgstab",
                                     exposure=result.exposure)  # fmt: skip
    if problem.gathers:
        images = [
            s
            * full_image(
                problem, k, patches.emission, patches.reflectance, radiosity, patches.irradiance
            )  # fmt: skip
            for k, s in enumerate(result.exposure)
        ]
    return radiosity, images
