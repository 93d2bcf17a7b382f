"""Two-pass rendering, mirror-world transport and final gather against Mitsuba's path tracer.

  .venv/bin/python experiments/specular.py [--out DIR] [--ref-spp 8192] [--spec-ref-spp 4096]

Measured in one run, each figure beside its baseline from the same run:
  1. Cornell box: final gather (N gather rays at spp samples per pixel) against the plain
     radiosity view and against Mitsuba's path tracer at increasing spp; relative MSE
     (eps 1e-2) against an 8192-spp reference; time of the whole in-process pipeline (load,
     patches, form factors, solve, render) beside the path tracer's render time.
  2. Cornell box with a mirror and a glass sphere: eye pass with and without mirror-world
     transport and final gather against a path-traced reference.
  3. Mirror and wall: the back wall's mean radiosity against the path tracer's (an
     irradiance meter on the wall, B = rho H), with and without mirror-world transport.
Writes ``specular.md`` and ``specular.png`` to --out (and to docs/benchmarks with --docs).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import diffrad  # noqa: E402
from diffrad._core._compare import compare_images  # noqa: E402
from diffrad._core._imageio import read_exr, to_srgb8, write_exr  # noqa: E402
from diffrad._render._passes import render_passes  # noqa: E402
from diffrad._render._view import render_reference  # noqa: E402

SCENES = ROOT / "scenes"


def sync_time() -> float:
    import drjit as dr

    dr.sync_thread()
    return time.perf_counter()


def pipeline(
    path, *, final_gather=0, spp=None, mirror_world=True, rays=None, eye_pass="diffrad",
    max_bounces=None,
):  # fmt: skip
    """(image, seconds, patches, radiosity) of load -> patches -> F -> solve -> render."""
    t = sync_time()
    scene = diffrad.load_scene(str(path))
    patches = diffrad.make_patches(scene)
    opts = {"mirror_world": mirror_world} if patches.specular else {}
    if max_bounces is not None:
        opts["max_bounces"] = max_bounces
    if rays:
        opts["rays"] = rays
    ff = diffrad.compute_form_factors(patches, show_progress=False, **opts)
    sol = diffrad.solve(patches, ff)
    img = diffrad.render(
        patches, sol.radiosity, scene.mi_scene, spp=spp, final_gather=final_gather,
        eye_pass=eye_pass, max_bounces=max_bounces, show_progress=False,
    )  # fmt: skip
    return img, sync_time() - t, patches, sol.radiosity


def path_traced(path, spp, seed=1 << 20):
    t = sync_time()
    mi_scene = diffrad.load_scene(str(path)).mi_scene
    img = render_reference(mi_scene, spp=spp, seed=seed, show_progress=False)
    return img, sync_time() - t


def reference(path, spp, cache: Path, reuse: list[Path] = ()) -> np.ndarray:
    for p in [cache, *reuse]:
        if p.is_file():
            return read_exr(str(p))
    print(f"rendering the {spp}-spp reference of {path.name} (once; cached in {cache})")
    img = render_reference(
        diffrad.load_scene(str(path)).mi_scene, spp=spp, seed=1 << 24, show_progress=True
    )
    write_exr(str(cache), img)
    return img


def pt_time_to(error: float, pt: list[tuple[int, float, float]]) -> float:
    """Path-tracer seconds to reach ``error``, interpolated in log-log between the measured
    (spp, seconds, relMSE) points (relMSE ~ 1/spp, seconds ~ spp); inf if never reached."""
    spp, sec, err = (np.array(c, dtype=float) for c in zip(*pt, strict=True))
    if error <= 0:
        return math.inf
    # Outside the measured range, extrapolate from the nearest end with relMSE * time const.
    if error < err.min():
        return float(sec[np.argmin(err)] * err.min() / error)
    if error > err.max():
        return float(sec[np.argmax(err)] * err.max() / error)
    order = np.argsort(err)
    return float(np.exp(np.interp(np.log(error), np.log(err[order]), np.log(sec[order]))))


def wall_irradiance(path: Path, shape_id: str, spp: int, seeds: int, tmp: Path):
    """Mean irradiance on shape ``shape_id`` by Mitsuba's path tracer (an irradiance meter
    attached to it), as mean and standard error over ``seeds`` independent runs."""
    import mitsuba as mi

    xml = path.read_text()
    meter = (
        '<sensor type="irradiancemeter"><sampler type="independent">'
        f'<integer name="sample_count" value="{spp}"/></sampler><film type="hdrfilm">'
        '<integer name="width" value="1"/><integer name="height" value="1"/>'
        '<rfilter type="box"/></film></sensor>'
    )
    xml, count = re.subn(
        rf'(<shape type="\w+" id="{re.escape(shape_id)}">)', rf"\1{meter}", xml, count=1
    )
    assert count == 1, shape_id
    tmp.write_text(xml)
    scene = mi.load_file(str(tmp), optimize=False)
    (index,) = [k for k, s in enumerate(scene.sensors()) if s.class_name() == "IrradianceMeter"]
    integrator = mi.load_dict({"type": "path", "max_depth": -1})
    runs = [
        render_passes(
            scene,
            integrator,
            scene.sensors()[index],
            spp,
            seed=s * 7919,
            desc="",
            show_progress=False,
        )[0, 0]  # fmt: skip
        for s in range(seeds)
    ]
    runs = np.array(runs, dtype=np.float64)
    return runs.mean(axis=0), runs.std(axis=0, ddof=1) / math.sqrt(seeds)


def shape_mean(patches, values, shape_id):
    k = patches.shape_ids.index(shape_id)
    m = patches.shape == k
    return np.average(values[m], axis=0, weights=patches.area[m])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "specular"))
    ap.add_argument("--ref-spp", type=int, default=8192)
    ap.add_argument("--spec-ref-spp", type=int, default=4096)
    ap.add_argument("--pt-spp", default="64,128,256,512,1024")
    ap.add_argument("--docs", action="store_true", help="also copy results to docs/benchmarks")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    diffrad.set_variant("llvm_ad_rgb")
    pt_spp = [int(s) for s in args.pt_spp.split(",")]
    md: list[str] = ["# Two-pass rendering, mirror world and final gather", ""]
    md.append(f"Machine: {os.cpu_count()} cores, llvm_ad_rgb; every ratio from this one run.")

    # Warm-up: compile (and disk-cache) the kernels once so no timing below includes it.
    for name in ("cornell_box.xml", "cornell_specular.xml"):
        pipeline(SCENES / name, final_gather=2, spp=1)
        pipeline(SCENES / name, spp=1)
        path_traced(SCENES / name, 1)

    # ---- 1. Cornell box: final gather vs path tracing
    cornell = SCENES / "cornell_box.xml"
    cached = ROOT / "out" / "bench_forward" / f"reference_{args.ref_spp}spp.exr"
    ref = reference(cornell, args.ref_spp, out / f"cornell_box_ref{args.ref_spp}.exr", [cached])
    pt = []
    for spp in pt_spp:
        img, sec = path_traced(cornell, spp)
        pt.append((spp, sec, compare_images(img, ref).relative_mse))
    rows = []
    plain, sec, _, _ = pipeline(cornell)
    rows.append(("radiosity view (64 spp)", sec, compare_images(plain, ref).relative_mse))
    fg_images = {}
    for n, spp in ((4, 16), (16, 16), (32, 16), (16, 32), (32, 32)):
        img, sec, _, _ = pipeline(cornell, final_gather=n, spp=spp)
        fg_images[(n, spp)] = img
        rows.append((f"final gather {n} at {spp} spp", sec, compare_images(img, ref).relative_mse))
    md += ["", "## 1. Cornell box: final gather", ""]
    md.append(f"Reference: path tracer at {args.ref_spp} spp. diffrad times are the whole "
              "in-process pipeline (load, patches, 1024-ray form factors, Jacobi, render); "
              "path-tracer times are load and render.")  # fmt: skip
    md += ["", "| configuration | seconds | relative MSE | path tracer to that error | "
           "speed-up |", "|---|---|---|---|---|"]  # fmt: skip
    for name, sec, err in rows:
        t_pt = pt_time_to(err, pt)
        md.append(f"| {name} | {sec:.2f} | {err:.2e} | {t_pt:.2f} s | {t_pt / sec:.2f}x |")
    md += ["", "| path tracer spp | seconds | relative MSE |", "|---|---|---|"]
    md += [f"| {s} | {t:.2f} | {e:.2e} |" for s, t, e in pt]

    # ---- 2. Cornell box with a mirror and a glass sphere
    spec = SCENES / "cornell_specular.xml"
    sref = reference(spec, args.spec_ref_spp, out / f"cornell_specular_ref{args.spec_ref_spp}.exr")
    spt = []
    for spp in pt_spp:
        img, sec = path_traced(spec, spp, seed=1 << 21)
        spt.append((spp, sec, compare_images(img, sref).relative_mse))
    srows, simgs = [], {}
    for label, mw, n, spp, eye in (
        ("no mirror world", False, 0, None, "diffrad"),
        ("mirror world", True, 0, None, "diffrad"),
        ("mirror world, eye pass by Mitsuba's path tracer", True, 0, None, "mitsuba"),
        ("mirror world + final gather 16 at 16 spp", True, 16, 16, "diffrad"),
        ("mirror world + final gather 32 at 32 spp", True, 32, 32, "diffrad"),
    ):
        img, sec, _, _ = pipeline(spec, final_gather=n, spp=spp, mirror_world=mw, eye_pass=eye)
        simgs[label] = img
        srows.append((label, sec, compare_images(img, sref).relative_mse))
    md += ["", "## 2. Cornell box with a mirror sphere and a glass sphere", ""]
    md.append(f"Reference: path tracer at {args.spec_ref_spp} spp (its own noise is included "
              "in every figure below).")  # fmt: skip
    md += ["", "| configuration | seconds | relative MSE | path tracer to that error |",
           "|---|---|---|---|"]  # fmt: skip
    for name, sec, err in srows:
        md.append(f"| {name} | {sec:.2f} | {err:.2e} | {pt_time_to(err, spt):.2f} s |")
    md += ["", "| path tracer spp | seconds | relative MSE |", "|---|---|---|"]
    md += [f"| {s} | {t:.2f} | {e:.2e} |" for s, t, e in spt]
    # Where the plain eye pass's error sits: the worst 1% of pixels, and the box of pixels
    # under the glass sphere where its caustic falls (rows 200-239, columns 150-229 of 256).
    err = ((simgs["mirror world"] - sref) ** 2 / (sref**2 + 1e-2)).mean(axis=2)
    worst = np.sort(err.ravel())[::-1][: err.size // 100]
    caustic = err[200:240, 150:230].sum() / err.sum()
    md.append("")
    md.append(f"Plain mirror-world eye pass: the worst 1% of pixels carry "
              f"{100 * worst.sum() / err.sum():.0f}% of its squared error, and the "
              f"{40 * 80}-pixel box under the glass sphere where the caustic falls carries "
              f"{100 * caustic:.0f}%.")  # fmt: skip

    md += ["", "Specular bounces (`--max-bounces`, form factors and eye pass; final gather 16 "
           "at 16 spp):", ""]  # fmt: skip
    md += ["| max bounces | seconds | relative MSE |", "|---|---|---|"]
    for bounces in (0, 1, 2, 4, 8, 32):
        img, sec, _, _ = pipeline(spec, final_gather=16, spp=16, max_bounces=bounces)
        md.append(f"| {bounces} | {sec:.2f} | {compare_images(img, sref).relative_mse:.2e} |")

    # ---- 3. Mirror and wall
    wall = SCENES / "mirror_wall.xml"
    h, h_se = wall_irradiance(wall, "back", 1 << 17, 8, out / "mirror_wall_meter.xml")
    md += ["", "## 3. A planar mirror lighting a wall: the back wall's mean radiosity", ""]
    md.append("Path tracer: an irradiance meter on the wall, 8 runs of 131072 paths, "
              "B = rho H (mean +- standard error).")  # fmt: skip
    md += ["", "| configuration | B (R, G, B) | vs path tracer |", "|---|---|---|"]
    wall_patches = diffrad.make_patches(diffrad.load_scene(str(wall)))
    rho = shape_mean(wall_patches, wall_patches.reflectance, "back")
    b_pt = rho * h
    b_se = rho * h_se
    se_text = ", ".join(f"{x:.1e}" for x in b_se)
    md.append(f"| path tracer | {np.array2string(b_pt, precision=4)} +- ({se_text}) | |")
    wall_rows = []
    for label, mw in (("no mirror world", False), ("mirror world", True)):
        _, _, patches, b = pipeline(wall, spp=1, mirror_world=mw)
        mean = shape_mean(patches, b, "back")
        rel = mean / b_pt - 1
        wall_rows.append((label, mean, rel))
        md.append(f"| diffrad, {label} | {np.array2string(mean, precision=4)} | "
                  f"{np.array2string(100 * rel, precision=2)} % |")  # fmt: skip

    # ---- 4. Rough and glossy objects: the two eye passes
    rough = SCENES / "rough_objects.xml"
    rref = reference(rough, args.spec_ref_spp, out / f"rough_objects_ref{args.spec_ref_spp}.exr")
    md += ["", "## 4. Rough and glossy objects: the two eye passes (16 spp)", ""]
    md.append(f"Reference: path tracer at {args.spec_ref_spp} spp.")
    md += ["", "| eye pass | seconds | relative MSE |", "|---|---|---|"]
    for eye in ("diffrad", "mitsuba"):
        img, sec, _, _ = pipeline(rough, eye_pass=eye)
        md.append(f"| {eye} | {sec:.2f} | {compare_images(img, rref).relative_mse:.2e} |")

    text = "\n".join(md) + "\n"
    (out / "specular.md").write_text(text)
    print(text)
    _figure(out / "specular.png", ref, plain, fg_images[(16, 16)], pt, rows, sref, simgs)
    if args.docs:
        dest = ROOT / "docs" / "benchmarks"
        for name in ("specular.md", "specular.png"):
            shutil.copy(out / name, dest / name)


def _figure(path, ref, plain, fg, pt, rows, sref, simgs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 4, figsize=(16, 8.4))
    panels = [
        (to_srgb8(ref), "Cornell: path tracer (reference)"),
        (to_srgb8(plain), "radiosity view"),
        (to_srgb8(fg), "final gather 16, 16 spp"),
        (to_srgb8(sref), "mirror + glass: path tracer"),
    ] + [(to_srgb8(img), label) for label, img in simgs.items() if "Mitsuba" not in label][:3]
    for a, (img, title) in zip(ax.ravel(), panels, strict=False):
        a.imshow(img)
        a.set_title(title, fontsize=9)
        a.axis("off")
    a = ax[1, 3]
    a.loglog([t for _, t, _ in pt], [e for _, _, e in pt], "o-", label="path tracer")
    for name, sec, err in rows:
        a.loglog([sec], [err], "s", label=name)
    a.set_xlabel("seconds")
    a.set_ylabel("relative MSE vs reference")
    a.set_title("Cornell box: error against time", fontsize=9)
    a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    main()
