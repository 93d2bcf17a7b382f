"""Stage 4: solve B = E + diag(rho) F B for the three colour channels together.

Iterative solvers run in Dr.Jit on the sparse F (``RadiosityOperator``); the direct solver
is a dense float64 LU in numpy, a reference for small scenes. The stopping quantity is the
relative max-norm of the update, max|B_new - B| / max|E|. For Jacobi this is exactly the
residual of B, and it decreases monotonically because ||diag(rho) F||_inf <= max(rho) < 1
when rows sum to <= 1.
"""

from __future__ import annotations

import math
import time
import warnings

import drjit as dr
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches
from ._direct import direct
from ._gauss_seidel import DEFAULT_BLOCKS, gauss_seidel_step
from ._operator import RadiosityOperator, iterate
from ._progressive import progressive
from ._solution import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL,
    Solution,
    check_direct_light,
    is_grey,
    relative_residual,
)
from ._southwell import southwell

METHODS = ("jacobi", "gauss-seidel", "direct")  # solve exactly the stored system F
# Southwell (reciprocity columns) and progressive refinement (rays traced per shot) solve
# F' = A^-1 F^T A, which equals F up to Monte-Carlo noise: see their modules.
SOLVERS = (*METHODS, "southwell", "progressive")
SLOW_REFLECTANCE = 0.999  # above this, iterative solvers get a warning about their cost


def _max_abs(x) -> float:
    return float(np.max(np.abs(np.asarray(x)))) if dr.width(x) else 0.0


def _iterative(patches, ff, method, tol, max_iter, precision, blocks, frames, callback, show):
    """Jacobi or block Gauss-Seidel in Dr.Jit: (B, history, status)."""
    op = RadiosityOperator(ff, precision=precision, channels=1 if is_grey(patches) else 3)
    E, rho = op.vector(patches.source), op.vector(patches.reflectance)
    if method == "jacobi":

        def step(B):
            return E + rho * op.F(B)

    else:
        step = gauss_seidel_step(op, E, rho, blocks)
    scale = _max_abs(E)

    def each(k, B):
        if frames and callback is not None and k % frames == 0:
            callback(k, op.to_numpy(B))

    B, history, status = iterate(
        step, op.Value(E), lambda change: _max_abs(change) / scale, tol=tol,
        max_iter=max_iter, show_progress=show, callback=each,
    )  # fmt: skip
    return op.to_numpy(B), history, status


def solve(
    patches: Patches,
    ff: FormFactors,
    *,
    method: str = "jacobi",
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    precision: str = "float32",
    blocks: int = DEFAULT_BLOCKS,
    frames: int | None = None,
    callback=None,
    show_progress: bool = False,
) -> Solution:
    """Solve the radiosity system by ``method`` (one of ``SOLVERS``); options keyword-only.

    ``frames=K`` calls ``callback(iteration, B)`` every K iterations (jacobi, gauss-seidel),
    or ``callback(Frame)`` every K shots (progressive, with and without its ambient term).
    Progressive refinement traces its own rays, the same ones as ``ff`` (rays and seed)."""
    if method not in SOLVERS:
        raise DiffradError(f"--solver {method!r}: choose one of {', '.join(SOLVERS)}")
    if frames is not None and method in ("direct", "southwell"):
        raise DiffradError(
            f"--frames: applies to jacobi, gauss-seidel and progressive, not {method}"
        )
    if not (tol > 0):
        raise DiffradError(f"--tol {tol}: must be positive")
    if precision not in ("float32", "float64"):
        raise DiffradError(f"--precision {precision!r}: choose float32 or float64")
    if not (isinstance(max_iter, int) and not isinstance(max_iter, bool) and max_iter > 0):
        raise DiffradError(f"--max-iter {max_iter}: must be a positive integer")
    if ff.n != patches.n:
        raise DiffradError(f"form factors are for {ff.n} patches, the scene has {patches.n}")
    check_direct_light(patches)
    if method == "southwell":
        return southwell(patches, ff, tol=tol, max_iter=max_iter, show_progress=show_progress)
    if method == "progressive":
        return progressive(patches, tol=tol, max_shots=max_iter * patches.n, rays=ff.rays,
                           seed=ff.seed, frames=frames, callback=callback,
                           show_progress=show_progress)  # fmt: skip
    t0 = time.perf_counter()
    if not np.any(patches.source > 0):
        zero = np.zeros((patches.n, 3))
        return Solution(zero, method, 0, 0.0, (), "no_emission", time.perf_counter() - t0)
    rho_max = float(patches.reflectance.max())
    if method != "direct" and rho_max > SLOW_REFLECTANCE:
        # The error of an iterate shrinks like rho_max^k: ln(tol) / ln(rho_max) iterations.
        need = math.ceil(math.log(tol) / math.log(rho_max))
        warnings.warn(
            f"max reflectance {rho_max:.6g} > {SLOW_REFLECTANCE}: {method} needs about {need} "
            f"iterations to --tol {tol:g} (--max-iter is {max_iter})",
            stacklevel=2,
        )
    if method == "direct":
        B = direct(patches, ff)
        history, status, iterations = [], "converged", 1
    else:
        B, history, status = _iterative(
            patches, ff, method, tol, max_iter, precision, blocks, frames, callback, show_progress
        )
        iterations = len(history)
    residual = relative_residual(patches, ff, B)
    return Solution(
        B,
        method,
        iterations,
        residual,
        tuple(history),
        status,
        time.perf_counter() - t0,
        1 if is_grey(patches) else 3,
    )
