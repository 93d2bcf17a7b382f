"""The forward model of every fit: unknowns -> images, with derivatives.

The unknowns are ``Block``s (``_unknowns``: per-shape values, per-patch maps, texel grids)
plus an exposure per target. The model image of target k is s_k (P_k B + bg_k), B the
solution of (I - diag(rho) F) B = E + rho H (H: the direct light of non-area emitters), P_k
the camera map (``PixelMap``: scipy.sparse over the target's selected pixels, each row times
sqrt of its weight), s_k the exposure; with gather cameras P_k B is the gathered view's
W L, L_g = E_i(g) + rho_i(g) (G_g [B; E] + D_g E + H_i(g)) (``GatherView``), whose pullback
adds direct parts to the derivatives by E and rho.

Every solve is ``Solves``: one batched float64 primal or adjoint solve on
``RadiosityOperator`` (the adjoint on F's sorted transpose), numpy in and out. To Dr.Jit's
autodiff the solve is the one ``dr.CustomOp`` ``RadiositySolve`` (``radiosity``); to JAX it
is ``_jax.JaxRadiosity`` (one ``pure_callback``). The fitting strategies use the model:
variable projection (``_fit``) its camera maps and batched solves, L-BFGS-B (``_mapfit``)
``ForwardModel.objective``, optimistix (``_fit``) the JAX bridge.

``ForwardModel``'s objective is

    f(z) = 1/2 sum_k ||sqrt(w_k) (s_k (P_k B + bg_k) - t_k)||^2 / sum_k ||sqrt(w_k) t_k||^2
           + lambda * sum_(map blocks) R(z)

(a relative squared error, so lambda has no units; R: ``_unknowns``). ``jvp`` is the
Jacobian's product with a direction (one tangent solve, (I - diag(rho) F) dB = dE +
drho (F B + H)); the objective's gradient is its transpose's (the VJP), one adjoint solve,
never a Jacobian:

    y = (I - diag(rho) F)^-T sum_k s_k P_k^T r_k,   df/dE = y,   df/drho = y (F B + H),
    df/ds_k = r_k . (P_k B + bg_k).

Linear problems: where every fitted quantity is an emission, the images are affine in the
unknowns, image_k = s_k (c_k + J_k z). With at most EXPLICIT_MAX groups J_k is built once,
from one batched solve of one right-hand side per group, and the objective and its gradient
are then products with it: no solve per evaluation.

Uncertainty: with that explicit Jacobian, marginal 1-sigma errors s sqrt((H^-1)_ii),
H = J^T J + (prior Hessian); otherwise conditional 1-sigma errors s / sqrt(H_ii), H the
Gauss-Newton Hessian of the objective, s^2 the residual variance (a lower bound on the
marginal error). diag(J^T J) comes from PROBES random sign vectors u in pixel space,
E[(J^T u)_i^2] = sum_p J_pi^2, in one batched adjoint solve (relative error sqrt(2 / PROBES)
of the variance).
"""

from __future__ import annotations

import math
import threading

import drjit as dr
import numpy as np
import scipy.sparse as sp

from .._core._errors import DiffradError
from .._render._camera import CameraWeights
from .._render._gather_camera import GatherCamera
from .._solvers._hierarchical import operator_for
from .._solvers._operator import DEFAULT_MAX_ITER, OPERATOR_METHODS, RadiosityOperator
from . import _distributed
from ._unknowns import adjacency, apply_blocks, light_parts, smoothness_matrix, total_variation

RHO_MAX = 0.999  # upper bound of a fitted reflectance: [0, 1) with margin for the solve
EXPOSURE_MIN = 1e-9
HOLDOUT = 8  # one pixel in HOLDOUT is held out to choose the prior weight
PROBES = 32
EXPLICIT_MAX = 256  # emission groups up to which J is explicit (objective, marginal sigma)
EXPLICIT_BYTES = 2**30  # ... and whose explicit J takes at most this much memory
TV_DELTA = 1e-3  # the total variation's smoothing, in the unknowns' units (E / e_ref, rho)


# ---------------------------------------------------------------------------------------------
# The solve: batched on the host, and as a Dr.Jit custom operation


class Solves:
    """Batched float64 solves of (I - diag(rho) F) x = rhs or its transpose, numpy in and
    out: rhs and x0 (k, n, 3) or (n, 3), rho (n, 3) shared by the k systems or (k, n, 3).
    Every solve's ``SolveStats`` is kept; one that misses ``tol`` raises (``check``). Inside
    ``_distributed.solves_on_cluster`` a call of many right-hand sides is solved in blocks of
    columns on the cluster's workers, with the same solver, tolerance and start."""

    def __init__(self, form_factors, *, tol: float, method: str = "bicgstab",
                 max_iter: int = DEFAULT_MAX_ITER, check: bool = True):  # fmt: skip
        if method not in OPERATOR_METHODS:
            raise DiffradError(f"solver {method!r}: choose one of {', '.join(OPERATOR_METHODS)}")
        self.op = operator_for(form_factors, precision="float64")
        self.form_factors = form_factors  # (what a cluster's workers are sent)
        self.n = form_factors.n
        self.tol, self.method, self.max_iter, self.check = tol, method, max_iter, check
        self.stats: list = []
        self.lock = threading.Lock()  # XLA may run host callbacks on its own threads

    @property
    def solves(self) -> int:
        return len(self.stats)

    @property
    def iterations(self) -> int:
        return int(sum(s.iterations for s in self.stats))

    def __call__(self, rhs, rho, *, transpose=False, x0=None, tol=None) -> np.ndarray:
        tol = self.tol if tol is None else tol
        options = dict(transpose=transpose, tol=tol, max_iter=self.max_iter, method=self.method)
        cluster = _distributed.active()
        with self.lock:
            if (cluster is not None and rhs.ndim == 3
                    and cluster.takes(rhs.shape[0], self.form_factors)):  # fmt: skip
                x, stats = _distributed.solve_on_cluster(cluster, self.form_factors, rhs, rho,
                                                         x0=x0, **options)  # fmt: skip
            else:
                x, stats = _distributed.batched_solve(self.op, rhs, rho, x0=x0, **options)
            self.stats.append(stats)
        if self.check and not stats.converged:
            raise DiffradError(
                f"a radiosity solve of the fit did not converge (residual {stats.delta:.1e} "
                f"> {tol:g})"
            )
        return x

    def F(self, B: np.ndarray) -> np.ndarray:  # noqa: N802 (the matrix)
        """F B, (n, 3)."""
        return self.op.to_numpy(self.op.F(self.op.vector(B)))


class RadiositySolve(dr.CustomOp):
    """B = (I - diag(rho) F)^-1 E in Dr.Jit, with implicit derivatives: the tangent system
    (I - diag(rho) F) dB = dE + drho (F B), and the adjoint (I - diag(rho) F)^T lam = dL/dB
    (on the transposed sparse structure), dL/dE = lam, dL/drho = lam (F B); all three by
    ``RadiosityOperator.solve`` (``solver``: "jacobi" or "bicgstab")."""

    def eval(self, E, rho, operator: RadiosityOperator, tol, max_iter, solver="jacobi"):
        self.op, self.rho = operator, operator.Array3(rho)
        self.kw = dict(tol=tol, max_iter=max_iter, method=solver)
        B, self.stats = operator.solve(E, rho, **self.kw)
        self.FB = operator.F(B)
        dr.eval(self.FB)
        self.tangent_stats = self.adjoint_stats = None
        return B

    def _grad(self, value):
        return value if isinstance(value, self.op.Array3) else dr.zeros(self.op.Array3, self.op.n)

    def forward(self):
        rhs = self._grad(self.grad_in("E")) + self._grad(self.grad_in("rho")) * self.FB
        dB, self.tangent_stats = self.op.solve(rhs, self.rho, **self.kw)
        self.set_grad_out(dB)

    def backward(self):
        g = self._grad(self.grad_out())
        lam, self.adjoint_stats = self.op.solve(g, self.rho, transpose=True, **self.kw)
        self.set_grad_in("E", lam)
        self.set_grad_in("rho", lam * self.FB)

    def name(self):
        return "RadiositySolve"


def radiosity(E, rho, operator: RadiosityOperator, *, method: str = "implicit",
              tol: float | None = None, max_iter: int = DEFAULT_MAX_ITER,
              iterations: int | None = None, solver: str = "jacobi"):  # fmt: skip
    """Differentiable B(E, rho) (Array3 per patch, in the operator's precision).

    ``method="implicit"``: the ``RadiositySolve`` custom operation, to ``tol``.
    ``method="unrolled"``: exactly ``iterations`` Jacobi steps B_{k+1} = E + rho F B_k from
    B_0 = E, recorded by AD (a reference for the implicit derivative)."""
    if method not in ("implicit", "unrolled"):
        raise DiffradError(f"method {method!r}: choose one of implicit, unrolled")
    if solver not in OPERATOR_METHODS:
        raise DiffradError(f"solver {solver!r}: choose one of {', '.join(OPERATOR_METHODS)}")
    E, rho = operator.Array3(E), operator.Array3(rho)
    for name, v in (("E", E), ("rho", rho)):
        if dr.width(v) != operator.n:
            raise DiffradError(f"{name} has {dr.width(v)} entries: expected {operator.n}")
    if method == "implicit":
        if iterations is not None:
            raise DiffradError("iterations= is for method='unrolled'; implicit uses tol=")
        return dr.custom(RadiositySolve, E, rho, operator, tol, max_iter, solver)
    if not (isinstance(iterations, int) and iterations > 0):
        raise DiffradError(
            f"method='unrolled' needs iterations= a positive integer, not {iterations!r}"
        )
    B = E
    for _ in range(iterations):
        B = E + rho * operator.F(B)
        dr.eval(B)
    return B


# ---------------------------------------------------------------------------------------------
# The camera map and the views


class PixelMap:
    """P over some pixels: one scipy.sparse matrix for all channels, or one per channel where
    a coloured texture's detail weighs them apart. ``P @ X`` and ``P.rmatmul(R)`` take
    (rows, 3) or (rows, 3 k) for k probes (channels innermost)."""

    def __init__(self, mats):
        self.mats = list(mats)

    def __matmul__(self, X):
        if len(self.mats) == 1:
            return self.mats[0] @ X
        return np.stack([m @ X[:, c] for c, m in enumerate(self.mats)], axis=1)

    def rmatmul(self, r):
        if len(self.mats) == 1:
            return self.mats[0].T @ r
        out = np.empty((self.mats[0].shape[1], r.shape[1]))
        for c, m in enumerate(self.mats):
            out[:, c::3] = m.T @ r[:, c::3]
        return out


def _rows(weight):
    w = weight.ravel()
    sel = np.flatnonzero(w > 0)
    return sel, np.sqrt(w[sel])


def pixel_system(cam: CameraWeights, target: np.ndarray, weight: np.ndarray, n: int):
    """(P, background, target) over the pixels of weight > 0, each row times sqrt(weight):
    the weighted least-squares rows of one sensor."""
    sel, sw = _rows(weight)
    local = np.full(cam.height * cam.width, -1)
    local[sel] = np.arange(len(sel))
    pix, patch, wgt = cam.matrix_entries()
    keep = local[pix] >= 0
    rows = local[pix[keep]]
    wgt = wgt[keep] * (sw[rows] if wgt.ndim == 1 else sw[rows, None])
    P = PixelMap(sp.csr_matrix((wc, (rows, patch[keep])), shape=(len(sel), n))
                 for wc in (wgt.T if wgt.ndim == 2 else [wgt]))  # fmt: skip
    return P, _selected(cam.background, sel, sw), target.reshape(-1, 3)[sel] * sw[:, None]


def _selected(image, sel, sw):
    if image is None:
        return np.zeros((len(sel), 3))
    return image.reshape(-1, 3)[sel] * sw[:, None]


def _tile(a: np.ndarray, k: int) -> np.ndarray:
    """(m, 3) -> (m, 3 k), channels innermost (k probes of the same values)."""
    return a if k == 1 else np.tile(a, (1, k))


class PlainView:
    """image = P B + bg over a target's selected pixels; ``push`` is d image along (dE,
    drho, dB), ``pull(r)`` gives (dE, drho, dB) of r . image (None where the image does not
    depend on it)."""

    sky = 1.0  # the strength of the sky in bg, where an emitter block fits it

    def __init__(self, cam, target, weight, n: int):
        self.P, self.bg, self.target = pixel_system(cam, target, weight, n)

    def image(self, E, rho, B):
        return self.P @ B + self.bg * self.sky

    def push(self, dE, drho, dB):
        return self.P @ dB

    def pull(self, r, rho):
        return None, None, self.P.rmatmul(r)


class GatherView:
    """image = W L + bg over a target's selected pixels (module docstring)."""

    def __init__(self, gc: GatherCamera, target, weight, n: int, H: np.ndarray | None):
        sel, sw = _rows(weight)
        self.W = PixelMap(sp.diags(sw) @ m[sel] for m in gc.weight)
        self.gc, self.G = gc, PixelMap(gc.gather)  # G: its transpose, for the pullback
        self.D, self.emitters, self.gp = gc.direct, gc.emitters, gc.group_patch
        groups = len(self.gp)
        self.S = sp.csr_matrix((np.ones(groups), (self.gp, np.arange(groups))), shape=(n, groups))
        self.n, self.H = n, H
        self.bg = _selected(gc.background, sel, sw)
        self.target = target.reshape(-1, 3)[sel] * sw[:, None]
        self._refl = None

    def image(self, E, rho, B):
        self._refl = refl = self.gc.reflected(B, E, self.H)  # (G, 3): G X + D E + H
        self._rho = rho
        return self.W @ (E[self.gp] + rho[self.gp] * refl) + self.bg

    def push(self, dE, drho, dB):
        """d image along (dE, drho, dB) at the last ``image``'s E, rho and B."""
        gp, d_refl = self.gp, self.gc.reflected(dB, dE, None)  # G [dB; dE] + D dE
        return self.W @ (dE[gp] + drho[gp] * self._refl + self._rho[gp] * d_refl)

    def pull(self, r, rho):
        """(dE, drho, dB) of r . image at the last ``image``'s E and B."""
        k = r.shape[1] // 3
        u = self.W.rmatmul(r)  # (G, 3 k): d(r . image) / dL
        v = u * _tile(rho[self.gp], k)  # ... / d(G X)
        dX = self.G.rmatmul(v)  # (2 n, 3 k)
        dE = self.S @ u + dX[self.n :]
        if self.D is not None:
            dE[self.emitters] += self.D.T @ v
        drho = self.S @ (u * _tile(self._refl, k))
        return dE, drho, dX[: self.n]


def views(problem, targets, masks, H):
    """One view per target: gathered where the problem has gather cameras, else plain."""
    n = problem.patches.n
    if problem.gathers:
        return [GatherView(g, t, m, n, H)
                for g, t, m in zip(problem.gathers, targets, masks, strict=True)]  # fmt: skip
    return [PlainView(c, t, m, n) for c, t, m in zip(problem.cameras, targets, masks, strict=True)]


# ---------------------------------------------------------------------------------------------
# The model


class ForwardModel:
    """Images of the unknowns z (blocks' values, emission divided by ``e_ref``, then the free
    exposures), the objective and its adjoint gradient (module docstring)."""

    def __init__(self, problem, blocks, kinds, targets, masks, exposure_free, e_ref, solve_tol,
                 rng, solver="bicgstab"):  # fmt: skip
        patches = problem.patches
        self.patches, self.blocks = patches, blocks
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
        # (after the camera maps)
        self.solve = Solves(problem.form_factors, tol=solve_tol, method=solver)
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
        # An emitter block (at most one): its index, the H_l of its lights, H without them,
        # which is the sky; H_now: the direct light at the last solution's strengths.
        self.light, self.H_now = None, self.H
        for i, b in enumerate(blocks):
            if b.quantity == "emitter":
                if problem.gathers:
                    raise DiffradError("emitters' strengths are fitted in the plain view: "
                                       "final_gather 0")  # fmt: skip
                self.light = (i, *light_parts(patches, b))
        self.evaluations = 0
        # curvature's estimates by seed, where they do not depend on z (``curvature``)
        self._curvatures: dict[int, np.ndarray] = {}
        self.X = self.dB = None  # the last columns' and tangents' solutions: their next start
        self._explicit = self._linear() or None  # (built at its first use)

    # -- the linear unknowns' columns; the explicit Jacobian of a linear problem --------

    def _linear(self) -> bool:
        groups = sum(b.groups for b in self.blocks)
        pixels = sum(len(t) for (_, t, _) in self.data)
        return (
            all(b.quantity != "reflectance" for b in self.blocks)
            and groups <= EXPLICIT_MAX
            and pixels * groups * 3 * 8 <= EXPLICIT_BYTES
        )

    def columns(self, values):
        """The images' affine part in the linear unknowns (emission and emitter blocks, in
        physical units) at the reflectance blocks' ``values``: per target (c_k, J_k (pixels,
        groups, 3)) with image_k = s_k (c_k + J_k x), x the linear blocks' values in order
        (an emitter's column: the image of its area emission and rho H_l, plus the sky for
        the environment); one batched solve of a right-hand side per group, warm-started
        from the last call's (``self.X``: the solutions, c's first)."""
        n = self.patches.n
        pairs = zip(self.blocks, values, strict=True)
        E, rho = self.sources([x if b.quantity == "reflectance" else 0 * x for b, x in pairs])
        units, sky = [], []  # sky: the column of the environment's strength, if fitted
        for b in self.blocks:
            if b.quantity == "emission":
                units.append(np.repeat(b.matrix(n).toarray().T[:, :, None], 3, axis=2))
            elif b.quantity == "emitter":
                _, parts, _, env = self.light
                sky = sum(len(u) for u in units) + np.flatnonzero(env)
                area = np.zeros((b.groups, n, 3))
                area[b.entry_group, b.entry_patch] = self.patches.emission[b.entry_patch]
                units.append(area + rho * parts)
        units = np.concatenate(units) if units else np.zeros((0, n, 3))
        rhs = np.concatenate([(E + rho * self.H_now)[None], units])
        lit = rhs.any(axis=(1, 2))  # (a source of zero, c's where nothing else emits: B = 0)
        X = np.zeros_like(rhs)
        x0 = None if self.X is None else self.X[lit]
        X[lit] = self.solve(rhs[lit], rho, x0=x0) if lit.any() else X[lit]
        self.X = X
        zero, out = np.zeros((n, 3)), []
        for view, _, _ in self.data:
            # c (also the state a gathered view's push reads; P 0 of a plain view skipped)
            gather = isinstance(view, GatherView)
            c = view.image(E, rho, self.X[0]) if lit[0] or gather else view.bg * view.sky
            J = np.zeros((len(c), len(units), 3))
            for g, (u, x) in enumerate(zip(units, self.X[1:], strict=True)):
                J[:, g] = view.push(u, zero, x)  # the image is affine in (E, B)
            J[:, sky] += view.bg[:, None]
            out.append((c, J))
        return out

    @property
    def explicit(self):
        """Per target (c_k, J_k) of ``columns`` in z's units where the images are linear in
        few unknowns (emission and emitters' strengths only, at most EXPLICIT_MAX groups),
        else None."""
        if self._explicit is True:
            self._explicit = self._explicit_jacobian()
        return self._explicit

    def _explicit_jacobian(self):
        e = [self.e_ref if b.quantity == "emission" else 1.0 for b in self.blocks]
        unit = np.repeat(e, [b.groups for b in self.blocks])
        zero = [np.zeros((b.groups, 3)) for b in self.blocks]
        return [(c, J * unit[:, None]) for c, J in self.columns(zero)]

    def _explicit_images(self, z) -> list[np.ndarray]:
        """Per target, c_k + J_k z: its image before the exposure, from the explicit J."""
        x = z[: sum(self.sizes)].reshape(-1, 3)
        return [c + np.einsum("pgc,gc->pc", J, x) for c, J in self.explicit]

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
            hi.append(np.full(size, RHO_MAX if b.quantity == "reflectance" else np.inf))
        ne = int(self.exposure_free.sum())
        lo.append(np.full(ne, EXPOSURE_MIN))
        hi.append(np.full(ne, np.inf))
        import scipy.optimize  # here: ~0.2 s of import that a per-shape fit never needs

        return scipy.optimize.Bounds(np.concatenate(lo), np.concatenate(hi))

    # -- solves -------------------------------------------------------------------------

    @property
    def solves(self) -> int:
        return self.solve.solves

    def jvp(self, z, dz, *, state=None, tol=None) -> list[np.ndarray]:
        """The Jacobian's product: per target, d image_k along dz (pixels, 3), or along each
        row of dz (k, p) (k, pixels, 3), by one batched tangent solve (I - diag(rho) F) dB =
        dE + drho (F B + H) + rho dH, warm-started from the last; ``state``: z's (E, rho, B)
        where it is known (no primal solve)."""
        values, s = self.split(z)
        E, rho, B = self.solution(values) if state is None else state
        reflected = self.solve.F(B) + self.H_now
        dirs = [self._direction(d) for d in np.atleast_2d(dz)]
        rhs = np.stack([dE + drho * reflected + rho * dH for dE, drho, dH, _, _ in dirs])
        x0 = self.dB if self.dB is not None and self.dB.shape == rhs.shape else None
        self.dB = self.solve(rhs, rho, x0=x0, tol=tol)
        out = []
        for k, ((view, _, _), sk) in enumerate(zip(self.data, s, strict=True)):
            # The image: d image / d s_k, and the state a gathered view's push reads.
            gather = isinstance(view, GatherView)
            base = view.image(E, rho, B) if gather or self.exposure_free[k] else 0.0
            along = zip(dirs, self.dB, strict=True)
            out.append(np.stack([sk * (view.push(dE, drho, db) + dsky * view.bg) + ds[k] * base
                                 for (dE, drho, _, dsky, ds), db in along]))  # fmt: skip
        return out if np.ndim(dz) == 2 else [o[0] for o in out]

    def _direction(self, dz):
        """(dE, drho, dH, dsky, ds) of a direction dz in z."""
        n = self.patches.n
        ds = np.zeros(len(self.data))
        ds[self.exposure_free] = dz[sum(self.sizes) :]
        dE, drho, dH, dsky = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), 0.0
        for b, dx in zip(self.blocks, self.split(dz)[0], strict=True):  # (values' part only)
            if b.quantity == "emitter":  # strengths: an area emitter's E, the others' H
                _, parts, _, sky = self.light
                dE[b.entry_patch] += dx[b.entry_group] * self.patches.emission[b.entry_patch]
                dH, dsky = np.einsum("knc,kc->nc", parts, dx), dx[sky].sum(axis=0)
                continue
            part = b.matrix(n) @ dx  # the block's patches take M x: M dx along dx
            dE, drho = (dE + part, drho) if b.quantity == "emission" else (dE, drho + part)
        return dE, drho, dH, dsky, ds

    def sources(self, values):
        """(E, rho) of the blocks' values, the emitters at their strengths (which also set
        H_now and the views' sky)."""
        E, rho = apply_blocks(self.patches, self.blocks, values)
        if self.light is not None:  # the emitters at their strengths x
            i, parts, rest, sky = self.light
            b, x = self.blocks[i], values[i]
            E = E.copy()
            E[b.entry_patch] *= x[b.entry_group]
            self.H_now = rest + np.einsum("knc,kc->nc", parts, x)
            for view, _, _ in self.data:
                view.sky = x[sky][0] if sky.any() else 1.0
        return E, rho

    def solution(self, values):
        E, rho = self.sources(values)
        return E, rho, self.solve(E + rho * self.H_now, rho, x0=self.B)

    def _reflected(self, B):
        """F B + H, what d rho multiplies in the tangent source (None without a fitted
        reflectance: one sparse product per evaluation saved)."""
        if not any(b.quantity == "reflectance" for b in self.blocks):
            return None
        return self.solve.F(B) + self.H_now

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
        """f(z) and its gradient; ``subset``: "train" or "all" pixels. Through the explicit
        Jacobian where there is one (products, no solve), else one solve and one adjoint."""
        values, s = self.split(z)
        self.evaluations += 1
        if self.explicit is not None:
            bases = self._explicit_images(z)
        else:
            E, rho, B = self.solution(values)
            self.B = B
            bases = [view.image(E, rho, B) for view, _, _ in self.data]
        norm, loss, ds, residuals = self.norms[subset], 0.0, np.zeros(len(self.data)), []
        for k, ((_, t, train), sk, base) in enumerate(zip(self.data, s, bases, strict=True)):
            r = sk * base - t
            if subset == "train":
                r = r * train[:, None]
            loss += 0.5 * float(np.sum(r * r))
            residuals.append(sk * r / norm)
            ds[k] = float(np.sum(r * base))
        if self.explicit is not None:
            pairs = zip(self.explicit, residuals, strict=True)
            grad = sum(np.einsum("pgc,pc->gc", J, r).ravel() for (_, J), r in pairs)
        else:
            grad = np.concatenate([g.ravel() for g in self.vjp(E, rho, B, residuals)])
        loss, grad = loss / norm, np.concatenate([grad, ds[self.exposure_free] / norm])
        if weight > 0:
            rv, rg = self.prior(z)
            loss, grad = loss + weight * rv, grad + weight * rg
        return loss, grad

    def vjp(self, E, rho, B, residuals) -> list[np.ndarray]:
        """Per block, (G, 3 m) d(sum_k r_k . image_k) / d(its values in z) at (E, rho, B) for
        residuals r_k (pixels, 3 m) of m probes (channels innermost), after each view's
        ``image`` at them: one batched adjoint solve (module docstring), warm-started."""
        m = residuals[0].shape[1] // 3
        dE, drho, g = self._pull(residuals, rho)
        x0 = self.y if m == 1 else None
        y = self.solve(g.reshape(-1, m, 3).transpose(1, 0, 2), rho, transpose=True, x0=x0)
        self.y = y if m == 1 else self.y
        y = y.transpose(1, 0, 2).reshape(self.patches.n, -1)
        dE, drho = y + dE, self._through_rho(y, B) + drho
        out = []
        for b in self.blocks:
            if b.quantity == "emitter":
                out.append(self._strengths(b, dE, y, rho, residuals))
            else:
                out.append(
                    b.gather(dE) * self.e_ref if b.quantity == "emission" else b.gather(drho)
                )
        return out

    def _pull(self, residuals, rho):
        """Sum over the targets of each view's (dE, drho, dB) of r . image, (n, 3 k)."""
        total = [0.0, 0.0, 0.0]
        for (view, _, _), r in zip(self.data, residuals, strict=True):
            for i, part in enumerate(view.pull(r, rho)):
                if part is not None:
                    total[i] = total[i] + part
        shape = (self.patches.n, residuals[0].shape[1])
        return [np.zeros(shape) if isinstance(t, float) else t for t in total]

    def _strengths(self, b, dE, y, rho, residuals):
        """(G, 3 k) d(r . image) / d(the emitters' strengths) for k probes (channels
        innermost): through an area emitter's E, the others' rho H_l, the sky's bg."""
        n, k = self.patches.n, y.shape[1] // 3
        _, parts, _, sky = self.light
        out = b.gather(dE * _tile(self.patches.emission, k))
        ry = (y * _tile(rho, k)).reshape(n, k, 3)
        out = out + np.einsum("gnc,npc->gpc", parts, ry).reshape(len(parts), 3 * k)
        for (view, _, _), r in zip(self.data, residuals, strict=True):
            out[sky] += np.sum(r * _tile(view.bg, k), axis=0)
        return out

    def _through_rho(self, y, B):
        """y (F B + H): the adjoint's part of d/d rho (0 without a fitted reflectance)."""
        fb = self._reflected(B)
        return 0.0 if fb is None else y * _tile(fb, y.shape[1] // 3)

    # -- curvature and uncertainty ------------------------------------------------------

    def curvature(self, z, seed: int = 0) -> np.ndarray:
        """Diagonal of the data term's Gauss-Newton Hessian J^T J / norm in the variables z,
        by PROBES random sign vectors (module docstring), or exactly from an explicit
        Jacobian; exposures exactly."""
        values, s = self.split(z)
        if self.explicit is not None:
            return np.diag(self.gauss_newton(z, s)) / self.norm
        # Without a fitted reflectance or a free exposure the images are linear in z, so J
        # and its probes' estimate are the same at every z: the estimate of a seed is made
        # once (the path's stages, the final fit and the 1 sigma share it): what each call
        # would make (the same probes, the same solve from no start) up to rounding.
        fixed = not self.exposure_free.any() and not any(
            b.quantity == "reflectance" for b in self.blocks
        )
        if fixed and seed in self._curvatures:
            return self._curvatures[seed].copy()
        E, rho, B = self.solution(values)
        rng = np.random.default_rng(seed)
        probes = []
        base = []
        for (view, t, _), sk in zip(self.data, s, strict=True):
            base.append(float(np.sum(view.image(E, rho, B) ** 2)))  # also sets the view's state
            probes.append(sk * rng.choice([-1.0, 1.0], size=(len(t), PROBES * 3)))
        parts = [np.asarray(base)[self.exposure_free]]
        for b, jt in zip(self.blocks, self.vjp(E, rho, B, probes), strict=True):
            parts.insert(-1, (jt.reshape(b.groups, PROBES, 3) ** 2).mean(axis=1).ravel())
        out = np.concatenate(parts) / self.norm
        if fixed:
            self._curvatures[seed] = out.copy()
        return out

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
        r2 = self.errors(E, rho, B, s)[2] * self.norm
        s2 = r2 / max(m - len(z), 1)  # residual variance per weighted pixel value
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
        """J^T J in the variables z, from the explicit Jacobian (``explicit``);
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
