"""Form factors on a Dask cluster (issue 30): 2 local workers against the in-process path at
about 10^5 patches, a measured cost model, and its predicted wall time on 10 and 100 workers.

  .venv/bin/python experiments/distributed.py [SCENE] [--patches 100000] [--rays 128]
                                              [--repeats 1] [--out DIR] [--docs]

1. Whole processes, cold (``diffrad form-factors`` keeps no cache), in one run, interleaved
   (in-process, --workers 2, in-process, ...) so that the load of the shared machine hits
   both alike: wall time, peak memory, and whether the printed shape-level matrices agree.
2. In this process, on the same patches: the in-process F, then F on a LocalCluster of 2
   workers (patches shipped), checked bit for bit, with what the cost model needs: seconds
   and rays per block on the workers, bytes per block, bytes shipped per worker, each
   worker's setup (scene load + tracer), the client's assembly, the scheduler's overhead per
   task (no-op tasks), and the non-zeros per row at 1024 rays (a sample of rows).
3. The model's wall time for a scene of 10^6 patches at 1024 rays on 10 and 100 workers of
   this machine's per-core speed (docs/benchmarks/distributed.md says what it assumes).

Writes DIR/distributed.json and DIR/distributed.md; --docs copies the latter to
docs/benchmarks/distributed.md.

--direct: only the direct-light stage of whole ``diffrad solve`` processes (cold: --no-cache,
--no-render, --no-error-estimate), in-process against --workers 2, interleaved, each
process's ``timings_s`` from its report.json and whether the saved H, its part per emitter
and the sky guide are the same bit for bit (DIR/direct.json, DIR/direct.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# This file's folder off the path: its name would shadow the ``distributed`` package.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

LIVING_ROOM = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"
STAIRCASE = ROOT.parent / "shared" / "real-scenes" / "staircase" / "scene.xml"
BANDWIDTH = 1.0e9  # bytes/s assumed between client and workers on a cluster (10 GbE)


def load() -> float:
    return os.getloadavg()[0]


def whole_process(argv: list[str]) -> dict:
    """Wall seconds, peak RSS (MB) and an md5 of stdout of one command as its own process."""
    before = load()
    t0 = time.perf_counter()
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    out = child.stdout.read()
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise RuntimeError(f"{' '.join(argv)} failed with exit code {code}")
    return {"seconds": seconds, "peak_mb": usage.ru_maxrss / 1024, "load_before": before,
            "load_after": load(), "stdout_md5": hashlib.md5(out).hexdigest()}  # fmt: skip


def processes(scene: str, patches: int, rays: int, repeats: int) -> list[dict]:
    base = [sys.executable, "-m", "diffrad", "form-factors", scene, "--patches", str(patches),
            "--rays", str(rays), "--json", "--quiet"]  # fmt: skip
    rows = []
    for k in range(repeats):
        for mode, extra in (("in-process", []), ("2 workers", ["--workers", "2"])):
            row = {"mode": mode, "repeat": k, **whole_process(base + extra)}
            rows.append(row)
            print(
                f"  [{k}] {mode:10s} {row['seconds']:7.1f} s {row['peak_mb']:7.0f} MB "
                f"(load {row['load_before']:.1f}-{row['load_after']:.1f})",
                flush=True,
            )
    return rows


def no_op(x):
    return x


def measure(scene: str, budget: int, rays: int) -> dict:
    """Part 2: the in-process F and the cluster's, with the cost model's inputs."""
    import pickle

    import diffrad
    from diffrad._core._cluster import cluster_client
    from diffrad._formfactors import _distributed
    from diffrad._formfactors._distributed import ClusterRun, SceneSource
    from diffrad._formfactors._raytrace import RowTracer

    diffrad.set_variant("llvm_ad_rgb")
    m: dict = {"scene": scene, "rays": rays, "load_start": load()}
    t = time.perf_counter()
    patches = diffrad.make_patches(diffrad.load_scene(scene), budget=budget)
    m["patches"] = patches.n
    m["client_load_and_patches_s"] = time.perf_counter() - t
    t = time.perf_counter()
    alone = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    m["in_process_s"] = time.perf_counter() - t
    m["nnz"] = int(alone.indptr[-1])
    print(f"  {patches.n} patches: in-process F {m['in_process_s']:.1f} s, "
          f"{m['nnz']} non-zeros", flush=True)  # fmt: skip
    t = time.perf_counter()
    with cluster_client(workers=2) as client:
        client.wait_for_workers(2, timeout=120)
        m["cluster_start_s"] = time.perf_counter() - t
        run = ClusterRun(client, SceneSource(scene))
        t = time.perf_counter()
        spread = diffrad.compute_form_factors(patches, rays=rays, show_progress=False,
                                              cluster=run)  # fmt: skip
        m["cluster_s"] = time.perf_counter() - t
        m["identical"] = all(np.array_equal(getattr(alone, k), getattr(spread, k))
                             for k in ("indptr", "indices", "values"))  # fmt: skip
        m["client_seconds"] = run.seconds
        m["shipped_bytes_per_worker"] = run.shipped_bytes
        setups = client.run(lambda: list(_distributed._SETUP_SECONDS)).values()
        m["worker_setup_s"] = sorted(tuple(s) for v in setups for s in v)
        blocks = run.blocks
        m["blocks"] = len(blocks)
        m["block_seconds"] = [b.seconds for b in blocks]
        m["block_rays"] = [(b.stop - b.first) * rays for b in blocks]
        m["block_bytes"] = [b.nbytes for b in blocks]
        # The scheduler's cost of a task: submit, run and gather no-op tasks.
        futures = [client.submit(no_op, k, pure=False) for k in range(10)]
        client.gather(futures)
        count = 400
        t = time.perf_counter()
        futures = [client.submit(no_op, k, pure=False) for k in range(count)]
        client.gather(futures)
        m["task_overhead_s"] = (time.perf_counter() - t) / count
    # A pickled block's size against its arrays' (what goes over the wire).
    sample = RowTracer(patches, rays=rays).trace(0, min(patches.n, 500))
    m["pickle_overhead_bytes"] = len(pickle.dumps(sample, protocol=5)) - sample.nbytes
    # Non-zeros per row at 1024 rays, on a sample of rows spread over the scene.
    tracer = RowTracer(patches, rays=1024)
    rows = np.linspace(0, patches.n - 200, 10).astype(int)
    nnz = [len(tracer.trace(int(r), int(r) + 20).cols) / 20 for r in rows]
    m["nnz_per_row_1024"] = float(np.mean(nnz))
    m["nnz_per_row"] = m["nnz"] / patches.n
    m["staircase_load_s"] = staircase_load() if STAIRCASE.exists() else float("nan")
    m["load_end"] = load()
    return m


def staircase_load() -> float:
    """Seconds to load the staircase (what a worker does before its blocks, with the
    shipped patches; the tracer build comes on top)."""
    import diffrad

    t = time.perf_counter()
    diffrad.load_scene(str(STAIRCASE))
    return time.perf_counter() - t


def model(m: dict, n: int, rays: int, workers: int) -> dict:
    """Predicted wall time of F on ``workers`` workers, each as fast as one of this
    machine's cores (a worker here had one Dr.Jit thread of the two cores)."""
    from diffrad._formfactors._distributed import block_edges

    per_ray = sum(m["block_seconds"]) / sum(m["block_rays"])  # s per ray on one worker
    blocks = len(block_edges(n, rays, workers, None)) - 1
    rays_per_block = n * rays / blocks
    trace = math.ceil(blocks / workers) * rays_per_block * per_ray
    nnz = n * m["nnz_per_row_1024"]
    result_bytes = nnz * 16 + blocks * m["pickle_overhead_bytes"]
    ship_bytes = m["shipped_bytes_per_worker"] / m["patches"] * n * workers
    # The scene load is the staircase's; the tracer build grows with the patches.
    setup = m["staircase_load_s"] + max(t for _, t in m["worker_setup_s"]) / m["patches"] * n
    assemble = m["client_seconds"]["assemble"] / max(m["nnz"], 1) * nnz
    tasks = blocks * m["task_overhead_s"]
    parts = {"trace": trace, "ship": ship_bytes / BANDWIDTH, "worker_setup": setup,
             "results": result_bytes / BANDWIDTH, "tasks": tasks, "assemble": assemble}  # fmt: skip
    return {"workers": workers, "patches": n, "rays": rays, "blocks": blocks,
            "result_gb": result_bytes / 1e9, "ship_gb": ship_bytes / 1e9,
            **{f"{k}_s": v for k, v in parts.items()}, "total_s": sum(parts.values())}  # fmt: skip


def markdown(procs: list[dict], m: dict, predictions: list[dict], args) -> str:
    name = Path(args.scene).parent.name if Path(args.scene).name == "scene.xml" else \
        Path(args.scene).stem  # fmt: skip
    inproc = [r["seconds"] for r in procs if r["mode"] == "in-process"]
    spread = [r["seconds"] for r in procs if r["mode"] == "2 workers"]
    same = len({r["stdout_md5"] for r in procs}) == 1
    loads = [x for r in procs for x in (r["load_before"], r["load_after"])]
    per_ray = sum(m["block_seconds"]) / sum(m["block_rays"])
    bb = np.array(m["block_bytes"])
    lines = [
        "# Form factors on a Dask cluster",
        "",
        f"Made by `experiments/distributed.py` ({name}, `--patches {args.patches}`, "
        f"`--rays {args.rays}`). The machine: 2 CPU cores shared with other sessions' work; "
        f"1-minute load {min(loads):.1f}-{max(loads):.1f} during the whole-process runs, "
        f"{m['load_start']:.1f}-{m['load_end']:.1f} during the measurements in one process. "
        "Under that load every time below is a sample, not a property of the code.",
        "",
        "## Whole processes: `diffrad form-factors` in-process against `--workers 2`",
        "",
        "Cold (the command keeps no form-factor cache), interleaved in one run. Both load the "
        "scene and build the patches in the client; `--workers 2` also starts a LocalCluster, "
        "ships the patches' arrays to each worker, which loads the scene file for its Mitsuba "
        "objects, and traces the rows in blocks, the two workers sharing the two cores (two "
        "Dr.Jit threads each, the minimum: docs/distributed.md).",
        "",
        "| run | in-process s | --workers 2 s | ratio | same output |",
        "|---|---|---|---|---|",
    ]
    for k in range(args.repeats):
        a = [r for r in procs if r["repeat"] == k]
        t_in = next(r["seconds"] for r in a if r["mode"] == "in-process")
        t_w = next(r["seconds"] for r in a if r["mode"] == "2 workers")
        lines.append(f"| {k} | {t_in:.1f} | {t_w:.1f} | {t_w / t_in:.2f} | "
                     f"{'yes' if same else 'no'} |")  # fmt: skip
    ratio = np.median(spread) / np.median(inproc)
    lines += [
        "",
        f"Median overhead of 2 workers: {100 * (ratio - 1):+.0f}% of the in-process wall time "
        "(the issue's target: at most +15%).",
        "",
        "## Measured in one process (the cost model's inputs)",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| patches | {m['patches']:,} |",
        f"| client: load the scene and build the patches | "
        f"{m['client_load_and_patches_s']:.1f} s |",
        f"| in-process F | {m['in_process_s']:.1f} s |",
        f"| LocalCluster of 2 workers started | {m['cluster_start_s']:.1f} s |",
        f"| F on the 2 workers (ship, blocks, assemble) | {m['cluster_s']:.1f} s "
        f"({m['client_seconds']['ship']:.1f} + {m['client_seconds']['blocks']:.1f} + "
        f"{m['client_seconds']['assemble']:.1f}) |",
        f"| F bit-identical to the in-process F | {'yes' if m['identical'] else 'NO'} |",
        f"| patches shipped to each worker (pickled) | "
        f"{m['shipped_bytes_per_worker'] / 1e6:.1f} MB |",
        "| worker setup: load the scene file and attach / build the tracer | "
        + ", ".join(f"{a:.1f} / {b:.1f} s" for a, b in m["worker_setup_s"])
        + " |",
        f"| the staircase's load_scene (a worker's setup there) | {m['staircase_load_s']:.1f} s |",
        f"| blocks | {m['blocks']} of {np.mean(m['block_rays']) / m['rays']:.0f} rows "
        f"({np.mean(m['block_rays']) / 1e6:.2f} M rays) |",
        f"| time per block on a worker | {np.median(m['block_seconds']):.2f} s median "
        f"({min(m['block_seconds']):.2f}-{max(m['block_seconds']):.2f}) |",
        f"| per ray on one worker | {per_ray * 1e9:.0f} ns |",
        f"| bytes per block, back to the client | {bb.mean() / 1e6:.2f} MB mean "
        f"({bb.mean() / np.mean(m['block_rays']):.1f} B per ray; 16 B per non-zero) "
        f"+ {m['pickle_overhead_bytes']} B pickling |",
        "| bytes per block, to the worker | a task of a few hundred bytes |",
        f"| scheduler overhead per task (no-op round trips) | "
        f"{m['task_overhead_s'] * 1e3:.2f} ms |",
        f"| non-zeros per row at {m['rays']} rays / at 1024 rays (sampled rows) | "
        f"{m['nnz_per_row']:.0f} / {m['nnz_per_row_1024']:.0f} |",
        "",
        "## Predicted: 10^6 patches at 1024 rays",
        "",
        "T(W) = ceil(B / W) x (rays per block) x (s per ray) + (patch bytes x W + result "
        "bytes) / bandwidth + worker setup + B x (task overhead) + assembly, with B = "
        "max(4 W, rays / 2^22) blocks; each worker as fast as one core here (the per-ray "
        f"time above), {BANDWIDTH / 1e9:.0f} GB/s between client and workers, the worker "
        "setup the staircase's scene load plus the tracer build scaled by patches, the "
        "assembly scaled by non-zeros, the "
        "non-zeros per row of the sampled rows above. For the staircase, the per-ray time "
        "and non-zeros of this scene stand in for its own (not measured at 10^6 patches "
        f"here: its F would hold about {10**6 * m['nnz_per_row_1024']:.2g} non-zeros, "
        f"{10**6 * m['nnz_per_row_1024'] * 12 / 1e9:.0f} GB as CSR on the client).",
        "",
        "| workers | blocks | trace s | ship s (GB) | results s (GB) | setup s | tasks s | "
        "assemble s | total s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in predictions:
        lines.append(
            f"| {p['workers']} | {p['blocks']} | {p['trace_s']:.0f} | {p['ship_s']:.1f} "
            f"({p['ship_gb']:.1f}) | {p['results_s']:.1f} ({p['result_gb']:.1f}) | "
            f"{p['worker_setup_s']:.0f} | {p['tasks_s']:.2f} | {p['assemble_s']:.0f} | "
            f"{p['total_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def direct_benchmark(scene: str, out: Path, repeats: int) -> dict:
    """The direct light of whole ``diffrad solve`` processes, in-process and on 2 workers."""
    base = [sys.executable, "-m", "diffrad", "solve", scene, "--no-cache", "--no-render",
            "--no-error-estimate", "--quiet", "--overwrite"]  # fmt: skip
    rows = []
    for k in range(repeats):
        for mode, extra in (("in-process", []), ("2 workers", ["--workers", "2"])):
            folder = out / f"direct-{k}-{mode.replace(' ', '-')}"
            row = {"mode": mode, "repeat": k,
                   **whole_process([*base, "--out", str(folder), *extra])}  # fmt: skip
            report = json.loads((folder / "report.json").read_text())
            row["timings_s"] = report["timings_s"]
            row["patches"] = report.get("patches")
            with np.load(folder / "solution.npz") as data:
                row["light_md5"] = hashlib.md5(b"".join(
                    np.ascontiguousarray(data[name]).tobytes()
                    for name in ("irradiance", "light_irradiance", "sky_guide") if name in data
                )).hexdigest()  # fmt: skip
            rows.append(row)
            t = row["timings_s"]
            print(f"  [{k}] {mode:10s} direct light {t.get('direct_light', float('nan')):7.1f} s, "
                  f"whole {row['seconds']:7.1f} s (load {row['load_before']:.1f}-"
                  f"{row['load_after']:.1f})", flush=True)  # fmt: skip
    return {"scene": scene, "cores": os.cpu_count(), "processes": rows}


def direct_markdown(r: dict) -> str:
    rows = r["processes"]
    name = Path(r["scene"]).parent.name if Path(r["scene"]).name == "scene.xml" else \
        Path(r["scene"]).stem  # fmt: skip
    loads = [x for row in rows for x in (row["load_before"], row["load_after"])]
    same = len({row["light_md5"] for row in rows}) == 1
    lines = [
        "## The direct light on 2 local workers (`solve --workers 2`)",
        "",
        f"The {name}, whole `diffrad solve SCENE --no-cache --no-render --no-error-estimate` "
        "processes at the defaults, in-process and with `--workers 2` interleaved in one run "
        "(cold: no form-factor cache). The direct-light stage (`timings_s.direct_light` of "
        "each report.json) traces the sky and the sky seen through the coatings onto every "
        "patch; on the cluster its patches go in blocks to the workers, which load the scene "
        "file while the client builds its patches. The machine: "
        f"{r['cores']} CPU cores, 1-minute load {min(loads):.1f}-{max(loads):.1f} during the "
        "runs; the two workers share the two cores (two Dr.Jit threads each).",
        "",
        "| run | patches | in-process direct light s | --workers 2 s | ratio | "
        "in-process whole s | --workers 2 whole s | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k in sorted({row["repeat"] for row in rows}):
        a = next(x for x in rows if x["repeat"] == k and x["mode"] == "in-process")
        b = next(x for x in rows if x["repeat"] == k and x["mode"] == "2 workers")
        da, db = a["timings_s"]["direct_light"], b["timings_s"]["direct_light"]
        lines.append(f"| {k} | {a['patches']:,} | {da:.1f} | {db:.1f} | {db / da:.2f} | "
                     f"{a['seconds']:.1f} | {b['seconds']:.1f} | "
                     f"{b['seconds'] / a['seconds']:.2f} |")  # fmt: skip
    stages = [k for k in rows[0]["timings_s"] if k != "total"]
    lines += [
        "",
        "H, its part per emitter and the sky guide saved in solution.npz: "
        + ("the same bit for bit in every run." if same else "NOT the same in every run."),
        "",
        "Each process's stages (report.json `timings_s`, seconds):",
        "",
        "| run | mode | " + " | ".join(stages) + " | total |",
        "|---|---|" + "---|" * (len(stages) + 1),
    ]
    for row in rows:
        t = row["timings_s"]
        lines.append(f"| {row['repeat']} | {row['mode']} | "
                     + " | ".join(f"{t.get(k, 0.0):.1f}" for k in stages)
                     + f" | {t['total']:.1f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def sweep_benchmark(out: Path) -> dict:
    """Part 4: a 12-case sweep of ``experiments/tradeoff.py`` (the Cornell box: diag/8 and
    /16, 128, 512 and 2048 rays, solvers auto and jacobi, tol 1e-3), serial and on 2 local
    workers (the cluster's start included), one after the other in this run."""
    import importlib.util
    from types import SimpleNamespace

    import distributed  # noqa: F401 - the package, before tradeoff.py puts experiments/ first

    from diffrad._core._cluster import cluster_client

    spec = importlib.util.spec_from_file_location("tradeoff", ROOT / "experiments" / "tradeoff.py")
    tradeoff = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tradeoff)
    here = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    scene = str(ROOT / "scenes" / "cornell_box.xml")
    grid = SimpleNamespace(edge_fractions="8,16", rays="128,512,2048", tols="1e-3",
                           solvers="auto,jacobi", methods="", gathers="",
                           gather_edge_fractions="", gather_rays="")  # fmt: skip
    configs = tradeoff.configs_from(grid)
    tradeoff.reference(scene, 64, out)
    ref = out / "reference_64spp.exr"
    result = {"cases": len(configs), "load_start": load()}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    serial = tradeoff.sweep(scene, ref, out, configs, None)
    result["serial_s"] = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # The serial cases' CPU time (their processes, waited for): on c cores no schedule of
    # the same work can take less than cpu / c, so cpu / (c * serial) bounds the ratio.
    result["serial_cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    result["cores"] = os.cpu_count()
    result["bound"] = result["serial_cpu_s"] / (result["cores"] * result["serial_s"])
    t = time.perf_counter()
    with cluster_client(workers=2) as client:
        spread = tradeoff.sweep(scene, ref, out, configs, client)
    result["two_workers_s"] = time.perf_counter() - t
    result["load_end"] = load()
    result["ratio"] = result["two_workers_s"] / result["serial_s"]
    pairs = list(zip(serial, spread, strict=True))
    result["same_errors"] = [a["rel_mse"] == b["rel_mse"] for a, b in pairs]
    result["case_seconds"] = [(a["seconds"], b["seconds"]) for a, b in pairs]
    print(f"  sweep of {len(configs)}: serial {result['serial_s']:.1f} s, 2 workers "
          f"{result['two_workers_s']:.1f} s ({result['ratio']:.2f}x)", flush=True)  # fmt: skip
    return result


def sweep_markdown(r: dict) -> str:
    same = sum(r["same_errors"])
    return "\n".join(
        [
            "## A 12-case sweep of `experiments/tradeoff.py` on 2 local workers",
            "",
            f"The Cornell box, {r['cases']} configurations (diag/8 and /16; 128, 512 and 2048 "
            "rays; solvers auto and jacobi; tol 1e-3), each a whole `diffrad solve` process "
            "scored against a 64-spp reference, run through `diffrad sweep`'s `run_cases`: "
            f"one after another, then on 2 local workers (the cluster's start included). 1-minute "
            f"load {r['load_start']:.1f} before, {r['load_end']:.1f} after.",
            "",
            "| serial s | serial CPU s | 2 workers s | ratio | bound |",
            "|---|---|---|---|---|",
            f"| {r['serial_s']:.1f} | {r['serial_cpu_s']:.1f} | {r['two_workers_s']:.1f} "
            f"| {r['ratio']:.2f} | {r['bound']:.2f} |",
            "",
            f"The bound is the least ratio any schedule of the serial run's work can reach on "
            f"{r['cores']} cores: its cases' CPU time over {r['cores']} times its wall time (the "
            "serial cases already run Dr.Jit's kernels on every core; only their single-threaded "
            "parts, Python start-up, scene loading and numpy, can overlap). The issue's target: "
            "at most 0.6. Cases whose image error is the same in both runs: "
            f"{same} of {r['cases']} (the float32 solve is not bit-reproducible, the form factors "
            "are).",
            "",
        ]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(LIVING_ROOM))
    ap.add_argument("--patches", type=int, default=100000)
    ap.add_argument("--rays", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "out" / "distributed"))
    ap.add_argument("--docs", action="store_true")
    ap.add_argument("--skip-processes", action="store_true")
    ap.add_argument("--sweep", action="store_true", help="only the 12-case sweep (part 4)")
    ap.add_argument("--direct", action="store_true",
                    help="only the direct light of whole solve processes")  # fmt: skip
    ap.add_argument("--report-only", action="store_true",
                    help="no runs: DIR/distributed.md from DIR/*.json")  # fmt: skip
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        d = json.loads((out / "distributed.json").read_text())
        text = markdown(d["processes"], d["measured"], d["predicted"], args)
        if (out / "sweep.json").exists():
            text += "\n" + sweep_markdown(json.loads((out / "sweep.json").read_text()))
        (out / "distributed.md").write_text(text)
        print(text)
        if args.docs:
            shutil.copy(out / "distributed.md", ROOT / "docs" / "benchmarks" / "distributed.md")
        return
    if args.direct:
        r = direct_benchmark(args.scene, out, args.repeats)
        (out / "direct.json").write_text(json.dumps(r, indent=2))
        (out / "direct.md").write_text(direct_markdown(r))
        print(direct_markdown(r))
        return
    if args.sweep:
        r = sweep_benchmark(out)
        (out / "sweep.json").write_text(json.dumps(r, indent=2))
        (out / "sweep.md").write_text(sweep_markdown(r))
        print(sweep_markdown(r))
        return
    print(f"whole processes (load {load():.1f}):", flush=True)
    procs = [] if args.skip_processes else processes(args.scene, args.patches, args.rays,
                                                     args.repeats)  # fmt: skip
    print("in one process:", flush=True)
    m = measure(args.scene, args.patches, args.rays)
    predictions = [model(m, 10**6, 1024, w) for w in (10, 100)]
    (out / "distributed.json").write_text(json.dumps(
        {"processes": procs, "measured": m, "predicted": predictions}, indent=2))  # fmt: skip
    if procs:
        text = markdown(procs, m, predictions, args)
        (out / "distributed.md").write_text(text)
        print(text)
        if args.docs:
            shutil.copy(out / "distributed.md", ROOT / "docs" / "benchmarks" / "distributed.md")
    else:
        print(json.dumps(predictions, indent=2))


if __name__ == "__main__":
    main()
