"""Several diffrad settings and the path tracer on one real scene, scored against one
high-spp reference, in one run (issue 12's living-room target).

    python -P experiments/real_scene_8192.py --reference REF.exr [--out DIR]
        [--spp 256 512 1024 2048] [--run NAME='OPTIONS' ...] [--score-only] [--append]

Every run is a whole process (``diffrad solve ... --no-cache`` or ``diffrad reference --spp N``),
timed wall-clock with its peak memory and the 1-minute load average (``/proc/loadavg``) just
before and just after it. The path tracer's runs are interleaved with diffrad's (one path-tracer
run before each diffrad run while both lists last), so a change in the machine's load falls on
both. Results go to DIR/runs.json after every run; ``--score-only`` re-scores the saved images
(against another ``--reference``, say) without running anything. The table gives, for each
diffrad run, the path tracer's spp and wall time at the same relative MSE, by log-log
interpolation between its runs (extrapolated from the two nearest runs outside their range,
marked so). The scene defaults to the shared living room, used by path, never copied.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, under python -P
from _bench import run_peak  # noqa: E402

from diffrad import compare_images  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LIVING_ROOM = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"
DIFFRAD = [sys.executable, "-P", "-c",
           "import sys; from diffrad._cli import main; sys.exit(main())"]  # fmt: skip
RUNS = [
    "defaults=",
    "refine 1=--refine 1",
    "refine 1, all=--refine 1 --refine-where all",
]


def _load() -> float:
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def _interp(x: np.ndarray, y: np.ndarray, at: float) -> tuple[float, bool]:
    """y at x = at by log-log interpolation over points sorted by x (extrapolated linearly
    in log-log from the nearest two where at lies outside; second value: extrapolated)."""
    lx, ly, la = np.log(x), np.log(y), np.log(at)
    order = np.argsort(lx)
    lx, ly = lx[order], ly[order]
    if lx[0] <= la <= lx[-1]:
        return float(np.exp(np.interp(la, lx, ly))), False
    i = 0 if la < lx[0] else len(lx) - 2
    slope = (ly[i + 1] - ly[i]) / (lx[i + 1] - lx[i])
    return float(np.exp(ly[i] + slope * (la - lx[i]))), True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(LIVING_ROOM))
    ap.add_argument("--reference", required=True, help="high-spp reference EXR")
    ap.add_argument("--out", default=str(ROOT / "out" / "living8192" / "runs"))
    ap.add_argument("--spp", type=int, nargs="*", default=[256, 512, 1024, 2048])
    ap.add_argument("--run", action="append", default=None, metavar="NAME=OPTIONS",
                    help="a diffrad solve run: its name and options (repeatable; default: "
                    + "; ".join(RUNS) + ")")  # fmt: skip
    ap.add_argument("--score-only", action="store_true", help="re-score DIR/runs.json's images")
    ap.add_argument("--append", action="store_true",
                    help="add these runs to DIR/runs.json's (a run cut short goes on)")  # fmt: skip
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "runs.json"

    if not args.score_only:
        solves = [r.split("=", 1) for r in (args.run or RUNS)]
        traces = list(args.spp)
        jobs: list[tuple[str, str, list[str]]] = []
        while solves or traces:
            if traces:
                spp = traces.pop(0)
                path = out / f"path_{spp}spp.exr"
                argv = [*DIFFRAD, "reference", args.scene, "--spp", str(spp), "--out", str(path),
                        "--overwrite", "--quiet", "--seed", str(7 + spp)]  # fmt: skip
                jobs.append(("path", f"path tracer, {spp} spp", argv))
            if solves:
                name, options = solves.pop(0)
                d = out / ("diffrad_" + "".join(c if c.isalnum() else "_" for c in name))
                jobs.append(("diffrad", name,
                             [*DIFFRAD, "solve", args.scene, "--out", str(d), "--overwrite",
                              "--quiet", "--no-cache", *shlex.split(options)]))  # fmt: skip
        runs = json.loads(log.read_text()) if args.append and log.is_file() else []
        for kind, name, argv in jobs:
            before = _load()
            seconds, peak = run_peak(argv)
            after = _load()
            i = argv.index("--out") + 1
            image = argv[i] if kind == "path" else str(Path(argv[i]) / "radiosity.exr")
            row = {"kind": kind, "name": name, "argv": argv[4:], "image": image,
                   "wall_s": seconds, "peak_mb": peak,
                   "load_before": before, "load_after": after}  # fmt: skip
            if kind == "path":
                row["spp"] = int(argv[argv.index("--spp") + 1])
            else:
                report = json.loads((Path(argv[i]) / "report.json").read_text())
                row["patches"] = report["patches"]
                row["stages_s"] = report["timings_s"]
            runs.append(row)
            log.write_text(json.dumps(runs, indent=1))
            print(f"{name}: {seconds:.1f} s, load {before:.2f} -> {after:.2f}", flush=True)

    runs = json.loads(log.read_text())
    reference = read_exr(args.reference)
    for row in runs:
        row["rel_mse"] = compare_images(read_exr(row["image"]), reference).relative_mse
    log.write_text(json.dumps(runs, indent=1))
    paths = [r for r in runs if r["kind"] == "path"]
    spp = np.array([r["spp"] for r in paths], float)
    wall = np.array([r["wall_s"] for r in paths])
    err = np.array([r["rel_mse"] for r in paths])
    # Path tracer runs repeated at one spp (--append): one point each, at their mean wall.
    keys = np.unique(spp)
    wall = np.array([wall[spp == k].mean() for k in keys])
    err = np.array([err[spp == k].mean() for k in keys])
    spp = keys

    print(f"\nScene: {args.scene}; reference {args.reference}\n")
    print("| run | relative MSE | wall (s) | load before/after | patches | path tracer "
          "at this error: spp | its wall (s) | diffrad / path tracer time |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for r in runs:
        cells = [r["name"], f"{r['rel_mse']:.3e}", f"{r['wall_s']:.1f}",
                 f"{r['load_before']:.1f} / {r['load_after']:.1f}"]  # fmt: skip
        if r["kind"] == "diffrad" and len(paths) >= 2:
            at_spp, ext = _interp(err, spp, r["rel_mse"])
            at_wall, _ = _interp(err, wall, r["rel_mse"])
            mark = " (extrapolated)" if ext else ""
            cells += [str(r["patches"]), f"{at_spp:.0f}{mark}", f"{at_wall:.1f}{mark}",
                      f"{r['wall_s'] / at_wall:.2f}x"]  # fmt: skip
        else:
            cells += ["-", "-", "-", "-"]
        print("| " + " | ".join(cells) + " |")
    if len(paths) >= 2:
        at_spp, ext = _interp(err, spp, 1e-2)
        at_wall, _ = _interp(err, wall, 1e-2)
        mark = " (extrapolated)" if ext else ""
        print(f"\npath tracer at relative MSE 1e-2: {at_spp:.0f} spp, {at_wall:.1f} s{mark}")
    for r in runs:
        if r["kind"] == "diffrad":
            print(f"{r['name']}: {r['patches']} patches, stages (s): "
                  + ", ".join(f"{k} {v:.1f}" for k, v in r["stages_s"].items()))  # fmt: skip


if __name__ == "__main__":
    main()
