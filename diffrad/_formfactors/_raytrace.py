"""Form factors by Monte-Carlo ray tracing (Nusselt's analogue): method ``raytrace``.

Each patch shoots ``rays`` rays from stratified points with cosine-weighted, stratified
directions. A cosine-weighted direction hits patch j with probability F_ij (the projected
solid angle of j over pi), so F_ij = (rays of i whose first hit is the front of j) / rays:
blocking is exact up to sampling. Points and directions are two Hammersley sets, each
Cranley-Patterson rotated per patch, paired by a per-patch Kensler permutation so that
position and direction strata are decorrelated. Every ray on its own is unbiased.

With ``mirror_world`` (the default), a ray that hits a specular object continues through it
(``_specular.transport``) and adds its throughput to the patch it finally reaches; without
it, specular objects only block. A coloured mirror or glass (brass, gold, tinted glass) makes
the throughput RGB, and F is then stored per colour channel. A ray of a split patch weighs
g(mu) of its direction (``_lobes``): what the patch's diffuse lobe takes from there; a ray
that reaches a split patch weighs g of the angle it sees it at: what that lobe sends there.

A ray whose origin is buried inside a solid (``_patches._solids``: it first meets the
solid's inside) is dropped, and F_ij is the fraction of the patch's other rays: the form
factor of its exposed area.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._patches._mesh import Patches
from ._lobes import lobe_shapes
from ._specular import DEFAULT_MAX_BOUNCES, check_max_bounces, mirror_world_hits
from ._tracing import Tracer, kept_rays

DEFAULT_RAYS = 1024
CHUNK_RAYS = 1 << 22  # rays traced per kernel: bounds memory at O(chunk), not O(n * rays)


def _csr_rows(hits: np.ndarray, weights: np.ndarray | None = None):
    """Run-length encode sorted rows of hit patch ids: (row, col, count or summed weight)
    of each non-zero; ``weights`` (rows, rays) grey or (rows, rays, 3) RGB."""
    rows, rays = hits.shape
    if weights is None:  # counts: a sort per row is faster than the list below
        s = np.sort(hits, axis=1).ravel()
        row = np.repeat(np.arange(rows), rays)
        start = np.ones(len(s), dtype=bool)
        start[1:] = (s[1:] != s[:-1]) | (row[1:] != row[:-1])
        pos = np.flatnonzero(start)
        counts = np.diff(np.append(pos, len(s)))
        keep = s[pos] >= 0
        return row[pos][keep], s[pos][keep], counts[keep]
    # Only the hits (a coating record is mostly misses), as one row-major list: a stable sort
    # by (row, patch) then orders each row's hits exactly as a stable sort of that row does,
    # so the sums below add the same numbers in the same order.
    idx = np.flatnonzero(hits.ravel() >= 0)
    n = max(int(hits.max()) + 1, 1)
    key = (idx // rays) * n + hits.ravel()[idx]
    order = np.argsort(key, kind="stable")
    k = key[order]
    start = np.ones(len(k), dtype=bool)
    start[1:] = k[1:] != k[:-1]
    pos = np.flatnonzero(start)
    row, col = k[pos] // n, (k[pos] % n).astype(hits.dtype)
    flat = idx[order]
    channels = weights.reshape(rows * rays, -1)
    # One contiguous channel at a time: reduceat along axis 0 of an (N, 3) array is several
    # times slower.
    counts = np.stack(
        [np.add.reduceat(channels[:, c][flat].astype(np.float64), pos)
         for c in range(channels.shape[1])], axis=-1,
    )  # fmt: skip
    keep = np.any(counts > 0, axis=1)
    counts = counts[:, 0] if counts.shape[1] == 1 else counts
    return row[keep], col[keep], counts[keep]


def raytrace(
    patches: Patches,
    *,
    rays: int = DEFAULT_RAYS,
    seed: int = 0,
    mirror_world: bool = True,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    show_progress=True,
):
    """(rows, cols, values) of F from ``rays`` rays per patch, and the share of each patch's
    rays that were not buried (None without solids); with ``mirror_world``, rays continue
    through specular objects for up to ``max_bounces`` bounces."""
    if not (isinstance(rays, int) and not isinstance(rays, bool) and rays > 0):
        raise DiffradError(f"--rays {rays}: must be a positive integer")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise DiffradError(f"--seed {seed}: must be an integer in [0, 2^32)")
    if not isinstance(mirror_world, bool):
        raise DiffradError(f"mirror_world {mirror_world!r}: must be True or False")
    check_max_bounces(max_bounces)
    tracer = Tracer(patches)
    shapes = lobe_shapes(patches)
    mirror = mirror_world and bool(patches.specular or patches.glossy)
    n = patches.n
    per_chunk = max(1, CHUNK_RAYS // rays)
    rows, cols, counts = [], [], []
    exposure = np.ones(n) if tracer.tri_solid is not None else None
    starts = range(0, n, per_chunk)
    for first in progress(starts, desc="form factors", unit="chunk", disable=not show_progress):
        count = min(per_chunk, n - first)
        # Generation and tracing fuse into one kernel; only the hit ids reach the host.
        ray, normal = tracer.rays(first, count, rays, seed, normals=True)
        if mirror:
            # Each ray's random stream is its global index: independent of the chunking.
            stream = dr.arange(mi.UInt32, count * rays) + dr.opaque(
                mi.UInt32, (first * rays) % 2**32
            )
            hit, weight, _, buried = mirror_world_hits(
                tracer, ray, stream, seed, max_bounces, (count, rays), coatings=True, lobes=shapes
            )
        else:
            hit, tri, uv, buried = tracer.first_hit(ray, details=True)
            weight = None
            if shapes is not None:  # a split patch seen at mu_o sends B g(mu_o) / pi there
                seen = shapes.seen(tracer, tri, uv, hit >= 0)(ray.d)
                weight = np.array(seen, dtype=np.float64).reshape(count, rays)
            hit = np.array(hit, dtype=np.int32).reshape(count, rays)
            if buried is not None:
                buried = np.array(buried, dtype=bool).reshape(count, rays)
        if shapes is not None:  # a split patch takes what its diffuse lobe lets in
            patch = dr.opaque(mi.UInt32, first) + dr.arange(mi.UInt32, count * rays) // rays
            g = np.array(shapes.of_patch(patch, dr.dot(ray.d, normal)), dtype=np.float64)
            g = g.reshape(count, rays)
            g = np.tile(g, (1, hit.shape[1] // rays))  # one record per coating reflection
            weight = weight * (g if weight.ndim == 2 else g[..., None])
        kept = kept_rays(buried, count, rays)
        if buried is not None:  # a buried origin is no point of the patch: its rays drop out
            exposure[first : first + count] = kept / rays
            hit[np.tile(buried, (1, hit.shape[1] // rays))] = -1  # every coating record
        r, c, k = _csr_rows(hit, weight)
        rows.append(r + first)
        cols.append(c)
        # F_ij is the fraction of the kept rays (its exposed area's); 0 for a buried patch.
        counts.append(k / np.maximum(kept[r], 1).reshape(-1, *(1,) * (k.ndim - 1)))
    if any(k.ndim == 2 for k in counts):  # a coloured mirror or glass: F per channel
        counts = [k if k.ndim == 2 else np.repeat(k[:, None], 3, axis=1) for k in counts]
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(counts), exposure
