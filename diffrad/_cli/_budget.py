"""Checks of a run's size before the work: patches, rays and peak memory estimated before
subdividing (``_patches._estimate``), and the bytes its outputs will take on disk."""

from __future__ import annotations

import sys

from .._core._errors import DiffradError
from .._core._memory import available_memory
from .._patches._estimate import estimate_run
from ._common import budget_rays
from ._outputs import image_bytes
from ._presets import quality

GB = 1 << 30
SHOW_ABOVE = 4 * GB  # the estimate is printed from this size on (smaller runs say nothing)


def check_run_size(args, scene) -> None:
    """Estimate the run at the options given (``args.run_estimate``, for the report) and
    refuse it in one line, naming the options to change, where its modelled peak memory
    exceeds the memory available. The rays are as ``apply_budget`` will choose them: the
    preset's (at most its larger count), capped by the ray budget."""
    preset = quality(args.quality)

    def rays(n: int) -> int:
        if args.rays is not None:
            return args.rays
        wanted = max(preset.rays, preset.plain_rays or 0)
        return budget_rays(wanted, n)

    est = estimate_run(scene, max_edge=args.max_edge, budget=args.patches, rays=rays)
    args.run_estimate = {
        "patches_estimated": est.patches,
        "rays_estimated": est.rays,
        "peak_bytes_estimated": est.peak_bytes,
    }
    available = available_memory()
    text = (
        f"about {est.patches:,} patches ({est.triangles:,} before merging) at {est.rays} rays "
        f"each, an estimated {est.peak_bytes / GB:.1f} GB of peak memory"
    )
    if available is not None and est.peak_bytes > available:
        edge = f"--max-edge {args.max_edge:g}" if args.max_edge is not None else "--patches"
        raise DiffradError(
            f"{edge}: {text}, more than the {available / GB:.1f} GB available; use a larger "
            "--max-edge, --patches N or fewer --rays"
        )
    if est.peak_bytes > SHOW_ABOVE and not args.quiet:
        print(f"diffrad: {text}", file=sys.stderr)


def output_bytes(patches, sensor) -> int:
    """An upper bound of the bytes the solve's outputs take: the image and its estimated
    error as float32 EXR and 8-bit PNG (uncompressed), the patch mesh and the saved solution
    (their arrays uncompressed, twice for the PLY's per-face attributes). Frames are not
    counted (their number follows the solve)."""
    arrays = sum(
        getattr(patches, name).nbytes
        for name in (
            "vertices",
            "faces",
            "patch_tri",
            "area",
            "normal",
            "reflectance",
            "emission",
            "tri_shape",
            "tri_front",
            "tri_back",
            "patch_side",
        )  # fmt: skip
    )
    lights = len(patches.lights)
    # solution and PLY, with B and the error estimate's arrays (3 of B's size and 3 per light)
    total = 3 * arrays + patches.n * 3 * 8 * (2 + 3 + 3 * lights)
    if sensor is not None:  # the image and the error estimate's (as large again)
        total += 2 * image_bytes(*sensor.film().size())
    return int(total)
