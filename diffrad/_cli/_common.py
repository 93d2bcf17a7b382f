"""What every command shares: the one-line-error parser, typed arguments (the library's
checks, ``_pipeline._checks``, after the text is parsed), the option groups (each declared
once), the ``Settings`` a command line makes, and never overwriting without asking."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from .._core import _imageio as io
from .._core._compare import write_error_png
from .._core._errors import DiffradError, OptionError, OptionWarning
from .._core._timing import Timer
from .._formfactors._compute import FORM_FACTOR_METHODS, compute_form_factors
from .._formfactors._direct import DEFAULT_LIGHT_SAMPLES
from .._patches._mesh import PATCH_BUDGET
from .._pipeline import _checks
from .._pipeline._checks import MAX_SPP, UINT32
from .._pipeline._policy import (
    LIGHT_BUDGET,
    MIN_RAYS,
    RAY_BUDGET,
    budget_rays,
    light_samples_for,
    max_edge_for,
    rays_for,
    view_for,
)
from .._pipeline._presets import DEFAULT_QUALITY, QUALITY
from .._pipeline._run import cached_form_factors, lit_patches
from .._pipeline._settings import FORM_FACTOR_OPTIONS, Settings
from .._render._pixel_direct import DIRECT_CHOICES

# Also what other commands and the tests take from here.
__all__ = ["LIGHT_BUDGET", "MAX_SPP", "MIN_RAYS", "RAY_BUDGET", "UINT32", "Timer",
           "budget_rays", "compute_form_factors"]  # fmt: skip

# Settings whose flag is not "--" and the name with dashes (switches that turn them off).
FLAGS = {
    "mirror_world": "--no-mirror-world",
    "render": "--no-render",
    "smooth": "--flat",
    "error_estimate": "--no-error-estimate",
}


def flag_of(parameter: str) -> str:
    return FLAGS.get(parameter, "--" + parameter.replace("_", "-"))


def in_flags(exc: OptionError | OptionWarning) -> str:
    """A library error or warning about a setting, naming the command line's flag."""
    return exc.with_flag(flag_of(exc.parameter))


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage block
        raise DiffradError(f"{self.prog}: {message}")


def _typed(convert, check, kind: str | None = None):
    """An argparse type: the text converted, then the library's check of the value;
    ``kind`` names what the text should have been where it does not convert."""

    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            what = kind or ("an integer" if convert is int else "a number")
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        try:
            return check("value", value)
        except OptionError as exc:  # the flag is argparse's to name
            raise argparse.ArgumentTypeError(exc.unnamed()) from None

    parse.__name__ = check.__name__
    return parse


int_arg = _typed(int, lambda _, value: value)
positive_int = _typed(int, _checks.positive_int)
nonneg_int = _typed(int, _checks.nonneg_int)
uint32_int = _typed(int, _checks.uint32_int)
spp_count = _typed(int, _checks.spp_count)
positive_float = _typed(float, _checks.positive_float)
open_unit_float = _typed(float, _checks.open_unit_float)
relative_jump = _typed(float, _checks.relative_jump)
patch_budget = _typed(str, _checks.patch_budget)
error_target = _typed(
    lambda t: t if t in ("quality", "off") else float(t), _checks.target, "a number, quality or off"
)


def depth(text: str) -> int:
    value = int_arg(text)
    if value < -1 or value == 0 or value >= 1 << 31:  # Mitsuba's max_depth is a 32-bit int
        raise argparse.ArgumentTypeError(
            f"{value}: use -1 (unbounded) or a positive depth below 2^31"
        )
    return value


def ff_methods() -> list[str]:
    return list(FORM_FACTOR_METHODS)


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


def settings_from_args(args, fields=None) -> Settings:
    """The library ``Settings`` of a command line: the options it has (of ``fields`` only,
    where a command's option of the same name means something else); the rest default."""
    names = {"ff_method": "form_factors"}
    switches = {"no_mirror_world": "mirror_world", "no_render": "render", "flat": "smooth",
                "no_error_estimate": "error_estimate"}  # fmt: skip
    given = {}
    for name in Settings.__dataclass_fields__:
        if hasattr(args, name):
            given[name] = getattr(args, name)
    for arg, name in names.items():
        if hasattr(args, arg):
            given[name] = getattr(args, arg)
    for arg, name in switches.items():
        if hasattr(args, arg):
            given[name] = not getattr(args, arg)
    if fields is not None:
        given = {k: v for k, v in given.items() if k in fields}
    return Settings(**given)


def cache_of(args):
    """The ``cache`` argument of ``solve_scene``: off, a folder or the user cache."""
    return False if args.no_cache else (args.cache or True)


# Steps of the library's policy for commands that run the stages themselves (``fit``,
# ``form-factors``, ``render``): each fills what the options left open.
def apply_quality(args, scene) -> None:
    """Fill --max-edge from the --quality preset unless given explicitly or --patches N sets
    it (--rays waits for the patch count: ``apply_budget``)."""
    args.max_edge = max_edge_for(
        Settings(quality=args.quality, max_edge=args.max_edge,
                 patches=getattr(args, "patches", "auto")), scene)  # fmt: skip


def apply_gather(args, patches, preset: str) -> None:
    """Fill --final-gather (and with it --spp) from the ``preset`` unless given explicitly
    (``_pipeline._policy.view_for``)."""
    if args.final_gather is not None:
        return
    chosen = Settings(quality=preset, spp=args.spp, eye_pass=args.eye_pass,
                      direct=getattr(args, "direct", None))  # fmt: skip
    args.final_gather, args.spp, sky_rays = view_for(chosen, patches)
    if sky_rays is not None:
        args.sky_rays = sky_rays


def apply_budget(args, patches) -> None:
    """Fill --rays (the --quality preset's, for the final gather in use: ``apply_gather``
    first) and --light-samples unless given explicitly, each capped by its ray budget."""
    chosen = Settings(quality=args.quality, rays=args.rays,
                      final_gather=getattr(args, "final_gather", None))  # fmt: skip
    args.rays = rays_for(chosen, patches, preset_rays=getattr(args, "sky_rays", None))
    if getattr(args, "light_samples", 0) is None:
        args.light_samples = light_samples_for(chosen, patches)


def form_factor_options(args) -> tuple[str, dict]:
    """The chosen form-factor method and the options it takes, from the command line."""
    s = settings_from_args(args, fields=("form_factors", "rays", "seed", "max_bounces",
                                         *FORM_FACTOR_OPTIONS))  # fmt: skip
    return s.form_factors, s.form_factor_options()


def direct_light(args, patches, timer, show):
    """Patches with the direct irradiance of the scene's non-area emitters (if it has any)."""
    chosen = Settings(light_samples=args.light_samples, seed=args.seed,
                      max_bounces=getattr(args, "max_bounces", None))  # fmt: skip
    return lit_patches(patches, chosen, timer=timer, show_progress=show)


def form_factors(args, patches, method, options, timer, show):
    """Form factors from the cache (keyed by geometry and settings) or computed; (ff, cached)."""
    return cached_form_factors(patches, method, options, cache=cache_of(args), timer=timer,
                               show_progress=show)  # fmt: skip
