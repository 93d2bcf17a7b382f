"""Benchmark of the forward pipeline on the Cornell box (issue 2). Prints a markdown table.

  .venv/bin/python experiments/bench_forward.py [--scene S] [--ref-spp 8192] [--out DIR]

Measured in one run, each figure beside its baseline:
  * form-factor throughput (rays/s, whole stage: ray generation, tracing, CSR build) beside
    Mitsuba's raw ``ray_intersect`` and ``ray_intersect_preliminary`` on the same rays;
  * solve time per iteration (Jacobi, block Gauss-Seidel) and peak resident memory per stage;
  * relative MSE (eps 1e-2) at default settings against a high-spp path-traced reference;
  * wall time of the whole ``diffrad solve`` process beside the wall time of whole
    ``diffrad reference`` processes (Mitsuba's path tracer) at increasing spp, to find the
    path tracer's time to the same error.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from _bench import peak_rss_mb, reset_peak_rss  # noqa: E402

import diffrad  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402
from diffrad._formfactors._tracing import Tracer  # noqa: E402


def timed(fn, *args, repeat=1, **kwargs):
    import drjit as dr

    best, out = float("inf"), None
    for _ in range(repeat):
        dr.sync_thread()
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        dr.sync_thread()
        best = min(best, time.perf_counter() - t)
    return out, best


def process_seconds(argv: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--ref-spp", type=int, default=8192)
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_forward"))
    ap.add_argument("--pt-spp", default="16,32,64,128,256,512,1024")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    import drjit as dr
    import mitsuba as mi

    diffrad.set_variant("llvm_ad_rgb")
    exe = str(Path(sys.executable).with_name("diffrad"))
    rows: list[tuple[str, str, str]] = []

    scene = diffrad.load_scene(args.scene)
    patches = diffrad.make_patches(scene)
    rays = diffrad.DEFAULT_RAYS
    n_rays = patches.n * rays

    # Form factors: the whole stage, best of 3 (first call also compiles the kernel).
    reset_peak_rss()
    rss0 = peak_rss_mb()
    ff, t_ff = timed(
        diffrad.compute_form_factors, patches, rays=rays, show_progress=False, repeat=3
    )
    rss_ff = peak_rss_mb() - rss0
    # Raw Mitsuba tracing of the same rays (materialised first; only the trace is timed).
    tracer = Tracer(patches)
    ray = tracer.rays(0, patches.n, rays, 0)
    dr.eval(ray)

    def raw(method):
        hit = getattr(tracer.scene, method)(ray)
        dr.eval(hit.t, hit.prim_index)
        return hit

    _, t_full = timed(raw, "ray_intersect", repeat=3)
    _, t_prelim = timed(raw, "ray_intersect_preliminary", repeat=3)
    rows += [
        ("patches / rays per patch", f"{patches.n} / {rays}", ""),
        ("form factors, whole stage", f"{n_rays / t_ff / 1e6:.2f} Mrays/s", f"{t_ff:.3f} s"),
        ("raw ray_intersect, same rays", f"{n_rays / t_full / 1e6:.2f} Mrays/s", f"{t_full:.3f} s"),
        (
            "raw ray_intersect_preliminary",
            f"{n_rays / t_prelim / 1e6:.2f} Mrays/s",
            f"{t_prelim:.3f} s",
        ),  # fmt: skip
        ("throughput ratio vs ray_intersect", f"{t_full / t_ff:.2f}", "target >= 0.7"),
        ("throughput ratio vs preliminary", f"{t_prelim / t_ff:.2f}", ""),
        ("form-factor nonzeros", f"{ff.nnz}", f"{ff.nnz / patches.n:.0f} per row"),
        ("peak RSS growth, form factors", f"{rss_ff:.0f} MB", ""),
    ]

    # Solvers: time per iteration.
    for method in ("jacobi", "gauss-seidel", "direct"):
        if method == "direct" and patches.n > 6000:
            continue
        reset_peak_rss()
        rss0 = peak_rss_mb()
        sol, t = timed(diffrad.solve, patches, ff, method=method, repeat=2)
        per = t / max(sol.iterations, 1)
        rows.append(
            (
                f"solve {method}",
                f"{sol.iterations} it, {per * 1e3:.2f} ms/it",
                f"{t:.3f} s, residual {sol.residual:.1e}, +{peak_rss_mb() - rss0:.0f} MB",
            )
        )

    # Accuracy at defaults against a high-spp reference (cached).
    ref_path = Path(args.out) / f"reference_{args.ref_spp}spp.exr"
    if not ref_path.exists():
        process_seconds([exe, "reference", args.scene, "--spp", str(args.ref_spp),
                         "--out", str(ref_path), "--overwrite", "--quiet"])  # fmt: skip
    reference = read_exr(str(ref_path))

    # The whole diffrad solve process (imports, JIT compilation, all stages, files), best of 2,
    # without the form-factor cache: the second run must not reuse the first one's work.
    solve_dir = Path(args.out) / "solve"
    t_solve = min(
        process_seconds(
            [exe, "solve", args.scene, "--out", str(solve_dir), "--overwrite", "--quiet"]
        )  # fmt: skip
        for _ in range(2)
    )
    image = read_exr(str(solve_dir / "radiosity.exr"))
    err = diffrad.compare_images(image, reference).relative_mse
    rows += [
        (f"relative MSE vs {args.ref_spp}-spp reference", f"{err:.2e}", "target <= 2.5e-3"),
        ("diffrad solve, whole process", f"{t_solve:.2f} s", ""),
    ]

    # Mitsuba's path tracer as whole processes at increasing spp: time to the same error.
    match = None
    for spp in (int(s) for s in args.pt_spp.split(",")):
        out = Path(args.out) / f"pt_{spp}spp.exr"
        t = process_seconds([exe, "reference", args.scene, "--spp", str(spp), "--out", str(out),
                             "--overwrite", "--quiet", "--seed", "7"])  # fmt: skip
        e = diffrad.compare_images(read_exr(str(out)), reference).relative_mse
        rows.append((f"path tracer {spp} spp, whole process", f"{t:.2f} s", f"relMSE {e:.2e}"))
        if e <= err and match is None:
            match = (spp, t)
            break
    if match:
        rows.append(("path tracer time to same error / diffrad", f"{match[1] / t_solve:.2f}x",
                     f"at {match[0]} spp; target >= 1"))  # fmt: skip
    else:
        rows.append(("path tracer time to same error", "not reached", f"up to {args.pt_spp}"))

    print(f"\n| measure ({mi.variant()}, {os.cpu_count()} cores) | value | note |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} |")
    np.save(Path(args.out) / "radiosity_rel_mse.npy", np.array([err]))


if __name__ == "__main__":
    main()
