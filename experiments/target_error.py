"""``diffrad solve --target-error E`` against the path tracer (issue 27), per scene.

For every scene: the whole ``diffrad solve --target-error E`` process (cold cache), its
measured relative MSE against the reference of ``experiments/error_estimate.py`` (two
halves, their noise subtracted), and the path tracer's wall time for the same error,
extrapolated from one whole ``diffrad reference`` process at ``--pt-spp`` (the path tracer
is unbiased: its error falls as 1/spp, its time grows as spp after its start-up, which is
timed at 1 spp). Prints a markdown table. ``--defaults`` solves at the defaults instead.

    python experiments/target_error.py [SCENE.xml ...] [--target 1e-3 | --defaults]
                                       [--ref-spp 1024] [--pt-spp 64]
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
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

from error_estimate import CLI, measured_mse, name_of, reference  # noqa: E402

from diffrad._core._imageio import read_exr  # noqa: E402

DIFFUSE = ["cornell_box", "occlusion", "colour_bleeding", "curved_emitters", "panel_room"]


def timed(argv: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(argv, check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*",
                        default=[str(ROOT / "scenes" / f"{n}.xml") for n in DIFFUSE])  # fmt: skip
    parser.add_argument("--target", type=float, default=1e-3)
    parser.add_argument("--defaults", action="store_true",
                        help="solve at the defaults (the preset's own target): issue 27's third "
                        "target, the defaults against the path tracer at equal error")  # fmt: skip
    parser.add_argument("--ref-spp", type=int, default=1024)
    parser.add_argument("--pt-spp", type=int, default=64)
    parser.add_argument("--refs", type=Path, default=ROOT / "out" / "references")
    args = parser.parse_args()
    print("| scene | target | estimated | measured | diffrad s | path tracer spp at that "
          "error | its s | ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for scene in args.scenes:
        ref, ref_var = reference(scene, args.ref_spp, args.refs)
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            target = [] if args.defaults else ["--target-error", str(args.target)]
            seconds = timed([*CLI, "solve", scene, "--out", str(tmp / "run"), "--cache",
                             str(tmp / "cache"), *target, "--quiet"])  # fmt: skip
            report = json.loads((tmp / "run" / "report.json").read_text())
            measured = measured_mse(read_exr(str(tmp / "run" / "radiosity.exr")), ref, ref_var)
            pt = {}
            for spp in (1, args.pt_spp):
                out = tmp / f"pt{spp}.exr"
                pt[spp] = timed([*CLI, "reference", scene, "--spp", str(spp), "--out", str(out),
                                 "--seed", "7", "--quiet"])  # fmt: skip
            pt_error = measured_mse(read_exr(str(tmp / f"pt{args.pt_spp}.exr")), ref, ref_var)
        spp_needed = args.pt_spp * pt_error / measured
        per_spp = (pt[args.pt_spp] - pt[1]) / (args.pt_spp - 1)
        pt_seconds = pt[1] + per_spp * (spp_needed - 1)
        print(f"| {name_of(scene)} | {'defaults' if args.defaults else f'{args.target:g}'} "
              f"| {report['estimated_error']['image_rel_mse']:.2e} | {measured:.2e} "
              f"| {seconds:.1f} | {spp_needed:.0f} | {pt_seconds:.1f} "
              f"| {seconds / pt_seconds:.2f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
