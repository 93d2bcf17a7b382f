"""The radiosity operator: F as Dr.Jit CSR arrays, with the one sparse product and the one
Jacobi iteration that every Dr.Jit solve uses (the forward Jacobi, block Gauss-Seidel and
Krylov solves, and the tangent and adjoint solves of ``diffrad._inverse``).

``RadiosityOperator.solve`` solves (I - diag(rho) F) x = rhs, or its transpose, batched over
right-hand sides, by Jacobi (``method="jacobi"``): x <- rhs + rho * (F x), resp.
x <- rhs + F^T (rho * x), from x = rhs. F^T diag(rho) has the spectrum of diag(rho) F, so its
spectral radius is < 1 and the transposed iteration converges too; unlike the primal one its
max-norm need not decrease monotonically (columns of F may sum to more than 1). Or by
BiCGSTAB (``method="bicgstab"``, ``_krylov``) on the same primal or transposed system.

``RadiosityOperator(ff, area=A)`` holds the symmetrised F~ = A^-1 (A F + (A F)^T) / 2 instead
of F (for ``cg``): its entries are F's and those of A^-1 F^T A, each halved, without merging
the pairs that appear twice (the scatter-add sums them), so it has 2 nnz entries and no CSR
row pointer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._formfactors._matrix import FormFactors
from ._krylov import krylov, start_from

PRECISIONS = ("float32", "float64")
DEFAULT_TOL = {"float32": 1e-6, "float64": 1e-12}  # of the tangent and adjoint solves
DEFAULT_MAX_ITER = 10_000  # of the tangent and adjoint solves
OPERATOR_METHODS = ("jacobi", "bicgstab")  # of the tangent and adjoint solves


def array_types(precision: str, channels: int = 3):
    """(Float, per-patch value, UInt32) types of the current Mitsuba variant (LLVM or CUDA)
    in ``precision``; the value is Array3 for three colour channels, Float for one."""
    if precision == "float32":
        return mi.Float, mi.Array3f if channels == 3 else mi.Float, mi.UInt32
    if precision == "float64":
        return mi.Float64, mi.Array3f64 if channels == 3 else mi.Float64, mi.UInt32
    raise DiffradError(f"precision {precision!r}: choose one of {', '.join(PRECISIONS)}")


@dataclass(frozen=True)
class SolveStats:
    """How a (batched) solve ended. ``delta``: Jacobi's largest relative update
    max|x_new - x| / max|rhs| over the batch at the last iteration (the residual of the
    iterate before it); BiCGSTAB's largest true relative residual max|rhs - A x| / max|rhs|."""

    iterations: int
    delta: float
    status: str  # "converged", "max_iter", "stagnated" or "zero" (all right-hand sides zero)
    transpose: bool
    batch: int
    method: str = "jacobi"

    @property
    def converged(self) -> bool:
        return self.status in ("converged", "zero")


PAD = 64  # entries of F are stored in multiples of this (zeros at patch 0)


def _padded(rows, cols, vals):
    """F's entries with zero entries at (0, 0) appended to a multiple of ``PAD``: no kernel
    over them has a partial last vector. With a partial one (37,087,229 float64 entries:
    the Cornell box at 13,440 patches x 8192 rays) the LLVM backend crashed in the first
    product, the size-dependent masked-tail failure of Dr.Jit's issue #468. An F without
    entries (a scene whose patches see no other: one flat plate) gets one block of zeros,
    so its products are kernels of width > 0 (F x = 0) like any other's."""
    extra = -len(vals) % PAD or (PAD if len(vals) == 0 else 0)
    if extra == 0:
        return rows, cols, vals
    zeros = np.zeros((extra, *vals.shape[1:]))
    pad = np.zeros(extra, dtype=np.asarray(rows).dtype)
    return np.concatenate([rows, pad]), np.concatenate([cols, pad]), np.concatenate([vals, zeros])


def iterate(step, x, measure, *, tol: float, max_iter: int, show_progress=False, callback=None,
            resolution=None):  # fmt: skip
    """The one fixed-point loop: x <- step(x) until ``measure(|x_new - x|) <= tol`` or
    ``max_iter`` steps. ``callback(k, x)`` sees every iterate. ``resolution(x)``, where
    given, is the smallest update the working precision resolves at x (in ``measure``'s
    units): an update at or below it also ends the loop, since rounding keeps it from
    shrinking further. Returns (x, history, status)."""
    history: list[float] = []
    status = "max_iter"
    bar = progress(range(max_iter), desc="solve", unit="it", disable=not show_progress)
    for _ in bar:
        x_new = step(x)
        change = dr.abs(x_new - x)
        dr.eval(x_new, change)  # one kernel for the step and its update
        delta = measure(change)
        x = x_new
        history.append(delta)
        if not math.isfinite(delta):
            raise DiffradError("the radiosity solve diverged (NaN or inf): is rho < 1?")
        bar.set_postfix_str(f"residual {delta:.1e}", refresh=False)
        if callback is not None:
            callback(len(history), x)
        if delta <= tol or (resolution is not None and delta <= resolution(x)):
            status = "converged"
            break
    bar.close()
    return x, history, status


class RadiosityOperator:
    """F as Dr.Jit CSR arrays (and, by swapping rows and columns, F^T), built once per form
    factors, in float32 or float64, for three colour channels or one (a grey scene).
    Vectors are values (``Value``) of width ``batch * n``."""

    def __init__(
        self,
        ff: FormFactors,
        *,
        precision: str = "float64",
        channels: int = 3,
        area: np.ndarray | None = None,
    ):
        if ff.channels == 3 and channels == 1:
            raise DiffradError("a coloured F (mirror-world RGB) needs channels=3")
        self.Float, self.Value, self.UInt32 = array_types(precision, channels)
        self.precision = precision
        self.channels = channels
        self.n = ff.n
        rows, cols, vals = ff.rows, ff.indices, ff.values
        if area is None:
            self.system = "stored"
            self.indptr = ff.indptr
        else:
            area = np.asarray(area, dtype=np.float64)
            if area.shape != (ff.n,) or not np.all(area > 0):
                raise DiffradError(f"area: expected {ff.n} positive patch areas")
            self.system = "symmetrised"
            self.indptr = None  # not CSR: F's entries, then those of A^-1 F^T A
            rows, cols = np.concatenate([rows, cols]), np.concatenate([cols, rows])
            ratio = area[ff.rows] / area[ff.indices]
            ratio = ratio if vals.ndim == 1 else ratio[:, None]
            vals = 0.5 * np.concatenate([vals, vals * ratio])
        rows, cols, vals = _padded(rows, cols, vals)
        self.nnz = len(vals)
        self._values = vals  # host float64 values, for another precision of the same matrix
        self._rows, self._cols = rows, cols  # host indices, for the sorted transpose
        self._transpose = None
        self.rows = self.UInt32(rows.astype(np.uint32))
        self.cols = self.UInt32(cols.astype(np.uint32))
        self.vals = self._entry_values(vals)
        dr.eval(self.rows, self.cols, self.vals)

    @property
    def Entry(self):  # noqa: N802 (a type)
        """The type of F's entries: Float, or the per-patch value for a coloured F."""
        return self.Float if self._values.ndim == 1 else self.Value

    def _entry_values(self, vals: np.ndarray):
        return self.Float(vals) if vals.ndim == 1 else self.Value(*vals.T)

    def with_precision(self, precision: str) -> RadiosityOperator:
        """The same matrix in ``precision`` (sharing the index arrays)."""
        if precision == self.precision:
            return self
        other = object.__new__(type(self))
        other.__dict__.update(self.__dict__)
        other.Float, other.Value, other.UInt32 = array_types(precision, self.channels)
        other.precision = precision
        other._upload()
        return other

    def _upload(self) -> None:
        """The matrix's values in this operator's precision (the indices are shared)."""
        self.vals = self._entry_values(self._values)
        self._transpose = None
        dr.eval(self.vals)

    @property
    def Array3(self):  # noqa: N802 (a type)
        """The per-patch value type (Array3 of three channels)."""
        return self.Value

    def vector(self, values: np.ndarray):
        """(n, 3) host values as a Dr.Jit value (its first channel only for one channel)."""
        return self.Value(*values[:, : self.channels].T)

    def to_numpy(self, x) -> np.ndarray:
        """A value of width n as (n, 3) float64 (one channel repeated for a grey scene)."""
        values = np.array(x, dtype=np.float64).reshape(self.channels, -1).T
        return np.repeat(values, 3 // self.channels, axis=1)

    # -- sparse products ----------------------------------------------------------------

    def product(self, x, rows, cols, vals, size: int):
        """y_i = sum_j v_ij x_j over the CSR entries (rows, cols, vals): a scatter-add into
        ``size`` rows; differentiable in x."""
        y = dr.zeros(self.Value, size)
        dr.scatter_reduce(dr.ReduceOp.Add, y, vals * dr.gather(self.Value, x, cols), rows)
        return y

    def _transposed(self):
        """F^T's entries sorted by their row (F's column), made on first use: a scatter-add
        into rows in order is ~5x faster than into F's columns, which are scattered (3360
        Cornell patches: a float64 adjoint BiCGSTAB solve 0.43 s against 0.12 s primal)."""
        if self._transpose is None:
            order = np.argsort(self._cols, kind="stable")
            vals = self._values[order]
            self._transpose = (
                self.UInt32(self._cols[order].astype(np.uint32)),
                self.UInt32(self._rows[order].astype(np.uint32)),
                self._entry_values(vals),
                vals,
            )
            dr.eval(*self._transpose[:3])
        return self._transpose[:3]

    def _entries(self, batch: int, transpose: bool = False):
        rows, cols, vals = self._transposed() if transpose else (self.rows, self.cols, self.vals)
        if batch == 1:
            return rows, cols, vals
        idx = dr.arange(self.UInt32, batch * self.nnz)
        e = idx % self.nnz
        offset = (idx // self.nnz) * self.n
        return (
            dr.gather(self.UInt32, rows, e) + offset,
            dr.gather(self.UInt32, cols, e) + offset,
            dr.gather(self.Entry, vals, e),
        )

    def F(self, x, *, transpose: bool = False, batch: int = 1):  # noqa: N802 (the matrix)
        """F x (or F^T x) for each of ``batch`` stacked vectors; differentiable in x."""
        rows, cols, vals = self._entries(batch, transpose)
        return self.product(x, rows, cols, vals, batch * self.n)

    def broadcast(self, rho, batch: int):
        """rho of width n (shared) or batch * n, as width batch * n."""
        width = dr.width(rho)
        if width == batch * self.n:
            return rho
        if width != self.n:
            raise DiffradError(f"rho has {width} entries: expected {self.n} or {batch * self.n}")
        if batch == 1:
            return rho
        return dr.gather(self.Value, rho, dr.arange(self.UInt32, batch * self.n) % self.n)

    # -- the batched solve of the tangent and adjoint systems ----------------------------

    def _max_abs(self, x, batch: int) -> np.ndarray:
        """(batch, channels): max over patches of |x| per vector and channel."""
        a = np.abs(np.asarray(x.numpy(), dtype=np.float64)).reshape(self.channels, batch, self.n)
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
        method: str = "jacobi",
        x0=None,
    ):
        """x with (I - diag(rho) F) x = rhs, or (I - diag(rho) F)^T x = rhs (``transpose``),
        starting from ``x0`` (default rhs: the first bounce).

        ``method="jacobi"`` (``iterate``) until max|x_new - x| <= tol * max|rhs| (max over
        patches) for every vector of the batch and every channel (the channels are
        independent systems); ``method="bicgstab"`` (``_krylov``) until the true residual
        max|rhs - A x| <= tol * max|rhs| for each of them, in this operator's precision.
        Returns (x, SolveStats). Inputs are detached: this is the primal solver, not an AD
        operation.
        """
        tol = DEFAULT_TOL[self.precision] if tol is None else tol
        if method not in OPERATOR_METHODS:
            raise DiffradError(f"method {method!r}: choose one of {', '.join(OPERATOR_METHODS)}")
        if not (0 < tol < 1):  # a relative residual: at 1 the start meets it
            raise DiffradError(f"tol {tol}: must be in (0, 1)")
        if not (isinstance(max_iter, int) and max_iter > 0):
            raise DiffradError(f"max_iter {max_iter}: must be a positive integer")
        if self.system != "stored":
            raise DiffradError("the symmetrised operator is solved by cg only (krylov)")
        if method == "bicgstab":
            result = krylov("bicgstab", self, rhs, rho, tol=tol, max_iter=max_iter,
                            transpose=transpose, batch=batch, x0=x0)  # fmt: skip
            stats = SolveStats(result.iterations, result.residual, result.status, transpose,
                               batch, method)  # fmt: skip
            return result.x, stats
        rhs = self.Value(dr.detach(rhs))
        rho = self.broadcast(self.Value(dr.detach(rho)), batch)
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
            return dr.zeros(self.Value, batch * self.n), SolveStats(
                0, 0.0, "zero", transpose, batch
            )
        inv = np.where(active, 1.0 / np.where(active, scale, 1.0), 0.0)

        def step(x):
            if transpose:
                return rhs + self.F(rho * x, transpose=True, batch=batch)
            return rhs + rho * self.F(x, batch=batch)

        def measure(change) -> float:
            return float(np.max(self._max_abs(change, batch) * inv))

        start = self.Value(rhs) if x0 is None else start_from(self, x0, scale, batch)
        x, history, status = iterate(step, start, measure, tol=tol, max_iter=max_iter)
        return x, SolveStats(len(history), history[-1], status, transpose, batch)
