"""The fits' large batched solves on a Dask cluster (``diffrad fit --workers N``).

A fit solves many right-hand sides against one operator (``_model.Solves``): the emitter
columns of an explicit Jacobian, the Hessian's probes, the tangents of groups of unknowns.
Inside ``solves_on_cluster(SolveCluster(client))`` every ``Solves`` call of at least
``min_columns`` right-hand sides on a CSR F goes to the cluster in blocks of columns, one
task each; smaller calls (the one or two columns of each objective evaluation) and
hierarchical links stay in this process. F's CSR arrays go to every worker once per
``FormFactors`` (a broadcast scatter); each worker builds the float64 operator of them once
and solves its block with ``batched_solve``, the function the in-process path calls, with
the same method, tolerance, iteration limit and start.

The columns are independent systems (per-system dot products; a system stops, frozen, once
its own residual meets its own target), so a block's columns follow the iterations they
follow in the whole batch. Not bit for bit: Dr.Jit's parallel scatter-add sums F's rows in
an order that varies from run to run (two in-process solves of the same batch already differ
by rounding), and where that moves a column's stop by an iteration its iterate moves by up
to the tolerance. What holds is the stopping rule: each column, wherever it was solved,
meets max|rhs - A x| <= tol max|rhs| in every channel, so two solutions of a column differ
by at most 2 tol ||A^-1||_inf max|rhs| (``tests/test_distributed_fit.py``).

What moves per call: each block's right-hand sides, reflectances and start out (in the
task, so that the scheduler can run it again on another worker when its worker dies) and
its solutions back, 24 bytes per patch and column each way (``SolveCall``)."""

from __future__ import annotations

import contextlib
import math
import threading
import time
import uuid
import warnings
from dataclasses import dataclass, field

import numpy as np

from .._core._cluster import broadcast, cluster_error
from .._core._errors import DiffradError
from .._formfactors._matrix import FormFactors
from .._solvers._hierarchical import operator_for
from .._solvers._operator import SolveStats

# Columns from which a call goes to the cluster: below it the scheduler's round trip and the
# worker's kernel launch cost more than the columns' share of the solve saves
# (docs/benchmarks/distributed.md, "The fits' batched solves").
MIN_COLUMNS = 32
BLOCKS_PER_WORKER = 2  # a lost worker's block is recomputed: half of its share, not all of it


def batched_solve(op, rhs, rho, *, transpose, tol, max_iter, method, x0=None):
    """(x, SolveStats) of (I - diag(rho) F) x = rhs, or its transpose, for every right-hand
    side of ``rhs`` ((k, n, 3) or (n, 3); rho (n, 3) or (k, n, 3), x0 as rhs or None) on
    ``op``: the one batched solve, in this process (``Solves``) and on a worker."""
    value = op.Value
    x, stats = op.solve(
        value(*rhs.reshape(-1, 3).T),
        value(*rho.reshape(-1, 3).T),
        transpose=transpose,
        tol=tol,
        max_iter=max_iter,
        batch=rhs.size // (3 * op.n),
        method=method,
        x0=None if x0 is None else value(*x0.reshape(-1, 3).T),
    )
    return np.asarray(x.numpy(), dtype=np.float64).T.reshape(rhs.shape), stats


@dataclass(frozen=True)
class SolveCall:
    """One ``Solves`` call on the cluster: its columns and blocks, the client's wall time
    (ship F where it was not yet, submit, gather, join), each block's seconds on its worker
    (operator build included where it was that worker's first) and the bytes of its arrays
    sent and returned."""

    columns: int
    blocks: int
    seconds: float
    block_seconds: tuple[float, ...]
    sent_bytes: int
    returned_bytes: int


@dataclass
class SolveCluster:
    """Where the large batched solves go: ``client`` (a ``distributed.Client``), calls of at
    least ``min_columns`` right-hand sides, in blocks of ``block_columns`` columns (None:
    ``BLOCKS_PER_WORKER`` blocks per worker). Afterwards ``calls`` holds each call's
    ``SolveCall`` and ``shipped_bytes`` F's pickled arrays sent to each worker."""

    client: object
    min_columns: int = MIN_COLUMNS
    block_columns: int | None = None
    calls: list = field(default_factory=list)
    shipped_bytes: int = 0
    # id(form factors) -> (form factors, future of their arrays on the workers, key)
    _held: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        for name in ("min_columns", "block_columns"):
            v = getattr(self, name)
            if v is None and name == "block_columns":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise DiffradError(f"{name}={v!r}: must be a positive integer")

    def takes(self, columns: int, form_factors) -> bool:
        """Whether a call of ``columns`` right-hand sides on ``form_factors`` goes out."""
        return columns >= self.min_columns and isinstance(form_factors, FormFactors)

    def report(self) -> dict:
        """What fit.json records of the cluster's work."""
        return {
            "workers": len(self.client.scheduler_info().get("workers", {})),
            "min_columns": self.min_columns,
            "calls": len(self.calls),
            "columns": sum(c.columns for c in self.calls),
            "blocks": sum(c.blocks for c in self.calls),
            "seconds": sum(c.seconds for c in self.calls),
            "shipped_bytes": self.shipped_bytes,
            "sent_bytes": sum(c.sent_bytes for c in self.calls),
            "returned_bytes": sum(c.returned_bytes for c in self.calls),
        }

    def release(self) -> None:
        """Free F's arrays held on the workers."""
        for _, future, _ in self._held.values():
            self.client.cancel(future)
        self._held.clear()


_ACTIVE: list = [None]  # process-wide: XLA runs the JAX bridge's solves on its own threads


def active() -> SolveCluster | None:
    """The ``SolveCluster`` of the enclosing ``solves_on_cluster``, or None."""
    return _ACTIVE[0]


@contextlib.contextmanager
def solves_on_cluster(cluster: SolveCluster | None):
    """Every ``Solves`` call inside goes to ``cluster`` where it ``takes`` the call (None:
    all in this process, as without it); F's arrays are freed on the workers on exit."""
    if cluster is not None and not isinstance(cluster, SolveCluster):
        raise DiffradError(f"cluster={cluster!r}: must be a SolveCluster")
    previous = _ACTIVE[0]
    _ACTIVE[0] = cluster
    try:
        yield cluster
    finally:
        _ACTIVE[0] = previous
        if cluster is not None:
            cluster.release()


def column_edges(columns: int, workers: int, block_columns: int | None) -> list[int]:
    """Column boundaries of the blocks: ``block_columns`` each, or ``BLOCKS_PER_WORKER``
    blocks per worker (at most one per column)."""
    if block_columns is None:
        blocks = min(columns, BLOCKS_PER_WORKER * max(workers, 1))
        block_columns = math.ceil(columns / blocks)
    return [*range(0, columns, block_columns), columns]


# Per worker process: the operators built (the last two F), and how many builds (tests).
_OPERATORS: dict = {}
_BUILDS: list[int] = [0]
_LOCK = threading.Lock()


def _operator(matrix: FormFactors, key: str, variant: str):
    with _LOCK:  # one build per process, however many task threads ask at once
        if key not in _OPERATORS:
            from .._core._variant import set_variant

            set_variant(variant)
            while len(_OPERATORS) >= 2:
                _OPERATORS.pop(next(iter(_OPERATORS)))
            _OPERATORS[key] = operator_for(matrix, precision="float64")
            _BUILDS[0] += 1
        return _OPERATORS[key]


def solve_block(matrix: FormFactors, key: str, variant: str, rhs, rho, x0, options: dict):
    """A task: ``batched_solve`` of one block of columns on this worker; (x, stats,
    seconds)."""
    t0 = time.perf_counter()
    x, stats = batched_solve(_operator(matrix, key, variant), rhs, rho, x0=x0, **options)
    return x, stats, time.perf_counter() - t0


def _ship(cluster: SolveCluster, ff: FormFactors):
    """(future, key) of F's CSR arrays on every worker: shipped at the first call on it."""
    held = cluster._held.get(id(ff))
    if held is not None and held[0] is ff:
        return held[1], held[2]
    import pickle

    arrays = FormFactors(ff.n, ff.indptr, ff.indices, ff.values, method=ff.method)
    cluster.shipped_bytes += len(pickle.dumps(arrays, protocol=5))
    future = broadcast(cluster.client, arrays, "F")
    key = uuid.uuid4().hex
    cluster._held[id(ff)] = (ff, future, key)
    return future, key


def _combined(stats: list[SolveStats], columns: int) -> SolveStats:
    """One call's SolveStats from its blocks': the in-process batch's (its iterations and
    residual are the largest over its systems, and so over the blocks)."""
    statuses = [s.status for s in stats]
    if all(s == "zero" for s in statuses):
        status = "zero"
    else:
        bad = [s for s in statuses if s not in ("converged", "zero")]
        status = bad[0] if bad else "converged"
    return SolveStats(max(s.iterations for s in stats), max(s.delta for s in stats), status,
                      stats[0].transpose, columns, stats[0].method)  # fmt: skip


def solve_on_cluster(cluster: SolveCluster, ff: FormFactors, rhs, rho, *, transpose, tol,
                     max_iter, method, x0=None):  # fmt: skip
    """``batched_solve``'s (x, SolveStats) of the (k, n, 3) ``rhs``, its columns in blocks on
    the cluster's workers (``column_edges``)."""
    import mitsuba as mi
    from distributed import wait

    t0 = time.perf_counter()
    client = cluster.client
    k = rhs.shape[0]
    matrix, key = _ship(cluster, ff)
    workers = len(client.scheduler_info().get("workers", {}))
    edges = column_edges(k, workers, cluster.block_columns)
    spans = list(zip(edges[:-1], edges[1:], strict=True))
    options = dict(transpose=transpose, tol=tol, max_iter=max_iter, method=method)
    token = uuid.uuid4().hex[:12]
    futures, sent = [], 0
    with warnings.catch_warnings():  # the blocks travel in their tasks (see the docstring)
        warnings.filterwarnings("ignore", message=".*large graph.*")
        for a, b in spans:
            block = (rhs[a:b], rho[a:b] if rho.ndim == 3 else rho,
                     None if x0 is None else x0[a:b])  # fmt: skip
            sent += sum(0 if v is None else v.nbytes for v in block)
            futures.append(client.submit(solve_block, matrix, key, mi.variant(), *block,
                                         options, key=f"diffrad-solve-{token}-{a}",
                                         pure=False))  # fmt: skip
    try:
        wait(futures)
        parts = []
        for future, (a, b) in zip(futures, spans, strict=True):
            try:
                parts.append(future.result())
            except DiffradError:
                raise
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection, ...
                raise cluster_error(exc, f"the radiosity solve of columns [{a}, {b})") from None
    finally:
        client.cancel(futures)
    x = np.concatenate([p[0] for p in parts])
    cluster.calls.append(SolveCall(k, len(spans), time.perf_counter() - t0,
                                   tuple(p[2] for p in parts), sent, x.nbytes))  # fmt: skip
    return x, _combined([p[1] for p in parts], k)
