"""The fits' batched solves on a Dask cluster (issue 30): a fit with many columns as whole
``diffrad fit`` processes, in-process against ``--workers 2``, and a measured cost model with
its predicted time on 10 and 100 workers.

  .venv/bin/python experiments/distributed_fit.py [--grid 8x8] [--repeats 1] [--out DIR]

The fit: the panel room's ceiling as a W x H texel grid of emission unknowns (at most 256
cells: the explicit Jacobian, one batched solve of a right-hand side per cell), exposure
fixed, exact emitter columns, from Mitsuba path-traced targets of its two sensors.

1. Whole processes, cold (--no-cache), interleaved (in-process, --workers 2, ...): wall
   time, the fit stage's time, the load, fit.json's ``cluster`` entry, the fitted maps'
   largest relative difference.
2. In this process, on the same problem: seconds per column-solve in-process at several
   batch widths; on a LocalCluster of 2 workers: F's bytes shipped per worker, each call's
   blocks' seconds on the workers (the first with the operator's build), bytes per column,
   and the scheduler's overhead per task (no-op round trips); the columns against the
   in-process ones.
3. The model: T(W) = ship + setup + ceil(B / W) (k / B) c + B o + bytes / bandwidth, the
   rest of the fit unchanged, on 10 and 100 workers of one core each.

Writes DIR/distributed_fit.json and prints the markdown rows."""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# This file's folder off the path: its name would shadow the ``distributed`` package.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

SCENE = ROOT / "scenes" / "panel_room.xml"
EXE = str(ROOT / ".venv" / "bin" / "diffrad")
MAX_EDGE, RAYS = 0.5, 512  # the fit's patches and rays, in both parts
BANDWIDTH = 1.0e9  # bytes/s assumed between client and workers (10 GbE), as for F


def load() -> float:
    return os.getloadavg()[0]


def targets(out: Path, spp: int) -> list[str]:
    import mitsuba as mi

    from diffrad._core._imageio import write_exr

    paths = []
    scene = mi.load_file(str(SCENE), optimize=False)
    for k in range(len(scene.sensors())):
        path = out / f"target_{k}.exr"
        if not path.exists():
            img = np.asarray(mi.render(scene, sensor=k, spp=spp, seed=k), dtype=np.float32)
            write_exr(str(path), img)
        paths.append(str(path))
    return paths


def fit_argv(paths, grid: str, out: Path, extra=()) -> list[str]:
    argv = [EXE, "fit", str(SCENE), "--fit", f"emission-map:ceiling@{grid}", "--no-cache",
            "--max-edge", str(MAX_EDGE), "--rays", str(RAYS), "--out", str(out),
            "--overwrite", "--quiet", *extra]  # fmt: skip
    for p in paths:
        argv += ["--target", p]
    return argv


def whole(paths, grid, out: Path, extra) -> dict:
    before = load()
    t0 = time.perf_counter()
    proc = subprocess.run(fit_argv(paths, grid, out, extra), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"diffrad fit failed:\n{proc.stderr[-3000:]}")
    report = json.loads((out / "fit.json").read_text())
    return {"wall_s": wall, "load": [before, load()], "timings_s": report["timings_s"],
            "cluster": report.get("cluster"), "solves": report["solves"],
            "map": str(out / "maps" / "ceiling.emission.exr")}  # fmt: skip


def processes(paths, grid, out: Path, repeats: int) -> list[dict]:
    from diffrad._core._imageio import read_exr

    rows = []
    for r in range(repeats):
        here = whole(paths, grid, out / f"here_{r}", ())
        there = whole(paths, grid, out / f"there_{r}", ("--workers", "2"))
        a, b = read_exr(here["map"]), read_exr(there["map"])
        diff = float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-300))
        rows.append({"run": r, "here": here, "there": there, "map_max_rel_diff": diff})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def no_op(x):
    return x


def measure(paths, grid: str) -> dict:
    """The cost model's inputs, on the fit's own problem and columns."""
    import drjit as dr

    import diffrad
    from diffrad._core._cluster import cluster_client
    from diffrad._core._imageio import read_exr
    from diffrad._formfactors._exact import exact_columns
    from diffrad._inverse._distributed import SolveCluster, solves_on_cluster
    from diffrad._inverse._model import Solves
    from diffrad._inverse._shapes import shape_map
    from diffrad._inverse._unknowns import make_block

    diffrad.set_variant("llvm_ad_rgb")
    scene = diffrad.load_scene(str(SCENE))
    patches = diffrad.make_patches(scene, max_edge=MAX_EDGE)
    ff = diffrad.compute_form_factors(patches, rays=RAYS, show_progress=False)
    ff = exact_columns(ff, patches, shape_map(patches, ["ceiling"], front_only=True).mask,
                       show_progress=False)  # fmt: skip
    cols, rows = (int(v) for v in grid.split("x"))
    block = make_block(patches, "emission", ["ceiling"], per_patch=True,
                       grids={"ceiling": (cols, rows)})  # fmt: skip
    unit = block.matrix(patches.n).toarray().T  # (groups, n): the columns' right-hand sides
    rhs = np.repeat(unit[:, :, None], 3, axis=2)
    rhs = rhs[rhs.any(axis=(1, 2))]
    rho = patches.reflectance
    k = len(rhs)
    m = {"patches": patches.n, "nnz": ff.nnz, "columns": k, "load": [load()]}
    solves = Solves(ff, tol=1e-10)  # (the fit's solve tolerance: DEFAULT_SOLVE_TOL)
    solves(rhs[:2], rho)  # kernels compiled
    widths = sorted({1, 8, 32, k})
    m["in_process"] = {}
    for w in widths:
        dr.sync_thread()
        t0 = time.perf_counter()
        solves(rhs[:w], rho)
        dr.sync_thread()
        m["in_process"][w] = (time.perf_counter() - t0) / w
    t0 = time.perf_counter()
    here = solves(rhs, rho)
    m["in_process_all_s"] = time.perf_counter() - t0
    m["iterations"] = solves.stats[-1].iterations
    m["load"].append(load())
    with cluster_client(workers=2) as client:
        client.wait_for_workers(2, timeout=120)
        t0 = time.perf_counter()
        for _ in range(50):
            client.submit(no_op, 0, pure=False).result()
        m["task_overhead_s"] = (time.perf_counter() - t0) / 50
        cluster = SolveCluster(client, min_columns=1)
        with solves_on_cluster(cluster):
            there = solves(rhs, rho)  # first: F shipped, operators built
            again = solves(rhs, rho)
            small = [solves(rhs[:2], rho) for _ in range(5)]  # 2 blocks of 1 column
        del again, small
        calls = cluster.calls
        m["shipped_bytes"] = cluster.shipped_bytes
        m["calls"] = [{"columns": c.columns, "blocks": c.blocks, "seconds": c.seconds,
                       "block_seconds": list(c.block_seconds), "sent_bytes": c.sent_bytes,
                       "returned_bytes": c.returned_bytes} for c in calls]  # fmt: skip
    m["load"].append(load())
    m["max_rel_diff"] = float(np.abs(here - there).max() / np.abs(here).max())
    del read_exr
    return m


def model(m: dict, workers: int, rest_s: float) -> dict:
    """The fit's batched solve of all columns on ``workers`` workers of one core each, and
    the whole fit with its other stages as measured (``rest_s``)."""
    first, warm = m["calls"][0], m["calls"][1]
    k = m["columns"]
    per_col = sum(warm["block_seconds"]) / warm["columns"]  # one worker, about one core
    setup = max(first["block_seconds"]) - max(warm["block_seconds"])  # operator build
    small = m["calls"][2:]
    call_fixed = float(np.median([c["seconds"] - max(c["block_seconds"]) for c in small]))
    blocks = min(k, 2 * workers)
    solve = math.ceil(blocks / workers) * math.ceil(k / blocks) * per_col
    data = m["shipped_bytes"] * workers + warm["sent_bytes"] + warm["returned_bytes"]
    ship = data / BANDWIDTH
    tasks = blocks * m["task_overhead_s"]
    total = solve + max(setup, 0.0) + ship + tasks + call_fixed
    return {"workers": workers, "blocks": blocks, "solve_s": solve, "setup_s": setup,
            "ship_s": ship, "ship_gb": data / 1e9, "tasks_s": tasks, "call_s": call_fixed,
            "total_s": total, "fit_s": rest_s + total, "per_col_s": per_col}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", default="8x8")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--out", default=str(ROOT / "out" / "distributed_fit"))
    ap.add_argument("--skip-processes", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import diffrad

    diffrad.set_variant("llvm_ad_rgb")
    paths = targets(out, args.spp)
    result = {"grid": args.grid}
    if not args.skip_processes:
        result["processes"] = processes(paths, args.grid, out, args.repeats)
    m = measure(paths, args.grid)
    result["measured"] = m
    print(json.dumps(m, indent=1), flush=True)
    if "processes" in result:
        here = result["processes"][-1]["here"]
        rest = here["wall_s"] - m["in_process_all_s"]
    else:
        rest = 0.0
    result["model"] = [model(m, w, rest) for w in (2, 10, 100)]
    for row in result["model"]:
        print(json.dumps(row), flush=True)
    (out / "distributed_fit.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
