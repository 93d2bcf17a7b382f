"""Every form-factor method at 3-4 settings: wall time, peak memory and error (issue 3).

  .venv/bin/python experiments/form_factor_methods.py [--out DIR] [--methods m1,m2]

Cases:
  * C-11: parallel opposed 1 x 1 plates at distance 1 (Howell), error of F_12 against the
    closed form; C-14: perpendicular 1 x 1 plates with a common edge. Plates are cut into
    patches of max edge 0.25, and F_12 is the shape-level form factor.
  * Cornell box at the default patches: relative RMS error of the patch-level F against
    ``raytrace`` at 16384 rays per patch (whose own noise is 1/4 of the variance of
    ``raytrace`` at 4096 rays: it is the floor of the error axis).
Each configuration runs in its own process, so time and peak memory are its own. Writes
DIR/form_factor_methods.csv, DIR/form_factor_methods.md and DIR/form_factor_methods.png
(error against time, log-log, one line per method and case).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "tests"))

import howell  # noqa: E402
from _bench import run_peak  # noqa: E402

SETTINGS = {
    "raytrace": [{"rays": 64}, {"rays": 256}, {"rays": 1024}, {"rays": 4096}],
    "hemisphere": [{"resolution": 8}, {"resolution": 16}, {"resolution": 32}, {"resolution": 64}],
    "hemicube": [{"resolution": 32}, {"resolution": 64}, {"resolution": 128}, {"resolution": 256}],
    "single-plane": [{"resolution": 64}, {"resolution": 128}, {"resolution": 256}],
    "analytic": [{"shadow_rays": 4}, {"shadow_rays": 16}, {"shadow_rays": 64}],
    "disk": [{"samples": 4}, {"samples": 16}, {"samples": 64}],
}
# On the Cornell box (3360 patches, ~5e6 candidate pairs) the pairwise methods cost
# samples^2 or shadow_rays rays per pair: fewer settings there.
CORNELL_SETTINGS = {
    "analytic": [{"shadow_rays": 4}, {"shadow_rays": 16}],
    "disk": [{"samples": 1}, {"samples": 4}],
}
CASES = {
    "C-11": (howell.parallel_rectangles_xml(1, 1, 1), howell.parallel_rectangles(1, 1, 1), 0.25),
    "C-14": (
        howell.perpendicular_rectangles_xml(1, 1, 1),
        howell.perpendicular_rectangles(1, 1, 1),
        0.25,
    ),
    "cornell": (None, None, None),
}
REFERENCE_RAYS = 16384


def child(args) -> None:
    """Compute one configuration and save its CSR (run in a process of its own)."""
    import diffrad

    diffrad.set_variant("llvm_ad_rgb")
    scene = diffrad.load_scene(args.scene)
    patches = diffrad.make_patches(scene, max_edge=args.max_edge)
    import time

    import drjit as dr

    t = time.perf_counter()
    ff = diffrad.compute_form_factors(
        patches, method=args.method, show_progress=False, **json.loads(args.options)
    )
    dr.sync_thread()
    seconds = time.perf_counter() - t
    np.savez(args.save, indptr=ff.indptr, indices=ff.indices, values=ff.values,
             grouped=ff.grouped(patches), seconds=seconds, n=ff.n)  # fmt: skip


def load(path):
    import scipy.sparse as sp

    d = np.load(path)
    n = int(d["n"])
    return sp.csr_matrix((d["values"], d["indices"], d["indptr"]), shape=(n, n)), d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "form_factor_methods"))
    ap.add_argument("--methods", default=None)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--max-edge", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--method", help=argparse.SUPPRESS)
    ap.add_argument("--options", help=argparse.SUPPRESS)
    ap.add_argument("--save", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    import diffrad

    available = list(diffrad.FORM_FACTOR_METHODS)
    methods = args.methods.split(",") if args.methods else [m for m in SETTINGS if m in available]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def run(scene, max_edge, method, options):
            save = tmp / "ff.npz"
            argv = [sys.executable, __file__, "--child", "--scene", str(scene), "--method", method,
                    "--options", json.dumps(options), "--save", str(save)]  # fmt: skip
            if max_edge:
                argv += ["--max-edge", str(max_edge)]
            wall, peak = run_peak(argv)
            matrix, data = load(save)
            return wall, peak, matrix, data

        cornell = ROOT / "scenes" / "cornell_box.xml"
        print(f"Cornell reference: raytrace at {REFERENCE_RAYS} rays per patch", flush=True)
        _, _, ref, _ = run(cornell, None, "raytrace", {"rays": REFERENCE_RAYS})
        ref_norm = math.sqrt(ref.multiply(ref).sum())
        for case, (xml, exact, max_edge) in CASES.items():
            scene = cornell
            if xml is not None:
                scene = tmp / f"{case}.xml"
                scene.write_text(howell.scene_xml(xml))
            for method in methods:
                settings = SETTINGS[method]
                if case == "cornell":
                    settings = CORNELL_SETTINGS.get(method, settings)
                for options in settings:
                    try:
                        wall, peak, matrix, data = run(scene, max_edge, method, options)
                    except RuntimeError as exc:
                        print(f"  {case} {method} {options}: failed ({exc})", flush=True)
                        continue
                    if exact is not None:
                        err = abs(float(data["grouped"][0, 1]) - exact) / exact
                    else:
                        diff = matrix - ref
                        err = math.sqrt(diff.multiply(diff).sum()) / ref_norm
                    n = int(data["n"])
                    row = {"case": case, "method": method, "setting": json.dumps(options),
                           "patches": n, "stage_s": float(data["seconds"]), "process_s": wall,
                           "peak_mb": peak, "rel_error": err,
                           "form_factors_per_s": n * n / float(data["seconds"])}  # fmt: skip
                    rows.append(row)
                    print(f"  {case:7s} {method:12s} {json.dumps(options):22s} "
                          f"{row['stage_s']:8.3f} s {peak:6.0f} MB  rel. error {err:.2e}",
                          flush=True)  # fmt: skip

    with open(out / "form_factor_methods.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    def raytrace_time_at(case, err):
        """Seconds raytrace needs for ``err`` on ``case``, log-log interpolated (or None)."""
        pts = sorted((r["rel_error"], r["stage_s"]) for r in rows
                     if r["case"] == case and r["method"] == "raytrace")  # fmt: skip
        if len(pts) < 2 or not (pts[0][0] <= err <= pts[-1][0]):
            return None
        e, t = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
        return float(np.exp(np.interp(np.log(err), e, t)))

    lines = [
        "| case | method | setting | patches | stage s | peak MB | rel. error | "
        "form factors/s | raytrace s at equal error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rt = raytrace_time_at(r["case"], r["rel_error"])
        lines.append(f"| {r['case']} | {r['method']} | {r['setting']} | {r['patches']} | "
                     f"{r['stage_s']:.3f} | {r['peak_mb']:.0f} | {r['rel_error']:.2e} | "
                     f"{r['form_factors_per_s']:.3g} | "
                     f"{'-' if rt is None else f'{rt:.3f}'} |")  # fmt: skip
    table = "\n".join(lines)
    (out / "form_factor_methods.md").write_text(table + "\n")
    print("\n" + table)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CASES), figsize=(5 * len(CASES), 4), dpi=100)
    for ax, case in zip(axes, CASES, strict=True):
        for method in methods:
            sel = [r for r in rows if r["case"] == case and r["method"] == method]
            if sel:
                ax.loglog([r["stage_s"] for r in sel], [r["rel_error"] for r in sel], "o-",
                          label=method)  # fmt: skip
        ax.set_title(case + (" (vs raytrace 16384)" if case == "cornell" else " (vs Howell)"))
        ax.set_xlabel("form-factor stage (s)")
        ax.set_ylabel("relative error")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "form_factor_methods.png")
    print(f"\nwrote {out}/form_factor_methods.{{csv,md,png}}")


if __name__ == "__main__":
    main()
