"""The form-factor matrix F: one sparse CSR structure, whichever method estimated it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._patches._mesh import Patches


@dataclass(frozen=True, eq=False)
class FormFactors:
    """Sparse F in CSR form: row i lists the patches j that patch i sends energy to."""

    n: int
    indptr: np.ndarray  # (n + 1,) int64
    indices: np.ndarray  # (nnz,) int32, sorted within each row
    values: np.ndarray  # (nnz,) float64 F_ij
    method: str = "raytrace"
    options: dict = field(default_factory=dict)  # the method's settings (rays, seed, ...)

    @property
    def rays(self) -> int | None:
        return self.options.get("rays")

    @property
    def seed(self) -> int | None:
        return self.options.get("seed")

    @property
    def nnz(self) -> int:
        return len(self.indices)

    @property
    def rows(self) -> np.ndarray:
        return np.repeat(np.arange(self.n), np.diff(self.indptr))

    def row_sums(self) -> np.ndarray:
        return np.bincount(self.rows, weights=self.values, minlength=self.n).astype(np.float64)

    def dot(self, x: np.ndarray) -> np.ndarray:
        """F x in float64 on the host, x of shape (n, 3) (residuals; solves run in Dr.Jit)."""
        rows, vals = self.rows, self.values
        return np.stack(
            [np.bincount(rows, vals * x[self.indices, c], self.n) for c in range(x.shape[1])],
            axis=1,
        )

    def to_dense(self) -> np.ndarray:
        """Dense n x n matrix (tests and the direct solver only)."""
        dense = np.zeros((self.n, self.n))
        dense[self.rows, self.indices] = self.values  # CSR entries are unique per (i, j)
        return dense

    def grouped(self, patches: Patches) -> np.ndarray:
        """Shape-level F_GH = (1/A_G) sum_{i in G} A_i sum_{j in H} F_ij."""
        shape = patches.shape
        g = len(patches.shape_ids)
        weight = patches.area[self.rows] * self.values
        key = shape[self.rows] * g + shape[self.indices]
        total = np.bincount(key, weights=weight, minlength=g * g).reshape(g, g)
        area = np.bincount(shape, weights=patches.area, minlength=g)
        return total / area[:, None]

    @classmethod
    def from_entries(cls, n: int, rows, cols, values, *, method: str, options: dict):
        """Assemble CSR from (row, col, value) triples; duplicates are summed, zeros dropped."""
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        values = np.asarray(values, dtype=np.float64)
        keep = values != 0
        key = rows[keep] * n + cols[keep]
        if np.all(key[1:] > key[:-1]):  # already sorted and unique (raytrace): no sort needed
            uniq, summed = key, values[keep]
        else:
            uniq, inverse = np.unique(key, return_inverse=True)
            summed = np.bincount(inverse, weights=values[keep], minlength=len(uniq))
        r = uniq // n
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(r, minlength=n), out=indptr[1:])
        return cls(n, indptr, (uniq % n).astype(np.int32), summed, method, dict(options))
