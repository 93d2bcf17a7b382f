"""Stage 4: solve B = E + diag(rho) F B for the three colour channels together.

Iterative solvers run in Dr.Jit on the sparse F; the direct solver is a dense float64 LU in
numpy, a reference for small scenes. The stopping quantity is the relative max-norm of the
update, max|B_new - B| / max|E|. For Jacobi this is exactly the residual of B, and it
decreases monotonically because ||diag(rho) F||_inf <= max(rho) < 1 when rows sum to <= 1.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._formfactors._compute import FormFactors
from .._patches._mesh import Patches

METHODS = ("jacobi", "gauss-seidel", "direct")  # solve exactly the stored system F
# Southwell (reciprocity columns) and progressive refinement (rays traced per shot) solve
# F' = A^-1 F^T A, which equals F up to Monte-Carlo noise: see their modules.
SOLVERS = (*METHODS, "southwell", "progressive")
DIRECT_MAX_PATCHES = 6000  # dense n x n float64 LU: 288 MB and ~1e11 flops per channel here
DEFAULT_TOL = 1e-6
DEFAULT_MAX_ITER = 1000
SLOW_REFLECTANCE = 0.999  # above this, iterative solvers get a warning about their cost
DEFAULT_BLOCKS = 8  # measured on the Cornell box: 14 sweeps at 8 blocks and at 64, 15 at 4


@dataclass(frozen=True, eq=False)
class Solution:
    """Radiosity per patch plus how the solver got there."""

    radiosity: np.ndarray  # (n, 3) W/m^2
    method: str
    iterations: int
    residual: float  # true relative residual max|E - (I - rho F) B| / max|E| of the result
    history: tuple[float, ...]  # stopping quantity per iteration
    status: str  # "converged", "max_iter" or "no_emission"
    seconds: float
    channels: int = 3  # 1 when the scene is grey (rho and E equal in R, G and B)

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "no_emission")


def _types(dtype: str, channels: int):
    """(scalar, per-patch value, index) array types of the current Mitsuba variant (LLVM or
    CUDA) in the requested precision; a grey scene carries one channel instead of three."""
    if dtype == "float32":
        return mi.Float, mi.Array3f if channels == 3 else mi.Float, mi.UInt32
    if dtype == "float64":
        return mi.Float64, mi.Array3f64 if channels == 3 else mi.Float64, mi.UInt32
    raise DiffradError(f"--precision {dtype!r}: choose float32 or float64")


def is_grey(patches: Patches) -> bool:
    """True when rho and E are the same in all three channels: one channel is solved."""
    rho, e = patches.reflectance, patches.emission
    return bool(np.all(rho == rho[:, :1]) and np.all(e == e[:, :1]))


class SparseSystem:
    """diag(rho) F and E as Dr.Jit arrays, built once per (patches, form factors)."""

    def __init__(self, patches: Patches, ff: FormFactors, dtype: str = "float32"):
        self.channels = 1 if is_grey(patches) else 3
        self.Float, self.Value, self.UInt32 = _types(dtype, self.channels)
        self.n = ff.n
        self.indptr = ff.indptr
        self.rows = self.UInt32(ff.rows.astype(np.uint32))
        self.cols = self.UInt32(ff.indices.astype(np.uint32))
        self.vals = self.Float(ff.values)
        pick = slice(0, self.channels)
        self.rho = self.Value(*patches.reflectance[:, pick].T)
        self.E = self.Value(*patches.emission[:, pick].T)

    def gather_sum(self, B, rows, cols, vals, size):
        """y_i = sum_j F_ij B_j over the given CSR entries (scatter-add into ``size`` rows)."""
        y = dr.zeros(self.Value, size)
        dr.scatter_reduce(dr.ReduceOp.Add, y, vals * dr.gather(self.Value, B, cols), rows)
        return y

    def apply(self, B):
        """E + diag(rho) F B."""
        return self.E + self.rho * self.gather_sum(B, self.rows, self.cols, self.vals, self.n)

    def to_numpy(self, B) -> np.ndarray:
        values = np.array(B, dtype=np.float64).reshape(self.channels, -1).T
        return np.repeat(values, 3 // self.channels, axis=1)


def _max_abs(x) -> float:
    return float(np.max(np.abs(np.asarray(x)))) if dr.width(x) else 0.0


def relative_residual(patches: Patches, ff: FormFactors, radiosity: np.ndarray) -> float:
    """max|E - (I - diag(rho) F) B| / max|E|, evaluated in float64 with numpy."""
    rows, vals = ff.rows, ff.values
    fb = np.stack(
        [np.bincount(rows, vals * radiosity[ff.indices, c], ff.n) for c in range(3)], axis=1
    )
    r = patches.emission + patches.reflectance * fb - radiosity
    scale = np.abs(patches.emission).max()
    return float(np.abs(r).max() / scale) if scale > 0 else float(np.abs(r).max())


def _blocks(indptr: np.ndarray, n: int, count: int):
    """Contiguous row ranges of about equal non-zero count (patches of a shape stay together)."""
    targets = np.linspace(0, indptr[-1], count + 1)
    cuts = np.unique(np.clip(np.searchsorted(indptr, targets), 0, n))
    cuts[0], cuts[-1] = 0, n
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]


def _iterate(system, step, tol: float, max_iter: int, show_progress: bool, frames, callback):
    scale = _max_abs(system.E)
    B = system.Value(system.E)
    history = []
    status = "max_iter"
    bar = progress(range(max_iter), desc="solve", unit="it", disable=not show_progress)
    for _ in bar:
        B_new = step(B)
        dr.eval(B_new)
        delta = _max_abs(B_new - B) / scale
        B = B_new
        history.append(delta)
        bar.set_postfix_str(f"residual {delta:.1e}", refresh=False)
        if frames and callback is not None and len(history) % frames == 0:
            callback(len(history), system.to_numpy(B))
        if delta <= tol:
            status = "converged"
            break
    bar.close()
    return B, history, status


def _gauss_seidel_step(system: SparseSystem, blocks: int):
    """Block Gauss-Seidel: blocks are updated in turn, each from the latest values of all
    blocks before it (Jacobi within a block). With one block it is Jacobi; with n blocks, GS."""
    Float, Value, UInt32 = system.Float, system.Value, system.UInt32
    rows_np = np.repeat(np.arange(system.n), np.diff(system.indptr))
    plan = []
    for a, b in _blocks(system.indptr, system.n, blocks):
        lo, hi = system.indptr[a], system.indptr[b]
        idx = UInt32(np.arange(a, b, dtype=np.uint32))
        plan.append(
            (
                idx,
                UInt32((rows_np[lo:hi] - a).astype(np.uint32)),
                dr.gather(UInt32, system.cols, UInt32(np.arange(lo, hi, dtype=np.uint32))),
                dr.gather(Float, system.vals, UInt32(np.arange(lo, hi, dtype=np.uint32))),
                dr.gather(Value, system.E, idx),
                dr.gather(Value, system.rho, idx),
                b - a,
            )
        )
    dr.eval([p[:6] for p in plan])

    def step(B):
        B = Value(B)  # a copy: the caller compares against the old iterate
        for idx, rows, cols, vals, E, rho, size in plan:
            dr.scatter(B, E + rho * system.gather_sum(B, rows, cols, vals, size), idx)
            dr.eval(B)
        return B

    return step


def _direct(patches: Patches, ff: FormFactors) -> np.ndarray:
    if ff.n > DIRECT_MAX_PATCHES:
        raise DiffradError(
            f"--solver direct: {ff.n} patches exceed the dense limit of {DIRECT_MAX_PATCHES}; "
            "use jacobi or gauss-seidel, or a larger --max-edge"
        )
    F = ff.to_dense()
    eye = np.eye(ff.n)
    out = np.empty((ff.n, 3))
    for c in range(3):  # one LU per colour channel: rho differs per channel
        out[:, c] = np.linalg.solve(
            eye - patches.reflectance[:, c, None] * F, patches.emission[:, c]
        )
    return out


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
    if method == "southwell":
        from ._southwell import southwell

        return southwell(patches, ff, tol=tol, max_iter=max_iter, show_progress=show_progress)
    if method == "progressive":
        from ._progressive import progressive

        return progressive(patches, tol=tol, max_shots=max_iter * patches.n, rays=ff.rays,
                           seed=ff.seed, frames=frames, callback=callback,
                           show_progress=show_progress)  # fmt: skip
    t0 = time.perf_counter()
    if not np.any(patches.emission > 0):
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
        B = _direct(patches, ff)
        history, status, iterations = [], "converged", 1
    else:
        system = SparseSystem(patches, ff, precision)
        step = system.apply if method == "jacobi" else _gauss_seidel_step(system, blocks)
        Bd, history, status = _iterate(system, step, tol, max_iter, show_progress, frames, callback)
        B = system.to_numpy(Bd)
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
