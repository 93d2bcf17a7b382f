"""View independence and relighting, measured (issue 6).

  .venv/bin/python experiments/views_relight.py [--views 10] [--ref-spp 1024]

1. New views: one solve, then N new camera positions rendered from the solution, against N
   path-traced renders of the same views at equal error. Equal error is found on the first
   view: its radiosity image is compared with a high-spp reference of that view, and the path
   tracer's spp is doubled until its own error is no larger. All N path-traced renders then use
   that spp (their error is checked on the first view only: the cost of a reference per view is
   the thing radiosity avoids).
2. Relighting: a full ``diffrad solve`` process beside one whose scene differs only in
   emission, which finds its form factors in the cache and only re-solves and re-renders.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import diffrad  # noqa: E402

EXE = str(Path(sys.executable).with_name("diffrad"))


def _seconds(fn, *args, **kwargs):
    import drjit as dr

    dr.sync_thread()
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    dr.sync_thread()
    return out, time.perf_counter() - t


def camera(mi, film, k: int, views: int, spp: int):
    """Views on an arc in front of the Cornell box's open side."""
    angle = math.radians(-25 + 50 * k / max(views - 1, 1))
    origin = [3.9 * math.sin(angle), 0.3 * math.cos(3 * angle), 3.9 * math.cos(angle)]
    width, height = (int(x) for x in film.size())
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": 39.3077,
            "to_world": mi.ScalarTransform4f().look_at(
                origin=origin, target=[0, 0, 0], up=[0, 1, 0]
            ),
            "film": {
                "type": "hdrfilm",
                "width": width,
                "height": height,
                "rfilter": {"type": "gaussian"},
            },
            "sampler": {"type": "independent", "sample_count": spp},
        }
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--ref-spp", type=int, default=1024)
    args = ap.parse_args()
    diffrad.set_variant("llvm_ad_rgb")
    import mitsuba as mi

    scene = diffrad.load_scene(args.scene)
    patches = diffrad.make_patches(scene)
    ff = diffrad.compute_form_factors(patches, show_progress=False)
    solution = diffrad.solve(patches, ff)
    film = scene.sensors[0].film()
    spp = scene.sensors[0].sampler().sample_count()
    cams = [camera(mi, film, k, args.views, spp) for k in range(args.views)]

    # Warm-up (kernel compilation), then N radiosity views.
    diffrad.render(patches, solution.radiosity, cams[0], show_progress=False)
    images, t_rad = _seconds(
        lambda: [diffrad.render(patches, solution.radiosity, c, show_progress=False) for c in cams]
    )
    # Equal error on the first view.
    shapes = {f"s{i}": s for i, s in enumerate(scene.mi_scene.shapes())}
    view0 = mi.load_dict({"type": "scene", **shapes, "sensor": cams[0]})
    ref = diffrad.render_reference(view0, spp=args.ref_spp, show_progress=False)
    err = diffrad.compare_images(images[0], ref).relative_mse
    pt_spp, pt_err = 4, math.inf
    while pt_err > err and pt_spp <= args.ref_spp // 4:
        pt_spp *= 2
        img = diffrad.render_reference(view0, spp=pt_spp, seed=11, show_progress=False)
        pt_err = diffrad.compare_images(img, ref).relative_mse
    t_pt = 0.0
    for c in cams:
        sc = mi.load_dict({"type": "scene", **shapes, "sensor": c})
        _, t = _seconds(diffrad.render_reference, sc, spp=pt_spp, seed=11, show_progress=False)
        t_pt += t

    # Relighting in process: the full pipeline against a re-solve with the same form factors.
    def full():
        sc = diffrad.load_scene(args.scene)
        p = diffrad.make_patches(sc)
        f = diffrad.compute_form_factors(p, show_progress=False)
        return diffrad.render(p, diffrad.solve(p, f).radiosity, sc.mi_scene, show_progress=False)

    def relight():
        import dataclasses

        p = dataclasses.replace(patches, emission=patches.emission * [0.5, 1.0, 3.0])
        return diffrad.render(
            p, diffrad.solve(p, ff).radiosity, scene.mi_scene, show_progress=False
        )

    t_full_in = min(_seconds(full)[1] for _ in range(2))
    t_relight_in = min(_seconds(relight)[1] for _ in range(2))
    # With a light basis (one unit solution and image per emitter, made once), relighting
    # new emitter strengths is a weighted sum of images: no solve, no render.
    basis, t_basis = _seconds(
        diffrad.light_basis, patches, ff,
        render=lambda case, b: diffrad.render(case, b, scene.mi_scene, show_progress=False),
    )  # fmt: skip
    (b_new, img_new), t_basis_relight = _seconds(basis.combine, {"light": (0.5, 1.0, 3.0)})
    check = relight()
    basis_err = diffrad.compare_images(img_new, check).relative_mse

    # Relighting as processes: a re-solve with cached form factors vs a full process.
    with tempfile.TemporaryDirectory() as tmp:
        relit = Path(tmp) / "relit.xml"
        text = Path(args.scene).read_text()
        relit.write_text(text.replace("18.387, 13.9873, 6.75357", "9.0, 14.0, 20.0"))
        cache = str(Path(tmp) / "cache")

        def solve(path, *extra):
            t = time.perf_counter()
            subprocess.run([EXE, "solve", str(path), "--out", str(Path(tmp) / "o"), "--overwrite",
                            "--quiet", *extra], check=True, stdout=subprocess.DEVNULL)  # fmt: skip
            return time.perf_counter() - t

        t_full = min(solve(args.scene, "--no-cache") for _ in range(2))
        solve(args.scene, "--cache", cache)  # fills the cache
        t_relight = min(solve(relit, "--cache", cache) for _ in range(2))

    print(f"\n| measure ({args.views} views, {mi.variant()}) | value |")
    print("|---|---|")
    print(f"| radiosity error on view 0 vs {args.ref_spp}-spp reference | {err:.2e} |")
    print(f"| path tracer spp at that error (view 0) | {pt_spp} (relMSE {pt_err:.2e}) |")
    print(f"| {args.views} radiosity views, in process | {t_rad:.2f} s |")
    print(f"| {args.views} path-traced views at {pt_spp} spp, in process | {t_pt:.2f} s |")
    print(f"| speed-up of new views | {t_pt / t_rad:.1f}x (target >= 5) |")
    print(f"| full pipeline in process (load to image) | {t_full_in:.2f} s |")
    print(f"| relit in process (solve + render, same F) | {t_relight_in:.2f} s |")
    print(f"| relighting speed-up in process | {t_full_in / t_relight_in:.1f}x (target >= 10) |")
    print(f"| light basis, made once (1 solve + 1 render per emitter) | {t_basis:.2f} s |")
    print(f"| relit from the light basis | {t_basis_relight * 1e3:.2f} ms |")
    print(f"| relighting speed-up with the basis | {t_full_in / t_basis_relight:.0f}x |")
    print(f"| basis image vs re-solved image, relative MSE | {basis_err:.1e} |")
    print(f"| full diffrad solve process | {t_full:.2f} s |")
    print(f"| relit solve process (cached form factors) | {t_relight:.2f} s |")
    print(f"| relighting speed-up as processes | {t_full / t_relight:.1f}x |")


if __name__ == "__main__":
    main()
