"""The error estimate of ``diffrad solve`` (issue 27) against the path tracer, per scene.

For every scene: ``diffrad solve`` at the defaults as a whole process (cold form-factor
cache), its ``estimated_error`` beside the relative MSE measured against a path-traced
reference of the same file (``--ref-spp``, cached under ``--refs``), the estimate's terms, and
the plain patch view of the same solution (``diffrad render --final-gather 0``) measured the
same way. Prints a markdown table (and writes it to ``--table`` if given).

    python experiments/error_estimate.py [SCENE.xml ...] [--ref-spp 4096] [--refs DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from diffrad._core._compare import compare_images  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402

CLI = [sys.executable, "-m", "diffrad._cli._main"]
REAL = ROOT.parent / "shared" / "real-scenes"
SCENES = sorted(str(p) for p in (ROOT / "scenes").glob("*.xml")) + [
    str(REAL / "staircase" / "scene.xml"),
    str(REAL / "living-room" / "scene.xml"),
]


def name_of(scene: str) -> str:
    path = Path(scene)
    return path.parent.name if path.name == "scene.xml" else path.stem


def reference(scene: str, spp: int, refs: Path) -> Path:
    out = refs / f"{name_of(scene)}_{spp}spp.exr"
    if not out.exists():
        refs.mkdir(parents=True, exist_ok=True)
        subprocess.run([*CLI, "reference", scene, "--spp", str(spp), "--out", str(out),
                        "--quiet"], check=True)  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=SCENES)
    parser.add_argument("--ref-spp", type=int, default=4096)
    parser.add_argument("--refs", type=Path, default=ROOT / "out" / "references")
    parser.add_argument("--table", type=Path)
    args = parser.parse_args()
    rows = [
        "| scene | measured | estimated | est./meas. | eye | solution | discretisation "
        "| plain view | solve s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(rows), flush=True)
    for scene in args.scenes:
        ref = read_exr(str(reference(scene, args.ref_spp, args.refs)))
        with tempfile.TemporaryDirectory() as tmp:
            out, cache = Path(tmp) / "run", Path(tmp) / "cache"
            t = time.perf_counter()
            subprocess.run([*CLI, "solve", scene, "--out", str(out), "--cache", str(cache),
                            "--quiet"], check=True, capture_output=True)  # fmt: skip
            seconds = time.perf_counter() - t
            report = json.loads((out / "report.json").read_text())
            measured = compare_images(read_exr(str(out / "radiosity.exr")), ref).relative_mse
            plain = Path(tmp) / "plain.exr"
            subprocess.run([*CLI, "render", str(out), "--out", str(plain), "--final-gather", "0",
                            "--no-error-estimate", "--quiet"], check=True,
                           capture_output=True)  # fmt: skip
            plain_mse = compare_images(read_exr(str(plain)), ref).relative_mse
        est = report["estimated_error"]
        terms = est["terms"]
        row = (
            f"| {name_of(scene)} | {measured:.2e} | {est['image_rel_mse']:.2e} "
            f"| {est['image_rel_mse'] / measured:.2f} | {terms.get('eye', 0):.1e} "
            f"| {terms.get('solution', 0):.1e} | {terms.get('discretisation', 0):.1e} "
            f"| {plain_mse:.2e} | {seconds:.1f} |"
        )
        rows.append(row)
        print(row, flush=True)
    if args.table:
        args.table.write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
