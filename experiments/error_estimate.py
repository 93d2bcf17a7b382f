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

import numpy as np  # noqa: E402

from diffrad._core._compare import REL_EPSILON, compare_images  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402

CLI = [sys.executable, "-m", "diffrad"]
REAL = ROOT.parent / "shared" / "real-scenes"
SCENES = sorted(str(p) for p in (ROOT / "scenes").glob("*.xml")) + [
    str(REAL / "staircase" / "scene.xml"),
    str(REAL / "living-room" / "scene.xml"),
]


def name_of(scene: str) -> str:
    path = Path(scene)
    return path.parent.name if path.name == "scene.xml" else path.stem


def reference(scene: str, spp: int, refs: Path) -> tuple[np.ndarray, np.ndarray]:
    """The path-traced reference at ``spp`` as two halves of independent seeds (cached):
    their mean, and the per-pixel variance of that mean, ((r1 - r2) / 2)^2."""
    halves = []
    for k in range(2):
        out = refs / f"{name_of(scene)}_{spp // 2}spp_seed{k}.exr"
        if not out.exists():
            refs.mkdir(parents=True, exist_ok=True)
            subprocess.run([*CLI, "reference", scene, "--spp", str(spp // 2), "--out", str(out),
                            "--seed", str((1 << 20) + k), "--quiet"], check=True)  # fmt: skip
        halves.append(read_exr(str(out)).astype(np.float64))
    return 0.5 * (halves[0] + halves[1]), (0.5 * (halves[0] - halves[1])) ** 2


def measured_mse(image: np.ndarray, ref: np.ndarray, ref_var: np.ndarray) -> float:
    """Relative MSE against the reference less the reference's own noise: E (a - r)^2 =
    (a - truth)^2 + var(r) for a reference independent of the image."""
    weight = 1.0 / (ref**2 + REL_EPSILON)
    raw = compare_images(image, ref.astype(np.float32)).relative_mse
    return raw - float(np.mean(ref_var * weight))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", default=SCENES)
    parser.add_argument("--ref-spp", type=int, default=4096)
    parser.add_argument("--refs", type=Path, default=ROOT / "out" / "references")
    parser.add_argument("--table", type=Path)
    parser.add_argument("--reports", type=Path, help="keep each solve's report.json here")
    args = parser.parse_args()
    rows = [
        "| scene | view | measured | estimated | est./meas. | eye | solution | discretisation "
        "| plain view | reference noise | solve s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(rows), flush=True)
    for scene in args.scenes:
        ref, ref_var = reference(scene, args.ref_spp, args.refs)
        ref_noise = float(np.mean(ref_var / (ref**2 + REL_EPSILON)))
        with tempfile.TemporaryDirectory() as tmp:
            out, cache = Path(tmp) / "run", Path(tmp) / "cache"
            t = time.perf_counter()
            subprocess.run([*CLI, "solve", scene, "--out", str(out), "--cache", str(cache),
                            "--quiet"], check=True, capture_output=True)  # fmt: skip
            seconds = time.perf_counter() - t
            report = json.loads((out / "report.json").read_text())
            if args.reports:
                args.reports.mkdir(parents=True, exist_ok=True)
                (args.reports / f"{name_of(scene)}.json").write_text(json.dumps(report, indent=1))
            measured = measured_mse(read_exr(str(out / "radiosity.exr")), ref, ref_var)
            plain = Path(tmp) / "plain.exr"
            subprocess.run([*CLI, "render", str(out), "--out", str(plain), "--final-gather", "0",
                            "--no-error-estimate", "--quiet"], check=True,
                           capture_output=True)  # fmt: skip
            plain_mse = measured_mse(read_exr(str(plain)), ref, ref_var)
        est = report["estimated_error"]
        terms = est["terms"]
        if est["image_rel_mse"] is None:  # not estimated (notes say why)
            row = f"| {name_of(scene)} | - | {measured:.2e} | - | - | {'; '.join(est['notes'])} |"
            rows.append(row)
            print(row, flush=True)
            continue
        # The plain view chosen over a gather has its discretisation measured against the
        # gather (marked *); otherwise the coarse meshes' term.
        by_gather = "discretisation_by_gather" in terms
        disc = terms.get("discretisation_by_gather" if by_gather else "discretisation", 0)
        r = report["render"]
        view = f"{r['eye_pass']} {r['final_gather']}@{r['spp'] or r['film_spp']}"
        row = (
            f"| {name_of(scene)} | {view} | {measured:.2e} | {est['image_rel_mse']:.2e} "
            f"| {est['image_rel_mse'] / measured:.2f} | {terms.get('eye', 0):.1e} "
            f"| {terms.get('solution', 0):.1e} | {disc:.1e}{'*' if by_gather else ''} "
            f"| {plain_mse:.2e} | {ref_noise:.1e} | {seconds:.1f} |"
        )
        rows.append(row)
        print(row, flush=True)
    if args.table:
        args.table.write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
