"""The form-factor matrix F: one sparse CSR structure, whichever method estimated it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._patches._mesh import Patches

# A patch with no kept ray counts this many rays' share of its area as exposed.
MIN_RAYS_SHARE = 0.5


@dataclass(frozen=True, eq=False)
class FormFactors:
    """Sparse F in CSR form: row i lists the patches j that patch i sends energy to.

    ``values`` is (nnz,) for one F shared by the colour channels, or (nnz, 3) when light is
    carried by coloured mirrors or glass (mirror-world transport with RGB throughput)."""

    n: int
    indptr: np.ndarray  # (n + 1,) int64
    indices: np.ndarray  # (nnz,) int32, sorted within each row
    values: np.ndarray  # (nnz,) or (nnz, 3) float64 F_ij
    method: str = "raytrace"
    options: dict = field(default_factory=dict)  # the method's settings (rays, seed, ...)
    # (n,) the share of each patch's area that lies outside solids (``_patches._solids``),
    # as the share of its rays that were kept; None: all of it. Row i is patch i's exposed
    # area's, so reciprocity reads A'_i F_ij = A'_j F_ji with A' = A * share.
    exposed_share: np.ndarray | None = None

    def exposed_area(self, patches: Patches) -> np.ndarray:
        """(n,) each patch's area outside solids: what its row of F is the mean over. A patch
        none of whose rays was kept may still have an exposed sliver that other rays reach:
        it counts half a ray's share, so that every area divides (``MIN_RAYS_SHARE``)."""
        area = np.asarray(patches.area, dtype=np.float64)
        if self.exposed_share is None:
            return area
        return area * np.maximum(self.exposed_share, MIN_RAYS_SHARE / self.rays)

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
    def channels(self) -> int:
        """1 when F is the same for R, G and B, else 3."""
        return 1 if self.values.ndim == 1 else 3

    def channel(self, c: int) -> np.ndarray:
        """(nnz,) the values of F in colour channel ``c``."""
        return self.values if self.values.ndim == 1 else self.values[:, c]

    @property
    def rows(self) -> np.ndarray:
        return np.repeat(np.arange(self.n), np.diff(self.indptr))

    def row_sums(self) -> np.ndarray:
        """(n,) sum_j F_ij, or (n, 3) per channel for a coloured F."""
        rows = self.rows
        sums = [np.bincount(rows, self.channel(c), self.n) for c in range(self.channels)]
        return sums[0] if self.channels == 1 else np.stack(sums, axis=1)

    def dot(self, x: np.ndarray) -> np.ndarray:
        """F x in float64 on the host, x of shape (n, 3) (residuals; solves run in Dr.Jit)."""
        rows = self.rows
        return np.stack(
            [
                np.bincount(rows, self.channel(c) * x[self.indices, c], self.n)
                for c in range(x.shape[1])
            ],
            axis=1,
        )

    def to_dense(self, channel: int = 0) -> np.ndarray:
        """Dense n x n matrix of one channel (tests and the direct solver only)."""
        dense = np.zeros((self.n, self.n))
        dense[self.rows, self.indices] = self.channel(channel)  # entries are unique per (i, j)
        return dense

    def grouped(self, patches: Patches) -> np.ndarray:
        """Shape-level F_GH = (1/A_G) sum_{i in G} A_i sum_{j in H} F_ij (the channel mean of
        a coloured F; A the exposed areas)."""
        shape = patches.shape
        g = len(patches.shape_ids)
        values = self.values if self.channels == 1 else self.values.mean(axis=1)
        exposed = self.exposed_area(patches)
        weight = exposed[self.rows] * values
        key = shape[self.rows] * g + shape[self.indices]
        total = np.bincount(key, weights=weight, minlength=g * g).reshape(g, g)
        area = np.bincount(shape, weights=exposed, minlength=g)
        return total / np.maximum(area, np.finfo(float).tiny)[:, None]

    @classmethod
    def from_entries(cls, n: int, rows, cols, values, *, method: str, options: dict,
                     exposed_share: np.ndarray | None = None):  # fmt: skip
        """Assemble CSR from (row, col, value) triples, values (m,) or (m, 3) per channel;
        duplicates are summed, zeros dropped."""
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        values = np.asarray(values, dtype=np.float64)
        keep = values != 0 if values.ndim == 1 else np.any(values != 0, axis=1)
        key = rows[keep] * n + cols[keep]
        if np.all(key[1:] > key[:-1]):  # already sorted and unique (raytrace): no sort needed
            uniq, summed = key, values[keep]
        else:
            uniq, inverse = np.unique(key, return_inverse=True)
            kept = values[keep]
            columns = [kept] if kept.ndim == 1 else list(kept.T)
            summed = np.stack(
                [np.bincount(inverse, weights=v, minlength=len(uniq)) for v in columns], axis=-1
            )
            summed = summed[:, 0] if kept.ndim == 1 else summed
        r = uniq // n
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(r, minlength=n), out=indptr[1:])
        return cls(n, indptr, (uniq % n).astype(np.int32), summed, method, dict(options),
                   exposed_share)  # fmt: skip
