"""A real scene at the defaults against Mitsuba's path tracer (issue 12).

    python experiments/real_scene.py [SCENE] [--reference REF.exr] [--spp 16 64 256]
                                     [--out DIR] [--options ...]

Runs ``diffrad solve SCENE`` at the defaults as a whole process with a cold form-factor cache,
and ``diffrad reference`` at several sample counts as whole processes, in the same run; each
image's relative MSE is taken against a high-spp reference (``--reference``, made with
``diffrad reference --spp 8192`` if absent). Prints a markdown table and writes the images
and an error-against-time plot into ``--out``. The scene defaults to the shared living room
(``../shared/real-scenes/living-room/scene.xml``), used by path, never copied.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from _bench import run_peak

from diffrad import compare_images
from diffrad._core._imageio import read_exr

ROOT = Path(__file__).resolve().parents[1]
LIVING_ROOM = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"
DIFFRAD = [sys.executable, "-c", "import sys; from diffrad._cli import main; sys.exit(main())"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(LIVING_ROOM))
    ap.add_argument("--reference", help="high-spp reference EXR (made at 8192 spp if absent)")
    ap.add_argument("--spp", type=int, nargs="+", default=[4, 16, 64, 256])
    ap.add_argument("--out", default=str(ROOT / "out" / "real_scene"))
    ap.add_argument("--options", nargs=argparse.REMAINDER, default=[],
                    help="extra diffrad solve options (default: none, the defaults)")  # fmt: skip
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ref_path = Path(args.reference or out / "reference_8192spp.exr")
    if not ref_path.is_file():
        subprocess.run([*DIFFRAD, "reference", args.scene, "--spp", "8192", "--out",
                        str(ref_path), "--quiet"], check=True)  # fmt: skip
    reference = read_exr(str(ref_path))

    rows = []
    with tempfile.TemporaryDirectory() as cache:  # a cold form-factor cache
        solve_dir = out / "diffrad"
        argv = [*DIFFRAD, "solve", args.scene, "--out", str(solve_dir), "--overwrite",
                "--quiet", "--cache", cache, *args.options]  # fmt: skip
        seconds, peak = run_peak(argv)
        img = read_exr(str(solve_dir / "radiosity.exr"))
        report = json.loads((solve_dir / "report.json").read_text())
        err = compare_images(img, reference).relative_mse
        rows.append(("diffrad solve (defaults)", seconds, peak, err, report))
    for spp in args.spp:
        path = out / f"path_{spp}spp.exr"
        argv = [*DIFFRAD, "reference", args.scene, "--spp", str(spp), "--out", str(path),
                "--overwrite", "--quiet", "--seed", str(7 + spp)]  # fmt: skip
        seconds, peak = run_peak(argv)
        err = compare_images(read_exr(str(path)), reference).relative_mse
        rows.append((f"path tracer, {spp} spp", seconds, peak, err, None))

    print(f"Scene: {args.scene}; reference {ref_path.name}\n")
    print("| run | wall time (s) | peak memory (MB) | relative MSE |")
    print("|---|---|---|---|")
    for name, seconds, peak, err, _ in rows:
        print(f"| {name} | {seconds:.1f} | {peak:.0f} | {err:.3e} |")
    report = rows[0][4]
    print(f"\ndiffrad: {report['patches']} patches, stages (s): " + ", ".join(
        f"{k} {v:.1f}" for k, v in report["timings_s"].items()))  # fmt: skip
    pt = [(s, e) for name, s, _, e, _ in rows[1:]]
    # The path tracer's time at diffrad's error, by log-log interpolation between runs.
    t, e = np.log([p[0] for p in pt]), np.log([p[1] for p in pt])
    target = np.log(rows[0][3])
    if e.min() <= target <= e.max():
        order = np.argsort(e)
        at = float(np.exp(np.interp(target, e[order], t[order])))
        print(f"path tracer at diffrad's error: {at:.1f} s ({at / rows[0][1]:.2f}x diffrad)")
    else:
        print("diffrad's error lies outside the path tracer's range: widen --spp")
    _plot(out / "error_vs_time.png", rows)


def _plot(path: Path, rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    pt = [(s, e) for name, s, _, e, _ in rows[1:]]
    ax.loglog(*zip(*pt, strict=True), "o-", label="Mitsuba path tracer")
    ax.loglog([rows[0][1]], [rows[0][3]], "s", label="diffrad solve (defaults)")
    ax.set_xlabel("whole-process wall time (s)")
    ax.set_ylabel("relative MSE vs reference")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    print(f"plot: {os.path.relpath(path)}")


if __name__ == "__main__":
    main()
