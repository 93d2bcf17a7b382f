"""Form factors by Monte-Carlo ray tracing (Nusselt's analogue): method ``raytrace``.

Each patch shoots ``rays`` rays from stratified points with cosine-weighted, stratified
directions. A cosine-weighted direction hits patch j with probability F_ij (the projected
solid angle of j over pi), so F_ij = (rays of i whose first hit is the front of j) / rays:
blocking is exact up to sampling. Points and directions are two Hammersley sets, each
Cranley-Patterson rotated per patch, paired by a per-patch Kensler permutation so that
position and direction strata are decorrelated. Every ray on its own is unbiased.
"""

from __future__ import annotations

import numpy as np

from ._errors import DiffradError
from ._patches import Patches
from ._progress import progress
from ._tracing import Tracer

DEFAULT_RAYS = 1024
CHUNK_RAYS = 1 << 22  # rays traced per kernel: bounds memory at O(chunk), not O(n * rays)


def _csr_rows(hits: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run-length encode sorted rows of hit patch ids: (row, col, count) of each non-zero."""
    rows, rays = hits.shape
    s = np.sort(hits, axis=1).ravel()
    row = np.repeat(np.arange(rows), rays)
    start = np.ones(len(s), dtype=bool)
    start[1:] = (s[1:] != s[:-1]) | (row[1:] != row[:-1])
    pos = np.flatnonzero(start)
    counts = np.diff(np.append(pos, len(s)))
    keep = s[pos] >= 0
    return row[pos][keep], s[pos][keep], counts[keep]


def raytrace(patches: Patches, *, rays: int = DEFAULT_RAYS, seed: int = 0, show_progress=True):
    """(rows, cols, values) of F from ``rays`` rays per patch."""
    if not (isinstance(rays, int) and not isinstance(rays, bool) and rays > 0):
        raise DiffradError(f"--rays {rays}: must be a positive integer")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise DiffradError(f"--seed {seed}: must be an integer in [0, 2^32)")
    tracer = Tracer(patches)
    n = patches.n
    per_chunk = max(1, CHUNK_RAYS // rays)
    rows, cols, counts = [], [], []
    starts = range(0, n, per_chunk)
    for first in progress(starts, desc="form factors", unit="chunk", disable=not show_progress):
        count = min(per_chunk, n - first)
        # Generation and tracing fuse into one kernel; only the hit ids reach the host.
        hit = tracer.first_hit(tracer.rays(first, count, rays, seed))
        r, c, k = _csr_rows(np.array(hit, dtype=np.int32).reshape(count, rays))
        rows.append(r + first)
        cols.append(c)
        counts.append(k)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(counts) / rays
