"""``diffrad render``: a saved solution from a new viewpoint, without solving."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._memory import available_memory
from .._core._variant import set_variant
from .._pipeline._presets import QUALITY
from .._render._adaptive import MIN_ADAPTIVE_SPP
from .._render._distributed import ViewTask, file_stamp, render_views_on
from .._render._error import SolutionTerms, image_error
from .._render._eyepass import choose_eye_pass
from .._render._passes import PASS_SPP
from .._render._pixel_direct import DIRECT_CHOICES
from .._render._view import SolutionView, render
from .._render._views import fov_problem, load_views, look_at_problem
from .._scene._load import load_mitsuba
from .._solvers._saved import SOLUTION_FILE, load_extras, load_solution
from ._cluster import add_cluster_options, cluster_client_from_args
from ._common import (
    UINT32,
    add_eye_pass_options,
    add_max_bounces,
    add_run_options,
    apply_gather,
    confirm_overwrite,
    nonneg_int,
    positive_int,
    spp_count,
    uint32_int,
    write_error,
    write_image,
)
from ._outputs import (
    OutputSet,
    check_free_space,
    check_member,
    check_writable_file,
    image_bytes,
    reading,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "render",
        help="re-render a saved solution from a new viewpoint (no solve)",
        description="Render DIR/solution.npz of a previous 'diffrad solve' from the original "
        "scene's sensor, from another scene file's sensor, or from a look-at camera.",
    )
    p.add_argument("solution", metavar="SOLUTION_DIR", help="output directory of diffrad solve")
    p.add_argument(
        "--out", required=True, metavar="FILE.exr",
        help="output EXR (PNG beside it); with --views a folder for one image per view",
    )  # fmt: skip
    p.add_argument(
        "--views", metavar="FILE",
        help="a walkthrough: render every view of FILE (a Mitsuba XML file of <sensor> "
        "elements, or a JSON list of {origin, target, up, fov[, width, height, spp, name]}) "
        "in one process, into --out DIR as view_NNN[_name].exr/.png with views.json (the time "
        "per view); writes no error estimates",
    )  # fmt: skip
    p.add_argument("--sensor-from", metavar="SCENE.xml", help="take the sensor from this file")
    p.add_argument("--sensor", type=nonneg_int, default=0, metavar="I", help="sensor index")
    p.add_argument(
        "--lookat", nargs=3, metavar=("ORIGIN", "TARGET", "UP"),
        help="perspective camera; each argument is x,y,z",
    )  # fmt: skip
    p.add_argument(
        "--fov", type=fov_degrees, default=39.3077, help="field of view, degrees, in (0, 180)"
    )
    p.add_argument(
        "--resolution", nargs=2, type=positive_int, metavar=("W", "H"),
        help="film size for --lookat (default: the original film's, else 256 256)",
    )  # fmt: skip
    p.add_argument(
        "--spp",
        type=spp_count,
        metavar="N",
        help="samples per pixel (default: the solve's with its final gather, else the film's)",
    )
    p.add_argument("--flat", action="store_true", help="flat-shaded patches")
    p.add_argument(
        "--adaptive",
        action="store_true",
        help="spread the same spp x pixels samples over the pixels by a uniform pilot's "
        "per-pixel variance (1/16 of the samples), towards the lowest relative MSE",
    )
    add_eye_pass_options(
        p,
        "the solve's: its final gather and spp, or its --quality preset's when it rendered "
        "no image",
    )
    add_max_bounces(p, "an eye ray")
    p.add_argument("--seed", type=uint32_int, default=0, metavar="S", help="random seed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE.exr")
    p.add_argument(
        "--no-error-estimate",
        action="store_true",
        help="write no FILE.error.png / .exr (the estimated error: 6 renders at 1/64 of the "
        "samples, with the noise and coarse solution the solve saved)",
    )
    add_run_options(p)
    add_cluster_options(p, what="render the --views on")


# The film's peak memory per pixel: the growth of a render's peak RSS, measured 95-110 bytes
# per pixel from 256^2 to 512^2 and 768^2 pixels (the patch view at 64 spp, an 8-ray gather
# at 4 spp): Mitsuba's film (RGBA and weight, float32), the passes' float64 sum and the
# float32 image.
FILM_BYTES = 128


def image_spp(args, sensors) -> int:
    """The image's samples per pixel: --spp, else its sensor's."""
    return args.spp or sensors[args.sensor].sampler().sample_count()


def fov_degrees(text: str) -> float:
    """A perspective field of view in (0, 180) degrees, as Mitsuba stores it (float32) and
    with tan(fov / 2) a normal float32 (0 and 180 have no finite camera; Mitsuba takes
    180 - 1e-8 as 180, and 1e-40 as 0)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    problem = fov_problem(value)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return value


def _check_view(origin, target, up) -> None:
    """Refuse a look-at that defines no view (``_views.look_at_problem``): the image was all
    black, exit 0, where up was parallel to the view direction."""
    problem = look_at_problem(origin, target, up)
    if problem:
        raise DiffradError(f"--lookat: {problem}")


def _check_film(width: int, height: int, spp: int, where: str | None = None) -> None:
    """Refuse a film that cannot be rendered: one render pass holds width x height x
    min(spp, PASS_SPP) samples in one Dr.Jit array (at most 2^32 - 1 entries), and the film
    takes FILM_BYTES per pixel of memory. ``where`` names it (default --resolution)."""
    where = where or f"--resolution {width} {height}"
    pixels = width * height
    per_pass = min(spp, PASS_SPP)
    if pixels * per_pass >= UINT32:
        raise DiffradError(
            f"{where}: {pixels:,} pixels x {per_pass} samples in a "
            "render pass exceed Dr.Jit's 2^32 entries per array; lower the film size or --spp"
        )
    available = available_memory()
    if available is not None and pixels * FILM_BYTES > available:
        raise DiffradError(
            f"{where}: the film needs about "
            f"{pixels * FILM_BYTES / 2**30:.1f} GB, more than the {available / 2**30:.1f} GB "
            "of memory available"
        )


def _vector(text: str, name: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise DiffradError(f"--lookat {name} {text!r}: expected x,y,z")
    return values


def _solve_report(solution: str) -> dict:
    """The report.json that ``diffrad solve`` wrote beside the solution ({} if none)."""
    folder = solution if os.path.isdir(solution) else os.path.dirname(solution)
    try:
        with open(os.path.join(folder, "report.json")) as fh:
            report = json.load(fh)
    except (OSError, ValueError):
        return {}
    return report if isinstance(report, dict) else {}


def follow_solve(args, patches, report: dict) -> None:
    """Unless given explicitly, --final-gather (and with a gather, --spp) as the solve rendered
    its image, or as its --quality preset sets them when it rendered none; --direct as the
    solve rendered (else auto)."""
    rendered = report.get("render")
    if args.direct is None:
        solved = rendered.get("direct") if isinstance(rendered, dict) else None
        args.direct = solved if solved in DIRECT_CHOICES else "auto"
    if args.final_gather is not None:
        return
    if isinstance(rendered, dict):
        gather = int(rendered.get("final_gather") or 0)
        args.final_gather = gather if args.eye_pass != "mitsuba" else 0
        if args.spp is None:  # the gather's, or the coatings' (None: the film's)
            args.spp = rendered.get("spp")
    elif report.get("quality") in QUALITY:
        apply_gather(args, patches, report["quality"])
    else:
        args.final_gather = 0


def _load(args):
    """(patches, radiosity, terms, scene path, the solved scene or None, --spp as given) of
    SOLUTION_DIR, with the options the solve sets filled in (``follow_solve``)."""
    folder = args.solution if os.path.isdir(args.solution) else os.path.dirname(args.solution)
    set_variant(args.variant)
    with reading(folder or "."):  # (a solve committing into it meanwhile waits)
        check_member(folder or ".", SOLUTION_FILE)  # the solution must be its report's
        patches, radiosity, scene_path = load_solution(args.solution)
        terms = SolutionTerms.from_arrays(load_extras(args.solution))
        report = _solve_report(args.solution)
    explicit_spp = args.spp
    follow_solve(args, patches, report)
    # The scene that load_solution loaded for its Mitsuba objects is the file's, sensors and
    # all: loading it again cost the staircase seconds.
    original = patches.mitsuba_owner
    if original is None and os.path.isfile(scene_path):
        original = load_mitsuba(scene_path)
    return patches, radiosity, terms, scene_path, original, explicit_spp


def run(args) -> int:
    if args.views:
        return run_views(args)
    for flag, given in (("--workers", args.workers), ("--scheduler", args.scheduler)):
        if given:
            raise DiffradError(f"{flag}: renders the views of --views FILE on a cluster; one "
                               "image renders in this process")  # fmt: skip
    if not args.out.lower().endswith(".exr"):
        raise DiffradError(f"--out {args.out}: must end in .exr")
    if args.lookat and args.sensor_from:
        raise DiffradError("--lookat and --sensor-from exclude each other")
    png = args.out[:-4] + ".png"
    error_png, error_exr = args.out[:-4] + ".error.png", args.out[:-4] + ".error.exr"
    estimate = not args.no_error_estimate
    confirm_overwrite([args.out, png] + ([error_png, error_exr] if estimate else []),
                      args.overwrite)  # fmt: skip
    check_writable_file(args.out, "--out")
    patches, radiosity, terms, scene_path, original, _ = _load(args)
    if args.lookat:
        origin, target, up = (
            _vector(t, n) for t, n in zip(args.lookat, ("ORIGIN", "TARGET", "UP"), strict=True)
        )
        _check_view(origin, target, up)
        if args.resolution:
            width, height = args.resolution
        elif original is not None and original.sensors():
            width, height = (int(x) for x in original.sensors()[0].film().size())
        else:
            width, height = 256, 256
        _check_film(width, height, args.spp or 64)
        source = mi.load_dict(
            {
                "type": "perspective",
                "fov": args.fov,
                "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up),
                "film": {
                    "type": "hdrfilm",
                    "width": width,
                    "height": height,
                    "rfilter": {"type": "gaussian"},
                },  # fmt: skip
                "sampler": {"type": "independent", "sample_count": args.spp or 64},
            }
        )
    elif args.resolution:
        raise DiffradError("--resolution: applies to --lookat (a scene's sensor has its film)")
    elif args.sensor_from:
        source = load_mitsuba(args.sensor_from)
    elif original is not None:
        source = original
    else:
        raise DiffradError(
            f"{scene_path} (the solved scene) is gone: pass --sensor-from SCENE.xml or --lookat"
        )
    sensors = [source] if isinstance(source, mi.Sensor) else source.sensors()
    film = sensors[args.sensor].film().size() if args.sensor < len(sensors) else (0, 0)
    images = 3 if estimate else 1  # the image and its error estimate's two
    check_free_space(os.path.dirname(args.out) or ".", images * image_bytes(*film), "--out")
    t = time.perf_counter()
    view = {"sensor": args.sensor, "smooth": not args.flat, "final_gather": args.final_gather,
            "max_bounces": args.max_bounces, "eye_pass": args.eye_pass,
            "direct": args.direct}  # fmt: skip
    image, samples = render(patches, radiosity, source, spp=args.spp, seed=args.seed, **view,
                            show_progress=not args.quiet, adaptive=args.adaptive or None,
                            return_samples=True)  # fmt: skip
    seconds = time.perf_counter() - t
    write_image(args.out, png, image)
    gather = f" with final gather {args.final_gather}" if args.final_gather else ""
    spread = ""
    if args.adaptive and samples.sum() == image_spp(args, sensors) * samples.size:
        spread = f", uniform (adaptive from {MIN_ADAPTIVE_SPP} spp)"
    elif args.adaptive:  # (the pilot's samples, the rest of the budget, are not in the image)
        spread = (f", adaptive: {int(samples.min())}-{int(samples.max())} samples per pixel "
                  f"(median {int(np.median(samples))})")  # fmt: skip
    print(f"rendered{gather} in {seconds:.2f} s{spread}: {args.out}, {png}")
    if estimate:  # the solve's noise draw and coarse solutions, seen from this view
        spp = image_spp(args, sensors)
        err = image_error(patches, radiosity, terms, source, view=view, spp=spp, image=image,
                          samples=samples)  # fmt: skip
        notes = "".join(f"; {n}" for n in err.notes)
        if err.error_image is None:
            print(f"no error estimate of the image{notes}")
        else:
            write_error(error_png, error_exr, err.error_image)
            shares = ", ".join(f"{k} {v:.2e}" for k, v in err.terms.items())
            print(f"estimated relative MSE {err.image_rel_mse:.2e} ({shares}{notes}): {error_png}")
    elif args.overwrite:  # an earlier render's estimate of this file is stale now
        for stale in (error_png, error_exr):
            with contextlib.suppress(FileNotFoundError):
                os.remove(stale)
    return 0


VIEWS_REPORT = "views.json"


def run_views(args) -> int:
    """``--views FILE``: every view of FILE from one solution, in one process: the scene
    traced and the integrators built once, each view rendered with its own sensor and the
    same seed (so view k is the image a plain render of that camera gives), written into
    --out DIR in place (each file atomically, views.json with the times last)."""
    for flag, given in (("--lookat", args.lookat), ("--sensor-from", args.sensor_from),
                        ("--resolution", args.resolution), ("--sensor", args.sensor)):  # fmt: skip
        if given:
            raise DiffradError(f"--views and {flag} exclude each other (a view file sets each "
                               "camera)")  # fmt: skip
    if args.out.lower().endswith((".exr", ".png")):
        raise DiffradError(f"--out {args.out}: with --views, a folder for the images")
    t0 = time.perf_counter()
    patches, radiosity, _, scene_path, original, explicit_spp = _load(args)
    base = original.sensors()[0] if original is not None and original.sensors() else None
    views = load_views(args.views, base)
    spps = [explicit_spp or v.spp or args.spp or int(v.sensor.sampler().sample_count())
            for v in views]  # fmt: skip
    for view, spp in zip(views, spps, strict=True):
        _check_film(*(int(x) for x in view.sensor.film().size()), spp, where=view.label)
    names = [n for v in views for n in (f"{v.name}.exr", f"{v.name}.png")]
    pixels = sum(image_bytes(*(int(x) for x in v.sensor.film().size())) for v in views)
    outputs = OutputSet(args.out, names, overwrite=args.overwrite, report=VIEWS_REPORT,
                        staged=False)  # fmt: skip
    with outputs:
        outputs.check_free_space(pixels)
        options = {"smooth": not args.flat, "final_gather": args.final_gather,
                   "max_bounces": args.max_bounces, "eye_pass": args.eye_pass,
                   "direct": args.direct}  # fmt: skip
        with cluster_client_from_args(args) as client:
            if client is not None and args.adaptive:
                raise DiffradError("--adaptive: renders in this process (not on --workers)")
            if client is not None:
                return _views_on(
                    client, args, patches, views, spps, options, outputs, scene_path, t0
                )
        t_setup = time.perf_counter()
        solution_view = SolutionView(patches, radiosity, views[0].sensor, **options)
        dr.sync_thread()
        setup = time.perf_counter() - t_setup
        load = t_setup - t0
        print(f"{len(views)} views of {scene_path}: loaded in {load:.2f} s, scene built in "
              f"{setup:.2f} s", flush=True)  # fmt: skip
        rows = []
        for k, (view, spp) in enumerate(zip(views, spps, strict=True)):
            t = time.perf_counter()
            image = solution_view.render(view.sensor, spp=spp, seed=args.seed,
                                         show_progress=not args.quiet, desc=f"view {k}",
                                         adaptive=args.adaptive or None)  # fmt: skip
            seconds = time.perf_counter() - t
            exr, png = outputs.path(f"{view.name}.exr"), outputs.path(f"{view.name}.png")
            write_image(exr, png, image)
            rows.append(_view_row(k, view, spp, outputs, {"seconds": seconds}))
        report = _views_report(args, options, solution_view.eye_pass, rows, load, setup, t0)
        outputs.commit(report)
    print(
        f"rendered {len(views)} views in {report['seconds']['total']:.2f} s (setup {setup:.2f} s, "
        f"{report['seconds']['views'] / len(views):.2f} s per view): {args.out}/"
    )
    return 0


def _views_on(client, args, patches, views, spps, options, outputs, scene_path, t0) -> int:
    """``--views`` with ``--workers``/``--scheduler``: one task per view on the cluster, each
    worker writing its images (``_render._distributed``); views.json as in this process, with
    each view's worker and the workers' set-up beside its seconds."""
    solution_file = (os.path.join(args.solution, SOLUTION_FILE) if os.path.isdir(args.solution)
                     else args.solution)  # fmt: skip
    stamps = (file_stamp(solution_file), file_stamp(args.views))
    tasks = [
        ViewTask(
            solution=os.path.abspath(args.solution),
            views_file=os.path.abspath(args.views),
            index=k,
            spp=spp,
            seed=args.seed,
            exr=os.path.abspath(outputs.path(f"{view.name}.exr")),
            png=os.path.abspath(outputs.path(f"{view.name}.png")),
            variant=args.variant,
            options=options,
            stamps=stamps,
        )  # fmt: skip
        for k, (view, spp) in enumerate(zip(views, spps, strict=True))
    ]
    load = time.perf_counter() - t0
    print(f"{len(views)} views of {scene_path} on the cluster", flush=True)
    done = render_views_on(client, tasks, show_progress=not args.quiet)
    missing = [t.exr for t in tasks if not (os.path.isfile(t.exr) and os.path.isfile(t.png))]
    if missing:  # (workers that do not share this file system wrote elsewhere)
        raise DiffradError(f"--out {args.out}: the workers' images are not there ({missing[0]}"
                           f"{' and more' if len(missing) > 1 else ''}): the workers must "
                           "share this file system")  # fmt: skip
    rows = [
        _view_row(k, view, spp, outputs, row)
        for k, (view, spp, row) in enumerate(zip(views, spps, done, strict=True))
    ]
    eye_pass = choose_eye_pass(patches, options["eye_pass"], options["final_gather"])
    report = _views_report(args, options, eye_pass, rows, load,
                           sum(r["setup_s"] for r in done), t0)  # fmt: skip
    report["workers"] = sorted({r["worker"] for r in rows})
    outputs.commit(report)
    print(f"rendered {len(views)} views in {report['seconds']['total']:.2f} s on "
          f"{len(report['workers'])} worker(s): {args.out}/")  # fmt: skip
    return 0


def _view_row(k: int, view, spp: int, outputs, measured: dict) -> dict:
    """views.json's row of view ``k`` (``measured``: its seconds, and on a cluster its
    worker and set-up), printed as it comes."""
    width, height = (int(x) for x in view.sensor.film().size())
    where = f" on {measured['worker']}" if "worker" in measured else ""
    print(f"view {k}: {width}x{height} at {spp} spp in {measured['seconds']:.2f} s{where}: "
          f"{outputs.final(view.name + '.exr')}", flush=True)  # fmt: skip
    return {"view": k, "label": view.label, "exr": f"{view.name}.exr", "png": f"{view.name}.png",
            "width": width, "height": height, "spp": spp, **measured}  # fmt: skip


def _views_report(args, options: dict, eye_pass: str, rows: list, load: float, setup: float,
                  t0: float) -> dict:  # fmt: skip
    """views.json: the solution, the options, the seconds per part and the views' rows."""
    return {"solution": os.path.abspath(args.solution), "views_file": args.views,
            "seed": args.seed, **options, "eye_pass": eye_pass,
            "seconds": {"load": load, "setup": setup,
                        "views": sum(r["seconds"] for r in rows),
                        "total": time.perf_counter() - t0},
            "views": rows}  # fmt: skip
