"""``diffrad sweep``: a grid of ``solve`` settings over scenes, each case a whole
``diffrad solve`` process in its own output folder, run as independent tasks in this process
(one after another) or on a Dask cluster (``--workers``/``--scheduler``); one table of the
cases (``sweep.csv``, ``sweep.json``) and a plot (``sweep.png``).

  diffrad sweep SCENE [SCENE ...] --out DIR --grid rays=64,256 --grid solver=jacobi,auto
                [--set no-render] [--set spp=4] [--reference REF.exr ...] [--workers N]

A case's wall time and peak memory are its process's (``os.wait4``), its error, where a
reference is given, the relative MSE of the ``radiosity.exr`` it wrote (as ``diffrad
compare`` scores it). A case that fails is a row with its exit code and last error line;
the sweep goes on. ``run_cases`` is the library form, which ``experiments/tradeoff.py`` uses.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .._core._cluster import cluster_error
from .._core._errors import DiffradError
from .._core._progress import progress
from ._cluster import add_cluster_options, cluster_client_from_args


@dataclass(frozen=True)
class Case:
    """One ``diffrad`` command line (``argv`` without the program, e.g. ``["solve", scene,
    "--out", folder, ...]``), with the settings it stands for (the table's columns) and the
    folder it writes. ``reference``: an image to score ``folder/radiosity.exr`` against."""

    name: str
    argv: tuple[str, ...]
    folder: str
    settings: dict = field(default_factory=dict)
    reference: str | None = None


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:300] if lines else ""


def _case_environment() -> dict:
    """This process's environment without what a Dask nanny set for its worker (one BLAS
    thread, an eager malloc trim): a case runs as ``diffrad solve`` from a shell would."""
    env = dict(os.environ)
    try:
        import dask

        spawned = dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {}
    except ImportError:
        return env
    for key, value in spawned.items():
        if env.get(key) == str(value):
            del env[key]
    return env


def run_case(case: Case) -> dict:
    """Run one case as its own process (``python -m diffrad``) and return its row: settings,
    exit code, wall seconds, peak resident MB, and from ``report.json`` the patch count,
    solver and stage timings; ``rel_mse`` against the reference if one is given."""
    os.makedirs(case.folder, exist_ok=True)
    log = Path(case.folder) / "sweep.log"
    t0 = time.perf_counter()
    with open(log, "w") as out:
        child = subprocess.Popen([sys.executable, "-m", "diffrad", *case.argv], stdout=out,
                                 stderr=subprocess.STDOUT, env=_case_environment())  # fmt: skip
        _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    row = {"case": case.name, **case.settings, "exit_code": child.returncode,
           "seconds": time.perf_counter() - t0, "peak_mb": usage.ru_maxrss / 1024,
           "folder": case.folder, "load": os.getloadavg()[0]}  # fmt: skip
    if child.returncode != 0:
        row["error"] = _last_line(log.read_text(errors="replace"))
        return row
    report_path = Path(case.folder) / "report.json"
    if report_path.exists():
        report = json.loads(report_path.read_text())
        solver = report.get("solver", {})
        row.update(patches=report.get("patches"), solver_used=solver.get("method"),
                   iterations=solver.get("iterations"),
                   **{f"t_{k}": v for k, v in report.get("timings_s", {}).items()})  # fmt: skip
    if case.reference:
        from .._core._compare import compare_images
        from .._core._imageio import read_exr

        image = read_exr(str(Path(case.folder) / "radiosity.exr"))
        row["rel_mse"] = compare_images(image, read_exr(case.reference)).relative_mse
    return row


def run_cases(cases: list[Case], client=None, *, show_progress: bool = True) -> list[dict]:
    """The rows of ``cases``, in their order: one after another in this process without a
    ``client``, else as independent tasks on its cluster (a worker that dies has its case
    rerun by the scheduler)."""
    if client is None:
        return [run_case(c) for c in progress(cases, desc="sweep", unit="case",
                                              disable=not show_progress)]  # fmt: skip
    from distributed import as_completed

    futures = [client.submit(run_case, c, key=f"diffrad-sweep-{c.name}-{time.time_ns()}",
                             pure=False) for c in cases]  # fmt: skip
    index = {f.key: k for k, f in enumerate(futures)}
    rows: list[dict | None] = [None] * len(cases)
    try:
        for future in progress(as_completed(futures), desc="sweep", unit="case",
                               total=len(futures), disable=not show_progress):  # fmt: skip
            try:
                rows[index[future.key]] = future.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection
                raise cluster_error(exc, f"sweep case {cases[index[future.key]].name}") from None
    finally:
        client.cancel(futures)
    return rows


def parse_grid(items: list[str], what: str = "--grid") -> dict[str, list[str]]:
    """``["rays=64,256", "solver=jacobi"]`` -> {"rays": ["64", "256"], "solver": ["jacobi"]}."""
    grid = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip().lstrip("-")
        if not key or (what == "--grid" and not (sep and values)):
            raise DiffradError(f"{what} {item!r}: write KEY=V1,V2,... (e.g. rays=64,256)")
        if key in grid:
            raise DiffradError(f"{what} {item!r}: {key} is given twice")
        grid[key] = [v.strip() for v in values.split(",")] if sep else []
    return grid


def flags(settings: dict[str, str | list]) -> list[str]:
    """``--key value`` for each setting (a bare ``--key`` for a ``--set`` without a value)."""
    out = []
    for key, value in settings.items():
        out.append(f"--{key}")
        if not isinstance(value, list):
            out.append(value)
    return out


def solve_cases(scenes, out: str, grid: dict, fixed: dict, references=None) -> list[Case]:
    """Every scene crossed with every combination of ``grid``: a ``solve`` each, in
    ``out/cases/NAME``, with ``fixed`` flags added."""
    references = references or [None] * len(scenes)
    keys = list(grid)
    cases = []
    for scene, ref in zip(scenes, references, strict=True):
        stem = Path(scene).stem
        for k, values in enumerate(itertools.product(*(grid[key] for key in keys))):
            settings = dict(zip(keys, values, strict=True))
            name = f"{stem}-{k:03d}"
            folder = os.path.join(os.path.abspath(out), "cases", name)
            argv = ("solve", os.path.abspath(scene), "--out", folder, "--overwrite", "--quiet",
                    *flags(fixed), *flags(settings))  # fmt: skip
            cases.append(Case(name, argv, folder, {"scene": stem, **settings},
                              None if ref is None else os.path.abspath(ref)))  # fmt: skip
    return cases


def write_table(out: Path, rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "sweep.json").write_text(json.dumps(rows, indent=2) + "\n")


def plot(path: Path, rows: list[dict], grid_keys: list[str]) -> None:
    """Relative MSE against wall time (log-log) where the cases were scored, else each
    case's wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["exit_code"] == 0]
    fig, ax = plt.subplots(figsize=(7.2, 4.8), dpi=110)
    name = {id(r): ", ".join(f"{k}={r[k]}" for k in grid_keys) for r in ok}
    if ok and all("rel_mse" in r for r in ok):
        for scene in dict.fromkeys(r["scene"] for r in ok):
            sel = [r for r in ok if r["scene"] == scene]
            ax.scatter([r["seconds"] for r in sel], [r["rel_mse"] for r in sel], label=scene)
            for r in sel:
                ax.annotate(name[id(r)], (r["seconds"], r["rel_mse"]), fontsize=5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time of the solve process (s)")
        ax.set_ylabel("relative MSE vs reference")
        ax.legend(fontsize=7)
    else:
        ax.barh([f"{r['case']}: {name[id(r)]}" for r in ok], [r["seconds"] for r in ok])
        ax.set_xlabel("wall time of the solve process (s)")
        ax.tick_params(axis="y", labelsize=6)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="a grid of solve settings over scenes, as independent tasks",
        description="Run `diffrad solve` for every scene and every combination of the --grid "
        "values, each as its own process in DIR/cases/NAME, in this process one after another "
        "or on a Dask cluster (--workers/--scheduler); write DIR/sweep.csv, DIR/sweep.json "
        "(one row per case: settings, exit code, wall seconds, peak MB, patches, solver, stage "
        "timings, relative MSE against --reference) and DIR/sweep.png.",
    )
    p.add_argument("scenes", nargs="+", metavar="SCENE", help="Mitsuba 3 XML scene files")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the cases and table")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a solve option and its values, e.g. rays=64,256 (repeat: the cases "
                   "are every combination)")  # fmt: skip
    p.add_argument("--set", action="append", default=[], metavar="KEY[=V]",
                   help="a solve option for every case, e.g. spp=4 or no-render")  # fmt: skip
    p.add_argument("--reference", action="append", default=None, metavar="REF.exr",
                   help="a reference image per scene (in their order): each case's "
                   "radiosity.exr is scored against it")  # fmt: skip
    add_cluster_options(p, what="run the cases as tasks on")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    grid = parse_grid(args.grid)
    fixed = parse_grid(args.set, "--set")
    fixed = {k: (v[0] if len(v) == 1 else v) for k, v in fixed.items()}
    both = sorted(set(fixed) & set(grid))
    if both:
        raise DiffradError(f"--set {both[0]}: also in --grid")
    for scene in args.scenes:
        if not os.path.isfile(scene):
            raise DiffradError(f"{scene}: no such scene file")
    if args.reference is not None:
        if len(args.reference) != len(args.scenes):
            raise DiffradError(f"--reference: {len(args.reference)} images for "
                               f"{len(args.scenes)} scenes (give one per scene)")  # fmt: skip
        for ref in args.reference:
            if not os.path.isfile(ref):
                raise DiffradError(f"--reference {ref}: no such file")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DiffradError(f"--out {out}: cannot be created ({exc.strerror})") from None
    cases = solve_cases(args.scenes, str(out), grid, fixed, args.reference)
    with cluster_client_from_args(args) as client:
        rows = run_cases(cases, client, show_progress=not args.quiet)
    write_table(out, rows)
    plot(out / "sweep.png", rows, list(grid))
    failed = [r for r in rows if r["exit_code"] != 0]
    for r in failed:
        print(f"diffrad: sweep case {r['case']} failed ({r['exit_code']}): {r.get('error')}",
              file=sys.stderr)  # fmt: skip
    print(f"{len(rows) - len(failed)} of {len(rows)} cases done: {out / 'sweep.csv'}")
    return 1 if failed else 0
