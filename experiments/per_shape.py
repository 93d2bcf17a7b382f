"""Per-shape agreement of ``diffrad solve`` with Mitsuba's path tracer on the same file.

    python experiments/per_shape.py SCENE [--spp 2048] [--out DIR] [--options ...]

Each pixel is assigned the shape its centre ray hits first (Mitsuba, the scene's sensor);
for every shape seen by at least 200 pixels the mean pixel radiance of the diffrad image and
of a path-traced reference are compared, with the reference's Monte-Carlo standard error of
that mean (from four independent quarter-spp renders). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DIFFRAD = [sys.executable, "-c", "import sys; from diffrad._cli import main; sys.exit(main())"]


def shape_mask(scene_path: str) -> tuple[np.ndarray, list[str]]:
    """(H, W) index of the shape each pixel centre sees (-1: none) and the shape ids."""
    import drjit as dr
    import mitsuba as mi

    import diffrad
    from diffrad._scene._load import load_mitsuba

    diffrad.set_variant("llvm_ad_rgb")
    scene = load_mitsuba(scene_path)
    sensor = scene.sensors()[0]
    w, h = (int(c) for c in sensor.film().crop_size())
    idx = dr.arange(mi.UInt32, w * h)
    pos = mi.Point2f(mi.Float(idx % w) + 0.5, mi.Float(idx // w) + 0.5)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos / mi.ScalarPoint2f(w, h), mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    shapes = scene.shapes()
    index = np.full(w * h, -1)
    valid = np.array(si.is_valid())
    ptr = np.array(mi.UInt32(dr.reinterpret_array(mi.UInt32, si.shape)))  # shape pointers
    ptrs = np.array(mi.UInt32(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shapes))))
    for k, p in enumerate(ptrs):
        index[valid & (ptr == p)] = k
    return index.reshape(h, w), [s.id() for s in shapes]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--spp", type=int, default=2048, help="reference samples per pixel")
    ap.add_argument("--out", default=str(ROOT / "out" / "per_shape"))
    ap.add_argument("--options", nargs=argparse.REMAINDER, default=[])
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from diffrad._core._imageio import read_exr

    subprocess.run([*DIFFRAD, "solve", args.scene, "--out", str(out / "diffrad"), "--overwrite",
                    "--quiet", *args.options], check=True)  # fmt: skip
    ours = read_exr(str(out / "diffrad" / "radiosity.exr"))
    quarters = []
    for k in range(4):
        path = out / f"reference_{k}.exr"
        subprocess.run([*DIFFRAD, "reference", args.scene, "--spp", str(args.spp // 4),
                        "--out", str(path), "--overwrite", "--quiet", "--seed",
                        str(1000 + k)], check=True)  # fmt: skip
        quarters.append(read_exr(str(path)))
    mask, ids = shape_mask(args.scene)
    print(f"Scene {args.scene}, reference {args.spp} spp\n")
    print("| shape | pixels | diffrad | path tracer | difference | reference s.e. |")
    print("|---|---|---|---|---|---|")
    for k, sid in enumerate(ids):
        sel = mask == k
        if sel.sum() < 200:
            continue
        ref_each = np.array([q[sel].mean() for q in quarters])
        ref = ref_each.mean()
        se = ref_each.std(ddof=1) / 2.0  # of the mean of four independent quarters
        mine = ours[sel].mean()
        print(f"| {sid} | {int(sel.sum())} | {mine:.4f} | {ref:.4f} | "
              f"{100 * (mine / ref - 1):+.2f}% | {100 * se / ref:.2f}% |")  # fmt: skip


if __name__ == "__main__":
    main()
