"""The per-shape fit stage, this checkout against another's ``_inverse/_fit.py``, in one
process: the same problem (patches, form factors, camera weights built once), the two ``fit``s
called alternately, so that load and caches are shared (a whole-process comparison on a
loaded machine moves by more than the difference it looks for).

  .venv/bin/python -P experiments/fit_stage_ab.py --old OLD/diffrad/_inverse/_fit.py
      [--target out/fit_speed/target_1024spp.exr] [--scene out/fit_speed/wrong.xml]
      [--rounds 5]

The old module is loaded inside this package (``diffrad._inverse._fit_old``): its relative
imports resolve here, so it must need no module this checkout removed (``_shapes`` and the
``_render``/``_solvers`` names it imports). Prints a table: seconds per round, and the ratio
new / old of the medians.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

FIT = dict(fit_emission=["light"], fit_reflectance=["red-wall"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="the other checkout's diffrad/_inverse/_fit.py")
    ap.add_argument("--target", default=str(ROOT / "out" / "fit_speed" / "target_1024spp.exr"))
    ap.add_argument("--scene", default=str(ROOT / "out" / "fit_speed" / "wrong.xml"))
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()

    import diffrad
    from diffrad._core._imageio import read_exr
    from diffrad._inverse import _fit as new

    spec = importlib.util.spec_from_file_location("diffrad._inverse._fit_old", args.old)
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old
    spec.loader.exec_module(old)

    diffrad.set_variant("llvm_ad_rgb")
    scene = diffrad.load_scene(args.scene)
    problem = new.fit_problem(scene)  # the CLI's defaults: 1024 rays, the film's spp
    old_problem = old.FitProblem(problem.patches, problem.form_factors, problem.cameras)
    target = [read_exr(args.target)]
    times: dict[str, list[float]] = {"old": [], "new": []}
    values = {}
    for _ in range(args.rounds):
        for name, mod, prob in (("old", old, old_problem), ("new", new, problem)):
            t = time.perf_counter()
            res = mod.fit(prob, target, **FIT)
            times[name].append(time.perf_counter() - t)
            values[name] = (res.emission("light"), res.reflectance("red-wall"), res.solves)
    print("| code | " + " | ".join(f"round {k + 1}" for k in range(args.rounds)) + " | median |")
    print("|---|" + "---|" * (args.rounds + 1))
    for name, ts in times.items():
        cells = " | ".join(f"{t:.3f}" for t in ts)
        print(f"| {name} | {cells} | {statistics.median(ts):.3f} |")
    ratio = statistics.median(times["new"]) / statistics.median(times["old"])
    (e_new, r_new, s_new), (e_old, r_old, s_old) = values["new"], values["old"]
    gap = max(abs(e_new - e_old).max() / abs(e_old).max(), abs(r_new - r_old).max())
    print(f"\nnew / old (medians): {ratio:.3f}; solves old {s_old}, new {s_new}; fitted "
          f"values apart by {gap:.1e} (relative E, absolute rho)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
