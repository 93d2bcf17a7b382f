"""Block Gauss-Seidel (method ``gauss-seidel``): rows are cut into contiguous blocks of about
equal non-zero count, updated in turn, each from the latest values of all blocks before it
(Jacobi within a block). With one block it is Jacobi; with n blocks, Gauss-Seidel."""

from __future__ import annotations

import drjit as dr
import numpy as np

from ._operator import RadiosityOperator

DEFAULT_BLOCKS = 8  # measured on the Cornell box: 14 sweeps at 8 blocks and at 64, 15 at 4


def blocks(indptr: np.ndarray, n: int, count: int):
    """Contiguous row ranges of about equal non-zero count (patches of a shape stay together)."""
    targets = np.linspace(0, indptr[-1], count + 1)
    cuts = np.unique(np.clip(np.searchsorted(indptr, targets), 0, n))
    cuts[0], cuts[-1] = 0, n
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]


def gauss_seidel_step(op: RadiosityOperator, E, rho, count: int = DEFAULT_BLOCKS):
    """One sweep x -> x' of block Gauss-Seidel on x = E + diag(rho) F x (values of ``op``)."""
    Value, UInt32 = op.Value, op.UInt32
    rows_np = np.repeat(np.arange(op.n), np.diff(op.indptr))
    plan = []
    for a, b in blocks(op.indptr, op.n, count):
        lo, hi = op.indptr[a], op.indptr[b]
        idx = UInt32(np.arange(a, b, dtype=np.uint32))
        entries = UInt32(np.arange(lo, hi, dtype=np.uint32))
        plan.append(
            (
                idx,
                UInt32((rows_np[lo:hi] - a).astype(np.uint32)),
                dr.gather(UInt32, op.cols, entries),
                dr.gather(op.Entry, op.vals, entries),
                dr.gather(Value, E, idx),
                dr.gather(Value, rho, idx),
                b - a,
            )
        )
    dr.eval([p[:6] for p in plan])

    def step(B):
        B = Value(B)  # a copy: the caller compares against the old iterate
        for idx, rows, cols, vals, E_k, rho_k, size in plan:
            dr.scatter(B, E_k + rho_k * op.product(B, rows, cols, vals, size), idx)
            dr.eval(B)
        return B

    return step
