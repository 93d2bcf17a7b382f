"""Stage 3: the form-factor matrix F, a sparse structure shared by every method.

F_ij is the fraction of the energy leaving patch i (diffusely) that arrives directly at the
front of patch j. Methods differ in how they estimate it (see ``FORM_FACTOR_METHODS``); all
return the same CSR structure, so solvers, rendering and the CLI do not care which was used.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from ._analytic import analytic
from ._disk import disk
from ._hemicube import hemicube
from ._hemisphere import hemisphere
from ._raytrace import raytrace
from ._single_plane import single_plane

# Every method: fn(patches, *, show_progress, **options) -> (rows, cols, values of F_ij).
FORM_FACTOR_METHODS = {
    "raytrace": raytrace,  # Monte-Carlo, cosine-weighted rays (Nusselt's analogue)
    "analytic": analytic,  # Stokes/Lambert contour integral + shadow-ray visibility
    "disk": disk,  # Wallace et al. 1989: source samples as disks, one shadow ray each
    "hemisphere": hemisphere,  # Nusselt's analogue on a deterministic stratified grid
    "hemicube": hemicube,  # Cohen & Greenberg 1985: delta form factors, ray-cast item buffer
    "single-plane": single_plane,  # Sillion & Puech 1989: one plane above the patch
}


def effective_options(method: str, options: dict) -> dict:
    """The method's settings with its defaults filled in (what the result depends on)."""
    import inspect

    params = inspect.signature(FORM_FACTOR_METHODS[method]).parameters
    full = {
        k: p.default
        for k, p in params.items()
        if p.kind is p.KEYWORD_ONLY and k != "show_progress" and p.default is not p.empty
    }
    unknown = set(options) - set(full)
    if unknown:
        raise DiffradError(f"form-factor method {method!r} takes no option {sorted(unknown)}")
    return {**full, **options}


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


def compute_form_factors(
    patches: Patches, *, method: str = "raytrace", show_progress: bool = True, **options
) -> FormFactors:
    """Form factors of all patch pairs by ``method``; options are the method's own
    (``raytrace``: ``rays`` (default 1024), ``seed``)."""
    if method not in FORM_FACTOR_METHODS:
        names = ", ".join(FORM_FACTOR_METHODS)
        raise DiffradError(f"--form-factors {method!r}: choose one of {names}")
    options = effective_options(method, options)
    if patches.specular and "mirror_world" not in options:
        warnings.warn(
            f"--form-factors {method}: specular objects only block light "
            "(mirror-world transport needs --form-factors raytrace)",
            stacklevel=2,
        )
    rows, cols, values = FORM_FACTOR_METHODS[method](
        patches, show_progress=show_progress, **options
    )
    return FormFactors.from_entries(patches.n, rows, cols, values, method=method, options=options)
