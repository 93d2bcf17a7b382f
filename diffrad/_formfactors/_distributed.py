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
(``RowBlock.nbytes``, 16 bytes per non-zero).

The direct light of the non-area emitters (``direct_light_on_cluster``) runs the same way in
blocks of patches (``LightTracer.trace``): a patch's samples are seeded by its index and
summed over that patch, so the assembled H, its part per emitter and the sky guide are the
in-process ones bit for bit. The worker also checks that the emitters it loaded are the
client's. The patches' arrays shipped for the direct light serve the form factors of the
same mesh that follow it (``ClusterRun.held``)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import pickle
import threading
import time
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

from .._core._cluster import broadcast, cluster_error
from .._core._errors import DiffradError
from .._core._progress import progress
from .._core._variant import DEFAULT_VARIANT
from .._patches._mesh import Patches, glossy_of, make_patches
from .._scene._load import DEFAULT_EDGE_FRACTION, load_scene
from ._cache import geometry_hash
from ._direct import (
    DEFAULT_LIGHT_SAMPLES,
    LightBlock,
    LightTracer,
    assemble_light,
    check_light_options,
)
from ._raytrace import CHUNK_RAYS, RowTracer, assemble, check_options
from ._specular import DEFAULT_MAX_BOUNCES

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
    client's wall time to ship, to receive the last block and to assemble F;
    ``light_blocks`` the direct light's blocks (``direct_light_on_cluster``)."""

    client: object
    source: SceneSource
    block_rows: int | None = None
    on_block: Callable[[int, int], None] | None = None
    ship: bool = True
    blocks: list = field(default_factory=list)
    shipped_bytes: int = 0
    seconds: dict = field(default_factory=dict)
    prepared: list = field(default_factory=list)
    light_blocks: list = field(default_factory=list)
    # (patches, future) of the arrays on the workers: the form factors reuse what the direct
    # light shipped while the mesh is the same objects (lighting replaces the sources only).
    held: tuple | None = field(default=None, repr=False)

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


# Per worker process: the form-factor tracers built so far (the last two recipes), how many
# times patches were built or attached (the tests check once per worker and tracer) and how
# long each such build and F's tracer build took (the benchmark's cost model reads them).
_STATE: dict = {}
_LOADS: list[int] = [0]
_SETUP_SECONDS: list[tuple[float, float]] = []  # (patches built or attached, tracer built)
_LOCK = threading.Lock()
_LIGHTS: dict = {}  # the direct light's tracers (the last two recipes)
_SCENES: dict = {}  # loaded scenes, by SceneSource's load settings
_SCENE_LOCK = threading.Lock()


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):  # not on a worker (called directly)
        return "in-process"


def _built(source: SceneSource, geometry: str, shipped) -> Patches:
    """The patches on this worker (``SceneSource.build``), checked against the client's
    geometry hash: one line naming the worker and the file where that fails."""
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
    return patches


def _keep(cache: dict, key, value):
    while len(cache) >= 2:  # the last two recipes
        cache.pop(next(iter(cache)))
    cache[key] = value
    return value


def _tracer(source: SceneSource, geometry: str, options: tuple, shipped) -> RowTracer:
    key = (source, geometry, options)
    with _LOCK:  # one build per process, however many task threads ask at once
        if key in _STATE:
            return _STATE[key]
        t0 = time.perf_counter()
        patches = _built(source, geometry, shipped)
        t1 = time.perf_counter()
        tracer = RowTracer(patches, **dict(options))
        _SETUP_SECONDS.append((t1 - t0, time.perf_counter() - t1))
        return _keep(_STATE, key, tracer)


def lights_key(lights) -> str:
    """A sha256 of the emitters' descriptions (type, placement, radiance, the scene's bounding
    sphere): a worker's loaded emitters must be the client's patches'."""
    return hashlib.sha256("\n".join(str(e) for e in lights).encode()).hexdigest()


def _light_tracer(source: SceneSource, geometry: str, lights: str, options: tuple,
                  shipped) -> LightTracer:  # fmt: skip
    key = (source, geometry, lights, options)
    with _LOCK:
        if key in _LIGHTS:
            return _LIGHTS[key]
        patches = _built(source, geometry, shipped)
        if lights_key(patches.lights) != lights:
            raise DiffradError(
                f"worker {_worker_address()}: the emitters it loaded from {source.path} differ "
                "from the client's patches' (the file differs there, or the patches were "
                "relit after make_patches: light them in-process)"
            )
        return _keep(_LIGHTS, key, LightTracer(patches, **dict(options)))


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


def light_block(source: SceneSource, geometry: str, lights: str, options: tuple, shipped,
                first: int, stop: int) -> LightBlock:  # fmt: skip
    """A task: the direct light of patches [first, stop), traced on this worker."""
    return _light_tracer(source, geometry, lights, options, shipped).trace(first, stop)


def block_edges(n: int, rays: int, workers: int, block_rows: int | None) -> list[int]:
    """Row boundaries of the blocks: ``block_rows`` each, or at least ``BLOCKS_PER_WORKER``
    per worker and each at most ``CHUNK_RAYS`` rays."""
    if block_rows is None:
        blocks = max(BLOCKS_PER_WORKER * max(workers, 1), math.ceil(n * rays / CHUNK_RAYS))
        block_rows = max(1, math.ceil(n / blocks))
    elif isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
        raise DiffradError(f"block_rows={block_rows!r}: must be a positive integer")
    return [*range(0, n, block_rows), n]


def _same_mesh(a: Patches, b: Patches) -> bool:
    """Whether ``b`` is ``a`` under other sources at most: every other field the same object."""
    return all(getattr(a, f.name) is getattr(b, f.name)
               for f in dataclasses.fields(Patches) if f.name != "sources")  # fmt: skip


def _ship(cluster: ClusterRun, patches: Patches):
    """The ``portable`` patches on every worker (None with ``ship`` off): what ``held``
    holds if its mesh is theirs, else shipped now (replacing it)."""
    if not cluster.ship:
        return None
    if cluster.held is not None and _same_mesh(cluster.held[0], patches):
        return cluster.held[1]
    release(cluster)
    arrays = portable(patches)
    cluster.shipped_bytes = len(pickle.dumps(arrays, protocol=5))
    cluster.held = (patches, broadcast(cluster.client, arrays, "the patches"))
    return cluster.held[1]


def release(cluster: ClusterRun) -> None:
    """Free the patches' arrays held on the workers."""
    if cluster.held is not None:
        cluster.client.cancel(cluster.held[1])
        cluster.held = None


def _gather_blocks(cluster: ClusterRun, task, args: tuple, spans: list, *, name: str,
                   what: str, show_progress: bool, on_block=None) -> list:  # fmt: skip
    """Run ``task(*args, first, stop)`` for each (first, stop) span on the workers and return
    the blocks in the order they arrive (``on_block(block, done, total)`` on each); a task
    that fails for the cluster's sake fails in one line naming ``what`` it computed and its
    span. The last of ``args`` is ``_ship``'s future, the others name the work in the keys."""
    from dask.base import tokenize
    from distributed import as_completed

    client = cluster.client
    # A call of its own: a key of an earlier call (being cancelled) would cancel this one's.
    token = f"{tokenize(*args[:-1])[:16]}-{uuid.uuid4().hex[:8]}"
    futures = [
        client.submit(task, *args, a, b, key=f"diffrad-{name}-{token}-{a}", pure=False)
        for a, b in spans
    ]  # fmt: skip
    span = {f.key: s for f, s in zip(futures, spans, strict=True)}
    blocks = []
    try:
        for future in progress(as_completed(futures), desc=name.replace("-", " "),
                               unit="block", total=len(futures),
                               disable=not show_progress):  # fmt: skip
            try:
                blocks.append(future.result())
            except DiffradError:
                raise
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection, ...
                a, b = span[future.key]
                raise cluster_error(exc, f"{what} [{a}, {b})") from None
            if on_block is not None:
                on_block(blocks[-1], len(blocks), len(futures))
    finally:
        client.cancel(futures)  # nothing left to run once this returns
    return blocks


def direct_light_on_cluster(
    patches: Patches,
    cluster: ClusterRun,
    *,
    samples: int = DEFAULT_LIGHT_SAMPLES,
    seed: int = 0,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    show_progress: bool = True,
) -> Patches:
    """``compute_direct_light`` with the patches traced in blocks on the cluster's workers:
    the same irradiance, its part per emitter and sky guide bit for bit."""
    check_light_options(samples, seed, max_bounces)
    if not isinstance(cluster.source, SceneSource):
        raise DiffradError(f"cluster.source={cluster.source!r}: must be a SceneSource")
    if not patches.lights:
        return patches
    options = (("samples", samples), ("seed", seed), ("max_bounces", max_bounces))
    workers = len(cluster.client.scheduler_info().get("workers", {}))
    edges = block_edges(patches.n, samples, workers, cluster.block_rows)
    shipped = _ship(cluster, patches)
    args = (cluster.source, geometry_hash(patches), lights_key(patches.lights), options,
            shipped)  # fmt: skip

    def arrived(block, done, total):
        cluster.light_blocks.append(BlockStat(block.first, block.stop, block.seconds,
                                              block.nbytes))  # fmt: skip

    blocks = _gather_blocks(cluster, light_block, args,
                            list(zip(edges[:-1], edges[1:], strict=True)),
                            name="direct-light", what="direct light of patches",
                            show_progress=show_progress, on_block=arrived)  # fmt: skip
    total, shadow, guide = assemble_light(blocks, patches.n)
    return patches.with_sources(irradiance=total, light_irradiance=shadow, sky_guide=guide)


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
    check_options(rays, seed, mirror_world, max_bounces)
    if not isinstance(cluster.source, SceneSource):
        raise DiffradError(f"cluster.source={cluster.source!r}: must be a SceneSource")
    options = (("rays", rays), ("seed", seed), ("mirror_world", mirror_world),
               ("max_bounces", max_bounces))  # fmt: skip
    geometry = geometry_hash(patches)
    workers = len(cluster.client.scheduler_info().get("workers", {}))
    edges = block_edges(patches.n, rays, workers, cluster.block_rows)
    t0 = time.perf_counter()

    def arrived(block, done, total):
        cluster.blocks.append(BlockStat(block.first, block.stop, block.seconds, block.nbytes))
        if cluster.on_block is not None:
            cluster.on_block(done, total)

    try:
        shipped = _ship(cluster, patches)  # once per worker, before any block
        t1 = time.perf_counter()
        blocks = _gather_blocks(cluster, trace_block, (cluster.source, geometry, options, shipped),
                                list(zip(edges[:-1], edges[1:], strict=True)),
                                name="form-factors", what="form factors of rows",
                                show_progress=show_progress, on_block=arrived)  # fmt: skip
    finally:
        cluster.client.cancel(cluster.prepared)
        release(cluster)  # F is the last stage of a mesh on the workers
    t2 = time.perf_counter()
    result = assemble(blocks, patches.n)
    cluster.seconds = {"ship": t1 - t0, "blocks": t2 - t1, "assemble": time.perf_counter() - t2}
    return result
