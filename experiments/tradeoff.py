"""Speed against accuracy on one scene (issue 6): sweeps and scaling, with the path tracer's
own error-against-time curve measured in the same run.

  .venv/bin/python experiments/tradeoff.py SCENE [--ref-spp 8192] [--out DIR] [--scaling]

Every configuration runs as its own ``diffrad solve`` process (no form-factor cache), so its
wall time is what a user waits and its peak memory is that process's maximum resident set.
Writes DIR/tradeoff.csv, DIR/tradeoff.png (relative MSE against time, log-log, radiosity
configurations beside Mitsuba's path tracer), and with --scaling DIR/scaling.csv and
DIR/scaling.png (time and peak memory against patch count, with fitted exponents).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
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


def sweep(scene: str, ref: np.ndarray, out: Path, configs) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for edge_fraction, rays, tol, solver, method in configs:
            h = scene_extent(scene) / edge_fraction
            argv = [EXE, "solve", scene, "--out", tmp, "--overwrite", "--quiet", "--no-cache",
                    "--max-edge", f"{h:.6g}", "--tol", str(tol), "--solver", solver]  # fmt: skip
            if method == "raytrace":
                argv += ["--rays", str(rays)]
            else:  # rays stands for the method's resolution setting here
                argv += ["--form-factors", method, "--resolution", str(rays)]
            seconds, peak = run(argv)
            report = json.loads((Path(tmp) / "report.json").read_text())
            err = compare_images(read_exr(str(Path(tmp) / "radiosity.exr")), ref).relative_mse
            row = {
                "kind": "radiosity",
                "edge_fraction": edge_fraction,
                "max_edge": h,
                "patches": report["patches"],
                "rays": rays,
                "tol": tol,
                "solver": solver,
                "method": method,
                "iterations": report["solver"]["iterations"],
                "seconds": seconds,
                "peak_mb": peak,
                "rel_mse": err,
                **{f"t_{k}": v for k, v in report["timings_s"].items()},
            }
            rows.append(row)
            print(f"  {method} h=diag/{edge_fraction:<3g} n={row['patches']:<6d} rays={rays:<5d} "
                  f"tol={tol:g} {solver}: {seconds:6.2f} s {peak:6.0f} MB relMSE {err:.2e}",
                  flush=True)  # fmt: skip
    return rows


def path_tracer_curve(scene: str, ref: np.ndarray, out: Path, spps) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spp in spps:
            exr = Path(tmp) / "pt.exr"
            seconds, peak = run([EXE, "reference", scene, "--spp", str(spp), "--out", str(exr),
                                 "--quiet", "--overwrite", "--seed", "7"])  # fmt: skip
            err = compare_images(read_exr(str(exr)), ref).relative_mse
            rows.append({"kind": "path tracer", "spp": spp, "seconds": seconds,
                         "peak_mb": peak, "rel_mse": err})  # fmt: skip
            print(f"  path tracer {spp:5d} spp: {seconds:6.2f} s relMSE {err:.2e}", flush=True)
    return rows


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
        if not any(o["seconds"] <= r["seconds"] and o["rel_mse"] < r["rel_mse"] for o in rows)
    ]


def plot_tradeoff(path: Path, rad: list[dict], pt: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=110)
    for frac in sorted({r["edge_fraction"] for r in rad}):
        sel = [r for r in rad if r["edge_fraction"] == frac and r["method"] == "raytrace"]
        ax.scatter([r["seconds"] for r in sel], [r["rel_mse"] for r in sel],
                   label=f"radiosity, max edge = diag/{frac:g}")  # fmt: skip
    for method in sorted({r["method"] for r in rad} - {"raytrace"}):
        sel = [r for r in rad if r["method"] == method]
        ax.scatter([r["seconds"] for r in sel], [r["rel_mse"] for r in sel], marker="x",
                   label=f"{method}, diag/16")  # fmt: skip
    front = sorted(pareto(rad), key=lambda r: r["seconds"])
    ax.plot([r["seconds"] for r in front], [r["rel_mse"] for r in front], "k--", lw=0.8,
            label="radiosity Pareto front")  # fmt: skip
    ax.plot([r["seconds"] for r in pt], [r["rel_mse"] for r in pt], "o-", color="tab:red",
            label="Mitsuba path tracer (spp doubling)")  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time of the whole process (s)")
    ax.set_ylabel("relative MSE vs reference (eps 1e-2)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--ref-spp", type=int, default=8192)
    ap.add_argument("--out", default=None)
    ap.add_argument("--edge-fractions", default="8,16,32")
    ap.add_argument("--rays", default="128,512,2048")
    ap.add_argument("--tols", default="1e-3,1e-6")
    ap.add_argument(
        "--methods",
        default="hemicube:32/64,hemisphere:16/32",
        help="other form-factor methods as METHOD:RES/RES,...",
    )
    ap.add_argument("--pt-spp", default="8,16,32,64,128,256,512")
    ap.add_argument("--scaling", action="store_true", help="also time n = 1e3 .. 5e4 patches")
    ap.add_argument("--scaling-fractions", default="8,16,32,64,128")
    ap.add_argument("--scaling-rays", type=int, default=256)
    args = ap.parse_args()
    name = Path(args.scene).stem
    out = Path(args.out or ROOT / "out" / "tradeoff" / name)
    out.mkdir(parents=True, exist_ok=True)

    print(f"reference: {args.ref_spp} spp (cached in {out})", flush=True)
    ref = reference(args.scene, args.ref_spp, out)
    configs = list(
        itertools.product(
            [float(x) for x in args.edge_fractions.split(",")],
            [int(x) for x in args.rays.split(",")],
            [float(x) for x in args.tols.split(",")],
            ["jacobi"],
            ["raytrace"],
        )
    )
    # Other form-factor methods at their resolutions, at the default patch size and tol.
    for spec in filter(None, args.methods.split(",")):
        method, _, res = spec.partition(":")
        configs += [(16.0, int(r), 1e-6, "jacobi", method) for r in res.split("/")]
    print("radiosity configurations:", flush=True)
    rad = sweep(args.scene, ref, out, configs)
    print("path tracer:", flush=True)
    pt = path_tracer_curve(args.scene, ref, out, [int(x) for x in args.pt_spp.split(",")])
    write_csv(out / "tradeoff.csv", rad + pt)
    plot_tradeoff(out / "tradeoff.png", rad, pt, f"{name}: error against time")

    print(f"\n| configuration ({name}) | patches | s | MB | relMSE | path tracer s at that error |")
    print("|---|---|---|---|---|---|")
    for r in sorted(pareto(rad), key=lambda r: r["seconds"]):
        match = next((p for p in pt if p["rel_mse"] <= r["rel_mse"]), None)
        pt_s = f"{match['seconds']:.2f} ({match['spp']} spp)" if match else "not reached"
        setting = "rays" if r["method"] == "raytrace" else f"{r['method']} resolution"
        print(f"| diag/{r['edge_fraction']:g}, {r['rays']} {setting}, tol {r['tol']:g} | "
              f"{r['patches']} | {r['seconds']:.2f} | {r['peak_mb']:.0f} | {r['rel_mse']:.2e} | "
              f"{pt_s} |")  # fmt: skip
    print(f"\nwrote {out / 'tradeoff.csv'} and {out / 'tradeoff.png'}")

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
