"""Fixed low-discrepancy points for per-patch averages (texture means, exposed shares)."""

from __future__ import annotations

import numpy as np


def hammersley(count: int) -> np.ndarray:
    """(count, 2) the 2D Hammersley set ((k + 1/2) / count, radical inverse of k in base 2),
    its second coordinate also moved to the middle of its stratum, so that no point lies on
    a stratum's edge (or, warped onto a triangle, on the triangle's edge)."""
    k = np.arange(count, dtype=np.uint32)
    bits = (k[:, None] >> np.arange(32, dtype=np.uint32)) & 1
    radical = (bits * 2.0 ** -np.arange(1, 33)).sum(axis=1)  # exact: dyadic terms
    return np.stack([(k + 0.5) / count, np.mod(radical + 0.5 / count, 1.0)], axis=1)
