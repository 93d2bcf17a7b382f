"""Hierarchical radiosity against flat ray-traced form factors, on the same patches.

  .venv/bin/python -P experiments/hierarchical.py [--scene scenes/cornell_box.xml]
      [--max-edges 0.5,0.25,0.125] [--tols 0.01,0.003,0.001] [--rays 256,1024]
      [--reference-rays 16384] [--out out/hierarchical]

For each mesh: a flat solution from ``--reference-rays`` rays per patch is the reference (its
own noise is 1/4 to 1/8 of 1024 rays'); then flat ``raytrace`` at each of ``--rays`` and
``hierarchical`` at each of ``--tols`` (their other settings at the defaults). Each is timed
in this process from patches to converged B (form factors + solve, Dr.Jit synchronised;
the first configuration also pays kernel compilation), with its stored size (links or
non-zeros), the largest per-shape error of the area-weighted mean B and the relative L2
deviation of B over the non-emitting patches. Prints a markdown table and writes it to
``--out``/hierarchical.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import diffrad  # noqa: E402


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def _timed(patches, **options):
    import drjit as dr

    t = time.perf_counter()
    ff = diffrad.compute_form_factors(patches, show_progress=False, **options)
    sol = diffrad.solve(patches, ff, tol=1e-7, precision="float64")
    dr.sync_thread()
    return ff, sol, time.perf_counter() - t


def _errors(patches, B, ref):
    shape, area = patches.shape, patches.area
    worst = 0.0
    for k in range(len(patches.shape_ids)):
        m = shape == k
        mean = (area[m, None] * B[m]).sum(0)
        truth = (area[m, None] * ref[m]).sum(0)
        ok = truth > 0
        if ok.any():
            worst = max(worst, float(np.abs(mean[ok] / truth[ok] - 1).max()))
    dark = patches.emission.max(axis=1) == 0
    rel = float(np.sqrt(((B - ref)[dark] ** 2).sum() / (ref[dark] ** 2).sum()))
    return worst, rel


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--max-edges", type=_floats, default=[0.5, 0.25, 0.125])
    ap.add_argument("--tols", type=_floats, default=[0.01, 0.003, 0.001])
    ap.add_argument("--rays", type=_floats, default=[256, 1024])
    ap.add_argument("--reference-rays", type=int, default=16384)
    ap.add_argument("--out", default=str(ROOT / "out" / "hierarchical"))
    args = ap.parse_args(argv)
    diffrad.set_variant("llvm_ad_rgb")
    scene = diffrad.load_scene(args.scene)
    rows = []
    for max_edge in args.max_edges:
        patches = diffrad.make_patches(scene, max_edge=max_edge)
        _, ref_sol, ref_t = _timed(patches, rays=args.reference_rays)
        ref = ref_sol.radiosity
        print(f"max-edge {max_edge}: {patches.n} patches, reference {ref_t:.1f} s", flush=True)
        configs = [("raytrace", {"rays": int(r)}) for r in args.rays]
        configs += [("hierarchical", {"method": "hierarchical", "tol": t}) for t in args.tols]
        for name, options in configs:
            ff, sol, seconds = _timed(patches, **options)
            worst, rel = _errors(patches, sol.radiosity, ref)
            setting = ", ".join(f"{k} {v}" for k, v in options.items() if k != "method")
            size = ff.nnz
            rows.append(
                f"| {patches.n} | {name} ({setting}) | {seconds:.2f} | {size:,} | "
                f"{size / patches.n:.0f} | {100 * worst:.2f}% | {rel:.4f} |"
            )
            print(rows[-1], flush=True)
    head = (
        "| patches | form factors | s (F + solve) | links / non-zeros | per patch | "
        "worst shape mean | B rel. L2 |\n|---:|---|---:|---:|---:|---:|---:|"
    )
    text = (
        f"Scene {os.path.relpath(args.scene, ROOT)}; reference: flat, "
        f"{args.reference_rays} rays per patch, same patches.\n\n" + head + "\n" + "\n".join(rows)
    )
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "hierarchical.md"), "w") as fh:
        fh.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
