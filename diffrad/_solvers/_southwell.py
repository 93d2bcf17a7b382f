"""Southwell relaxation of B = E + diag(rho) F B (method ``southwell``).

Southwell keeps the residual r = E + diag(rho) F B - B and relaxes one patch at a time: the
one with the largest *unshot power* A_i sum_c r_ic (all three colour channels together: the
channel sum is the quantity whose decrease is proved below, and relaxing all channels of the
chosen patch at once costs no more than one). Relaxing i by dB_i = r_i / (1 - rho_i F_ii)
zeroes r_i and changes every other residual by

    r_j += rho_j F_ji dB_i,

i.e. it needs *column* i of F. The stored structure holds rows F_i., so by default
(``columns="reciprocity"``) the column is taken from row i through reciprocity,
F_ji = A_i F_ij / A_j: one step touches row i only, O(row length). This is progressive
refinement with a stored F (Gortler, Cohen & Slusallek 1993: progressive refinement *is*
Southwell relaxation).

Because ray-traced form factors are reciprocal only in expectation, ``reciprocity`` solves
B = E + diag(rho) F' B with F' = A^-1 F^T A (``reciprocal_form_factors``), which differs from
the stored F by Monte-Carlo noise. ``columns="transpose"`` instead builds the exact columns
(CSR of F^T, O(nnz) once) and solves the same system as Jacobi, Gauss-Seidel and direct.

Convergence. In power P = A r the reciprocity update is P <- P - P_i e_i + diag(rho) F^T e_i
P_i, and every column of diag(rho) F^T sums to at most rho_max (rows of F sum to <= 1). Hence
each step lowers the total unshot power sum_jc P_jc by at least (1 - rho_max) P_i, and since i
carries the largest power, P_{k+1} <= (1 - (1 - rho_max) / n) P_k: a geometric decrease of at
least a factor rho_max per n steps. Residuals stay >= 0 (all terms are non-negative). For
``transpose`` the same holds only up to the Monte-Carlo non-reciprocity of F (column sums of
diag(rho) F weighted by area need not be <= rho_max); it converges as fast in practice.

Cost and comparison with the sweep-based solvers. A step is the O(row length) update above
plus the choice of the next patch, an O(n) ``argmax`` in numpy (a C loop, no Python loop
over patches), and the O(n) stopping test. **n relaxations count as one sweep**, the work of
one Jacobi iteration in patch updates; ``work`` also counts the row entries touched, in units
of nnz (one Jacobi sweep touches nnz entries). ``max_iter`` is in sweeps too, so
``--max-iter`` means the same for every solver. With ``block=k > 1`` each step relaxes the
k largest patches at once (block Southwell; Jacobi among the k, O(n + their entries)); the
proof above holds for it unchanged (sum over the k relaxed patches). The state is float64
numpy on the host: relaxation is sequential and small per step, unsuited to kernel launches.

Stopping: relative residual max|r| / max|E| <= tol, the residual tracked incrementally;
``Solution.residual`` is recomputed from B in float64 for the system solved.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .._core._errors import DiffradError, OptionError
from .._core._progress import progress
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches
from ._solution import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL,
    Solution,
    check_direct_light,
    check_tol,
    relative_residual,
)

COLUMNS = ("reciprocity", "transpose")
HISTORY_POINTS_PER_SWEEP = 8  # default recording density of the history


@dataclass(frozen=True, eq=False)
class SouthwellSolution(Solution):
    """A Solution with Southwell's own counters. ``iterations`` counts steps (each relaxes
    ``block`` patches); ``history`` holds max|r| / max|E| at the recorded steps."""

    relaxations: int = 0  # patches relaxed in all
    sweeps: float = 0.0  # relaxations / n: n relaxations = one sweep
    work: float = 0.0  # row entries touched / nnz: one Jacobi sweep = 1
    block: int = 1
    columns: str = "reciprocity"
    residual_stored: float = math.nan  # true residual against the stored F (not F')
    history_sweeps: tuple[float, ...] = ()  # relaxations / n at each history point
    history_power: tuple[float, ...] = ()  # unshot power sum A r / sum A E at each point
    history_seconds: tuple[float, ...] = ()


def _reciprocal_values(patches: Patches, ff: FormFactors) -> np.ndarray:
    """A_i F_ij / A_j for every stored entry (per channel for a coloured F)."""
    area = ff.exposed_area(patches)
    a, b = area[ff.rows], area[ff.indices]
    if ff.channels == 3:
        a, b = a[:, None], b[:, None]
    return ff.values * a / b


def reciprocal_form_factors(patches: Patches, ff: FormFactors) -> FormFactors:
    """F' = A^-1 F^T A, F'_ji = A_i F_ij / A_j: the matrix that shooting from the stored rows
    uses. Equal to F where F is exactly reciprocal; the same structure transposed."""
    scaled = _reciprocal_values(patches, ff)
    options = {**ff.options, "reciprocal": True}
    return FormFactors.from_entries(
        ff.n, ff.indices, ff.rows, scaled, method=ff.method, options=options,
        exposed_share=ff.exposed_share,
    )  # fmt: skip


def _check(patches: Patches, ff: FormFactors, tol, max_iter, block, columns, record_every):
    check_tol(tol)
    if not (isinstance(max_iter, int) and not isinstance(max_iter, bool) and max_iter > 0):
        raise OptionError("max_iter", "must be a positive integer", max_iter)
    if not (isinstance(block, int) and not isinstance(block, bool) and block > 0):
        raise OptionError("block", "must be a positive integer", block)
    if columns not in COLUMNS:
        raise DiffradError(f"columns {columns!r}: choose one of {', '.join(COLUMNS)}")
    if record_every is not None and not (isinstance(record_every, int) and record_every > 0):
        raise DiffradError(f"record_every {record_every}: must be a positive integer")
    if ff.n != patches.n:
        raise DiffradError(f"form factors are for {ff.n} patches, the scene has {patches.n}")


def _column_structure(patches: Patches, ff: FormFactors, columns: str):
    """(indptr, cols, vals): row i lists the j with C_ij = F_ji, the coefficients of r_j's
    update when patch i is relaxed; vals (nnz, 1), or (nnz, 3) for a coloured F."""
    if columns == "reciprocity":
        vals = _reciprocal_values(patches, ff)
        return ff.indptr, ff.indices.astype(np.int64), vals.reshape(ff.nnz, ff.channels)
    t = FormFactors.from_entries(
        ff.n, ff.indices, ff.rows, ff.values, method=ff.method, options=ff.options
    )
    return t.indptr, t.indices.astype(np.int64), t.values.reshape(t.nnz, t.channels)


def southwell(
    patches: Patches,
    ff: FormFactors,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    block: int = 1,
    columns: str = "reciprocity",
    record_every: int | None = None,
    show_progress: bool = False,
) -> SouthwellSolution:
    """Solve by Southwell relaxation (module docstring). ``max_iter`` is in sweeps (n
    relaxations each); ``record_every`` (steps) sets the history's density, by default
    ``HISTORY_POINTS_PER_SWEEP`` points per sweep."""
    _check(patches, ff, tol, max_iter, block, columns, record_every)
    check_direct_light(patches)
    t0 = time.perf_counter()
    n = patches.n
    method = "southwell"
    if not np.any(patches.source > 0):
        zero = np.zeros((n, 3))
        return SouthwellSolution(
            zero, method, 0, 0.0, (), "no_emission", time.perf_counter() - t0,
            block=block, columns=columns, residual_stored=0.0,
        )  # fmt: skip
    indptr, cols, cvals = _column_structure(patches, ff, columns)
    rho = np.asarray(patches.reflectance, dtype=np.float64)
    E = np.asarray(patches.source, dtype=np.float64)
    area = ff.exposed_area(patches)  # a patch partly inside a solid: its power is its rest's
    rows = np.repeat(np.arange(n), np.diff(indptr))
    own = cols == rows
    diag = np.stack(
        [np.bincount(rows[own], cvals[own, c], minlength=n) for c in range(cvals.shape[1])], 1
    )
    relax = 1.0 / (1.0 - rho * diag)  # 1 when F_ii = 0 (planar patches): exact
    coef = rho[cols] * cvals  # (nnz, 3): rho_j C_ij
    row_len = np.diff(indptr)
    nnz = max(int(indptr[-1]), 1)

    B = np.zeros((n, 3))
    r = E.copy()
    score = area * r.sum(axis=1)
    scale = float(E.max())
    total_power = float(score.sum())
    k = min(block, n)
    steps_per_sweep = math.ceil(n / k)
    record = record_every or max(1, math.ceil(steps_per_sweep / HISTORY_POINTS_PER_SWEEP))
    max_steps = max_iter * steps_per_sweep

    history, h_sweeps, h_power, h_seconds = [], [], [], []
    relaxations = touched = steps = 0
    status = "max_iter"
    res = float(r.max()) / scale
    bar = progress(None, desc="southwell", unit="sweep", total=max_iter, disable=not show_progress)
    while True:
        if res <= tol:
            status = "converged"
        if steps % record == 0 or status == "converged" or steps >= max_steps:
            history.append(res)
            h_sweeps.append(relaxations / n)
            h_power.append(float(score.sum()) / total_power)
            h_seconds.append(time.perf_counter() - t0)
        if status == "converged" or steps >= max_steps:
            break
        if k == 1:
            i = int(score.argmax())
            d = r[i] * relax[i]
            B[i] += d
            r[i] -= d
            lo, hi = indptr[i], indptr[i + 1]
            c = cols[lo:hi]
            r[c] += coef[lo:hi] * d
            score[c] = area[c] * r[c].sum(axis=1)
            score[i] = area[i] * r[i].sum()
            touched += hi - lo
        else:
            chosen = np.argpartition(score, n - k)[n - k :]
            d = r[chosen] * relax[chosen]
            B[chosen] += d
            r[chosen] -= d
            lengths = row_len[chosen]
            starts = indptr[chosen]
            owner = np.repeat(np.arange(k), lengths)
            pos = np.arange(int(lengths.sum())) + np.repeat(
                starts - (np.cumsum(lengths) - lengths), lengths
            )
            c = cols[pos]
            inc = coef[pos] * d[owner]
            for ch in range(3):
                r[:, ch] += np.bincount(c, inc[:, ch], minlength=n)
            score = area * r.sum(axis=1)
            touched += int(lengths.sum())
        relaxations += k
        steps += 1
        res = float(r.max()) / scale
        if steps % steps_per_sweep == 0:
            bar.update(1)
            bar.set_postfix_str(f"residual {res:.1e}", refresh=False)
    bar.close()

    if columns == "reciprocity":
        residual = relative_residual(patches, reciprocal_form_factors(patches, ff), B)
        residual_stored = relative_residual(patches, ff, B)
    else:
        residual = residual_stored = relative_residual(patches, ff, B)
    return SouthwellSolution(
        B,
        method,
        steps,
        residual,
        tuple(history),
        status,
        time.perf_counter() - t0,
        relaxations=relaxations,
        sweeps=relaxations / n,
        work=touched / nnz,
        block=k,
        columns=columns,
        residual_stored=residual_stored,
        history_sweeps=tuple(h_sweeps),
        history_power=tuple(h_power),
        history_seconds=tuple(h_seconds),
    )
