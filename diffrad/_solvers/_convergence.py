"""Whether the radiosity system has a finite solution, decided exactly on the discrete F.

Every solver computes (or approximates) the Neumann series B = sum_k M^k S of
B = S + M B, M = diag(rho) F, S = ``patches.source``. Rows of F sum to at most 1 and rho is at
most 1, so rows of M sum to at most 1 and the series converges unless M's spectral radius is
1. For a nonnegative matrix that radius is the largest over the strongly connected components
K of the graph of F (i -> j where F_ij > 0), and an irreducible M_KK whose rows sum to at most
1 has radius 1 exactly when every row sums to 1: every patch of K has rho = 1 and sends all
its light (row sum 1) into K alone. Such a K is a closed reflectance-1 enclosure: light in it
is never absorbed and never leaves. Per colour channel (of rho, and of F where coloured
mirrors make it RGB):

* light in K (S > 0 on a patch of K): B grows without bound there, the system has no finite
  solution, and it is refused;
* no light in K: K gathers only from K, so B = 0 there exactly (the limit of rho -> 1 from
  below). Reflectance 0 on K gives the same B everywhere and a nonsingular system for every
  solver. This is the inside of a closed two-sided mesh of reflectance 1, which only sees
  itself.

A row sum or reflectance within ``ONE`` of 1 counts as 1: float32 rounding, below which no
float32 solve could converge anyway. Edges count however small their F: a leak is a leak.
With Monte-Carlo form factors the row sums are 1 only where every ray hit a patch.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from .._core._errors import DiffradError
from .._formfactors._hierarchy import LinkedFormFactors
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches

ONE = 1e-6  # tolerance of "equal to 1" for rho and row sums of F
_NAMED = 8  # shape ids listed in a message


def _closed_classes(tight: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(n,) component label of each patch in a closed class of the ``tight`` patches (rho = 1,
    row sum 1), -1 elsewhere. A class is closed when no edge leaves it."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(tight)
    members = np.flatnonzero(tight)
    local = np.full(n, -1)
    local[members] = np.arange(len(members))
    from_tight = tight[rows]
    r, c = local[rows[from_tight]], cols[from_tight]
    inside = tight[c]
    ri, ci = r[inside], local[c[inside]]
    graph = csr_matrix(
        (np.ones(len(ri), dtype=np.int8), (ri, ci)), shape=(len(members), len(members))
    )
    count, label = connected_components(graph, directed=True, connection="strong")
    leaves = np.zeros(count, dtype=bool)
    leaves[label[r[~inside]]] = True  # an edge to a patch that absorbs or leaks
    leaves[label[ri][label[ri] != label[ci]]] = True  # an edge into another class
    out = np.full(n, -1)
    closed = ~leaves[label]
    out[members[closed]] = label[closed]
    return out


def _shapes(patches: Patches, mask: np.ndarray) -> str:
    ids = [patches.shape_ids[k] for k in np.unique(patches.shape[mask])]
    more = f" and {len(ids) - _NAMED} more" if len(ids) > _NAMED else ""
    names = ", ".join(repr(s) for s in ids[:_NAMED]) + more
    return f"shape{'s' if len(ids) > 1 else ''} {names}"


def check_convergent(patches: Patches, ff: FormFactors) -> Patches:
    """Refuse a system with no finite solution (a closed reflectance-1 enclosure holding
    light); return ``patches`` with reflectance 0 on closed reflectance-1 enclosures that no
    light reaches (their B is 0 either way), or ``patches`` itself when there are none."""
    rho = patches.reflectance
    one = rho >= 1.0 - ONE
    if not one.any():
        return patches
    if isinstance(ff, LinkedFormFactors):  # links between clusters: no patch graph to search
        warnings.warn(
            f"{_shapes(patches, one.any(axis=1))}: reflectance 1 with hierarchical "
            "form factors, whose links cannot tell a closed enclosure (no finite solution) "
            "from an open one; a solve that does not converge says so",
            stacklevel=2,
        )
        return patches
    rows, cols = ff.rows, ff.indices.astype(np.int64)
    sums = ff.row_sums().reshape(patches.n, -1)  # (n, 1), or (n, 3) for a coloured F
    source = patches.source
    lit = np.zeros(patches.n, dtype=bool)
    dark = np.zeros((patches.n, 3), dtype=bool)
    found: dict[tuple, np.ndarray] = {}  # one graph search per distinct (F, tight set)
    for c in range(3):
        k = 0 if ff.channels == 1 else c
        tight = one[:, c] & (sums[:, k] >= 1.0 - ONE)
        if not tight.any():
            continue
        key = (k, tight.tobytes())
        if key not in found:
            edge = ff.channel(k) > 0
            found[key] = _closed_classes(tight, rows[edge], cols[edge])
        label = found[key]
        closed = label >= 0
        if not closed.any():
            continue
        has_light = np.zeros(label.max() + 1, dtype=bool)
        has_light[label[closed & (source[:, c] > 0)]] = True
        lit |= closed & has_light[np.maximum(label, 0)]
        dark[:, c] = closed & ~has_light[np.maximum(label, 0)]
    if lit.any():
        raise DiffradError(
            f"{_shapes(patches, lit)}: {int(lit.sum())} patches of reflectance 1 enclose light "
            "that they neither absorb nor let out: the radiosity system has no finite "
            "solution; lower their reflectance below 1"
        )
    if not dark.any():
        return patches
    any_dark = dark.any(axis=1)
    warnings.warn(
        f"{_shapes(patches, any_dark)}: {int(any_dark.sum())} patches of reflectance 1 see "
        "only each other and no light reaches them (the inside of a closed mesh?): "
        "their radiosity is 0",
        stacklevel=2,
    )
    return dataclasses.replace(patches, reflectance=np.where(dark, 0.0, rho))
