"""Form factors (method ``raytrace``) in row blocks on a Dask cluster.

A worker needs the patches and the Mitsuba objects they carry (specular shapes, split BSDFs,
emitters), which do not pickle. By default (``ClusterRun.ship``) the client scatters the
patches' arrays to every worker once, and each worker loads the scene file for the Mitsuba
objects alone (``load_scene``: seconds, where ``make_patches``'s merging of a real scene
takes tens of seconds); with ``ship=False`` each worker rebuilds the patches from the file
and the settings (``SceneSource``), which moves nothing but cannot follow patches changed
after ``make_patches``. Either way the worker checks the geometry hash against the client's,
keeps the tracer per process (keyed by source, hash and settings) and traces the blocks of
rows it is given (``RowTracer.trace``). A block's rows depend on their own rays alone, so
the assembled F is the in-process F bit for bit, whichever worker traced which block, and a
block the scheduler recomputes after its worker died is the same block. What moves per
block is the task (a few hundred bytes) out and the block's CSR entries back
(``RowBlock.nbytes``, 16 bytes per non-zero)."""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

from .._core._cluster import cluster_error
from .._core._errors import DiffradError
from .._core._progress import progress
from .._core._variant import DEFAULT_VARIANT
from .._patches._mesh import Patches, glossy_of, make_patches
from .._scene._load import DEFAULT_EDGE_FRACTION, load_scene
from ._cache import geometry_hash
from ._raytrace import CHUNK_RAYS, RowBlock, RowTracer, assemble, check_options

BLOCKS_PER_WORKER = 4  # at least: a slow or lost worker delays a quarter of its share


@dataclass(frozen=True)
class SceneSource:
    """What a worker loads: ``load_scene(path, max_edge=load_max_edge, edge_fraction=...,
    approximate_bsdf=...)`` in ``variant``, for the Mitsuba objects of shipped patches, and
    without them (``ClusterRun.ship`` False) ``make_patches(scene, max_edge=max_edge,
    budget=budget)``. ``path`` must be readable on the workers (a shared file system on a
    real cluster)."""

    path: str
    max_edge: float | None = None
    budget: int | str = "auto"
    load_max_edge: float | None = None
    edge_fraction: float = DEFAULT_EDGE_FRACTION
    approximate_bsdf: bool = False
    variant: str = DEFAULT_VARIANT

    def __post_init__(self):
        object.__setattr__(self, "path", os.path.abspath(self.path))

    def build(self, shipped: Patches | None = None) -> Patches:
        """The patches: ``shipped`` (``portable`` arrays) with the Mitsuba objects of the
        loaded scene attached, or without it rebuilt by ``make_patches``."""
        scene = self.scene()
        if shipped is not None:
            return dataclasses.replace(shipped, specular=scene.specular, lights=scene.lights,
                                       glossy=glossy_of(scene))  # fmt: skip
        with warnings.catch_warnings():  # the client has shown the scene's warnings
            warnings.simplefilter("ignore")
            return make_patches(scene, max_edge=self.max_edge, budget=self.budget)

    def scene(self):
        """The loaded scene, once per process (the last two kept): ``prepare`` loads it on
        the workers while the client builds its patches."""
        from .._core._variant import set_variant

        key = (self.path, self.load_max_edge, self.edge_fraction, self.approximate_bsdf,
               self.variant)  # fmt: skip
        with _SCENE_LOCK:
            if key not in _SCENES:
                set_variant(self.variant)
                with warnings.catch_warnings():  # the client has shown the scene's warnings
                    warnings.simplefilter("ignore")
                    scene = load_scene(self.path, max_edge=self.load_max_edge,
                                       edge_fraction=self.edge_fraction,
                                       approximate_bsdf=self.approximate_bsdf)  # fmt: skip
                while len(_SCENES) >= 2:
                    _SCENES.pop(next(iter(_SCENES)))
                _SCENES[key] = scene
            return _SCENES[key]


def portable(patches: Patches) -> Patches:
    """The patches without their Mitsuba objects (what pickles): the arrays a worker needs
    for the form factors (textures do not enter them)."""
    return dataclasses.replace(patches, specular=(), lights=(), glossy=(), textures=(),
                               mitsuba_owner=None)  # fmt: skip


@dataclass
class ClusterRun:
    """Where and how form factors run on a cluster: ``client`` (a ``distributed.Client``),
    the ``source`` the workers load the scene from, rows per block (None: at least
    ``BLOCKS_PER_WORKER`` blocks per worker, each at most ``CHUNK_RAYS`` rays) and
    ``on_block(done, total)``, called on the client as each block arrives; ``ship``: scatter
    the patches' arrays to the workers (else they rebuild them from the source). Afterwards
    ``blocks`` holds the blocks' timings and sizes (``BlockStat``), ``shipped_bytes`` the
    pickled size of the patches sent to each worker (0 when rebuilt) and ``seconds`` the
    client's wall time to ship, to receive the last block and to assemble F."""

    client: object
    source: SceneSource
    block_rows: int | None = None
    on_block: Callable[[int, int], None] | None = None
    ship: bool = True
    blocks: list = field(default_factory=list)
    shipped_bytes: int = 0
    seconds: dict = field(default_factory=dict)
    prepared: list = field(default_factory=list)

    def prepare(self) -> ClusterRun:
        """Have every worker load the scene now, as a task of its own, while this process
        goes on (builds its patches): the blocks then find it loaded. A worker that cannot
        load it fails the blocks it is given, in one line."""
        workers = list(self.client.scheduler_info().get("workers", {}))
        self.prepared = [
            self.client.submit(
                prepare, self.source, workers=[w], pure=False, allow_other_workers=False
            )  # fmt: skip
            for w in workers
        ]
        return self


@dataclass(frozen=True)
class BlockStat:
    first: int
    stop: int
    seconds: float  # tracing the block on its worker
    nbytes: int  # its arrays, as sent back


# Per worker process: the tracers built so far (the last two recipes), how many times a
# scene was loaded (the tests check that each worker loads it once) and how long each
# load and tracer build took (the benchmark's cost model reads them).
_STATE: dict = {}
_LOADS: list[int] = [0]
_SETUP_SECONDS: list[tuple[float, float]] = []  # (patches built or attached, tracer built)
_LOCK = threading.Lock()
_SCENES: dict = {}  # loaded scenes, by SceneSource's load settings
_SCENE_LOCK = threading.Lock()


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):  # not on a worker (called directly)
        return "in-process"


def _tracer(source: SceneSource, geometry: str, options: tuple, shipped) -> RowTracer:
    key = (source, geometry, options)
    with _LOCK:  # one build per process, however many task threads ask at once
        if key in _STATE:
            return _STATE[key]
        t0 = time.perf_counter()
        try:
            patches = source.build(shipped)
        except Exception as exc:  # noqa: BLE001 - a missing file, a Mitsuba parse error, ...
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
            raise DiffradError(
                f"worker {_worker_address()} cannot load the scene {source.path}: {first}"
            ) from None
        _LOADS[0] += 1
        if geometry_hash(patches) != geometry:
            why = ("the scene file differs there" if shipped is not None else
                   "the file differs there, or the patches were changed after make_patches: "
                   "ship them")  # fmt: skip
            raise DiffradError(
                f"worker {_worker_address()}: the patches it built from {source.path} differ "
                f"from the client's ({why})"
            )
        t1 = time.perf_counter()
        tracer = RowTracer(patches, **dict(options))
        _SETUP_SECONDS.append((t1 - t0, time.perf_counter() - t1))
        while len(_STATE) >= 2:
            _STATE.pop(next(iter(_STATE)))
        _STATE[key] = tracer
        return tracer


def prepare(source: SceneSource) -> float | None:
    """A task: load the scene on this worker (the seconds it took; None if it failed)."""
    t0 = time.perf_counter()
    try:
        source.scene()
    except Exception:  # noqa: BLE001 - the blocks load it again and say why, in one line
        return None
    return time.perf_counter() - t0


def trace_block(source: SceneSource, geometry: str, options: tuple, shipped, first, stop):
    """A task: rows [first, stop) of F, traced on this worker (``shipped``: the ``portable``
    patches, or None to rebuild them)."""
    return _tracer(source, geometry, options, shipped).trace(first, stop)


def block_edges(n: int, rays: int, workers: int, block_rows: int | None) -> list[int]:
    """Row boundaries of the blocks: ``block_rows`` each, or at least ``BLOCKS_PER_WORKER``
    per worker and each at most ``CHUNK_RAYS`` rays."""
    if block_rows is None:
        blocks = max(BLOCKS_PER_WORKER * max(workers, 1), math.ceil(n * rays / CHUNK_RAYS))
        block_rows = max(1, math.ceil(n / blocks))
    elif isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
        raise DiffradError(f"block_rows={block_rows!r}: must be a positive integer")
    return [*range(0, n, block_rows), n]


def _scatter(client, data, tries: int = 3):
    """``data`` on every worker: a connection closed on the way (a worker restarting) is
    tried again, up to ``tries`` times in all, then reported in one line."""
    for attempt in range(tries):
        try:
            return client.scatter(data, broadcast=True, hash=False)
        except OSError as exc:  # distributed's CommClosedError is one
            if attempt == tries - 1:
                raise cluster_error(exc, "shipping the patches to the workers") from None
            time.sleep(1.0)


def raytrace_on_cluster(
    patches: Patches,
    cluster: ClusterRun,
    *,
    rays: int,
    seed: int,
    mirror_world: bool,
    max_bounces: int,
    show_progress: bool = True,
):
    """``raytrace``'s (rows, cols, values, exposure) with the rows traced in blocks on the
    cluster's workers: the same arrays bit for bit."""
    from dask.base import tokenize
    from distributed import as_completed

    check_options(rays, seed, mirror_world, max_bounces)
    if not isinstance(cluster.source, SceneSource):
        raise DiffradError(f"cluster.source={cluster.source!r}: must be a SceneSource")
    client = cluster.client
    options = (("rays", rays), ("seed", seed), ("mirror_world", mirror_world),
               ("max_bounces", max_bounces))  # fmt: skip
    geometry = geometry_hash(patches)
    workers = len(client.scheduler_info().get("workers", {}))
    edges = block_edges(patches.n, rays, workers, cluster.block_rows)
    token = tokenize(cluster.source, geometry, options)
    t0 = time.perf_counter()
    shipped = None
    if cluster.ship:  # once per worker, before any block: the tasks refer to it by key
        arrays = portable(patches)
        cluster.shipped_bytes = len(pickle.dumps(arrays, protocol=5))
        shipped = _scatter(client, arrays)
    t1 = time.perf_counter()
    spans = list(zip(edges[:-1], edges[1:], strict=True))
    futures = [
        client.submit(
            trace_block,
            cluster.source,
            geometry,
            options,
            shipped,
            a,
            b,
            key=f"diffrad-form-factors-{token}-{a}",
            pure=False,
        )  # fmt: skip
        for a, b in spans
    ]
    span = {f.key: s for f, s in zip(futures, spans, strict=True)}
    blocks: list[RowBlock] = []
    done = as_completed(futures)
    try:
        for future in progress(done, desc="form factors", unit="block", total=len(futures),
                               disable=not show_progress):  # fmt: skip
            try:
                block = future.result()
            except DiffradError:
                raise
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection, ...
                a, b = span[future.key]
                raise cluster_error(exc, f"form factors of rows [{a}, {b})") from None
            blocks.append(block)
            cluster.blocks.append(BlockStat(block.first, block.stop, block.seconds, block.nbytes))
            if cluster.on_block is not None:
                cluster.on_block(len(blocks), len(futures))
    finally:
        client.cancel(futures + cluster.prepared)  # nothing left to run once this returns
        if shipped is not None:
            client.cancel(shipped)
    t2 = time.perf_counter()
    result = assemble(blocks, patches.n)
    cluster.seconds = {"ship": t1 - t0, "blocks": t2 - t1, "assemble": time.perf_counter() - t2}
    return result
