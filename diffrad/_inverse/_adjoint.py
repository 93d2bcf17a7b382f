"""Derivatives of the radiosity solve in Dr.Jit: B(E, rho) with (I - diag(rho) F) B = E.

``radiosity(E, rho, operator)`` is one ``dr.CustomOp`` ("RadiositySolve"):

* eval: Jacobi, B <- E + rho * (F B), to a relative tolerance;
* forward: the tangent system (I - diag(rho) F) dB = dE + drho * (F B), by the same solver;
* backward: the adjoint system (I - diag(rho) F)^T lam = dL/dB, i.e.
  lam <- g + F^T (rho * lam), by the same solver on the transposed sparse structure (the CSR
  rows and columns swapped: (diag(rho) F)^T = F^T diag(rho)); then dL/dE = lam and
  dL/drho = lam * (F B).

The solver is ``RadiosityOperator.solve``: one routine for the primal, tangent and adjoint
systems, batched over right-hand sides (the JAX bridge solves a Jacobian's columns in one go).
Convergence of the transposed iteration: F^T diag(rho) has the spectrum of diag(rho) F, so
its spectral radius is < 1 and the iteration converges; unlike the primal one its max-norm
need not decrease monotonically (columns of F may sum to more than 1).

``method="unrolled"`` instead records K Jacobi iterations with Dr.Jit's AD (a reference for
the implicit derivative, and what one gets without a custom operation).

Per-shape parameters: ``ShapeMap`` says which patches take the value of which fitted shape;
``expand`` gathers per-shape values onto patches, so AD scatters patch gradients back onto
the shapes (``patches.shape`` gives each patch's shape).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._compute import FormFactors
from .._patches._mesh import Patches

METHODS = ("implicit", "unrolled")
PRECISIONS = ("float32", "float64")
DEFAULT_TOL = {"float32": 1e-6, "float64": 1e-12}
DEFAULT_MAX_ITER = 10_000


def array_types(precision: str):
    """(Float, Array3, UInt32) of the current Mitsuba variant (LLVM or CUDA) in ``precision``."""
    if precision == "float32":
        return mi.Float, mi.Array3f, mi.UInt32
    if precision == "float64":
        return mi.Float64, mi.Array3f64, mi.UInt32
    raise DiffradError(f"precision {precision!r}: choose one of {', '.join(PRECISIONS)}")


@dataclass(frozen=True)
class SolveStats:
    """How a (batched) Jacobi solve ended. ``delta``: the largest relative update
    max|x_new - x| / max|rhs| over the batch at the last iteration."""

    iterations: int
    delta: float
    status: str  # "converged", "max_iter" or "zero" (all right-hand sides are zero)
    transpose: bool
    batch: int

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "zero")


class RadiosityOperator:
    """F as Dr.Jit CSR arrays (and, by swapping rows and columns, F^T), built once per
    form factors, in float32 or float64. Vectors are Array3 of width ``batch * n``."""

    def __init__(self, ff: FormFactors, *, precision: str = "float64"):
        self.Float, self.Array3, self.UInt32 = array_types(precision)
        self.precision = precision
        self.n = ff.n
        self.nnz = ff.nnz
        self.rows = self.UInt32(ff.rows.astype(np.uint32))
        self.cols = self.UInt32(ff.indices.astype(np.uint32))
        self.vals = self.Float(ff.values)
        dr.eval(self.rows, self.cols, self.vals)

    # -- sparse products ----------------------------------------------------------------

    def _entries(self, batch: int):
        if batch == 1:
            return self.rows, self.cols, self.vals
        idx = dr.arange(self.UInt32, batch * self.nnz)
        e = idx % self.nnz
        offset = (idx // self.nnz) * self.n
        return (
            dr.gather(self.UInt32, self.rows, e) + offset,
            dr.gather(self.UInt32, self.cols, e) + offset,
            dr.gather(self.Float, self.vals, e),
        )

    def F(self, x, *, transpose: bool = False, batch: int = 1):
        """F x (or F^T x) for each of ``batch`` stacked vectors; differentiable in x."""
        rows, cols, vals = self._entries(batch)
        if transpose:
            rows, cols = cols, rows
        y = dr.zeros(self.Array3, batch * self.n)
        dr.scatter_reduce(dr.ReduceOp.Add, y, vals * dr.gather(self.Array3, x, cols), rows)
        return y

    def broadcast(self, rho, batch: int):
        """rho of width n (shared) or batch * n, as width batch * n."""
        width = dr.width(rho)
        if width == batch * self.n:
            return rho
        if width != self.n:
            raise DiffradError(f"rho has {width} entries: expected {self.n} or {batch * self.n}")
        if batch == 1:
            return rho
        return dr.gather(self.Array3, rho, dr.arange(self.UInt32, batch * self.n) % self.n)

    # -- the one iterative solver -------------------------------------------------------

    def _max_abs(self, x, batch: int) -> np.ndarray:
        """(batch, 3): max over patches of |x| per vector and channel."""
        a = np.abs(np.asarray(x.numpy(), dtype=np.float64)).reshape(3, batch, self.n)
        return a.max(axis=2).T

    def solve(
        self,
        rhs,
        rho,
        *,
        transpose: bool = False,
        tol: float | None = None,
        max_iter: int = DEFAULT_MAX_ITER,
        batch: int = 1,
    ):
        """x with (I - diag(rho) F) x = rhs, or (I - diag(rho) F)^T x = rhs (``transpose``).

        Jacobi: x <- rhs + rho * (F x), resp. x <- rhs + F^T (rho * x), from x = rhs, until
        max|x_new - x| <= tol * max|rhs| (max over patches) for every vector of the batch and
        every channel (the channels are independent systems). Returns (x, SolveStats).
        Inputs are detached: this is the primal solver, not an AD operation.
        """
        tol = DEFAULT_TOL[self.precision] if tol is None else tol
        if not (tol > 0):
            raise DiffradError(f"tol {tol}: must be positive")
        if not (isinstance(max_iter, int) and max_iter > 0):
            raise DiffradError(f"max_iter {max_iter}: must be a positive integer")
        rhs = self.Array3(dr.detach(rhs))
        rho = self.broadcast(self.Array3(dr.detach(rho)), batch)
        if dr.width(rhs) != batch * self.n:
            raise DiffradError(
                f"right-hand side has {dr.width(rhs)} entries: expected {batch * self.n}"
            )
        dr.eval(rhs, rho)
        scale = self._max_abs(rhs, batch)
        if not np.all(np.isfinite(scale)):
            raise DiffradError("right-hand side of the radiosity solve has NaN or inf")
        active = scale > 0
        if not np.any(active):
            return dr.zeros(self.Array3, batch * self.n), SolveStats(
                0, 0.0, "zero", transpose, batch
            )
        inv = np.where(active, 1.0 / np.where(active, scale, 1.0), 0.0)
        x = self.Array3(rhs)
        delta, status, it = np.inf, "max_iter", 0
        for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
            if transpose:
                x_new = rhs + self.F(rho * x, transpose=True, batch=batch)
            else:
                x_new = rhs + rho * self.F(x, batch=batch)
            change = dr.abs(x_new - x)
            dr.eval(x_new, change)  # one kernel for the step and its update
            delta = float(np.max(self._max_abs(change, batch) * inv))
            x = x_new
            if not np.isfinite(delta):
                raise DiffradError("the radiosity solve diverged (NaN or inf): is rho < 1?")
            if delta <= tol:
                status = "converged"
                break
        return x, SolveStats(it, delta, status, transpose, batch)


class RadiositySolve(dr.CustomOp):
    """B = (I - diag(rho) F)^-1 E with implicit forward and adjoint derivatives."""

    def eval(self, E, rho, operator: RadiosityOperator, tol, max_iter):
        self.op, self.tol, self.max_iter = operator, tol, max_iter
        self.rho = operator.Array3(rho)
        B, self.stats = operator.solve(E, rho, tol=tol, max_iter=max_iter)
        self.FB = operator.F(B)
        dr.eval(self.FB)
        self.tangent_stats = self.adjoint_stats = None
        return B

    def _grad(self, value):
        return value if isinstance(value, self.op.Array3) else dr.zeros(self.op.Array3, self.op.n)

    def forward(self):
        rhs = self._grad(self.grad_in("E")) + self._grad(self.grad_in("rho")) * self.FB
        dB, self.tangent_stats = self.op.solve(rhs, self.rho, tol=self.tol, max_iter=self.max_iter)
        self.set_grad_out(dB)

    def backward(self):
        lam, self.adjoint_stats = self.op.solve(
            self._grad(self.grad_out()),
            self.rho,
            transpose=True,
            tol=self.tol,
            max_iter=self.max_iter,
        )
        self.set_grad_in("E", lam)
        self.set_grad_in("rho", lam * self.FB)

    def name(self):
        return "RadiositySolve"


def radiosity(
    E,
    rho,
    operator: RadiosityOperator,
    *,
    method: str = "implicit",
    tol: float | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    iterations: int | None = None,
):
    """Differentiable B(E, rho) (Array3 per patch, in the operator's precision).

    ``method="implicit"``: the ``RadiositySolve`` custom operation (Jacobi to ``tol``;
    derivatives by the tangent and adjoint solves). ``method="unrolled"``: exactly
    ``iterations`` Jacobi steps B_{k+1} = E + rho * F B_k from B_0 = E, recorded by AD.
    """
    if method not in METHODS:
        raise DiffradError(f"method {method!r}: choose one of {', '.join(METHODS)}")
    E = operator.Array3(E)
    rho = operator.Array3(rho)
    for name, v in (("E", E), ("rho", rho)):
        if dr.width(v) != operator.n:
            raise DiffradError(f"{name} has {dr.width(v)} entries: expected {operator.n}")
    if method == "implicit":
        if iterations is not None:
            raise DiffradError("iterations= is for method='unrolled'; implicit uses tol=")
        return dr.custom(RadiositySolve, E, rho, operator, tol, max_iter)
    if not (isinstance(iterations, int) and iterations > 0):
        raise DiffradError(
            f"method='unrolled' needs iterations= a positive integer, not {iterations!r}"
        )
    B = E
    for _ in range(iterations):
        B = E + rho * operator.F(B)
        dr.eval(B)
    return B


# -- per-shape parameters -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ShapeMap:
    """Patches that take a per-shape value: ``patch_param[i]`` is the index (into
    ``shape_ids``) of the parameter patch i takes, or -1 where it keeps its own value."""

    shape_ids: tuple[str, ...]
    patch_param: np.ndarray  # (n,) int64

    @property
    def mask(self) -> np.ndarray:
        return self.patch_param >= 0

    def mean(self, values: np.ndarray, area: np.ndarray) -> np.ndarray:
        """(G, 3) area-weighted mean of per-patch ``values`` over each shape's patches."""
        g = len(self.shape_ids)
        m = self.mask
        idx, w = self.patch_param[m], area[m]
        total = np.bincount(idx, w, minlength=g)
        return (
            np.stack([np.bincount(idx, w * values[m, c], minlength=g) for c in range(3)], axis=1)
            / np.maximum(total, np.finfo(float).tiny)[:, None]
        )


def shape_map(patches: Patches, ids, *, front_only: bool = False) -> ShapeMap:
    """Map shape ``ids`` (in that order) to their patches; ``front_only`` leaves back sides
    out (an area emitter emits from its front only)."""
    ids = tuple(ids)
    known = {sid: k for k, sid in enumerate(patches.shape_ids)}
    for sid in ids:
        if sid not in known:
            raise DiffradError(
                f"unknown shape id {sid!r}; the scene has: {', '.join(patches.shape_ids)}"
            )
    if len(set(ids)) != len(ids):
        raise DiffradError(f"shape ids repeated: {', '.join(ids)}")
    lookup = np.full(len(patches.shape_ids), -1, dtype=np.int64)
    lookup[[known[s] for s in ids]] = np.arange(len(ids))
    param = lookup[patches.shape]
    if front_only:
        param = np.where(patches.patch_side > 0, param, -1)
    return ShapeMap(ids, param)


def expand(values, smap: ShapeMap, base, operator: RadiosityOperator):
    """Per-patch Array3: ``values[patch_param[i]]`` where mapped, else ``base[i]``.
    Differentiable in ``values`` (a gather: its adjoint scatter-adds patch gradients onto
    the shapes) and in ``base``."""
    idx = operator.UInt32(np.maximum(smap.patch_param, 0).astype(np.uint32))
    picked = dr.gather(operator.Array3, operator.Array3(values), idx)
    mask = dr.mask_t(operator.Float)(smap.mask)
    return dr.select(mask, picked, operator.Array3(base))
