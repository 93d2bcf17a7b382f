"""Issue 13's first target: the plain radiosity view of the Cornell box (no final gather) at
relative MSE <= 5e-4 against 8192 spp, in less wall time than Mitsuba's path tracer at that
error.

Whole ``diffrad solve`` processes (cold form-factor cache: ``--no-cache``) and whole
``diffrad reference`` processes (Mitsuba's path tracer, seed 7, not the reference's 0),
interleaved: every round runs each configuration once, in the same order; wall and CPU
(user + system) times are medians over the rounds (CPU time depends less on what else
the shared machine runs), errors those of the images written (each run is deterministic).
The path tracer runs at spp values bracketing the diffrad errors; for each diffrad run the
table gives the path tracer's time at the same error from two fits over its runs: error
c / spp (Monte-Carlo variance) and wall time a + b spp (least squares over the medians).

    .venv/bin/python -P experiments/refine_target.py [--rounds 3] [--out out/refine_target]

Writes OUT/refine_target.md (the table, with the load average before and after), the raw
times in OUT/refine_target.json, and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EXE = str(Path(sys.executable).parent / "diffrad")
SCENE = str(ROOT / "scenes" / "cornell_box.xml")
REFERENCE = ROOT / "out" / "tradeoff" / "cornell_box" / "reference_8192spp.exr"
TARGET = 5e-4

PLAIN = ["--final-gather", "0", "--no-cache", "--quiet", "--overwrite"]
RUNS = {
    "defaults (no refinement)": [],
    "--refine 2 --rays 2048 (before)": ["--refine", "2", "--rays", "2048"],
    "--refine 2 --rays 128 --area-lights sampled": [
        "--refine", "2", "--rays", "128", "--area-lights", "sampled",
    ],
    "--refine 2 --rays 64 --area-lights sampled": [
        "--refine", "2", "--rays", "64", "--area-lights", "sampled",
    ],
    "--refine 1 --rays 128 --area-lights sampled": [
        "--refine", "1", "--rays", "128", "--area-lights", "sampled",
    ],
}  # fmt: skip
PT_SPP = (128, 192, 256, 320)


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def timed(argv: list[str]) -> tuple[float, float]:
    """(wall s, CPU s: user + system of the process and its children)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def rel_mse(exr: Path) -> float:
    out = subprocess.run(
        [EXE, "compare", str(exr), str(REFERENCE), "--json"],
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout)["relative_mse"]


def pt_model(pt: list[tuple[int, float, float]]):
    """(c, a, b): the path tracer's error c / spp (fitted in log) and wall time a + b spp
    (least squares over the medians): robust to one noisy median."""
    spp = np.array([r[0] for r in pt], dtype=float)
    err = np.array([r[1] for r in pt])
    t = np.array([r[2] for r in pt])
    c = float(np.exp(np.mean(np.log(err * spp))))
    b, a = np.polyfit(spp, t, 1)
    return c, float(a), float(b)


def pt_time_at(error: float, pt: list[tuple[int, float, float]]) -> str:
    """The path tracer at ``error``: the spp the 1/spp fit needs and the linear time fit."""
    c, a, b = pt_model(pt)
    spp = c / error
    lo = max((r[0] for r in pt if r[1] > error), default=None)
    hi = min((r[0] for r in pt if r[1] <= error), default=None)
    where = f"between {lo} and {hi} spp" if lo and hi else "outside the measured spp"
    return f"{a + b * spp:.2f} at {spp:.0f} spp ({where})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "out" / "refine_target"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    before = load()
    print(f"load average before: {before}", flush=True)
    names = [*RUNS, *(f"pt{s}" for s in PT_SPP)]
    times: dict[str, list[float]] = {k: [] for k in names}
    cpus: dict[str, list[float]] = {k: [] for k in names}
    for r in range(args.rounds):
        # Interleaved: diffrad runs and path-tracer runs alternate within each round.
        jobs = []
        pts = list(PT_SPP)
        for k, (name, flags) in enumerate(RUNS.items()):
            d = out / f"run{k}"
            jobs.append((name, [EXE, "solve", SCENE, "--out", str(d), *flags, *PLAIN]))
            if pts:
                s = pts.pop(0)
                exr = str(out / f"pt_{s}spp.exr")
                argv = [EXE, "reference", SCENE, "--spp", str(s), "--out", exr, "--seed", "7"]
                jobs.append((f"pt{s}", [*argv, "--quiet", "--overwrite"]))
        for name, argv in jobs:
            t, c = timed(argv)
            times[name].append(t)
            cpus[name].append(c)
            print(f"round {r + 1}: {name}: {t:.2f} s, CPU {c:.2f} s (load {load()})", flush=True)
    after = load()
    rows = []
    for k, name in enumerate(RUNS):
        d = out / f"run{k}"
        report = json.loads((d / "report.json").read_text())
        rows.append((name, report["patches"], rel_mse(d / "radiosity.exr"), times[name]))
    pt = [(s, rel_mse(out / f"pt_{s}spp.exr"), statistics.median(times[f"pt{s}"]))
          for s in PT_SPP]  # fmt: skip
    lines = [
        f"Cornell box, plain view (`--final-gather 0`), relative MSE against "
        f"`{REFERENCE.relative_to(ROOT)}`; wall s: median of {args.rounds} interleaved whole "
        f"processes (all runs: min-max), cold form-factor cache. Load average (1, 5, 15 min) "
        f"before: {before}; after: {after}.",
        "",
        "| run | patches | rel MSE | wall s (min-max) | CPU s | <= 5e-4 "
        "| path tracer at that error: wall s (fits) |",
        "|---|---:|---:|---:|---:|:---:|---|",
    ]
    for name, n, e, ts in rows:
        lines.append(
            f"| diffrad {name} | {n} | {e:.3e} | {statistics.median(ts):.2f} "
            f"({min(ts):.2f}-{max(ts):.2f}) | {statistics.median(cpus[name]):.2f} | "
            f"{'yes' if e <= TARGET else 'no'} | {pt_time_at(e, pt)} |"
        )
    for s, e, t in pt:
        ts = times[f"pt{s}"]
        cpu = statistics.median(cpus[f"pt{s}"])
        lines.append(
            f"| path tracer {s} spp | - | {e:.3e} | {t:.2f} ({min(ts):.2f}-{max(ts):.2f}) | "
            f"{cpu:.2f} | {'yes' if e <= TARGET else 'no'} | - |"
        )
    c, a, b = pt_model(pt)
    lines += [
        "",
        f"Path tracer fits: relative MSE = {c:.4g} / spp; wall = {a:.2f} s + {b * 1000:.2f} ms "
        f"x spp (so {TARGET:g} at {c / TARGET:.0f} spp, {a + b * c / TARGET:.2f} s).",
    ]
    text = "\n".join(lines) + "\n"
    raw = {"load_before": before, "load_after": after, "wall_s": times, "cpu_s": cpus}
    (out / "refine_target.json").write_text(json.dumps(raw, indent=1))
    (out / "refine_target.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
