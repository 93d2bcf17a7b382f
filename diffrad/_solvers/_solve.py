"""Stage 4: solve B = S + diag(rho) F B for the three colour channels together (S =
``patches.source``: E, plus rho times the direct irradiance of non-area emitters).

Iterative solvers run in Dr.Jit on the sparse F (``RadiosityOperator``); the direct solver
is a dense float64 LU in numpy, a reference for small scenes. Jacobi and Gauss-Seidel stop on
the relative max-norm of the update, max|B_new - B| / max|S|: for Jacobi this is exactly the
residual of B, and it decreases monotonically because ||diag(rho) F||_inf <= q < 1 (q =
max_i rho_i sum_j F_ij, at most max rho when rows sum to <= 1). The Krylov solvers
(``_krylov``: ``bicgstab`` on the stored F, ``cg`` on the symmetrised one) stop on the true
relative residual max|S - (I - diag(rho) F) B| / max|S| of the system they solve, evaluated
in float64.

``method="auto"`` (the default) picks a method from the scene (``choose_method``):
``jacobi`` when its guaranteed sweep count ln(tol) / ln(q) is small, ``bicgstab`` otherwise
(never ``cg``, which solves a different system); a Jacobi result whose residual float32
rounding left above tol is refined by ``bicgstab`` ("auto: jacobi + bicgstab"), so every
converged auto solution meets tol on max|S - (I - diag(rho) F) B| / max|S| in float64. When
``max_iter`` is not given, the limit follows from the same estimate (``iteration_limit``).

Every method is scale-free: ``solve`` solves for S / 2^e, e from max|S| = m 2^e (m in
[0.5, 1)), and multiplies B (and whatever else of the solution is in W/m^2 or W, the frames
included) back by 2^e (``_solution.normalised``, ``rescaled``). Division by a power of two is
exact, so the normalised system is the same numbers at another exponent; without it the
float32 Krylov inner products of B overflowed from a light x 1e19 and underflowed from x 1e-15.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import drjit as dr
import numpy as np

from .._core._errors import DiffradError, OptionError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches
from ._convergence import check_convergent
from ._direct import direct
from ._gauss_seidel import DEFAULT_BLOCKS, gauss_seidel_step
from ._hierarchical import check_solver, operator_for
from ._krylov import krylov
from ._operator import iterate
from ._progressive import progressive
from ._solution import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL,
    Solution,
    check_direct_light,
    check_tol,
    normalised,
    relative_residual,
    rescaled,
    solve_channels,
    source_exponent,
)
from ._southwell import southwell

METHODS = ("jacobi", "gauss-seidel", "direct", "bicgstab")  # solve exactly the stored system F
# cg solves the symmetrised F~ = A^-1 (A F + (A F)^T) / 2 (``_krylov``); Southwell
# (reciprocity columns) and progressive refinement (rays traced per shot) solve
# F' = A^-1 F^T A. Both equal F up to Monte-Carlo noise: see their modules.
SOLVERS = ("auto", *METHODS, "cg", "southwell", "progressive")
FRAME_METHODS = ("jacobi", "gauss-seidel", "bicgstab", "cg", "progressive")
SLOW_REFLECTANCE = 0.999  # above this, Jacobi and Gauss-Seidel get a warning about their cost

# The auto rule (measured by experiments/krylov.py on 2 shared CPU cores, see choose_method
# and docs/benchmarks/krylov.md): jacobi while its guaranteed sweep count is at most this.
AUTO_JACOBI_SWEEPS = 40
# Iteration limits when max_iter is not given (iteration_limit).
JACOBI_SAFETY = 1.1  # x the guaranteed sweep count, + JACOBI_SLACK for rounding
JACOBI_SLACK = 10
KRYLOV_SLACK = 50
LIMIT_CAP = {"jacobi": 1_000_000, "gauss-seidel": 1_000_000, "cg": 100_000, "bicgstab": 100_000}
RESOLUTION_ULPS = 2  # the smallest float32 Jacobi / Gauss-Seidel update resolved: 2 ulps
CONTRACTION_STEPS = 32  # products of M on the host to bound its spectral radius below 1


@dataclass(frozen=True, eq=False)
class KrylovSolution(Solution):
    """A Solution of ``cg`` or ``bicgstab``. ``system``: "stored" (F as given) or "symmetrised"
    (cg: F~ = A^-1 (A F + (A F)^T) / 2); ``residual`` is always the one against the stored F,
    ``system_residual`` the one of the system solved (the stopping rule's). ``iterations``
    are Krylov iterations (bicgstab: 2 products each, cg: 1); ``products`` counts all sparse
    products, the ``checks`` of the true residual included; ``precision`` is the working
    precision of the iterations (residuals and B accumulate in float64)."""

    system: str = "stored"
    system_residual: float = 0.0
    products: int = 0
    checks: int = 0
    precision: str = "float32"


def contraction(patches: Patches, ff: FormFactors) -> float:
    """An upper bound q < 1 on the spectral radius of M = diag(rho) F per step, for the
    iteration limits and the auto rule: q = ||M||_inf = max_i max_c rho_ic sum_j F_ij (F of
    channel c when coloured), Jacobi's guaranteed factor per sweep (its error and update
    shrink at least like q^k). With reflectance 1 that can be 1 although the system is
    convergent (light leaves a closed reflectance-1 region only after several bounces); then
    q = ||M^k||_inf^(1/k) for the first k <= CONTRACTION_STEPS at which
    ||M^k||_inf = max(M^k 1) < 1 (M >= 0), k host products, else 1 (no estimate)."""
    if ff.n == 0:
        return 0.0
    rows_f = ff.row_sums()  # (n,), or (n, 3) for a coloured F
    v = patches.reflectance * (rows_f[:, None] if rows_f.ndim == 1 else rows_f)  # M 1
    q = float(v.max())
    for k in range(2, CONTRACTION_STEPS + 1):
        if q < 1:
            break
        v = patches.reflectance * ff.dot(v)
        top = float(v.max())
        q = top ** (1 / k) if top < 1 else 1.0
    return min(q, 1.0)


def jacobi_sweeps(q: float, tol: float) -> float:
    """Sweeps that guarantee Jacobi's update <= tol (from q^(k+1) <= tol): ln(tol) / ln(q)."""
    if q <= 0:
        return 1.0
    if q >= 1:
        return math.inf
    return math.log(tol) / math.log(q)


def iteration_limit(method: str, q: float, tol: float) -> int:
    """The iteration limit of ``method`` when none is given, from the estimate q:

    * jacobi, gauss-seidel: JACOBI_SAFETY x ln(tol) / ln(q) + JACOBI_SLACK (block Gauss-
      Seidel contracts at least as fast: each block update uses the same bound q);
    * cg, bicgstab: sqrt(kappa) ln(2 / tol) + KRYLOV_SLACK, kappa = (1 + q) / (1 - q) the
      condition estimate of I - diag(rho) F (eigenvalues of diag(rho) F within [-q, q]): twice
      CG's bound 1/2 sqrt(kappa) ln(2 / tol), which BiCGSTAB has no theorem for.

    Without an estimate (q = 1, see ``contraction``) or beyond it: LIMIT_CAP[method]."""
    if method in ("jacobi", "gauss-seidel"):
        need = JACOBI_SAFETY * jacobi_sweeps(q, tol) + JACOBI_SLACK
    elif q < 1:
        need = math.sqrt((1 + q) / (1 - q)) * math.log(2 / tol) + KRYLOV_SLACK
    else:
        need = math.inf
    return int(min(math.ceil(need), LIMIT_CAP[method]))


def choose_method(patches: Patches, ff: FormFactors, tol: float, q: float | None = None) -> str:
    """The ``auto`` rule: ``jacobi`` when its guaranteed sweep count ln(tol) / ln(q) is at most
    AUTO_JACOBI_SWEEPS (q = ``contraction``: low reflectance), else ``bicgstab``.

    Why (docs/benchmarks/krylov.md): a Jacobi sweep is one sparse product, a BiCGSTAB
    iteration two plus six reductions, and on the scenes measured BiCGSTAB needs 6-8
    iterations at tol 1e-6 where Jacobi needs 22-26 sweeps (about a fifth to a half of the
    bound), so BiCGSTAB is already faster on the Cornell box (q = 0.886, bound 114), and its
    iteration count does not grow like 1 / (1 - rho): the furnace at rho = 0.999 needs
    ~13,800 Jacobi sweeps. Below the threshold (q <= 0.71 at tol 1e-6) Jacobi's sweeps are
    as few as BiCGSTAB's products, and it is the simpler, monotone iteration. BiCGSTAB solves F
    as stored (Monte-Carlo, mirror world, per channel) and, in float32, refines to float64
    residuals.

    Size does not enter: both methods cost about one pass over F per product, and
    ``direct`` (dense LU) was slower than both at every size measured (0.6 s at 210
    patches on shared cores, where Jacobi takes 9 ms). Symmetry: never ``cg``, which solves
    the symmetrised F~, a system that differs from F by F's Monte-Carlo noise (and can be
    indefinite in a closed scene with rho near 1)."""
    q = contraction(patches, ff) if q is None else q
    if jacobi_sweeps(q, tol) <= AUTO_JACOBI_SWEEPS:
        return "jacobi"
    return "bicgstab"


def _device_max(x) -> float:
    """max |x| over patches and channels, reduced on the device (one scalar read)."""
    return float(dr.max(dr.max(x, axis=None)).numpy().reshape(-1)[0]) if dr.width(x) else 0.0


def _iterative(patches, ff, method, tol, max_iter, precision, blocks, frames, callback, show):
    """Jacobi or block Gauss-Seidel in Dr.Jit: (B, history, status)."""
    op = operator_for(ff, precision=precision, channels=solve_channels(patches, ff))
    E, rho = op.vector(patches.source), op.vector(patches.reflectance)
    if method == "jacobi":

        def step(B):
            return E + rho * op.F(B)

    else:
        step = gauss_seidel_step(op, E, rho, blocks)
    scale = float(np.abs(patches.source).max())

    def each(k, B):
        if frames and callback is not None and k % frames == 0:
            callback(k, op.to_numpy(B))

    # In float32 an update of RESOLUTION_ULPS ulps of max |B| is all rounding can resolve:
    # below tol x max |S| / max |B| (tol 1e-6 at B = 10 S: one ulp is 1.2e-6) the iterates
    # oscillate by an ulp and never meet tol. The residual then stays above tol, which the
    # caller sees (Solution.residual).
    resolution = None
    if precision == "float32":
        ulp = RESOLUTION_ULPS * 2.0**-23 / scale
        resolution = lambda x: ulp * _device_max(x)  # noqa: E731
    B, history, status = iterate(
        step, op.Value(E), lambda change: _device_max(change) / scale, tol=tol,
        max_iter=max_iter, show_progress=show, callback=each, resolution=resolution,
    )  # fmt: skip
    return op.to_numpy(B), history, status


def symmetrised_residual(patches: Patches, ff: FormFactors, radiosity: np.ndarray) -> float:
    """``relative_residual`` against F~ = A^-1 (A F + (A F)^T) / 2, float64 on the host."""
    area = ff.exposed_area(patches)[:, None]  # A' F is the symmetric part (solids)
    FtAB = np.stack(
        [np.bincount(ff.indices, ff.channel(c) * (area * radiosity)[ff.rows, c], ff.n)
         for c in range(radiosity.shape[1])], axis=1,
    )  # fmt: skip
    r = patches.source + patches.reflectance * 0.5 * (ff.dot(radiosity) + FtAB / area) - radiosity
    scale = np.abs(patches.source).max()
    return float(np.abs(r).max() / scale) if scale > 0 else float(np.abs(r).max())


def _krylov(patches, ff, method, tol, max_iter, precision, frames, callback, show, x0=None):
    """cg or bicgstab in Dr.Jit: (B, KrylovResult). The iterations run in ``precision``, the
    true residuals and B in float64 (iterative refinement; ``_krylov``); from B = S, or x0."""
    channels = solve_channels(patches, ff)
    area = ff.exposed_area(patches) if method == "cg" else None  # A' F is symmetric
    op = operator_for(ff, precision=precision, channels=channels, area=area)
    exact = op.with_precision("float64")
    scale = np.full((1, channels), np.abs(patches.source).max())  # relative_residual's
    result = krylov(
        method, op, exact.vector(patches.source), exact.vector(patches.reflectance), tol=tol,
        max_iter=max_iter, exact=exact, scale=scale, area=area, show_progress=show,
        x0=None if x0 is None else exact.vector(x0),
        frames=frames, callback=None if callback is None else (
            lambda k, x: callback(k, exact.to_numpy(x))),
    )  # fmt: skip
    return exact.to_numpy(result.x), result


def solve(
    patches: Patches,
    ff: FormFactors,
    *,
    method: str = "auto",
    tol: float = DEFAULT_TOL,
    max_iter: int | None = None,
    precision: str = "float32",
    blocks: int = DEFAULT_BLOCKS,
    frames: int | None = None,
    callback=None,
    show_progress: bool = False,
) -> Solution:
    """Solve the radiosity system by ``method`` (one of ``SOLVERS``); options keyword-only.

    ``method="auto"`` picks one by ``choose_method``; ``Solution.method`` then reads e.g.
    "auto: bicgstab". ``max_iter=None`` derives the limit from the scene
    (``iteration_limit``; Southwell and progressive refinement: DEFAULT_MAX_ITER sweeps).
    ``frames=K`` calls ``callback(iteration, B)`` every K iterations (jacobi, gauss-seidel,
    bicgstab, cg), or ``callback(Frame)`` every K shots (progressive, with and without its
    ambient term). Progressive refinement traces its own rays, the same ones as ``ff`` (rays
    and seed)."""
    if method not in SOLVERS:
        raise OptionError("solver", f"choose one of {', '.join(SOLVERS)}", method)
    check_tol(tol)
    if precision not in ("float32", "float64"):
        raise OptionError("precision", "choose float32 or float64", precision)
    if max_iter is not None and not (
        isinstance(max_iter, int) and not isinstance(max_iter, bool) and max_iter > 0
    ):
        raise OptionError("max_iter", "must be a positive integer", max_iter)
    if ff.n != patches.n:
        raise DiffradError(f"form factors are for {ff.n} patches, the scene has {patches.n}")
    check_direct_light(patches)
    # A closed reflectance-1 enclosure holding light has no solution (refused); a dark one
    # gets rho 0, which changes no B and keeps the system nonsingular for every solver.
    patches = check_convergent(patches, ff)
    # Scale-free: every method solves for S / 2^e with max|S / 2^e| in [0.5, 1), and B (and
    # what else of the solution is in W/m^2) is multiplied back by 2^e. Powers of two are
    # exact, so this is the same arithmetic at another exponent, and float32 Krylov inner
    # products of B ~ 1e19 (overflow) or 1e-15 (underflow) never arise.
    e = source_exponent(patches)
    if e and callback is not None:  # frames of the normalised system, scaled back
        inner = callback
        if method == "progressive":  # (auto never picks it) callback(Frame)
            callback = lambda frame: inner(rescaled(frame, e))  # noqa: E731
        else:  # callback(iteration, B)
            callback = lambda k, B: inner(k, np.ldexp(B, e))  # noqa: E731
    return rescaled(
        _dispatch(normalised(patches, e), ff, method, tol, max_iter, precision, blocks, frames,
                  callback, show_progress),
        e,
    )  # fmt: skip


def _dispatch(patches, ff, method, tol, max_iter, precision, blocks, frames, callback,
              show_progress) -> Solution:  # fmt: skip
    """``solve`` on checked arguments, ``patches`` normalised (max|S| in [0.5, 1), or 0)."""
    t0 = time.perf_counter()
    q = None  # the contraction estimate, computed when a rule or a limit needs it
    if method == "auto":
        q = contraction(patches, ff)
        chosen = choose_method(patches, ff, tol, q)
    else:
        chosen = method
    check_solver(ff, chosen)
    if frames is not None and chosen not in FRAME_METHODS:  # auto picks only frame methods
        raise OptionError("frames", f"applies to {', '.join(FRAME_METHODS)}, not {method}")
    label = f"auto: {chosen}" if method == "auto" else chosen
    if chosen == "southwell":
        limit = DEFAULT_MAX_ITER if max_iter is None else max_iter
        return southwell(patches, ff, tol=tol, max_iter=limit, show_progress=show_progress)
    if chosen == "progressive":
        limit = DEFAULT_MAX_ITER if max_iter is None else max_iter
        return progressive(patches, tol=tol, max_shots=limit * patches.n, rays=ff.rays,
                           seed=ff.seed, frames=frames, callback=callback,
                           show_progress=show_progress)  # fmt: skip
    channels = solve_channels(patches, ff)
    if not np.any(patches.source > 0):
        zero = np.zeros((patches.n, 3))
        return Solution(zero, label, 0, 0.0, (), "no_emission", time.perf_counter() - t0, channels)
    slow = chosen in ("jacobi", "gauss-seidel")  # the warning below needs q too
    if q is None and chosen != "direct" and (max_iter is None or slow):
        q = contraction(patches, ff)
    if max_iter is not None:
        limit = max_iter
    elif chosen == "direct":
        limit = 1
    else:
        limit = iteration_limit(chosen, q, tol)
    rho_max = float(patches.reflectance.max())
    if slow and rho_max > SLOW_REFLECTANCE:
        # The error of an iterate shrinks like q^k: ln(tol) / ln(q) iterations.
        need = jacobi_sweeps(q, tol)
        warnings.warn(
            f"max reflectance {_above(rho_max, SLOW_REFLECTANCE)} > {SLOW_REFLECTANCE}: "
            f"{chosen} needs about {need:.0f} iterations to tol {tol:g} (the iteration limit "
            f"is {limit}); bicgstab needs far fewer",
            stacklevel=3,  # solve's caller: _dispatch is called by solve
        )
    if chosen == "direct":
        B = direct(patches, ff)
        history, status, iterations = [], "converged", 1
    elif chosen in ("cg", "bicgstab"):
        B, result = _krylov(
            patches, ff, chosen, tol, limit, precision, frames, callback, show_progress
        )
        if chosen == "cg":
            residual = relative_residual(patches, ff, B)
            system_residual = result.residual
        else:  # the stopping rule's float64 residual is relative_residual's, on the device
            residual = system_residual = result.residual
        return KrylovSolution(
            B, label, result.iterations, residual, result.history, result.status,
            time.perf_counter() - t0, channels, system="symmetrised" if chosen == "cg" else
            "stored", system_residual=system_residual, products=result.products,
            checks=result.checks, precision=precision,
        )  # fmt: skip
    else:
        B, history, status = _iterative(
            patches, ff, chosen, tol, limit, precision, blocks, frames, callback, show_progress
        )
        iterations = len(history)
    residual = relative_residual(patches, ff, B)
    if method == "auto" and chosen == "jacobi" and status == "converged" and residual > tol:
        # Jacobi's update met tol, the residual of its float32 result did not (rounding of B):
        # BiCGSTAB refines it from there to the float64 residual the stopping rule asks for.
        B, result = _krylov(patches, ff, "bicgstab", tol, iteration_limit("bicgstab", q, tol),
                            precision, None, None, show_progress, x0=B)  # fmt: skip
        return KrylovSolution(
            B, "auto: jacobi + bicgstab", iterations + result.iterations, result.residual,
            (*history, *result.history), result.status, time.perf_counter() - t0, channels,
            system_residual=result.residual, products=iterations + result.products,
            checks=result.checks, precision=precision,
        )  # fmt: skip
    return Solution(
        B, label, iterations, residual, tuple(history), status, time.perf_counter() - t0,
        channels,
    )  # fmt: skip


def _above(value: float, bound: float) -> str:
    """``value`` to the digits that show it above ``bound`` (0.999 at 6 digits read as 0.999
    > 0.999)."""
    for digits in (6, 9, 17):
        text = f"{value:.{digits}g}"
        if float(text) > bound:
            return text
    return repr(value)
