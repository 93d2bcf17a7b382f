"""Convergence of the radiosity solvers (issue 4): residual against work for Jacobi, block
Gauss-Seidel (``diffrad.solve``), Southwell and progressive refinement, with the area-weighted
mean reflectance set to 0.5, 0.9 and 0.99, on the Cornell box and on a closed Cornell box
(the same scene with a front wall). Prints markdown tables; writes
``OUT/convergence.png`` (residual against sweeps and against seconds).

  .venv/bin/python experiments/convergence.py [--max-edge 1.0] [--rays 256] [--out DIR]
      [--skip-first-image] [--skip-memory] [--memory-edges 0.25,0.125,0.0625]

Work units: a Jacobi or Gauss-Seidel iteration is one sweep; n Southwell relaxations are one
sweep; n progressive shots are one sweep (a shot traces ``rays`` rays from one patch, the
work of computing one row of F). Each solver stops on its own quantity at 1e-6: Jacobi and
Gauss-Seidel max|B_new - B| / max E, Southwell max|r| / max E, progressive refinement the
unshot power / emitted power. Every solver here uses the same F (the same ``--rays`` and seed
0): Southwell and progressive refinement solve its reciprocal form F' = A^-1 F^T A.

Reflectance scaling: rho' = rho t / m when the target t is below the current mean m, else
1 - rho' = (1 - rho)(1 - t) / (1 - m) (the absorptance scaled), so that rho' stays in [0, 1)
and keeps its order; the mean is over patches (area-weighted) and channels.

Also measured: progressive refinement's first images (after as many shots as there are
emitting patches, and multiples) against the converged solution, with and without the
ambient term, at the Cornell box's default patch size and 1024 rays; and its peak memory for
up to ~54,000 patches (VmHWM of a child process, reset after setup), beside that of the
stored form factors.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from _bench import peak_rss_mb, reset_peak_rss, rss_mb  # noqa: E402

import diffrad  # noqa: E402
from diffrad._solvers._progressive import progressive  # noqa: E402
from diffrad._solvers._southwell import southwell  # noqa: E402

TOL = 1e-6
FRONT_WALL = (
    '<shape type="rectangle" id="front-wall"><transform name="to_world">'
    '<rotate y="1" angle="180"/><translate z="1"/></transform><ref id="white"/></shape>'
)


# ---------------------------------------------------------------------------------------------
# Helpers


def closed_cornell(out: Path) -> str:
    """The Cornell box with a front wall at z = 1 facing the room: a closed scene."""
    text = (ROOT / "scenes" / "cornell_box.xml").read_text()
    path = out / "closed_cornell_box.xml"
    path.write_text(text.replace("</scene>", FRONT_WALL + "\n</scene>"))
    return str(path)


def mean_reflectance(patches) -> float:
    return float((patches.area[:, None] * patches.reflectance).sum() / (3 * patches.area.sum()))


def scale_reflectance(patches, target: float):
    """Patches with area-weighted mean reflectance ``target`` (module docstring)."""
    rho, m = patches.reflectance, mean_reflectance(patches)
    new = rho * (target / m) if target <= m else 1.0 - (1.0 - rho) * (1.0 - target) / (1.0 - m)
    return dataclasses.replace(patches, reflectance=new)


def first_at(history, xs, tol: float) -> float:
    """x of the first history point at or below tol (nan if none)."""
    for h, x in zip(history, xs, strict=True):
        if h <= tol:
            return x
    return math.nan


# ---------------------------------------------------------------------------------------------
# 1. Solvers against work


def run_solvers(patches, ff, rays: int, batch: int, max_sweeps: int) -> dict:
    n = patches.n
    out = {}
    for method in ("jacobi", "gauss-seidel"):
        s = diffrad.solve(patches, ff, method=method, tol=TOL, max_iter=max_sweeps)
        k = np.arange(1, s.iterations + 1)
        out[method] = dict(
            sweeps=k, history=np.array(s.history), seconds=k * s.seconds / max(s.iterations, 1),
            to_tol=s.iterations if s.converged else math.nan, time=s.seconds, status=s.status,
        )  # fmt: skip
    s = southwell(patches, ff, tol=TOL, max_iter=max_sweeps)
    out["southwell"] = dict(
        sweeps=np.array(s.history_sweeps), history=np.array(s.history),
        seconds=np.array(s.history_seconds), to_tol=s.sweeps if s.converged else math.nan,
        time=s.seconds, status=s.status,
    )  # fmt: skip
    for name, ov in (("progressive", False), ("progressive+overshoot", "gather")):
        s = progressive(
            patches, tol=TOL, rays=rays, seed=0, batch=batch, overshoot=ov,
            max_shots=max_sweeps * n,
        )  # fmt: skip
        sweeps = np.array(s.history_shots) / n
        out[name] = dict(
            sweeps=sweeps, history=np.array(s.history), seconds=np.array(s.history_seconds),
            residual=np.array(s.history_residual),
            to_tol=s.shots / n if s.converged else math.nan, time=s.seconds, status=s.status,
            shots=s.shots,
            residual_to_tol=first_at(s.history_residual, sweeps, TOL),
        )  # fmt: skip
    return out


def plot(results: dict, ff_seconds: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(results)
    targets = list(results[scenes[0]])
    fig, axes = plt.subplots(
        2 * len(scenes), len(targets), figsize=(4.2 * len(targets), 3.2 * 2 * len(scenes))
    )
    axes = np.atleast_2d(axes)
    styles = {
        "jacobi": "C0-",
        "gauss-seidel": "C1-",
        "southwell": "C2-",
        "progressive": "C3-",
        "progressive+overshoot": "C4--",
    }
    for si, scene in enumerate(scenes):
        for ti, t in enumerate(targets):
            runs = results[scene][t]
            for row, xkey in ((2 * si, "sweeps"), (2 * si + 1, "seconds")):
                ax = axes[row, ti]
                ff_s = 0.0 if xkey == "sweeps" else ff_seconds[scene]
                for name, r in runs.items():
                    x = r[xkey] + (0.0 if name.startswith("progressive") else ff_s)
                    ax.semilogy(x, np.maximum(r["history"], 1e-12), styles[name], label=name)
                    if "residual" in r:  # progressive's max|dB| / max E: Southwell's quantity
                        ax.semilogy(
                            x, np.maximum(r["residual"], 1e-12), styles[name][:2] + ":", lw=0.8
                        )
                ax.axhline(TOL, color="k", lw=0.5, ls=":")
                ax.set_title(f"{scene}, mean rho {t}", fontsize=9)
                ax.set_xlabel(
                    "sweeps (n relaxations / n shots)"
                    if xkey == "sweeps"
                    else "seconds (stored-F solvers: after building F)"
                )
                ax.set_ylabel("stopping quantity")
                ax.grid(True, which="both", lw=0.2)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(
        "Jacobi/GS: max|B_new-B|/max E; Southwell: max|r|/max E; progressive: unshot power "
        "fraction (dotted: its max|dB|/max E)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def convergence_section(args, out: Path) -> None:
    scenes = {
        "cornell": str(ROOT / "scenes" / "cornell_box.xml"),
        "closed": closed_cornell(out),
    }
    targets = [float(t) for t in args.targets.split(",")]
    results: dict = {}
    ff_seconds: dict = {}
    for name, path in scenes.items():
        base = diffrad.make_patches(diffrad.load_scene(path), max_edge=args.max_edge)
        t0 = time.perf_counter()
        ff = diffrad.compute_form_factors(base, rays=args.rays, seed=0, show_progress=False)
        ff_seconds[name] = time.perf_counter() - t0
        print(
            f"\n{name}: {base.n} patches, nnz {ff.nnz}, max row sum {ff.row_sums().max():.4f}, "
            f"mean F row sum {ff.row_sums().mean():.4f}, mean rho {mean_reflectance(base):.3f}, "
            f"F built in {ff_seconds[name]:.2f} s ({args.rays} rays; Jacobi, GS and Southwell "
            "need it first)",
            flush=True,
        )
        results[name] = {}
        for t in targets:
            patches = scale_reflectance(base, t)
            assert patches.reflectance.max() < 1 and patches.reflectance.min() >= 0
            results[name][t] = run_solvers(patches, ff, args.rays, args.batch, args.max_sweeps)
            print(f"  rho {t}: done", flush=True)
    plot(results, ff_seconds, out / "convergence.png")

    print("\n### Sweeps to 1e-6 (each solver's own stopping quantity; seconds in brackets)\n")
    names = list(next(iter(next(iter(results.values())).values())))
    print("| scene | mean rho | " + " | ".join(names) + " | GS / Jacobi |")
    print("|---" * (len(names) + 3) + "|")
    for scene, by_t in results.items():
        for t, runs in by_t.items():
            cells = [f"{runs[m]['to_tol']:.1f} ({runs[m]['time']:.2f} s)" for m in names]
            ratio = runs["gauss-seidel"]["to_tol"] / runs["jacobi"]["to_tol"]
            print(f"| {scene} | {t} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    print("\n### Progressive refinement: overshooting's gain (shots to unshot power < 1e-6)\n")
    print("| scene | mean rho | shots | shots, overshoot | ratio | sweeps to max|dB|/max E<=1e-6 |")
    print("|---|---|---|---|---|---|")
    for scene, by_t in results.items():
        for t, runs in by_t.items():
            a, b = runs["progressive"], runs["progressive+overshoot"]
            print(
                f"| {scene} | {t} | {a['shots']} ({a['status']}) | {b['shots']} ({b['status']}) "
                f"| {b['shots'] / a['shots']:.2f} | {a['residual_to_tol']:.1f} / "
                f"{b['residual_to_tol']:.1f} |"
            )


# ---------------------------------------------------------------------------------------------
# 2. Progressive refinement's first images


def first_image_section(args) -> None:
    scene = diffrad.load_scene(str(ROOT / "scenes" / "cornell_box.xml"))
    patches = diffrad.make_patches(scene)
    m = int(np.count_nonzero(patches.emission.max(axis=1) > 0))
    rays = 1024
    ff = diffrad.compute_form_factors(patches, rays=rays, seed=0, show_progress=False)
    conv = southwell(patches, ff, tol=1e-8)  # the same system F' as progressive (same rays)
    assert conv.converged
    spp = args.image_spp

    def image(B):
        return diffrad.render(patches, B, scene.mi_scene, spp=spp, seed=0, show_progress=False)

    ref = image(conv.radiosity)
    runs = {}
    for amb in ("cohen", "open"):
        frames = []
        t = time.perf_counter()
        progressive(
            patches, tol=1e-12, rays=rays, seed=0, batch=m, frames=m, max_shots=8 * m,
            ambient=amb, callback=frames.append,
        )  # fmt: skip
        runs[amb] = (frames, time.perf_counter() - t)
    print(
        f"\n### First images: Cornell box, {patches.n} patches, m = {m} emitting, {rays} rays, "
        f"rendered at {spp} spp (same seed for test and reference)\n"
    )
    print(
        "reference: Southwell on the stored F of the same rays (the same system F'), tol 1e-8; "
        f"8 m shots take {runs['cohen'][1]:.2f} s"
    )
    print(
        "\n| shots | unshot power | escape e | rel. MSE, Cohen ambient | rel. MSE, open ambient "
        "| rel. MSE, no ambient |"
    )
    print("|---|---|---|---|---|---|")
    for fc, fo in zip(runs["cohen"][0], runs["open"][0], strict=True):
        if fc.shots not in (m, 2 * m, 4 * m, 8 * m):
            continue
        a = diffrad.compare_images(image(fc.with_ambient), ref).relative_mse
        b = diffrad.compare_images(image(fo.with_ambient), ref).relative_mse
        c = diffrad.compare_images(image(fc.radiosity), ref).relative_mse
        print(f"| {fc.shots} | {fc.unshot:.3f} | {fo.escape:.3f} | {a:.4f} | {b:.4f} | {c:.4f} |")
    print("\ntarget: rel. MSE < 0.05 after m shots with the ambient term")


# ---------------------------------------------------------------------------------------------
# 3. Memory: a child process per size


def memory_child(max_edge: float, shots: int, with_ff: bool) -> None:
    diffrad.set_variant("llvm_ad_rgb")
    scene = diffrad.load_scene(str(ROOT / "scenes" / "cornell_box.xml"))
    patches = diffrad.make_patches(scene, max_edge=max_edge)
    result = {"n": patches.n, "max_edge": max_edge}
    reset_peak_rss()
    base = rss_mb()
    t = time.perf_counter()
    s = progressive(patches, tol=1e-12, max_shots=shots, batch=16, rays=1024)
    result.update(
        base_mb=base, progressive_peak_mb=peak_rss_mb(), shots=s.shots,
        ms_per_shot=1e3 * (time.perf_counter() - t) / s.shots,
    )  # fmt: skip
    if with_ff:
        reset_peak_rss()
        base = rss_mb()
        ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
        result.update(ff_base_mb=base, ff_peak_mb=peak_rss_mb(), nnz=ff.nnz)
    print(json.dumps(result))


def memory_section(args) -> None:
    edges = [float(e) for e in args.memory_edges.split(",")]
    rows = []
    for e in edges:
        cmd = [sys.executable, __file__, "--memory-child", str(e), "--memory-shots"]
        cmd += [str(args.memory_shots)]
        if e >= args.ff_min_edge:
            cmd.append("--memory-ff")
        proc = subprocess.run(cmd, check=True, capture_output=True, text=True)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(
        f"\n### Progressive refinement's memory ({args.memory_shots} shots, batch 16, 1024 rays)\n"
    )
    print(
        "| n | RSS after setup MB | peak during progressive MB | increase MB | increase B/patch "
        "| ms/shot | stored F: nnz | stored F: peak increase MB |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        inc = r["progressive_peak_mb"] - r["base_mb"]
        ff = f"{r['nnz']} | {r['ff_peak_mb'] - r['ff_base_mb']:.0f}" if "nnz" in r else "- | -"
        print(
            f"| {r['n']} | {r['base_mb']:.0f} | {r['progressive_peak_mb']:.0f} | {inc:.1f} "
            f"| {inc * 2**20 / r['n']:.0f} | {r['ms_per_shot']:.2f} | {ff} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-edge", type=float, default=1.0)
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--targets", default="0.5,0.9,0.99")
    ap.add_argument("--max-sweeps", type=int, default=4000)
    ap.add_argument("--image-spp", type=int, default=16)
    ap.add_argument("--out", default=str(ROOT / "out" / "convergence"))
    ap.add_argument("--skip-convergence", action="store_true")
    ap.add_argument("--skip-first-image", action="store_true")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--memory-edges", default="0.25,0.125,0.0625")
    ap.add_argument("--memory-shots", type=int, default=512)
    ap.add_argument("--ff-min-edge", type=float, default=0.125)
    ap.add_argument("--memory-child", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--memory-ff", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child is not None:
        memory_child(args.memory_child, args.memory_shots, args.memory_ff)
        return
    out = Path(args.out)
    os.makedirs(out, exist_ok=True)
    diffrad.set_variant("llvm_ad_rgb")
    if not args.skip_convergence:
        convergence_section(args, out)
        print(f"\nfigure: {out / 'convergence.png'}")
    if not args.skip_first_image:
        first_image_section(args)
    if not args.skip_memory:
        memory_section(args)


if __name__ == "__main__":
    main()
