"""Speed against accuracy on one scene (issues 6 and 14): sweeps and scaling, with the path
tracer's own error-against-time curve measured in the same run.

  .venv/bin/python experiments/tradeoff.py SCENE [--ref-spp 8192] [--out DIR] [--scaling]
                                                [--duel 3] [--docs] [--workers N]

Every configuration runs as its own ``diffrad solve`` process (no form-factor cache), so its
wall time is what a user waits and its peak memory is that process's maximum resident set;
its error is that of the image ``solve`` wrote (with ``--final-gather N --spp S`` the
gathered image), scored as ``diffrad compare`` scores it. The sweep covers patch size, rays,
tolerance and solver (auto, jacobi) for the plain patch view, the other form-factor methods,
and final-gather configurations (gather rays x spp on coarser meshes with fewer form-factor
rays: a gather hides a coarse solution); ``--workers N`` (or ``--scheduler ADDRESS``) runs
these processes as independent tasks on a Dask cluster (``diffrad sweep``'s ``run_cases``),
N at a time on a local one. The path tracer's time at each configuration's
error is interpolated on its curve (log-log, between the spp that bracket it).

Writes DIR/tradeoff.csv (a ``pareto`` column marks the radiosity configurations no other
beats in both time and error), DIR/tradeoff.md (the table), DIR/tradeoff.png (relative MSE
against time, log-log, beside Mitsuba's path tracer). --duel K then times the --quality
presets and the path tracer at the spp that reaches each preset's error, interleaved
(preset, path tracer, preset, ...) K times so that load on the shared cores hits both alike,
and reports the medians (DIR/duel.csv, appended to DIR/tradeoff.md). --docs copies the
table and plot to docs/benchmarks/tradeoff_NAME.{md,png}. With --scaling also DIR/scaling.csv
and DIR/scaling.png (time and peak memory against patch count, with fitted exponents).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from _bench import run_peak  # noqa: E402

from diffrad._core._compare import compare_images  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402

EXE = str(Path(sys.executable).with_name("diffrad"))


def load() -> float:
    """One-minute load average of the (shared) machine."""
    return os.getloadavg()[0]


def run(argv: list[str]) -> tuple[float, float]:
    """(wall seconds, peak RSS in MB) of one command run as its own process."""
    return run_peak(argv)


def scene_extent(scene: str) -> float:
    import diffrad

    diffrad.set_variant("llvm_ad_rgb")
    return diffrad.load_scene(scene).extent


def reference(scene: str, spp: int, out: Path) -> np.ndarray:
    path = out / f"reference_{spp}spp.exr"
    if not path.exists():
        run([EXE, "reference", scene, "--spp", str(spp), "--out", str(path), "--quiet",
             "--overwrite"])  # fmt: skip
    return read_exr(str(path))


def label(c: dict) -> str:
    """A configuration in words (the table's first column)."""
    if "quality" in c:
        return f"--quality {c['quality']}"
    setting = "rays" if c["method"] == "raytrace" else f"{c['method']} resolution"
    text = f"diag/{c['edge_fraction']:g}, {c['rays']} {setting}, {c['solver']}, tol {c['tol']:g}"
    if c["gather"]:
        text += f", gather {c['gather']} x {c['gather_spp']} spp"
    return text


def solve_argv(scene: str, extent: float, c: dict, tmp: str) -> list[str]:
    argv = [EXE, "solve", scene, "--out", tmp, "--overwrite", "--quiet", "--no-cache"]
    if "quality" in c:  # a preset as a user runs it: nothing else given
        return argv + ["--quality", c["quality"]]
    argv += ["--max-edge", f"{extent / c['edge_fraction']:.6g}", "--tol", str(c["tol"]),
             "--solver", c["solver"], "--final-gather", str(c["gather"])]  # fmt: skip
    if c["gather"]:
        argv += ["--spp", str(c["gather_spp"])]
    if c["method"] == "raytrace":
        argv += ["--rays", str(c["rays"])]
    else:  # rays stands for the method's resolution setting here
        argv += ["--form-factors", c["method"], "--resolution", str(c["rays"])]
    return argv


def solve_once(scene: str, extent: float, ref: np.ndarray, c: dict, tmp: str) -> dict:
    """One configuration as its own process: time, peak memory, error of the image it wrote."""
    before = load()
    seconds, peak = run(solve_argv(scene, extent, c, tmp))
    err = compare_images(read_exr(str(Path(tmp) / "radiosity.exr")), ref).relative_mse
    res = {"seconds": seconds, "peak_mb": peak, "rel_mse": err, "load": load()}
    return solve_row(c, tmp, res, before)


def sweep(scene: str, ref_path: Path, out: Path, configs, client=None) -> list[dict]:
    """Every configuration as its own ``diffrad solve`` process, through ``diffrad sweep``'s
    ``run_cases``: one after another without a ``client``, else as independent tasks on its
    Dask cluster (``--workers``/``--scheduler``), each in its own folder."""
    from diffrad._cli._sweep import Case, run_cases

    extent = scene_extent(scene)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = []
        for k, c in enumerate(configs):
            folder = os.path.join(tmp, f"case{k:03d}")
            argv = solve_argv(scene, extent, c, folder)[1:]  # without the program
            cases.append(Case(f"case{k:03d}", tuple(argv), folder, {}, str(ref_path)))
        before = load()
        results = run_cases(cases, client, show_progress=False)
        for c, case, res in zip(configs, cases, results, strict=True):
            if res["exit_code"] != 0:
                raise RuntimeError(f"{' '.join(case.argv)} failed: {res.get('error')}")
            row = solve_row(c, case.folder, res, before)
            rows.append(row)
            print(f"  {row['config']:58s} n={row['patches']:<6d} {row['seconds']:6.2f} s "
                  f"{row['peak_mb']:6.0f} MB relMSE {row['rel_mse']:.2e} "
                  f"(load {row['load_after']:.1f})", flush=True)  # fmt: skip
    return rows


def solve_row(c: dict, folder: str, res: dict, before: float) -> dict:
    """A sweep case's row in the table's terms (``run_case``'s result and its report)."""
    report = json.loads((Path(folder) / "report.json").read_text())
    rendered = report.get("render", {})
    return {
        "kind": "radiosity",
        **c,
        "config": label(c),
        "patches": report["patches"],
        "rays_used": report["form_factors"].get("rays"),
        "solver_used": report["solver"]["method"],
        "final_gather_used": rendered.get("final_gather"),
        "spp_used": rendered.get("spp"),
        "iterations": report["solver"]["iterations"],
        "seconds": res["seconds"],
        "peak_mb": res["peak_mb"],
        "rel_mse": res["rel_mse"],
        "load_before": before,
        "load_after": res["load"],
        **{f"t_{k}": v for k, v in report["timings_s"].items()},
    }


def path_tracer_once(scene: str, ref: np.ndarray, spp: int, tmp: str) -> dict:
    exr = Path(tmp) / "pt.exr"
    before = load()
    seconds, peak = run([EXE, "reference", scene, "--spp", str(spp), "--out", str(exr),
                         "--quiet", "--overwrite", "--seed", "7"])  # fmt: skip
    err = compare_images(read_exr(str(exr)), ref).relative_mse
    return {"kind": "path tracer", "config": f"path tracer {spp} spp", "spp": spp,
            "seconds": seconds, "peak_mb": peak, "rel_mse": err, "load_before": before,
            "load_after": load()}  # fmt: skip


def path_tracer_curve(scene: str, ref: np.ndarray, out: Path, spps) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spp in spps:
            rows.append(path_tracer_once(scene, ref, spp, tmp))
            print(f"  path tracer {spp:5d} spp: {rows[-1]['seconds']:6.2f} s relMSE "
                  f"{rows[-1]['rel_mse']:.2e} (load {rows[-1]['load_before']:.1f})",
                  flush=True)  # fmt: skip
    return rows


def _interpolate(pt: list[dict], err: float, key: str) -> tuple[float | None, str]:
    """The path tracer's ``key`` (seconds or spp) at relative MSE ``err``, interpolated
    log-log between the two spp of its curve that bracket ``err``, with "" ; beyond its
    most accurate point extrapolated, with "extrapolated"; (None, why) above its least."""
    curve = sorted(pt, key=lambda p: p["spp"])
    if err < min(p["rel_mse"] for p in curve):
        # Beyond the curve: error ~ 1/spp (the path tracer is unbiased) and time linear in
        # spp through its last two points; an estimate, marked as such.
        a, b = curve[-2], curve[-1]
        spp = b["spp"] * b["rel_mse"] / err
        if key == "spp":
            return spp, "extrapolated"
        slope = (b["seconds"] - a["seconds"]) / (b["spp"] - a["spp"])
        return b["seconds"] + slope * (spp - b["spp"]), "extrapolated"
    if err >= curve[0]["rel_mse"]:
        return None, f"< {curve[0][key]:.3g}"
    for a, b in itertools.pairwise(curve):
        lo, hi = sorted((a["rel_mse"], b["rel_mse"]))
        if lo <= err <= hi and a["rel_mse"] != b["rel_mse"]:
            w = math.log(err / a["rel_mse"]) / math.log(b["rel_mse"] / a["rel_mse"])
            return math.exp((1 - w) * math.log(a[key]) + w * math.log(b[key])), ""
    return None, "not bracketed"


def pt_time_at(pt: list[dict], err: float) -> tuple[float | None, str]:
    return _interpolate(pt, err, "seconds")


def pt_spp_at(pt: list[dict], err: float) -> int | None:
    spp, why = _interpolate(pt, err, "spp")
    return None if spp is None or why else math.ceil(spp)


def write_csv(path: Path, rows: list[dict]) -> None:
    keys = sorted({k for r in rows for k in r})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def pareto(rows: list[dict]) -> list[dict]:
    """Configurations no other configuration beats in both time and error."""
    return [
        r
        for r in rows
        if not any(
            o is not r
            and o["seconds"] <= r["seconds"]
            and o["rel_mse"] <= r["rel_mse"]
            and (o["seconds"] < r["seconds"] or o["rel_mse"] < r["rel_mse"])
            for o in rows
        )
    ]


def mark_pareto(rad: list[dict], pt: list[dict]) -> None:
    """The ``pareto`` flag and the path tracer's time at each configuration's error."""
    front = {id(r) for r in pareto(rad)}
    for r in rad:
        r["pareto"] = id(r) in front
        seconds, why = pt_time_at(pt, r["rel_mse"])
        r["pt_seconds_equal_error"] = seconds
        r["pt_equal_error_note"] = why
        r["speedup_vs_pt"] = None if seconds is None else seconds / r["seconds"]


def plot_tradeoff(path: Path, rad: list[dict], pt: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.2, 5.0), dpi=110)
    fractions = sorted({r["edge_fraction"] for r in rad})
    colour = {f: plt.cm.viridis(i / max(len(fractions) - 1, 1)) for i, f in enumerate(fractions)}
    kinds = [  # (label, marker, selection)
        ("patches, auto", "o", lambda r: r["method"] == "raytrace" and not r["gather"]
         and r["solver"] == "auto"),
        ("patches, jacobi", "D", lambda r: r["method"] == "raytrace" and not r["gather"]
         and r["solver"] == "jacobi"),
        ("final gather", "^", lambda r: r["gather"]),
        ("other form factors", "x", lambda r: r["method"] != "raytrace"),
    ]  # fmt: skip
    for kind, marker, pick in kinds:
        for f in fractions:
            sel = [r for r in rad if pick(r) and r["edge_fraction"] == f]
            if sel:
                ax.scatter([r["seconds"] for r in sel], [r["rel_mse"] for r in sel], s=18,
                           marker=marker, color=colour[f], alpha=0.8,
                           label=f"{kind}, diag/{f:g}")  # fmt: skip
    front = sorted(pareto(rad), key=lambda r: r["seconds"])
    ax.plot([r["seconds"] for r in front], [r["rel_mse"] for r in front], "k--", lw=0.8,
            label="radiosity Pareto front")  # fmt: skip
    ax.plot([r["seconds"] for r in pt], [r["rel_mse"] for r in pt], "o-", color="tab:red",
            label="Mitsuba path tracer (spp doubling)")  # fmt: skip
    ax.axhline(1e-3, color="grey", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    ax.xaxis.set_major_locator(LogLocator(subs=(1, 2, 5)))
    ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("wall time of the whole process (s)")
    ax.set_ylabel("relative MSE vs reference (eps 1e-2)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def table(rad: list[dict], pt: list[dict], name: str, ref_spp: int) -> str:
    loads = [r["load_before"] for r in rad + pt]
    lines = [
        f"## {name}: every configuration (one run each; reference {ref_spp} spp)\n",
        "Whole `diffrad solve` processes with no form-factor cache, on 2 CPU cores shared with "
        f"other work (1-minute load {min(loads):.1f}-{max(loads):.1f} over the run). Path "
        "tracer time at equal error: interpolated log-log on its curve below, measured in the "
        "same run; ~: extrapolated beyond its last spp as error ~ 1/spp, time linear in spp. "
        "Sorted by time.\n",
        "| configuration | patches | s | peak MB | relative MSE | Pareto | path tracer s at "
        "that error | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rad, key=lambda r: r["seconds"]):
        t, note = r["pt_seconds_equal_error"], r["pt_equal_error_note"]
        approx = "~" if note else ""  # extrapolated beyond the curve
        pt_s = f"{approx}{t:.2f}" if t is not None else note
        ratio = f"{approx}{r['speedup_vs_pt']:.2f}x" if t is not None else ""
        lines.append(
            f"| {r['config']} | {r['patches']} | {r['seconds']:.2f} | {r['peak_mb']:.0f} | "
            f"{r['rel_mse']:.2e} | {'yes' if r['pareto'] else 'no'} | {pt_s} | {ratio} |"
        )
    lines += ["", "| path tracer | s | peak MB | relative MSE |", "|---|---|---|---|"]
    for p in pt:
        lines.append(f"| {p['spp']} spp | {p['seconds']:.2f} | {p['peak_mb']:.0f} | "
                     f"{p['rel_mse']:.2e} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def duel(scene: str, ref: np.ndarray, pt: list[dict], presets: list[str], repeats: int):
    """Each preset and the path tracer at the spp that reaches that preset's error (from the
    curve), as whole processes interleaved ``repeats`` times."""
    from diffrad._pipeline._presets import quality

    extent = scene_extent(scene)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        # One preset run first to know its error, hence the path tracer's spp.
        spp = {}
        for q in presets:
            probe = solve_once(scene, extent, ref, {"quality": q}, tmp)
            spp[q] = pt_spp_at(pt, probe["rel_mse"])
            print(f"  probe {q}: relMSE {probe['rel_mse']:.2e} -> path tracer {spp[q]} spp",
                  flush=True)  # fmt: skip
        for k in range(repeats):
            for q in presets:
                r = solve_once(scene, extent, ref, {"quality": q}, tmp)
                rows.append({**r, "repeat": k, "preset": q, "describe": quality(q).describe()})
                print(f"  [{k}] {q}: {r['seconds']:.2f} s relMSE {r['rel_mse']:.2e} "
                      f"(load {r['load_before']:.1f})", flush=True)  # fmt: skip
                if spp[q] is not None:
                    p = path_tracer_once(scene, ref, spp[q], tmp)
                    rows.append({**p, "repeat": k, "preset": q})
                    print(f"  [{k}] path tracer {spp[q]} spp: {p['seconds']:.2f} s relMSE "
                          f"{p['rel_mse']:.2e} (load {p['load_before']:.1f})",
                          flush=True)  # fmt: skip
    return rows


def duel_table(rows: list[dict]) -> str:
    """The duel's markdown: medians over the rounds, and each preset's spread."""
    from diffrad._pipeline._presets import quality

    presets = list(dict.fromkeys(r["preset"] for r in rows))
    repeats = len({r["repeat"] for r in rows})
    loads = [r["load_before"] for r in rows]
    lines = [
        f"## Presets against the path tracer at equal error ({repeats} interleaved rounds, "
        "medians)\n",
        "Each round runs each preset, then the path tracer at the spp its curve needs for "
        "that preset's error (rounded up), as whole processes one after the other, so that "
        "load on the 2 shared cores hits both alike (1-minute load "
        f"{min(loads):.1f}-{max(loads):.1f}). Preset: `diffrad solve SCENE` with "
        "`--quality` only (no form-factor cache).\n",
        "| preset | configuration | s (min-max) | peak MB | relative MSE | path tracer spp | "
        "path tracer s (min-max) | path tracer relative MSE | ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def spread(sel):
        t = [r["seconds"] for r in sel]
        return statistics.median(t), f"{statistics.median(t):.2f} ({min(t):.2f}-{max(t):.2f})"

    for q in presets:
        mine = [r for r in rows if r["preset"] == q and r["kind"] == "radiosity"]
        theirs = [r for r in rows if r["preset"] == q and r["kind"] == "path tracer"]
        t, t_text = spread(mine)
        e = statistics.median(r["rel_mse"] for r in mine)
        mb = statistics.median(r["peak_mb"] for r in mine)
        if theirs:
            pt_t, pt_text = spread(theirs)
            pt_e = statistics.median(r["rel_mse"] for r in theirs)
            cells = f"{theirs[0]['spp']} | {pt_text} | {pt_e:.2e} | {pt_t / t:.2f}x"
        else:
            cells = "beyond its curve: not run | | |"
        describe = mine[0].get("describe") or quality(q).describe()
        lines.append(f"| {q} | {describe} | {t_text} | {mb:.0f} | {e:.2e} | {cells} |")
    return "\n".join(lines) + "\n"


def scaling(scene: str, out: Path, fractions, rays: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for frac in fractions:
            h = scene_extent(scene) / frac
            seconds, peak = run([EXE, "solve", scene, "--out", tmp, "--overwrite", "--quiet",
                                 "--no-cache", "--no-render", "--max-edge", f"{h:.6g}",
                                 "--rays", str(rays)])  # fmt: skip
            report = json.loads((Path(tmp) / "report.json").read_text())
            timings = {f"t_{k}": v for k, v in report["timings_s"].items()}
            rows.append({"patches": report["patches"], "rays": rays, "seconds": seconds,
                         "peak_mb": peak, **timings})  # fmt: skip
            print(f"  n={report['patches']:6d}: {seconds:6.2f} s, {peak:6.0f} MB", flush=True)
    return rows


def fit_offset_power(n, y) -> tuple[float, float, float]:
    """Least-squares fit y = a + c n^p: a is the fixed cost (interpreter, Mitsuba, Dr.Jit,
    kernels), p the growth exponent of what scales with the scene."""
    from scipy.optimize import curve_fit

    n = np.asarray(n, dtype=float)
    scale = n.max()
    (a, c, p), _ = curve_fit(
        lambda x, a, c, p: a + c * (x / scale) ** p,
        n,
        y,
        p0=(min(y), max(y) - min(y), 1.0),
        bounds=([0, 0, 0], [np.inf, np.inf, 3]),
    )
    return a, c, p


def fit_exponent(x, y) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def read_csv(path: Path) -> list[dict]:
    def value(text: str):
        for cast in (int, float):
            try:
                return cast(text)
            except ValueError:
                pass
        return {"True": True, "False": False, "": None}.get(text, text)

    with open(path, newline="") as f:
        return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(f)]


def configs_from(args) -> list[dict]:
    def floats(text):
        return [float(x) for x in text.split(",") if x]

    def ints(text):
        return [int(x) for x in text.split(",") if x]

    base = {"method": "raytrace", "gather": 0, "gather_spp": None}
    configs = [
        {**base, "edge_fraction": f, "rays": r, "tol": t, "solver": s}
        for f, r, t, s in itertools.product(floats(args.edge_fractions), ints(args.rays),
                                            floats(args.tols), args.solvers.split(","))
    ]  # fmt: skip
    # Other form-factor methods at their resolutions, at the default patch size and tol.
    for spec in filter(None, args.methods.split(",")):
        method, _, res = spec.partition(":")
        configs += [{**base, "edge_fraction": 16.0, "rays": int(r), "tol": 1e-6, "solver": "auto",
                     "method": method} for r in res.split("/")]  # fmt: skip
    # Final gathers (N rays x spp) over coarser meshes and fewer form-factor rays.
    gathers = [tuple(int(x) for x in g.split("x")) for g in args.gathers.split(",") if g]
    for f, r, (n, spp) in itertools.product(floats(args.gather_edge_fractions),
                                            ints(args.gather_rays), gathers):  # fmt: skip
        configs.append({**base, "edge_fraction": f, "rays": r, "tol": 1e-6, "solver": "auto",
                        "gather": n, "gather_spp": spp})  # fmt: skip
    return configs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--ref-spp", type=int, default=8192)
    ap.add_argument("--out", default=None)
    ap.add_argument("--edge-fractions", default="8,16,32", help="plain patch view: diag/F")
    ap.add_argument("--rays", default="128,512,2048", help="plain patch view: rays per patch")
    ap.add_argument("--tols", default="1e-3,1e-6")
    ap.add_argument("--solvers", default="auto,jacobi")
    ap.add_argument(
        "--methods",
        default="hemicube:32/64,hemisphere:16/32",
        help="other form-factor methods as METHOD:RES/RES,...",
    )
    ap.add_argument("--gathers", default="4x4,4x8,4x16,8x4,8x8,8x16,16x4,16x8,16x16,32x4,32x8",
                    help="final gathers as RAYSxSPP,...")  # fmt: skip
    ap.add_argument("--gather-edge-fractions", default="4,8,16")
    ap.add_argument("--gather-rays", default="64,256,1024")
    ap.add_argument("--pt-spp", default="8,16,32,64,128,256,512")
    ap.add_argument("--duel", type=int, default=0, metavar="K",
                    help="then presets against the path tracer, K interleaved rounds")  # fmt: skip
    ap.add_argument("--duel-presets", default="draft,medium,high")
    ap.add_argument("--duel-only", action="store_true",
                    help="no sweep: the path tracer's curve from DIR/tradeoff.csv")  # fmt: skip
    ap.add_argument("--report-only", action="store_true",
                    help="no runs: table, plot from DIR/tradeoff.csv, duel.csv")  # fmt: skip
    ap.add_argument("--docs", action="store_true", help="copy the table and plot to docs/")
    ap.add_argument("--scaling", action="store_true", help="also time n = 1e3 .. 5e4 patches")
    ap.add_argument("--scaling-fractions", default="8,16,32,64,128")
    ap.add_argument("--scaling-rays", type=int, default=256)
    ap.add_argument("--workers", type=int, default=None,
                    help="run the sweep's cases on a local Dask cluster of N workers")  # fmt: skip
    ap.add_argument("--scheduler", default=None, help="or on the Dask cluster at ADDRESS")
    args = ap.parse_args()
    name = Path(args.scene).stem
    out = Path(args.out or ROOT / "out" / "tradeoff" / name)
    out.mkdir(parents=True, exist_ok=True)

    print(f"reference: {args.ref_spp} spp (cached in {out}); load {load():.2f}", flush=True)
    ref = reference(args.scene, args.ref_spp, out)
    ref_path = out / f"reference_{args.ref_spp}spp.exr"
    md = out / "tradeoff.md"
    if args.duel_only or args.report_only:  # the sweep of an earlier run, as it was measured
        rows = read_csv(out / "tradeoff.csv")
        rad = [r for r in rows if r["kind"] == "radiosity"]
        pt = [r for r in rows if r["kind"] == "path tracer"]
        mark_pareto(rad, pt)
        plot_tradeoff(out / "tradeoff.png", rad, pt, f"{name}: error against time")
        text = table(rad, pt, name, args.ref_spp)
    else:
        configs = configs_from(args)
        print(f"{len(configs)} radiosity configurations:", flush=True)
        from diffrad._core._cluster import cluster_client

        with cluster_client(args.workers, args.scheduler) as client:
            rad = sweep(args.scene, ref_path, out, configs, client)
        print("path tracer:", flush=True)
        pt = path_tracer_curve(args.scene, ref, out, [int(x) for x in args.pt_spp.split(",")])
        mark_pareto(rad, pt)
        write_csv(out / "tradeoff.csv", rad + pt)
        plot_tradeoff(out / "tradeoff.png", rad, pt, f"{name}: error against time")
        text = table(rad, pt, name, args.ref_spp)
        print()
        front = [ln for ln in text.splitlines() if ln.startswith("| configuration")
                 or "| yes |" in ln]  # fmt: skip
        print("\n".join(front))
    if args.duel:
        print("duel:", flush=True)
        rows = duel(args.scene, ref, pt, args.duel_presets.split(","), args.duel)
        write_csv(out / "duel.csv", rows)
    if args.duel or (args.report_only and (out / "duel.csv").exists()):
        duel_text = duel_table(read_csv(out / "duel.csv"))
        print(duel_text)
        text = duel_text + "\n" + text
    header = (
        f"# {name}: radiosity configurations and presets against Mitsuba's path tracer\n\n"
        f"Made by `experiments/tradeoff.py` (reference: {args.ref_spp} spp, `diffrad "
        f"reference`); plot: `tradeoff_{name}.png`.\n\n"
    )
    md.write_text(header + text)
    print(f"\nwrote {out / 'tradeoff.csv'}, {md} and {out / 'tradeoff.png'}")
    if args.docs:
        docs = ROOT / "docs" / "benchmarks"
        shutil.copy(md, docs / f"tradeoff_{name}.md")
        if (out / "tradeoff.png").exists():
            shutil.copy(out / "tradeoff.png", docs / f"tradeoff_{name}.png")
        print(f"copied to {docs}/tradeoff_{name}.{{md,png}}")

    if args.scaling:
        print("scaling:", flush=True)
        rows = scaling(args.scene, out, [float(x) for x in args.scaling_fractions.split(",")],
                       args.scaling_rays)  # fmt: skip
        write_csv(out / "scaling.csv", rows)
        n = np.array([r["patches"] for r in rows], dtype=float)
        t = np.array([r["seconds"] for r in rows])
        ff = np.array([r["t_form_factors"] for r in rows])
        solve = np.array([r["t_solve"] for r in rows])
        mem = np.array([r["peak_mb"] for r in rows])
        base, _, p_mem = fit_offset_power(n, mem)
        print("\n| fit over n | exponent |\n|---|---|")
        print(f"| whole process time | {fit_exponent(n, t):.2f} |")
        print(f"| form-factor time | {fit_exponent(n, ff):.2f} |")
        print(f"| solve time | {fit_exponent(n, solve):.2f} |")
        print(f"| peak memory = {base:.0f} MB + c n^p | p = {p_mem:.2f} |")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(9, 3.6), dpi=110)
        ax[0].loglog(n, t, "o-", label=f"whole process (n^{fit_exponent(n, t):.2f})")
        ax[0].loglog(n, ff, "s-", label=f"form factors (n^{fit_exponent(n, ff):.2f})")
        ax[0].loglog(n, solve, "^-", label=f"solve (n^{fit_exponent(n, solve):.2f})")
        ax[0].set_xlabel("patches")
        ax[0].set_ylabel("seconds")
        ax[0].legend(fontsize=7)
        ax[1].loglog(n, mem, "o-", label=f"peak RSS = {base:.0f} MB + c n^{p_mem:.2f}")
        ax[1].set_xlabel("patches")
        ax[1].set_ylabel("MB")
        ax[1].legend(fontsize=7)
        fig.suptitle(f"{name}: scaling at {args.scaling_rays} rays per patch")
        fig.tight_layout()
        fig.savefig(out / "scaling.png")
        plt.close(fig)
        print(f"wrote {out / 'scaling.csv'} and {out / 'scaling.png'}")


if __name__ == "__main__":
    main()
