"""A walkthrough's views on a Dask cluster (issue 30): one task per view.

Each worker loads the solution and the view file once (``_VIEWS``, kept per process for the
tasks after the first), builds its ``SolutionView`` (the traced scene, the integrators and
their kernels) and renders the views the scheduler gives it, writing each image itself:
the images stay where the workers wrote them (a file system the client shares), and only
the times travel back. A view's image is the one the in-process path renders for it (the
same seed and sensor), up to the order of the film's float additions.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field

from .._core._cluster import cluster_error
from .._core._errors import DiffradError
from .._core._progress import progress

# Per worker process: the last (solution, view file, options) -> (SolutionView, views).
_VIEWS: dict = {}
_VIEWS_LOCK = threading.Lock()


@dataclass(frozen=True)
class ViewTask:
    """View ``index`` of ``views_file`` from the solution in ``solution`` (a ``diffrad
    solve`` folder), at ``spp`` with ``seed``, written to ``exr`` and ``png``; ``options``,
    ``SolutionView``'s keywords; ``variant``, the Mitsuba variant to render in."""

    solution: str
    views_file: str
    index: int
    spp: int
    seed: int
    exr: str
    png: str
    variant: str
    options: dict = field(default_factory=dict)
    # (mtime_ns, size) of the solution file and the view file as the client read them: a
    # worker of a long-lived cluster loads them again when either changed since.
    stamps: tuple = ()

    def key(self) -> tuple:
        return (os.path.abspath(self.solution), os.path.abspath(self.views_file), self.variant,
                tuple(sorted(self.options.items())), self.stamps)  # fmt: skip


def _view_of(task: ViewTask):
    """The worker's (SolutionView, views) for ``task``'s solution, made once per process."""
    with _VIEWS_LOCK:
        key = task.key()
        if key not in _VIEWS:
            from .._core._variant import set_variant
            from .._scene._load import load_mitsuba
            from .._solvers._saved import load_solution
            from ._view import SolutionView
            from ._views import load_views

            set_variant(task.variant)
            _VIEWS.clear()  # one solution at a time: its scene and kernels are large
            patches, radiosity, scene_path = load_solution(task.solution)
            # The solved scene's sensor fills in what a JSON view leaves out (film, filter,
            # sampler), as in the client: its Mitsuba scene, loaded again where the solution
            # keeps none (a scene of diffuse patches alone).
            owner = patches.mitsuba_owner
            if owner is None and os.path.isfile(scene_path):
                owner = load_mitsuba(scene_path)
            base = owner.sensors()[0] if owner is not None and owner.sensors() else None
            views = load_views(task.views_file, base)
            _VIEWS[key] = (SolutionView(patches, radiosity, views[0].sensor, **task.options),
                           views)  # fmt: skip
        return _VIEWS[key]


def render_view(task: ViewTask) -> dict:
    """Render and write one view (on a worker): its seconds, without the set-up the first
    view of a worker pays (``setup_s``)."""
    from .._core._imageio import write_exr, write_png

    t = time.perf_counter()
    solution_view, views = _view_of(task)
    setup = time.perf_counter() - t
    t = time.perf_counter()
    image = solution_view.render(views[task.index].sensor, spp=task.spp, seed=task.seed,
                                 show_progress=False)  # fmt: skip
    seconds = time.perf_counter() - t
    write_exr(task.exr, image)
    write_png(task.png, image)
    return {"seconds": seconds, "setup_s": setup, "worker": f"{os.uname().nodename}:{os.getpid()}"}


def file_stamp(path: str) -> tuple[int, int]:
    """(mtime_ns, size) of ``path``: what ``ViewTask.stamps`` holds."""
    st = os.stat(path)
    return st.st_mtime_ns, st.st_size


def render_views_on(client, tasks: list[ViewTask], *, show_progress: bool = True) -> list[dict]:
    """Each task's ``render_view`` row, in the tasks' order, rendered on ``client``'s
    cluster (a worker that dies has its views rendered again by the scheduler)."""
    from distributed import as_completed

    stamp = time.time_ns()
    futures = [client.submit(render_view, t, key=f"diffrad-view-{t.index}-{stamp}", pure=False)
               for t in tasks]  # fmt: skip
    index = {f.key: k for k, f in enumerate(futures)}
    rows: list[dict | None] = [None] * len(tasks)
    try:
        for future in progress(as_completed(futures), desc="views", unit="view",
                               total=len(futures), disable=not show_progress):  # fmt: skip
            k = index[future.key]
            try:
                rows[k] = future.result()
            except DiffradError:
                raise  # bad input (a view file the worker cannot read): its own line
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection
                raise cluster_error(exc, f"view {tasks[k].index}") from None
    finally:
        client.cancel(futures)
    return rows
