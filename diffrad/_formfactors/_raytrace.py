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

Every row of F depends on its own rays alone (their seeds are the row's index and ``seed``,
their sums run over that row in ray order, and a row is stored per colour channel only
where its own rays met a coloured weight), so F does not depend on how the rows are grouped:
``RowTracer.trace`` computes any block of rows, in this process or on a Dask worker
(``_distributed``), and ``assemble`` joins blocks into the same F bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass
class RowBlock:
    """Rows [first, stop) of F: (row, col, value) of each non-zero (values (m,) or (m, 3) per
    colour channel), the share of each row's rays kept (None without solids), and how long
    tracing them took (seconds; for cost models, never part of F)."""

    first: int
    stop: int
    rows: np.ndarray  # (m,) int32, global row index
    cols: np.ndarray  # (m,) int32
    values: np.ndarray  # (m,) or (m, 3) float64
    exposure: np.ndarray | None  # (stop - first,) float64
    seconds: float = 0.0

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays (what a worker sends back, up to pickling's few hundred)."""
        arrays = (self.rows, self.cols, self.values, self.exposure)
        return sum(a.nbytes for a in arrays if a is not None)


def check_options(rays, seed, mirror_world, max_bounces) -> None:
    if not (isinstance(rays, int) and not isinstance(rays, bool) and rays > 0):
        raise DiffradError(f"--rays {rays}: must be a positive integer")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise DiffradError(f"--seed {seed}: must be an integer in [0, 2^32)")
    if not isinstance(mirror_world, bool):
        raise DiffradError(f"mirror_world {mirror_world!r}: must be True or False")
    check_max_bounces(max_bounces)


class RowTracer:
    """The form-factor rays of one geometry and one setting: built once per process (a Dask
    worker keeps its own), then ``trace`` gives any block of rows."""

    def __init__(
        self,
        patches: Patches,
        *,
        rays: int = DEFAULT_RAYS,
        seed: int = 0,
        mirror_world: bool = True,
        max_bounces: int = DEFAULT_MAX_BOUNCES,
    ):
        check_options(rays, seed, mirror_world, max_bounces)
        self.n, self.rays, self.seed, self.max_bounces = patches.n, rays, seed, max_bounces
        self.tracer = Tracer(patches)
        self.shapes = lobe_shapes(patches)
        self.mirror = mirror_world and bool(patches.specular or patches.glossy)
        self.per_chunk = max(1, CHUNK_RAYS // rays)

    def chunks(self, first: int = 0, stop: int | None = None) -> range:
        """Starts of the kernels that trace rows [first, stop)."""
        return range(first, self.n if stop is None else stop, self.per_chunk)

    def trace(self, first: int, stop: int, *, show_progress: bool = False) -> RowBlock:
        """Rows [first, stop) of F, traced in kernels of at most ``CHUNK_RAYS`` rays."""
        import time

        t0 = time.perf_counter()
        parts = [self._chunk(c, min(c + self.per_chunk, stop))
                 for c in progress(self.chunks(first, stop), desc="form factors", unit="chunk",
                                   disable=not show_progress)]  # fmt: skip
        rows, cols, values, exposure = _join(parts)
        block = RowBlock(first, stop, rows, cols, values, exposure)
        block.seconds = time.perf_counter() - t0
        return block

    def _chunk(self, first: int, stop: int):
        tracer, shapes, rays, seed = self.tracer, self.shapes, self.rays, self.seed
        count = stop - first
        # Generation and tracing fuse into one kernel; only the hit ids reach the host.
        ray, normal = tracer.rays(first, count, rays, seed, normals=True)
        if self.mirror:
            # Each ray's random stream is its global index: independent of the chunking.
            stream = dr.arange(mi.UInt32, count * rays) + dr.opaque(
                mi.UInt32, (first * rays) % 2**32
            )
            hit, weight, coloured, buried = mirror_world_hits(
                tracer, ray, stream, seed, self.max_bounces, (count, rays), coatings=True,
                lobes=shapes, per_ray=True,
            )  # fmt: skip
            if weight.ndim == 3:  # per channel only the rows whose own rays met colour
                grey = ~coloured.any(axis=1)
                weight[grey, :, 1:] = weight[grey, :, :1]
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
        exposure = None
        if buried is not None:  # a buried origin is no point of the patch: its rays drop out
            exposure = kept / rays
            hit[np.tile(buried, (1, hit.shape[1] // rays))] = -1  # every coating record
        r, c, k = _csr_rows(hit, weight)
        # F_ij is the fraction of the kept rays (its exposed area's); 0 for a buried patch.
        k = k / np.maximum(kept[r], 1).reshape(-1, *(1,) * (k.ndim - 1))
        return (r + first).astype(np.int32), c.astype(np.int32), k, exposure


def _join(parts):
    """(rows, cols, values, exposure) of consecutive pieces, in their order; grey values
    become three equal channels where a piece is per channel."""
    if any(p[2].ndim == 2 for p in parts):  # a coloured mirror or glass: F per channel
        parts = [(r, c, k if k.ndim == 2 else np.repeat(k[:, None], 3, axis=1), e)
                 for r, c, k, e in parts]  # fmt: skip
    rows, cols, values, exposure = zip(*parts, strict=True)
    exposure = None if exposure[0] is None else np.concatenate(exposure)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(values), exposure


def assemble(blocks: list[RowBlock], n: int):
    """(rows, cols, values, exposure) of F from blocks that cover rows [0, n) once each, in
    any order: the same arrays whatever the blocks were."""
    blocks = sorted(blocks, key=lambda b: b.first)
    edges = [b.first for b in blocks] + [n]
    if edges[0] != 0 or any(b.stop != e for b, e in zip(blocks, edges[1:], strict=True)):
        raise ValueError(f"blocks {[(b.first, b.stop) for b in blocks]} do not tile [0, {n})")
    rows, cols, values, exposure = _join([(b.rows, b.cols, b.values, b.exposure) for b in blocks])
    return rows.astype(np.int64), cols.astype(np.int64), values, exposure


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
    tracer = RowTracer(patches, rays=rays, seed=seed, mirror_world=mirror_world,
                       max_bounces=max_bounces)  # fmt: skip
    block = tracer.trace(0, patches.n, show_progress=show_progress)
    return assemble([block], patches.n)
