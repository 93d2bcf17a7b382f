"""A Dask client for the stages that run on a cluster: none (in-process, the default), an
embedded ``LocalCluster`` of ``workers`` processes, or an existing scheduler at ``scheduler``
(or ``DASK_SCHEDULER_ADDRESS``). ``dask.distributed`` is imported only when one is asked for,
so that in-process runs neither pay for nor need it."""

from __future__ import annotations

import contextlib
import os
import time

from ._errors import DiffradError

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
CONNECT_TIMEOUT = 30  # seconds to reach an existing scheduler


def scheduler_address(scheduler: str | None = None) -> str | None:
    """The scheduler to use: ``scheduler``, else ``DASK_SCHEDULER_ADDRESS``, else None."""
    return scheduler or os.environ.get(SCHEDULER_ENV) or None


def check_cluster_options(workers: int | None, scheduler: str | None) -> None:
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise DiffradError(f"workers={workers!r}: must be a positive integer")
    if workers is not None and scheduler:
        raise DiffradError(f"workers={workers!r}, scheduler={scheduler!r}: give one, not both")
    if scheduler is not None and not (isinstance(scheduler, str) and scheduler.strip()):
        raise DiffradError(f"scheduler={scheduler!r}: must be an address such as tcp://host:8786")


def _drjit_threads(threads: int):
    """A worker plugin: each worker's Dr.Jit uses ``threads`` threads, so that the workers of
    an embedded cluster share the machine's cores instead of each taking all of them."""
    from distributed import WorkerPlugin

    class DrJitThreads(WorkerPlugin):
        name = "diffrad-drjit-threads"

        def setup(self, worker):
            import drjit as dr

            dr.set_thread_count(threads)

    return DrJitThreads()


@contextlib.contextmanager
def cluster_client(workers: int | None = None, scheduler: str | None = None, *, flags=False):
    """Yield a ``distributed.Client``, or None for the in-process path (neither given and no
    ``DASK_SCHEDULER_ADDRESS``). ``workers`` starts a ``LocalCluster`` of that many worker
    processes (one task thread each, the cores shared out among their Dr.Jit thread pools,
    two threads at least)
    and shuts it down on exit; ``scheduler`` connects to an existing cluster, which is left
    running. An explicit ``workers`` wins over the environment variable. With ``flags``,
    errors name the command line's ``--scheduler`` instead of the parameter."""
    check_cluster_options(workers, scheduler)
    address = None if workers is not None else scheduler_address(scheduler)
    if workers is None and address is None:
        yield None
        return
    import logging

    from distributed import Client, LocalCluster

    if address is not None:
        which = ("--scheduler" if flags else "scheduler") if scheduler else SCHEDULER_ENV
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise DiffradError(f"{which} {address}: cannot connect ({first})") from None
        try:
            yield client
        finally:
            client.close()
        return
    # At least 2: in a Dr.Jit pool of one thread, Mitsuba's EXR reader waits forever (the
    # living room's sky, in a worker whose pool was set to 1 thread, never loaded).
    threads = max(2, (os.cpu_count() or 1) // workers)
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",  # a free port: several clusters on one machine do not collide
        silence_logs=logging.ERROR,
    )
    try:
        client = Client(cluster)
        try:
            client.register_plugin(_drjit_threads(threads))
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def cluster_error(exc: BaseException, what: str) -> DiffradError:
    """One line for a task that failed on the cluster for another reason than bad input (a
    worker killed too often, a lost connection): what failed and the first line of why."""
    first = (str(exc).strip().splitlines() or [""])[0][:300]
    return DiffradError(f"{what} failed on the cluster: {type(exc).__name__}: {first}")


def broadcast(client, data, what: str, tries: int = 3):
    """``data`` scattered to every worker (a future of it): a connection closed on the way (a
    worker restarting) is tried again, up to ``tries`` times in all, then reported in one
    line naming ``what`` was shipped."""
    for attempt in range(tries):
        try:
            return client.scatter(data, broadcast=True, hash=False)
        except OSError as exc:  # distributed's CommClosedError is one
            if attempt == tries - 1:
                raise cluster_error(exc, f"shipping {what} to the workers") from None
            time.sleep(1.0)
