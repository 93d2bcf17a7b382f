"""Krylov solvers of (I - diag(rho) F) x = b, or of its transpose, in Dr.Jit: methods ``cg`` and
``bicgstab``, batched over right-hand sides and colour channels like
``RadiosityOperator.solve`` (each vector and channel is an independent system).

**bicgstab** (van der Vorst 1992) works on any F as stored (Monte-Carlo, mirror world, per
channel) and on the transposed system (x - F^T (rho x), the adjoint); two sparse products per
iteration, no preconditioner. A breakdown (shadow residual orthogonal to the residual, or
omega = 0) restarts that system's shadow residual on the device.

**cg** needs a symmetric positive definite form. With D = diag(A / rho) and A F symmetric,
D (I - diag(rho) F) = D - A F is symmetric, and positive definite exactly when the largest
eigenvalue of diag(rho) F is below 1 (diag(rho) F is similar to the symmetric
D^-1/2 (A F) D^-1/2, so its eigenvalues are real): the condition for the system to be
solvable at all. Patches with rho_i = 1 are fine (D_ii = A_i); patches with rho_i = 0 are
eliminated: their equation is B_i = S_i exactly. Starting from B = S makes their residual
zero, their weight D_ii is set to 0, and every search direction stays zero there, so CG runs
on the remaining rows (on which the principal submatrix of D - A F is SPD). Preconditioned
by D itself, the iteration is written in terms of the unscaled residual s = b - (I - rho F) x
(z = D^-1 D s = s), so only the weights w = A / rho enter its inner products. A Monte-Carlo F
is not reciprocal (A_i F_ij != A_j F_ji), so CG runs on the symmetrised
F~ = A^-1 (A F + (A F)^T) / 2 (``RadiosityOperator(..., area=...)``): a *different* system,
whose solution differs from the stored one's by the non-reciprocity of F. If p^T (D - A F~) p
<= 0 for a search direction, the symmetrised system is not positive definite (symmetrising
can push the largest eigenvalue of diag(rho) F~ above 1 in a closed scene with rho near 1:
its area-weighted row sums average exactly 1 but scatter around it) and CG stops with status
"indefinite".

**Stopping rule.** Both stop on the *true* relative residual of the system they solve,

    max_i |b_i - x_i + rho_i sum_j F_ij x_j| / scale   <= tol     (primal; transposed alike)

per system (vector and channel), with ``scale`` the system's max|b| (or a common scale given by
the caller: the forward solve uses max|S| over all channels, as ``relative_residual``). The
recursive residual of the iteration is only a trigger: when it meets tol for every system, the
true residual is evaluated (one more product) on the ``exact`` operator, which holds the same
matrix in float64. Systems that miss tol restart from the true residual, so the iteration is
iterative refinement: corrections are solved in the working precision and accumulated in
``exact``'s. In float32 that reaches float64-level residuals, which float32 alone cannot: its
rounding of r = b - (I - rho F) x is about u32 max|x|, i.e. u32 / (1 - rho) relative in a
closed box. Refinement stops as "stagnated" when three checks in a row fail to halve the best
true residual, and as "max_iter" after ``max_iter`` iterations.

Inner products and norms reduce on the device (``dr.block_sum``, ``dr.block_reduce``, in
float64); the one host read per iteration is the vector of relative residuals, one number per
system.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress

KRYLOV_METHODS = ("cg", "bicgstab")
STAGNATION_CHECKS = 3  # true-residual checks in a row without halving the best: stagnated
BREAKDOWN = 1e-30  # |<r^, r>| <= BREAKDOWN ||r^|| ||r||: restart the shadow residual
# One refinement step reduces the residual by at most this before its true residual is checked:
# a float32 correction is accurate to about u32 kappa, no more (u32 = 6e-8), a float64 one to
# u64 kappa; the recursive residual goes on shrinking past that, the true one does not.
REDUCTION = {"float32": 1e-5, "float64": 1e-10}
PATIENCE = 100  # iterations without halving the recursive residual: check the true one
ROUNDING_FACTOR = 8  # cg: |p^T M p| below this x u x p^T D p is rounding (see _cg)


@dataclass(frozen=True)
class KrylovResult:
    """How a (batched) Krylov solve ended. ``residual``: the largest true relative residual over
    the systems at the last check; ``history``: per iteration the largest recursive relative
    residual, replaced by the true one at the iterations where it was checked (the last one
    among them); ``products``: sparse products, checks included."""

    x: object  # the solution, a value of the ``exact`` operator's precision
    iterations: int
    products: int
    checks: int
    residual: float
    history: tuple[float, ...]
    status: str  # "converged", "zero", "max_iter", "stagnated" or "indefinite"

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "zero")


class _Vectors:
    """Batched vector helpers for one operator: per-system reductions and broadcasts."""

    def __init__(self, op, batch: int):
        self.n, self.batch = op.n, batch
        self.V = op.Value
        self.V64 = dr.float64_array_t(op.Value)
        self.channels = op.channels
        self.unit_roundoff = 2.0**-24 if op.precision == "float32" else 2.0**-53
        self.index = dr.arange(op.UInt32, batch * op.n) // op.n  # system of each entry
        dr.eval(self.index)

    def dot(self, a, b, w=None):
        """Per system sum_i w_i a_i b_i, float64, width ``batch``."""
        prod = self.V64(a * b if w is None else w * a * b)
        return dr.block_sum(prod, self.n)

    def max_abs(self, a):
        return dr.block_reduce(dr.ReduceOp.Max, self.V64(dr.abs(a)), self.n)

    def expand(self, c):
        """A per-system value (width ``batch``) as a working-precision vector."""
        return self.V(dr.gather(self.V64, c, self.index))

    def expand_mask(self, m):
        return dr.gather(dr.mask_t(self.V64), m, self.index)

    def read(self, c) -> np.ndarray:
        """(batch, channels) on the host: the one read per iteration."""
        return np.asarray(c.numpy(), dtype=np.float64).reshape(self.channels, self.batch).T

    def upload(self, values: np.ndarray):
        """(batch, channels) host values as a per-system float64 value."""
        if self.channels == 1:
            return self.V64(values[:, 0])
        return self.V64(*values.T)


class _Target:
    """When an inner solve (one refinement step) hands over to a true-residual check: per
    system, once its recursive relative residual is below max(tol, REDUCTION x its value at
    the start of the step), or when the largest has not halved in PATIENCE iterations."""

    def __init__(self, vec: _Vectors, rel0: np.ndarray, tol: float, precision: str):
        self.host = np.maximum(tol, REDUCTION[precision] * rel0)
        self.device = vec.upload(self.host)
        self.best, self.since = math.inf, 0

    def met(self, values: np.ndarray) -> bool:
        return bool(np.all(values <= self.host))

    def stalled(self, values: np.ndarray) -> bool:
        worst = float(values.max())
        if worst <= 0.5 * self.best:
            self.best, self.since = worst, 0
        else:
            self.since += 1
        return self.since >= PATIENCE


def start_from(op, x0, scale: np.ndarray, batch: int):
    """The start x0 of a warm-started solve, with the systems whose right-hand side is 0
    (``scale``: (batch, channels) max|rhs|) set to 0: their solution, which a stopping rule
    relative to max|rhs| = 0 cannot check."""
    vec = _Vectors(op, batch)
    keep = vec.expand(vec.upload((np.asarray(scale) > 0).astype(np.float64)))
    return op.Value(dr.detach(x0)) * op.Value(keep)


def _div(a, b):
    """a / b, 0 where b = 0 (a converged or broken-down system)."""
    return dr.select(b != 0, a / b, 0)


def _matvec(op, rho, transpose: bool, batch: int):
    if transpose:
        return lambda x: x - op.F(rho * x, transpose=True, batch=batch)
    return lambda x: x - rho * op.F(x, batch=batch)


def _bicgstab(A, vec: _Vectors, r0, active, inv, target, budget, each):
    """BiCGSTAB on A d = r0 from d = 0; systems freeze once their recursive relative residual
    meets their ``target`` (``_Target``). Returns (d, iterations, status); ``each(k, d, rel)``
    sees every iteration."""
    V, V64 = vec.V, vec.V64
    width = vec.batch * vec.n
    r = V(r0)
    rh = V(r)
    p, v, d = dr.zeros(V, width), dr.zeros(V, width), dr.zeros(V, width)
    rho_old = alpha = omega = dr.full(V64, 1.0, vec.batch)
    hh = vec.dot(rh, rh)  # ||r^||^2, which changes only when r^ restarts
    for k in range(1, budget + 1):
        rho_new = vec.dot(rh, r)
        rr = vec.dot(r, r)
        restart = (dr.abs(rho_new) <= BREAKDOWN * dr.sqrt(hh * rr)) | (omega == 0)
        beta = dr.select(restart, 0.0, _div(rho_new, rho_old) * _div(alpha, omega))
        rho_new = dr.select(restart, rr, rho_new)
        hh = dr.select(restart, rr, hh)
        rh = dr.select(vec.expand_mask(restart), r, rh)
        p = r + vec.expand(beta) * (p - vec.expand(omega) * v)
        v = A(p)
        alpha = _div(rho_new, vec.dot(rh, v))
        s = r - vec.expand(alpha) * v
        t = A(s)
        omega = _div(vec.dot(t, s), vec.dot(t, t))
        mask = vec.expand_mask(active)
        d = dr.select(mask, d + vec.expand(alpha) * p + vec.expand(omega) * s, d)
        r = dr.select(mask, s - vec.expand(omega) * t, r)
        rho_old = rho_new
        rel = vec.max_abs(r) * inv
        active = active & (rel > target.device)
        dr.eval(d, r, rh, p, v, rho_old, hh, alpha, omega, rel, active)
        values = vec.read(rel)
        each(k, d, float(values.max()))
        status = _verdict(values, target, "bicgstab")
        if status:
            return d, k, status
    return d, budget, "max_iter"


def _verdict(values, target, method: str) -> str | None:
    """Why a Krylov iteration stops after this step (None: it goes on), from the residuals
    read on the host."""
    if not np.all(np.isfinite(values)):
        raise DiffradError(f"the radiosity solve diverged (NaN or inf) in {method}")
    if target.met(values):
        return "converged"
    if target.stalled(values):
        return "stalled"
    return None


def _cg(A, vec: _Vectors, r0, w, active, inv, target, budget, each):
    """Preconditioned CG (preconditioner D = diag(w), w = A / rho) on A d = r0 from d = 0, in
    terms of the unscaled residual (module docstring). Returns (d, iterations, status)."""
    V = vec.V
    width = vec.batch * vec.n
    s = V(r0)
    p = V(s)
    d = dr.zeros(V, width)
    gamma = vec.dot(s, s, w)
    for k in range(1, budget + 1):
        u = A(p)
        den = vec.dot(p, u, w)
        # p^T (D - A F~) p, rounded: within ROUNDING_FACTOR u p^T D p of 0 it carries no sign
        # (a breakdown at the rounding floor: stop and check), clearly below: not SPD.
        floor = ROUNDING_FACTOR * vec.unit_roundoff * vec.dot(p, p, w)
        bad = active & (den < -floor)
        tiny = active & ~bad & (dr.abs(den) <= floor)
        alpha = _div(gamma, den)
        mask = vec.expand_mask(active & ~bad & ~tiny)
        d = dr.select(mask, d + vec.expand(alpha) * p, d)
        s = dr.select(mask, s - vec.expand(alpha) * u, s)
        gamma_new = vec.dot(s, s, w)
        p = s + vec.expand(_div(gamma_new, gamma)) * p
        gamma = gamma_new
        rel = vec.max_abs(s) * inv
        active = active & ~bad & ~tiny & (rel > target.device)
        report = dr.select(bad, -1.0, dr.select(tiny, -2.0, rel))
        dr.eval(d, s, p, gamma, rel, active, report)
        values = vec.read(report)
        if np.any(values == -1.0):
            return d, k, "indefinite"
        if np.any(values == -2.0):
            return d, k, "stalled"
        each(k, d, float(values.max()))
        status = _verdict(values, target, "cg")
        if status:
            return d, k, status
    return d, budget, "max_iter"


def krylov(
    method: str,
    op,
    rhs,
    rho,
    *,
    tol: float,
    max_iter: int,
    exact=None,
    transpose: bool = False,
    batch: int = 1,
    scale: np.ndarray | None = None,
    area: np.ndarray | None = None,
    x0=None,
    callback=None,
    frames: int | None = None,
    show_progress: bool = False,
) -> KrylovResult:
    """Solve (I - diag(rho) F) x = rhs (or its transpose) by ``method`` ("cg" or "bicgstab").

    ``op``: a ``RadiosityOperator`` (F, or the symmetrised F~ for cg) in the working precision;
    ``exact``: the same matrix in the precision of the true residuals and of x (default
    ``op``). ``rhs``, ``rho``: values of width ``batch * n`` (rho may be width n, shared).
    ``scale``: (batch, channels) reference magnitudes of the stopping rule (default: each
    system's max|rhs|). ``area`` (cg only): patch areas, the weights A / rho. ``x0``: the
    initial guess (default rhs). ``callback(k, x)`` every ``frames`` iterations."""
    if method not in KRYLOV_METHODS:
        raise DiffradError(f"krylov method {method!r}: choose one of {', '.join(KRYLOV_METHODS)}")
    if method == "cg" and (transpose or area is None):
        raise DiffradError("cg solves the symmetrised primal system: it needs area=, no transpose")
    if not (0 < tol < 1):  # a relative residual: at 1 the start meets it
        raise DiffradError(f"tol {tol}: must be in (0, 1)")
    if not (isinstance(max_iter, int) and max_iter > 0):
        raise DiffradError(f"max_iter {max_iter}: must be a positive integer")
    exact = op if exact is None else exact
    vec, vex = _Vectors(op, batch), _Vectors(exact, batch)
    V, VX = op.Value, exact.Value
    b = VX(dr.detach(rhs))
    if dr.width(b) != batch * op.n:
        raise DiffradError(f"right-hand side has {dr.width(b)} entries: expected {batch * op.n}")
    rho_x = exact.broadcast(VX(dr.detach(rho)), batch)
    rho_w = V(rho_x)
    dr.eval(b, rho_x, rho_w)
    if scale is None:
        scale = vex.read(vex.max_abs(b))
    scale = np.broadcast_to(np.asarray(scale, dtype=np.float64), (batch, op.channels))
    if not np.all(np.isfinite(scale)):
        raise DiffradError("right-hand side of the radiosity solve has NaN or inf")
    if not np.any(scale > 0):
        return KrylovResult(dr.zeros(VX, batch * op.n), 0, 0, 0, 0.0, (), "zero")
    inv_host = np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0), 0.0)
    inv = vec.upload(inv_host)
    A_w = _matvec(op, rho_w, transpose, batch)
    A_x = _matvec(exact, rho_x, transpose, batch)
    w = None
    if method == "cg":
        a = dr.gather(op.Float, op.Float(np.asarray(area, dtype=np.float64)), vec.index % op.n)
        w = dr.select(rho_w > 0, a / rho_w, 0.0)  # rho = 0: eliminated (module docstring)
        dr.eval(w)
    x = VX(b) if x0 is None else start_from(exact, x0, scale, batch)

    history: list[float] = []
    iterations = products = checks = 0
    best, stalls, inner_status = math.inf, 0, None
    bar = progress(None, total=max_iter, desc=method, unit="it", disable=not show_progress)

    def each(k, d, worst):
        history.append(worst)
        bar.update(1)
        bar.set_postfix_str(f"residual {worst:.1e}", refresh=False)
        if frames and callback is not None and (iterations + k) % frames == 0:
            callback(iterations + k, x + VX(d))

    while True:
        r = b - A_x(x)
        rel = vex.read(vex.max_abs(r)) * inv_host
        products, checks = products + 1, checks + 1
        true = float(rel.max())
        if not math.isfinite(true):
            raise DiffradError(f"the radiosity solve diverged (NaN or inf) in {method}")
        if history:
            history[-1] = true  # the true residual replaces the recursive estimate
        if true <= tol:
            status = "converged"
            break
        if inner_status == "indefinite":
            status = "indefinite"
            break
        if iterations >= max_iter:
            status = "max_iter"
            break
        stalls = stalls + 1 if true > 0.5 * best else 0
        best = min(best, true)
        if stalls >= STAGNATION_CHECKS:
            status = "stagnated"
            break
        active = vec.upload(rel) > tol
        target = _Target(vec, rel, tol, op.precision)
        r_w = V(r)
        budget = max_iter - iterations
        if method == "cg":
            d, k, inner_status = _cg(A_w, vec, r_w, w, active, inv, target, budget, each)
        else:
            d, k, inner_status = _bicgstab(A_w, vec, r_w, active, inv, target, budget, each)
        iterations += k
        products += k * (1 if method == "cg" else 2)
        x = x + VX(d)
        dr.eval(x)
    bar.close()
    return KrylovResult(x, iterations, products, checks, true, tuple(history), status)
