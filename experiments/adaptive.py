"""Adaptive against uniform sampling of the eye pass at equal total samples (issue 28, item 1).

    python experiments/adaptive.py NAME=SOLUTION_DIR[:SPP] ... [--ref-factor 16] [--seeds 2]
        [--out out/adaptive]

SOLUTION_DIR: a ``diffrad solve SCENE --out DIR --no-render`` output; SPP, the budget per
pixel (default 256). The view is the one ``diffrad render DIR`` renders (the solve's eye pass,
gather and lights drawn at the pixel, fixed at SPP's choice for every render here). For each
solution, in one process:

* the reference: the same solution rendered uniformly at ref-factor x SPP (the eye pass's own
  noise is what adaptivity changes, so the reference is of the same solution, not the path
  tracer's);
* per seed, the uniform render at SPP and the adaptive one at SPP (same total samples) for
  each of ``--configs`` (pilot fraction, floor fraction, smoothing window), each timed (the
  first render of each kind compiles its kernels: the table takes the last seed's time),
  and the relative MSE of each against the reference (``compare``); "own loop": uniform
  counts through the adaptive passes' own wavefront (no pilot), the loop's cost against
  ``mi.render``'s.

The reference's own noise adds to both errors: at ref-factor f it is about the uniform
render's error / f, so the uniform's own error is measured x f / (f + 1) and the reference's
share, measured / (f + 1), is taken off the adaptive's as well ("corrected"). The spp for
equal error: uniform eye noise falls as 1 / spp, so the uniform render needs
SPP x E_uniform / E_adaptive samples for the adaptive's error. Writes OUT/NAME_*.exr and
OUT/adaptive.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def measure(name: str, solution: str, spp: int, ref_factor: int, seeds: int, out: Path,
            configs: list[tuple[int, int, int]], reference_file=None) -> dict:  # fmt: skip
    import drjit as dr
    import numpy as np

    from diffrad._cli import build_parser
    from diffrad._cli._render import _load
    from diffrad._core._compare import compare_images
    from diffrad._core._imageio import read_exr, write_exr
    from diffrad._render import _adaptive
    from diffrad._render._passes import sensor_of
    from diffrad._render._pixel_direct import drawn_lights
    from diffrad._render._view import SolutionView

    args = build_parser().parse_args(["render", solution, "--out", "unused.exr", "--quiet"])
    patches, radiosity, _, _, original, _ = _load(args)
    cam = sensor_of(original, 0)
    view = SolutionView(patches, radiosity, cam, final_gather=args.final_gather,
                        max_bounces=args.max_bounces, eye_pass=args.eye_pass,
                        direct=args.direct)  # fmt: skip
    drawn = drawn_lights(patches, args.direct, spp)

    def timed(**kw):
        dr.sync_thread()
        t = time.perf_counter()
        image = view.render(cam, drawn=drawn, show_progress=False, return_samples=True, **kw)
        dr.sync_thread()
        return image, time.perf_counter() - t

    if reference_file:  # an earlier run's reference of this solution, at ref_factor x spp
        reference, ref_seconds = read_exr(reference_file), 0.0
    else:
        (reference, _), ref_seconds = timed(spp=ref_factor * spp, seed=1 << 15)
        write_exr(str(out / f"{name}_reference.exr"), reference)
    rows = []
    for k in range(seeds):
        row = {"seed": k}
        adaptive = [f"adaptive {p},{f},{m}" for p, f, m in configs]
        for mode in ["uniform", "own loop", *adaptive]:
            if mode == "own loop":  # uniform counts through the adaptive passes' wavefront
                _adaptive.PILOT_FRACTION, _adaptive.MIN_ADAPTIVE_SPP = 1, 1 << 30
            elif mode != "uniform":  # the pilot fraction, floor fraction and smoothing window
                knobs = (int(x) for x in mode.split()[1].split(","))
                _adaptive.PILOT_FRACTION, _adaptive.FLOOR_FRACTION, _adaptive.SMOOTH = knobs
                _adaptive.MIN_ADAPTIVE_SPP = 16
            (image, samples), seconds = timed(spp=spp, seed=k, adaptive=mode != "uniform")
            row[mode] = {"rel_mse": compare_images(image, reference).relative_mse,
                         "mean_ratio": float(image.mean() / reference.mean()),
                         "seconds": seconds, "samples_min": int(samples.min()),
                         "samples_max": int(samples.max()),
                         "samples_median": float(np.median(samples)),
                         "image_samples": int(samples.sum())}  # fmt: skip
            if k == 0 and mode != "own loop":
                tag = mode.replace(" ", "_").replace(",", "-")
                write_exr(str(out / f"{name}_{tag}.exr"), image)
                if mode.startswith("adaptive"):
                    counts = np.repeat(samples[..., None], 3, axis=2).astype(np.float32)
                    write_exr(str(out / f"{name}_{tag}_samples.exr"), counts)
        rows.append(row)
        print(name, row, flush=True)
    modes = [m for m in rows[0] if m != "seed"]
    error = {m: float(np.mean([r[m]["rel_mse"] for r in rows])) for m in modes}
    ref_share = error["uniform"] / (ref_factor + 1)
    own = {m: e - ref_share for m, e in error.items()}
    w, h = (int(x) for x in cam.film().crop_size())
    return {
        "name": name, "solution": solution, "spp": spp, "pixels": w * h,
        "eye_pass": view.eye_pass, "final_gather": args.final_gather, "drawn": drawn,
        "ref_spp": ref_factor * spp, "ref_seconds": ref_seconds, "rows": rows,
        "rel_mse": error, "ratio": {m: error[m] / error["uniform"] for m in modes},
        "ratio_corrected": {m: own[m] / own["uniform"] for m in modes},
        "equal_error_spp": {m: spp * own["uniform"] / own[m] for m in modes},
        "seconds": {m: rows[-1][m]["seconds"] for m in modes},
        "mean_ratio": {m: float(np.mean([r[m]["mean_ratio"] for r in rows])) for m in modes},
        "load": os.getloadavg(),
    }  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("solutions", nargs="+", metavar="NAME=DIR[:SPP]")
    p.add_argument("--ref-factor", type=int, default=16)
    p.add_argument(
        "--reference",
        metavar="EXR",
        help="reuse this reference (of the one solution, at --ref-factor x SPP, from a run "
        "whose SPP draws the same lights at the pixel: SKY_PIXEL_SPP)",
    )
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument(
        "--configs",
        nargs="+",
        default=["16,8,5"],
        metavar="P,F,S",
        help="adaptive settings to compare: PILOT_FRACTION,FLOOR_FRACTION,SMOOTH",
    )
    p.add_argument("--out", default=str(ROOT / "out" / "adaptive"))
    args = p.parse_args()
    import diffrad

    diffrad.set_variant(args.variant)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for item in args.solutions:
        name, rest = item.split("=", 1)
        folder, _, spp = rest.partition(":")
        configs = [tuple(int(x) for x in c.split(",")) for c in args.configs]
        results.append(measure(name, folder, int(spp or 256), args.ref_factor, args.seeds, out,
                               configs, args.reference))  # fmt: skip
        (out / "adaptive.json").write_text(json.dumps(results, indent=1))
    print("| scene | spp | mode | rel MSE | ratio (corrected) | uniform spp for equal error | "
          "render s | time / uniform's | mean / reference's |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        for m in r["rel_mse"]:
            print(f"| {r['name']} | {r['spp']} | {m} | {r['rel_mse'][m]:.3e} | "
                  f"{r['ratio'][m]:.3f} ({r['ratio_corrected'][m]:.3f}) | "
                  f"{r['equal_error_spp'][m]:.0f} | {r['seconds'][m]:.2f} | "
                  f"{r['seconds'][m] / r['seconds']['uniform']:.2f}x | "
                  f"{r['mean_ratio'][m]:.4f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
