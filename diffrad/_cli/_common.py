"""What every command shares: the one-line-error parser, typed arguments, the option groups
(each declared once), the form-factor cache, timing, and never overwriting without asking."""

from __future__ import annotations

import argparse
import inspect
import math
import os
import sys
import time
import warnings

import drjit as dr
import numpy as np

from .._core import _imageio as io
from .._core._compare import write_error_png
from .._core._errors import DiffradError
from .._formfactors._cache import (
    cache_inputs,
    default_cache_dir,
    inputs_key,
    load_cached,
    store_cached,
)
from .._formfactors._compute import FORM_FACTOR_METHODS, compute_form_factors, effective_options
from .._formfactors._direct import DEFAULT_LIGHT_SAMPLES, compute_direct_light
from .._patches._mesh import PATCH_BUDGET, check_budget
from .._render._eyepass import choose_eye_pass, lit_by_sky_only
from .._render._passes import PASS_SPP
from .._render._pixel_direct import DIRECT_CHOICES
from ._presets import DEFAULT_QUALITY, QUALITY, quality

# Rays traced per stage at the defaults, whatever the patch count: F holds at most one entry
# per ray (12-28 bytes each with its indices, per colour channel), so this bounds memory at
# about 1 GB and keeps an artist's scene of half a million patches to seconds per stage.
# A Cornell box at any preset is far below it (13440 patches x 1024 rays = 1.4e7).
RAY_BUDGET = 1 << 25
LIGHT_BUDGET = 1 << 24  # shadow rays per emitter
MIN_RAYS = 32  # the fewest form-factor rays or light samples per patch a budget leaves


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage block
        raise DiffradError(f"{self.prog}: {message}")


def int_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def positive_int(text: str) -> int:
    value = int_arg(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be a positive integer")
    return value


def nonneg_int(text: str) -> int:
    value = int_arg(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} must be >= 0")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{value} must be a positive finite number")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def open_unit_float(text: str) -> float:
    """A relative tolerance: a number in (0, 1). At 1 or above the start already meets it
    (``--tol 2`` stopped after one sweep as "converged", B 47-100% low)."""
    value = _number(text)
    if not 0 < value < 1:  # NaN too
        raise argparse.ArgumentTypeError(f"{value} must be a number in (0, 1)")
    return value


def relative_jump(text: str) -> float:
    """A jump |a - b| relative to the mean (a + b) / 2 of non-negative a, b: in (0, 2), since
    |a - b| <= a + b; at 2 or above no jump could exceed it."""
    value = _number(text)
    if not 0 < value < 2:
        raise argparse.ArgumentTypeError(
            f"{value} must be a number in (0, 2): a jump between non-negative values is at "
            "most twice their mean"
        )
    return value


UINT32 = 1 << 32  # seeds and loop counters (bounces, gather rays) are 32-bit in Dr.Jit


def uint32_int(text: str) -> int:
    """A seed or a loop count: an integer in [0, 2^32), Dr.Jit's and Mitsuba's unsigned 32-bit
    range (a larger --seed wrapped around silently, --max-bounces failed inside Dr.Jit)."""
    value = int_arg(text)
    if not 0 <= value < UINT32:
        raise argparse.ArgumentTypeError(f"{value} must be an integer in [0, 2^32)")
    return value


# Render passes of PASS_SPP samples (``_render._passes``) have distinct seeds across renders
# for up to 2^16 passes: beyond that more samples repeat another seed's, and the list of
# passes alone ran out of memory at --spp 1e11.
MAX_SPP = PASS_SPP << 16


def spp_count(text: str) -> int:
    value = positive_int(text)
    if value > MAX_SPP:
        raise argparse.ArgumentTypeError(
            f"{value} must be at most {MAX_SPP} (2^16 render passes of {PASS_SPP})"
        )
    return value


def patch_budget(text: str) -> int | str:
    try:
        return check_budget(text)
    except DiffradError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--patches ")) from None


def depth(text: str) -> int:
    value = int_arg(text)
    if value < -1 or value == 0 or value >= 1 << 31:  # Mitsuba's max_depth is a 32-bit int
        raise argparse.ArgumentTypeError(
            f"{value}: use -1 (unbounded) or a positive depth below 2^31"
        )
    return value


def ff_methods() -> list[str]:
    return list(FORM_FACTOR_METHODS)


def form_factor_options(args) -> tuple[str, dict]:
    """The chosen form-factor method and the options it takes, from the command line."""
    method = args.ff_method
    if method not in FORM_FACTOR_METHODS:
        raise DiffradError(f"--form-factors {method!r}: choose one of {', '.join(ff_methods())}")
    accepted = inspect.signature(FORM_FACTOR_METHODS[method]).parameters
    given = {"rays": args.rays, "seed": args.seed, "resolution": args.resolution,
             "samples": args.samples, "shadow_rays": args.shadow_rays,
             "tol": getattr(args, "link_tol", None),
             "mirror_world": False if args.no_mirror_world else None,
             "max_bounces": getattr(args, "max_bounces", None)}  # fmt: skip
    for name, value in given.items():
        # --rays and --seed have other uses; --max-bounces steers eye rays and direct light.
        if (
            value is not None
            and name not in accepted
            and name not in ("rays", "seed", "max_bounces")
        ):
            flag = {"mirror_world": "--no-mirror-world", "tol": "--link-tol"}.get(
                name, "--" + name.replace("_", "-")
            )
            raise DiffradError(f"{flag} does not apply to --form-factors {method}")
    return method, {k: v for k, v in given.items() if k in accepted and v is not None}


def add_scene_options(p) -> None:
    """Patches and form factors: what ``solve``, ``form-factors`` and ``fit`` build."""
    p.add_argument(
        "--max-edge",
        type=positive_float,
        metavar="H",
        help="longest patch edge in scene units (default: the --quality preset's, a fraction "
        "of the scene diagonal)",
    )
    p.add_argument(
        "--patches",
        type=patch_budget,
        default="auto",
        metavar="N|auto|off",
        help="patch budget: N merges triangles far below the target area (total area / N) "
        "into connected patches of similar normal and splits larger ones (without "
        f"--max-edge) to about N patches; auto (default): merge toward {PATCH_BUDGET} only "
        "where a scene has more patches at --max-edge; off: never merge",
    )
    p.add_argument(
        "--rays",
        type=positive_int,
        metavar="N",
        help="form-factor rays per patch (default: the --quality preset's; fewer when "
        f"patches x rays would exceed {RAY_BUDGET})",
    )
    p.add_argument(
        "--form-factors",
        dest="ff_method",
        default="raytrace",
        metavar="METHOD",
        help="form-factor method: " + ", ".join(ff_methods()) + " (default: raytrace)",
    )
    p.add_argument(
        "--resolution",
        type=positive_int,
        metavar="R",
        help="grid resolution of the hemicube, hemisphere and single-plane methods",
    )
    p.add_argument(
        "--samples",
        type=positive_int,
        metavar="N",
        help="source sample points per patch pair of the disk method; point pairs per link "
        "of the hierarchical method",
    )
    p.add_argument(
        "--link-tol",
        dest="link_tol",
        type=open_unit_float,
        metavar="T",
        help="hierarchical method: refine a link while the radiosity it may carry wrongly "
        "exceeds T times the scene's mean (default 0.003)",
    )
    p.add_argument(
        "--shadow-rays",
        type=positive_int,
        metavar="N",
        help="shadow rays per patch pair of the analytic method",
    )
    presets = "; ".join(
        f"{name}: {q.describe()}" + (", the default" if name == DEFAULT_QUALITY else "")
        for name, q in QUALITY.items()
    )
    p.add_argument(
        "--quality",
        choices=tuple(QUALITY),
        default=DEFAULT_QUALITY,
        help=f"preset for --max-edge, --rays and solve's --final-gather and --spp ({presets}); "
        "explicit options win",
    )
    p.add_argument(
        "--seed", type=uint32_int, default=0, metavar="S", help="random seed (default: 0)"
    )
    p.add_argument(
        "--approximate-bsdf",
        action="store_true",
        help="use a non-diffuse BSDF's diffuse albedo (with a warning) instead of keeping "
        "the shape as a specular object",
    )
    p.add_argument(
        "--no-mirror-world",
        action="store_true",
        help="specular objects only block form-factor rays (default: rays continue "
        "through mirrors and glass to the diffuse patch they reach; raytrace only)",
    )


def add_light_options(p) -> None:
    p.add_argument(
        "--light-samples",
        type=positive_int,
        metavar="N",
        help="shadow-ray points per patch for point, spot, directional and environment "
        f"emitters (default: {DEFAULT_LIGHT_SAMPLES}, fewer above "
        f"{LIGHT_BUDGET // DEFAULT_LIGHT_SAMPLES} patches: {LIGHT_BUDGET} in all)",
    )


def add_max_bounces(p, ray: str = "a form-factor or eye ray") -> None:
    p.add_argument(
        "--max-bounces",
        type=uint32_int,
        metavar="N",
        help=f"specular bounces {ray} may take (default: 32)",
    )


def add_cache_options(p) -> None:
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="form-factor cache, keyed by geometry and form-factor settings "
        "(default: $XDG_CACHE_HOME/diffrad/form-factors)",
    )
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")


def add_run_options(p, *, variant: bool = True) -> None:
    if variant:
        p.add_argument(
            "--variant",
            default="llvm_ad_rgb",
            metavar="V",
            help="Mitsuba variant: llvm_ad_rgb (CPU, default) or cuda_ad_rgb (GPU)",
        )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_eye_pass_options(p, gather_default: str) -> None:
    p.add_argument(
        "--final-gather",
        type=uint32_int,
        default=None,
        metavar="N",
        help="at each eye ray's first diffuse hit, gather the solution with N cosine rays "
        "(and N shadow rays to the emitters) instead of showing the patch; 0: off (default: "
        f"{gather_default})",
    )
    p.add_argument(
        "--eye-pass",
        choices=("auto", "diffrad", "mitsuba"),
        default="auto",
        help="who traces eye rays through specular objects and coatings: diffrad's "
        "BSDF-sampled chains or Mitsuba's path tracer on the derived scene (next-event "
        "estimation at rough objects; no --final-gather); auto (default): Mitsuba's when an "
        "object is rough or glossy and there is no final gather, except for coatings in a "
        "scene lit by the sky alone",
    )
    p.add_argument(
        "--direct",
        choices=DIRECT_CHOICES,
        default=None,
        help="which emitters' direct light is drawn at each pixel by shadow rays, sharp, "
        "instead of shown per patch as the solve found it: auto point, spot and directional "
        "lights (exact) and, from 512 spp on, a sky sampled where its patch saw it; pixel "
        "every emitter; patch none (the fastest, blurred at shadow edges); diffrad's eye pass "
        "only (default: auto; render: as the solve rendered)",
    )


def confirm_overwrite(paths: list[str], overwrite: bool) -> None:
    """Nothing a user wrote is replaced without --overwrite or a 'y' at an interactive prompt."""
    existing = [p for p in paths if os.path.exists(p)]
    if not existing or overwrite:
        return
    if sys.stdin.isatty() and sys.stderr.isatty():
        answer = input(f"diffrad: overwrite {', '.join(existing)}? [y/N] ").strip().lower()
        if answer in ("y", "yes"):
            return
    raise DiffradError(f"{existing[0]} exists; pass --overwrite to replace it")


def write_image(exr: str, png: str, image) -> None:
    """The linear EXR and its sRGB PNG preview, creating the folder if needed."""
    parent = os.path.dirname(exr)
    if parent:
        os.makedirs(parent, exist_ok=True)
    io.write_exr(exr, image)
    io.write_png(png, image)


def write_error(png: str, exr: str, error) -> None:
    """An estimated per-pixel relative squared error: false colour (as ``compare
    --error-image`` draws a measured one) and its values as a grey EXR."""
    write_error_png(png, error)
    io.write_exr(exr, np.repeat(np.asarray(error, np.float32)[..., None], 3, axis=-1))


class Timer:
    def __init__(self):
        self.times: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def stage(self, name: str, fn, *args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        dr.sync_thread()  # Dr.Jit is asynchronous: finish the work before reading the clock
        # A stage run again (adaptive refinement's rounds) adds to its time.
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t
        return out

    def total(self) -> dict:
        return {**self.times, "total": time.perf_counter() - self._t0}


def apply_quality(args, scene) -> None:
    """Fill --max-edge from the --quality preset unless given explicitly or --patches N sets
    it (--rays waits for the patch count: ``apply_budget``)."""
    preset = quality(args.quality)
    if args.max_edge is None and not isinstance(getattr(args, "patches", None), int):
        args.max_edge = scene.extent / preset.edge_fraction


def apply_gather(args, patches, preset: str) -> None:
    """Fill --final-gather (and, with it, --spp) from the ``preset`` unless given explicitly:
    the preset's gather where diffrad's eye pass renders, none where Mitsuba's does
    (--eye-pass mitsuba, or auto with rough or glossy objects where next-event estimation
    pays); where diffrad's pass samples split BSDFs' coatings, no gather and the preset's
    coating spp, or, lit by one sky drawn at the pixel, its sky spp and sky gather."""
    if args.final_gather is not None:
        return
    q = quality(preset)
    args.final_gather = 0
    if args.eye_pass != "mitsuba" and choose_eye_pass(patches, args.eye_pass, 0) == "diffrad":
        if patches.glossy:  # coatings are sampled per eye sample: spp, not a gather
            if args.spp is None:
                args.spp = q.coating_spp
                if q.sky_spp is not None and sky_at_pixel(args, patches):
                    args.spp, args.sky_rays = q.sky_spp, q.sky_rays
                    args.final_gather = q.sky_gather
        elif q.final_gather:
            args.final_gather = q.final_gather
            if args.spp is None:
                args.spp = q.spp


def sky_at_pixel(args, patches) -> bool:
    """Whether the image will draw the scene's one sky at the pixel (``_pixel_direct``): lit by
    it alone, and --direct not patch."""
    one = len(patches.environments) == 1 and lit_by_sky_only(patches)
    return one and getattr(args, "direct", None) != "patch"


def budget_rays(rays: int, patches: int) -> int:
    """``rays`` per patch, capped so that ``patches`` patches trace at most ``RAY_BUDGET``
    rays in all (never below ``MIN_RAYS``)."""
    return min(rays, max(MIN_RAYS, RAY_BUDGET // max(patches, 1)))


def apply_budget(args, patches) -> None:
    """Fill --rays (the --quality preset's, for the final gather in use: ``apply_gather``
    first) and --light-samples unless given explicitly, each capped so that the stage traces
    at most its budget of rays over all patches."""
    n = max(patches.n, 1)
    if args.rays is None:
        rays = getattr(args, "sky_rays", None)  # the patches carry the indirect light only
        if rays is None:
            rays = quality(args.quality).rays_for(getattr(args, "final_gather", None) or 0)
        args.rays = budget_rays(rays, n)
        if args.rays < rays:  # said, not silent: fewer rays are more noise
            warnings.warn(
                f"--rays {args.rays} per patch, not the --quality preset's {rays}: the ray "
                f"budget of {RAY_BUDGET:,} rays over {n:,} patches (give --rays to choose)",
                stacklevel=1,
            )
    if getattr(args, "light_samples", 0) is None:
        args.light_samples = min(DEFAULT_LIGHT_SAMPLES, max(MIN_RAYS, LIGHT_BUDGET // n))


def direct_light(args, patches, timer, show):
    """Patches with the direct irradiance of the scene's non-area emitters (if it has any)."""
    if not patches.lights:
        return patches
    bounces = (
        {} if getattr(args, "max_bounces", None) is None else {"max_bounces": args.max_bounces}
    )
    return timer.stage(
        "direct_light", compute_direct_light, patches, samples=args.light_samples,
        seed=args.seed, show_progress=show, **bounces,
    )  # fmt: skip


def form_factors(args, patches, method, options, timer, show):
    """Form factors from the cache (keyed by geometry and settings) or computed; (ff, cached)."""
    cache_dir = None if args.no_cache else (args.cache or default_cache_dir())
    # The key includes the method's defaults: a changed default must not reuse old results.
    # The entry records these inputs: one copied under another key is recomputed.
    inputs = cache_inputs(patches, method, effective_options(method, options))
    key = inputs_key(inputs)
    ff = load_cached(cache_dir, key, expect=inputs) if cache_dir else None
    if ff is not None:
        timer.times["form_factors"] = 0.0
        return ff, True
    ff = timer.stage(
        "form_factors", compute_form_factors, patches, method=method, show_progress=show, **options
    )
    if cache_dir:
        store_cached(cache_dir, key, ff, inputs=inputs)  # warns if it cannot
    return ff, False
