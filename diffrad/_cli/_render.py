"""``diffrad render``: a saved solution from a new viewpoint, without solving."""

from __future__ import annotations

import json
import math
import os
import time

import mitsuba as mi

from .._core._errors import DiffradError
from .._core._variant import set_variant
from .._render._pixel_direct import DIRECT_CHOICES
from .._render._view import render
from .._scene._load import load_mitsuba
from .._solvers._saved import SOLUTION_FILE, load_solution
from ._common import (
    add_eye_pass_options,
    add_max_bounces,
    add_run_options,
    apply_gather,
    confirm_overwrite,
    nonneg_int,
    positive_float,
    positive_int,
    write_image,
)
from ._outputs import check_free_space, check_member, check_writable_file
from ._presets import QUALITY


def add_parser(sub) -> None:
    p = sub.add_parser(
        "render",
        help="re-render a saved solution from a new viewpoint (no solve)",
        description="Render DIR/solution.npz of a previous 'diffrad solve' from the original "
        "scene's sensor, from another scene file's sensor, or from a look-at camera.",
    )
    p.add_argument("solution", metavar="SOLUTION_DIR", help="output directory of diffrad solve")
    p.add_argument("--out", required=True, metavar="FILE.exr", help="output EXR (PNG beside it)")
    p.add_argument("--sensor-from", metavar="SCENE.xml", help="take the sensor from this file")
    p.add_argument("--sensor", type=nonneg_int, default=0, metavar="I", help="sensor index")
    p.add_argument(
        "--lookat", nargs=3, metavar=("ORIGIN", "TARGET", "UP"),
        help="perspective camera; each argument is x,y,z",
    )  # fmt: skip
    p.add_argument("--fov", type=positive_float, default=39.3077, help="field of view, degrees")
    p.add_argument(
        "--resolution", nargs=2, type=positive_int, metavar=("W", "H"),
        help="film size for --lookat (default: the original film's, else 256 256)",
    )  # fmt: skip
    p.add_argument(
        "--spp",
        type=positive_int,
        metavar="N",
        help="samples per pixel (default: the solve's with its final gather, else the film's)",
    )
    p.add_argument("--flat", action="store_true", help="flat-shaded patches")
    add_eye_pass_options(
        p,
        "the solve's: its final gather and spp, or its --quality preset's when it rendered "
        "no image",
    )
    add_max_bounces(p, "an eye ray")
    p.add_argument("--seed", type=nonneg_int, default=0, metavar="S", help="random seed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE.exr")
    add_run_options(p)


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


def run(args) -> int:
    if not args.out.lower().endswith(".exr"):
        raise DiffradError(f"--out {args.out}: must end in .exr")
    if args.lookat and args.sensor_from:
        raise DiffradError("--lookat and --sensor-from exclude each other")
    png = args.out[:-4] + ".png"
    confirm_overwrite([args.out, png], args.overwrite)
    check_writable_file(args.out, "--out")
    if os.path.isdir(args.solution):  # a solve's folder: its solution must be its report's
        check_member(args.solution, SOLUTION_FILE)
    set_variant(args.variant)
    patches, radiosity, scene_path = load_solution(args.solution)
    follow_solve(args, patches, _solve_report(args.solution))
    original = load_mitsuba(scene_path) if os.path.isfile(scene_path) else None
    if args.lookat:
        origin, target, up = (
            _vector(t, n) for t, n in zip(args.lookat, ("ORIGIN", "TARGET", "UP"), strict=True)
        )
        if args.resolution:
            width, height = args.resolution
        elif original is not None and original.sensors():
            width, height = (int(x) for x in original.sensors()[0].film().size())
        else:
            width, height = 256, 256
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
    # Room for the float32 EXR and the 8-bit PNG, uncompressed: 15 bytes per pixel.
    check_free_space(os.path.dirname(args.out) or ".", int(film[0]) * int(film[1]) * 15, "--out")
    t = time.perf_counter()
    image = render(patches, radiosity, source, sensor=args.sensor, spp=args.spp,
                   smooth=not args.flat, seed=args.seed, final_gather=args.final_gather,
                   max_bounces=args.max_bounces, eye_pass=args.eye_pass, direct=args.direct,
                   show_progress=not args.quiet)  # fmt: skip
    seconds = time.perf_counter() - t
    write_image(args.out, png, image)
    gather = f" with final gather {args.final_gather}" if args.final_gather else ""
    print(f"rendered{gather} in {seconds:.2f} s: {args.out}, {png}")
    return 0
