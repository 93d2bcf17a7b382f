"""The run-size estimate of ``diffrad solve`` (issue 31) against measured whole processes.

For each scene, patch size and ray count: the patch count and peak memory that
``diffrad._patches._estimate`` predicts before subdividing, beside the patch count and peak
resident memory that the ``diffrad solve --no-render`` process reached (its report). Prints a
markdown table; the model is meant to bound the peak from above where it was fitted.

    python experiments/memory_estimate.py [--cases cornell_box.xml:0.1:32 ...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CASES = [
    "cornell_box.xml:0.1:32",
    "cornell_box.xml:0.1:256",
    "cornell_box.xml:0.05:32",
    "cornell_box.xml:0.05:256",
    "cornell_box.xml:0.025:32",
    "cornell_box.xml:0.025:256",
    "occlusion.xml:0.1:64",
    "colour_bleeding.xml:0.1:64",
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=CASES, metavar="SCENE:EDGE:RAYS")
    args = parser.parse_args()
    print("| scene | max edge | rays | patches (est.) | patches | peak MB (est.) | peak MB "
          "| est./peak |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        scene, edge, rays = case.split(":")
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            argv = [sys.executable, "-m", "diffrad", "solve",
                    str(ROOT / "scenes" / scene), "--out", str(out), "--max-edge", edge,
                    "--rays", rays, "--no-render", "--no-cache", "--quiet"]  # fmt: skip
            subprocess.run(argv, check=True, capture_output=True)
            report = json.loads((out / "report.json").read_text())
        m = report["memory"]
        est, peak = m["peak_bytes_estimated"] / 2**20, m["peak_bytes"] / 2**20
        print(f"| {scene} | {edge} | {rays} | {m['patches_estimated']:,} | {report['patches']:,} "
              f"| {est:.0f} | {peak:.0f} | {est / peak:.2f} |")  # fmt: skip
        sys.stdout.flush()


if __name__ == "__main__":
    main()
