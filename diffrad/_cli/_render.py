"""``diffrad render``: a saved solution from a new viewpoint, without solving."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import time

import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._memory import available_memory
from .._core._variant import set_variant
from .._render._error import SolutionTerms, image_error
from .._render._passes import PASS_SPP
from .._render._pixel_direct import DIRECT_CHOICES
from .._render._view import render
from .._scene._load import load_mitsuba
from .._solvers._saved import SOLUTION_FILE, load_extras, load_solution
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
from ._outputs import check_free_space, check_member, check_writable_file, image_bytes, reading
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
        help="write no FILE.error.png / .exr (the estimated error: 6 renders at 1/32 of the "
        "samples, with the noise and coarse solution the solve saved)",
    )
    add_run_options(p)


# The film's peak memory per pixel: the growth of a render's peak RSS, measured 95-110 bytes
# per pixel from 256^2 to 512^2 and 768^2 pixels (the patch view at 64 spp, an 8-ray gather
# at 4 spp): Mitsuba's film (RGBA and weight, float32), the passes' float64 sum and the
# float32 image.
FILM_BYTES = 128
# Up at an angle theta to the view direction sets the roll through the float32 cross product
# up x d, whose rounding (u32 = 6e-8 relative) turns the roll by about u32 / sin(theta): at
# sin(theta) >= 1e-3 that is <= 6e-5 rad, under a pixel of a 10,000-pixel film at the
# default 39 degree fov (6.9e-5 rad); nearer parallel the roll is rounding, at 0 undefined.
MIN_UP_SINE = 1e-3
FLOAT32 = np.finfo(np.float32)


def fov_degrees(text: str) -> float:
    """A perspective field of view in (0, 180) degrees, as Mitsuba stores it (float32) and
    with tan(fov / 2) a normal float32 (0 and 180 have no finite camera; Mitsuba takes
    180 - 1e-8 as 180, and 1e-40 as 0)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    stored = float(np.float32(value)) if math.isfinite(value) else math.nan
    half = math.tan(math.radians(stored) / 2) if 0 < stored < 180 else math.nan
    if not FLOAT32.tiny <= half <= FLOAT32.max:  # NaN too
        raise argparse.ArgumentTypeError(f"{value} must be a field of view in (0, 180) degrees")
    return value


def _text(v) -> str:
    return ",".join(f"{x:g}" for x in v)


def _check_view(origin, target, up) -> None:
    """Refuse a look-at that defines no view, as Mitsuba's float32 transform would see it:
    origin = target (no direction), up of zero length or parallel to the view direction (no
    roll: the image was all black, exit 0), or coordinates beyond float32."""
    with np.errstate(over="ignore"):  # a coordinate beyond float32 becomes inf: refused below
        o, t, u = (np.asarray(v, dtype=np.float32).astype(np.float64) for v in (origin, target, up))
    if not all(np.all(np.isfinite(v)) for v in (o, t, u)):
        raise DiffradError("--lookat: coordinates beyond float32's range (3.4e38)")
    d = t - o
    length, up_length = float(np.linalg.norm(d)), float(np.linalg.norm(u))
    if not FLOAT32.tiny <= length <= FLOAT32.max:
        raise DiffradError(
            f"--lookat: ORIGIN {_text(origin)} and TARGET {_text(target)} must be distinct "
            "points (no view direction)"
        )
    if not FLOAT32.tiny <= up_length <= FLOAT32.max:
        raise DiffradError(f"--lookat: UP {_text(up)} must be a nonzero vector")
    sine = float(np.linalg.norm(np.cross(d / length, u / up_length)))
    if not sine >= MIN_UP_SINE:
        raise DiffradError(
            f"--lookat: UP {_text(up)} is parallel to the view direction TARGET - ORIGIN (sine of "
            f"their angle {sine:.2g} < {MIN_UP_SINE:g}): it sets no roll"
        )


def _check_film(width: int, height: int, spp: int) -> None:
    """Refuse a film that cannot be rendered: one render pass holds width x height x
    min(spp, PASS_SPP) samples in one Dr.Jit array (at most 2^32 - 1 entries), and the film
    takes FILM_BYTES per pixel of memory."""
    pixels = width * height
    per_pass = min(spp, PASS_SPP)
    if pixels * per_pass >= UINT32:
        raise DiffradError(
            f"--resolution {width} {height}: {pixels:,} pixels x {per_pass} samples in a "
            "render pass exceed Dr.Jit's 2^32 entries per array; lower --resolution or --spp"
        )
    available = available_memory()
    if available is not None and pixels * FILM_BYTES > available:
        raise DiffradError(
            f"--resolution {width} {height}: the film needs about "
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


def run(args) -> int:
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
    folder = args.solution if os.path.isdir(args.solution) else os.path.dirname(args.solution)
    set_variant(args.variant)
    with reading(folder or "."):  # (a solve committing into it meanwhile waits)
        check_member(folder or ".", SOLUTION_FILE)  # the solution must be its report's
        patches, radiosity, scene_path = load_solution(args.solution)
        terms = SolutionTerms.from_arrays(load_extras(args.solution))
        report = _solve_report(args.solution)
    follow_solve(args, patches, report)
    original = load_mitsuba(scene_path) if os.path.isfile(scene_path) else None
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
    image = render(patches, radiosity, source, spp=args.spp, seed=args.seed, **view,
                   show_progress=not args.quiet)  # fmt: skip
    seconds = time.perf_counter() - t
    write_image(args.out, png, image)
    gather = f" with final gather {args.final_gather}" if args.final_gather else ""
    print(f"rendered{gather} in {seconds:.2f} s: {args.out}, {png}")
    if estimate:  # the solve's noise draw and coarse solutions, seen from this view
        spp = args.spp or sensors[args.sensor].sampler().sample_count()
        err = image_error(patches, radiosity, terms, source, view=view, spp=spp, image=image)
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
