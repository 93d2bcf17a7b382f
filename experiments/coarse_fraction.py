"""The error estimate's coarse solutions at fewer rays (``_render._error.COARSE_FRACTION``).

C's and C''s own noise leaves the discretisation term's expectation unchanged and only
spreads it, so fewer rays in the coarse solves trade the estimate's own spread for its cost.
For each scene and fraction, ``diffrad.solve_scene`` at the defaults (the preset's
settings as they are: no target's plan) with seeds 0..S-1 (one
process, kernels warm after the first run): the mean and spread over seeds of the estimated
image relative MSE and of its discretisation term, and the estimate stage's seconds.
Prints a markdown table.

    python experiments/coarse_fraction.py [SCENE.xml ...] [--fractions 1 2 4] [--seeds 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import diffrad  # noqa: E402
from diffrad._render import _error  # noqa: E402

DEFAULT_SCENES = ["cornell_box", "occlusion", "colour_bleeding", "panel_room",
                  "curved_emitters", "rough_objects"]  # fmt: skip


def disc(terms: dict) -> float:
    return terms.get("discretisation", 0.0) + terms.get("discretisation_by_gather", 0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*")
    ap.add_argument("--fractions", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    scenes = args.scenes or [str(ROOT / "scenes" / f"{s}.xml") for s in DEFAULT_SCENES]
    diffrad.set_variant("llvm_ad_rgb")
    warnings.simplefilter("ignore")
    print("| scene | coarse fraction | estimate mean (spread) | discretisation mean (spread) "
          "| estimate stage s |")  # fmt: skip
    print("|---|---|---|---|---|")
    for scene in scenes:
        for fraction in args.fractions:
            _error.COARSE_FRACTION = fraction
            est, dis, secs = [], [], []
            for seed in range(args.seeds):
                settings = diffrad.Settings(seed=seed, target_error=None)
                run = diffrad.solve_scene(scene, settings, cache=False, show_progress=False)
                est.append(run.error.image_rel_mse)
                dis.append(disc(run.error.terms))
                secs.append(run.timings.get("error_estimate", float("nan")))

            def cell(v):
                sd = statistics.stdev(v) if len(v) > 1 else 0.0
                return f"{statistics.mean(v):.3e} ({sd:.1e})"

            print(f"| {Path(scene).stem} | {fraction} | {cell(est)} | {cell(dis)} "
                  f"| {statistics.mean(secs):.2f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
