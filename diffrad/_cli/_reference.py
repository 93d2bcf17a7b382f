"""``diffrad reference``: Mitsuba's path tracer on the same scene file."""

from __future__ import annotations

import os
import time

from .._core._errors import DiffradError
from .._core._variant import set_variant
from .._render._view import render_reference
from .._scene._load import load_mitsuba
from ._common import (
    add_run_options,
    confirm_overwrite,
    depth,
    nonneg_int,
    spp_count,
    uint32_int,
    write_image,
)
from ._outputs import check_free_space, check_writable_file, image_bytes


def add_parser(sub) -> None:
    p = sub.add_parser(
        "reference",
        help="path-traced reference of a scene (Mitsuba's path integrator)",
        description="Render the scene with Mitsuba's path tracer from its own sensor and film. "
        "Writes FILE.exr and a PNG preview beside it.",
    )
    p.add_argument("scene", help="Mitsuba 3 XML scene file")
    p.add_argument("--spp", type=spp_count, required=True, metavar="N", help="samples/pixel")
    p.add_argument("--out", required=True, metavar="FILE.exr", help="output EXR")
    p.add_argument(
        "--max-depth", type=depth, default=-1, metavar="D", help="path depth (-1: unbounded)"
    )
    p.add_argument("--sensor", type=nonneg_int, default=0, metavar="I", help="sensor index")
    p.add_argument("--seed", type=uint32_int, default=1 << 20, metavar="S", help="random seed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing FILE.exr")
    add_run_options(p)


def run(args) -> int:
    if not args.out.lower().endswith(".exr"):
        raise DiffradError(f"--out {args.out}: must end in .exr")
    png = args.out[:-4] + ".png"
    confirm_overwrite([args.out, png], args.overwrite)
    check_writable_file(args.out, "--out")
    set_variant(args.variant)
    # The path tracer handles more than radiosity does: load the file as Mitsuba would.
    mi_scene = load_mitsuba(args.scene)
    if 0 <= args.sensor < len(mi_scene.sensors()):  # (render_reference names a bad index)
        width, height = (int(x) for x in mi_scene.sensors()[args.sensor].film().size())
        check_free_space(os.path.dirname(args.out) or ".", image_bytes(width, height), "--out")
    t = time.perf_counter()
    image = render_reference(
        mi_scene, spp=args.spp, max_depth=args.max_depth, sensor=args.sensor, seed=args.seed,
        show_progress=not args.quiet,
    )  # fmt: skip
    seconds = time.perf_counter() - t
    write_image(args.out, png, image)
    print(f"{args.spp} spp in {seconds:.2f} s: {args.out}, {png}")
    return 0
