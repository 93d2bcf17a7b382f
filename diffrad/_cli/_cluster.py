"""``--workers N`` and ``--scheduler ADDRESS``: where the form factors (and sweeps) run.

Neither (and no ``DASK_SCHEDULER_ADDRESS``): in this process, as without a cluster.
``--workers N`` starts a local Dask cluster of N worker processes for the run and stops it
afterwards; ``--scheduler`` (or the variable) uses a running cluster (docs/distributed.md).
A command adds the flags with ``add_cluster_options``, opens the client with
``cluster_client_from_args``, makes ``cluster_run(...)`` before loading the scene (the
workers load it meanwhile) and passes it as ``compute_form_factors``'s ``cluster``."""

from __future__ import annotations

import argparse

from .._core._cluster import SCHEDULER_ENV, cluster_client
from .._core._errors import DiffradError
from .._formfactors._distributed import ClusterRun, SceneSource


def _workers(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: must be a positive integer")
    return value


def add_cluster_options(p, what: str = "trace the form factors on", *,
                        reads_scene: bool = True) -> None:  # fmt: skip
    g = p.add_argument_group("cluster (Dask)")
    g.add_argument(
        "--workers",
        type=_workers,
        metavar="N",
        help=f"{what} a local Dask cluster of N worker processes, started for this run "
        "(default: in this process)"
        + ("; the result is the same bit for bit" if what.startswith("trace") else ""),
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help=f"use a running Dask cluster at ADDRESS (e.g. tcp://host:8786; default: "
        f"${SCHEDULER_ENV} if set)"
        + ("; its workers must read the scene file at the same path" if reads_scene else ""),
    )


def cluster_client_from_args(args):
    """A context manager giving the Dask client of ``--workers``/``--scheduler`` (None:
    in-process); errors name the flags."""
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is not None and scheduler:
        raise DiffradError("--workers and --scheduler: give one, not both")
    return cluster_client(workers, scheduler, flags=True)


def cluster_run(client, args, *, load_max_edge, edge_fraction: float) -> ClusterRun | None:
    """``compute_form_factors``'s ``cluster`` for the parsed ``args`` (None without a
    client), its workers already loading ``args.scene`` (``ClusterRun.prepare``): call it
    before this process loads the scene, so that they load it meanwhile. ``load_max_edge``
    and ``edge_fraction`` are what ``load_scene`` is given (``--max-edge`` as on the command
    line, before the preset fills it in). The patches are shipped to the workers."""
    if client is None:
        return None
    source = SceneSource(
        args.scene,
        load_max_edge=load_max_edge,
        edge_fraction=edge_fraction,
        approximate_bsdf=args.approximate_bsdf,
        variant=args.variant,
    )
    return ClusterRun(client, source).prepare()


def check_cluster_method(cluster: ClusterRun | None, args, method: str) -> None:
    """Only ``--form-factors raytrace`` runs on a cluster: say so, naming the flag."""
    if cluster is not None and method != "raytrace":
        flag = "--workers" if getattr(args, "workers", None) else "--scheduler"
        raise DiffradError(f"{flag}: runs --form-factors raytrace only, not {method}")
