"""The ``diffrad`` command line. Bad input ends in one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings

from .._core._errors import DiffradError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage block
        raise DiffradError(f"{self.prog}: {message}")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _positive_int(text: str) -> int:
    value = _int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be a positive integer")
    return value


def _nonneg_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} must be >= 0")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{value} must be a positive finite number")
    return value


def _depth(text: str) -> int:
    value = _int(text)
    if value < -1 or value == 0:
        raise argparse.ArgumentTypeError(f"{value}: use -1 (unbounded) or a positive depth")
    return value


def _ff_methods() -> list[str]:
    from .._formfactors._compute import FORM_FACTOR_METHODS

    return list(FORM_FACTOR_METHODS)


def _ff_options(args) -> tuple[str, dict]:
    """The chosen form-factor method and the options it takes, from the command line."""
    import inspect

    from .._formfactors._compute import FORM_FACTOR_METHODS

    method = args.ff_method
    if method not in FORM_FACTOR_METHODS:
        raise DiffradError(f"--form-factors {method!r}: choose one of {', '.join(_ff_methods())}")
    accepted = inspect.signature(FORM_FACTOR_METHODS[method]).parameters
    given = {"rays": args.rays, "seed": args.seed, "resolution": args.resolution,
             "samples": args.samples, "shadow_rays": args.shadow_rays,
             "mirror_world": False if args.no_mirror_world else None,
             "max_bounces": args.max_bounces}  # fmt: skip
    for name, value in given.items():
        if value is not None and name not in accepted and name not in ("rays", "seed"):
            flag = "--no-mirror-world" if name == "mirror_world" else "--" + name.replace("_", "-")
            raise DiffradError(f"{flag} does not apply to --form-factors {method}")
    return method, {k: v for k, v in given.items() if k in accepted and v is not None}


def _add_common(p, *, geometry: bool = True, variant: bool = True):
    if geometry:
        p.add_argument(
            "--max-edge",
            type=_positive_float,
            metavar="H",
            help="longest patch edge in scene units (default: scene diagonal / 16, or the "
            "--quality preset's)",
        )
        p.add_argument(
            "--rays",
            type=_positive_int,
            metavar="N",
            help="form-factor rays per patch (default: 1024, or the --quality preset's)",
        )
        p.add_argument(
            "--form-factors",
            dest="ff_method",
            default="raytrace",
            metavar="METHOD",
            help="form-factor method: " + ", ".join(_ff_methods()) + " (default: raytrace)",
        )
        p.add_argument(
            "--resolution",
            type=_positive_int,
            metavar="R",
            help="grid resolution of the hemicube, hemisphere and single-plane methods",
        )
        p.add_argument(
            "--samples",
            type=_positive_int,
            metavar="N",
            help="source sample points per patch pair of the disk method",
        )
        p.add_argument(
            "--shadow-rays",
            type=_positive_int,
            metavar="N",
            help="shadow rays per patch pair of the analytic method",
        )
        p.add_argument(
            "--quality",
            choices=("draft", "medium", "high"),
            default="medium",
            help="preset for --max-edge and --rays (draft: diag/16, 128 rays; medium: diag/16, "
            "1024 rays, the default; high: diag/32, 1024 rays); explicit options win",
        )
        p.add_argument(
            "--seed", type=_nonneg_int, default=0, metavar="S", help="random seed (default: 0)"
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
        p.add_argument(
            "--max-bounces",
            type=_nonneg_int,
            metavar="N",
            help="specular bounces a form-factor or eye ray may take (default: 32)",
        )
    if variant:
        p.add_argument(
            "--variant",
            default="llvm_ad_rgb",
            metavar="V",
            help="Mitsuba variant: llvm_ad_rgb (CPU, default) or cuda_ad_rgb (GPU)",
        )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _add_eye_pass_options(p) -> None:
    p.add_argument(
        "--final-gather",
        type=_nonneg_int,
        default=0,
        metavar="N",
        help="at each eye ray's first diffuse hit, gather the solution with N cosine rays "
        "(and N shadow rays to the emitters) instead of showing the patch (default: 0, off)",
    )
    p.add_argument(
        "--eye-pass",
        choices=("auto", "diffrad", "mitsuba"),
        default="auto",
        help="who traces eye rays through specular objects: diffrad's BSDF-sampled chains "
        "or Mitsuba's path tracer on the derived scene (next-event estimation at rough "
        "objects; no --final-gather); auto (default): Mitsuba's when an object is rough or "
        "glossy and there is no final gather",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="diffrad",
        description="Differentiable radiosity for Mitsuba 3 scenes of diffuse surfaces and "
        "area lights, with mirrors and glass by ray tracing: form factors, solve, render, and "
        "comparison with Mitsuba's path tracer.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser(
        "solve",
        help="solve a scene and render it from its own sensor",
        description="Solve B = E + rho F B and write DIR/report.json, DIR/radiosity.exr, "
        "DIR/radiosity.png and DIR/patches.ply.",
    )
    s.add_argument("scene", help="Mitsuba 3 XML scene file")
    s.add_argument("--out", required=True, metavar="DIR", help="output directory")
    _add_common(s)
    s.add_argument(
        "--solver",
        default="jacobi",
        choices=("jacobi", "gauss-seidel", "direct", "southwell", "progressive"),
        help="jacobi (default), block gauss-seidel, direct (dense float64, small scenes), "
        "southwell (relax the largest residual), or progressive (shooting, form factors "
        "traced on the fly: O(n) memory)",
    )
    s.add_argument(
        "--frames",
        type=_positive_int,
        metavar="K",
        help="write DIR/frames/ images every K iterations (progressive: every K shots, with "
        "and without the ambient term)",
    )
    s.add_argument(
        "--ambient",
        choices=("cohen", "open", "none"),
        default="open",
        help="progressive: ambient term for display: 'open' (default) is Cohen et al.'s 1988 "
        "term corrected for the light that escapes an open scene (equal in closed scenes); "
        "'cohen' is the original",
    )
    s.add_argument(
        "--overshoot",
        choices=("none", "gather", "ambient"),
        default="none",
        help="progressive: over-relaxation of each shot",
    )
    s.add_argument(
        "--tol",
        type=_positive_float,
        default=1e-6,
        metavar="T",
        help="stop at relative residual max|B_new - B| / max|E| <= T (default: 1e-6)",
    )
    s.add_argument(
        "--max-iter",
        type=_positive_int,
        default=1000,
        metavar="K",
        help="iteration cap (default: 1000)",
    )
    s.add_argument(
        "--precision",
        default="float32",
        choices=("float32", "float64"),
        help="iterative solver precision (default: float32)",
    )
    s.add_argument(
        "--spp", type=_positive_int, metavar="N", help="samples per pixel (default: the film's)"
    )
    s.add_argument(
        "--sensor", type=_nonneg_int, default=0, metavar="I", help="sensor index (default: 0)"
    )
    s.add_argument(
        "--flat", action="store_true", help="flat-shaded patches instead of Gouraud (smooth)"
    )
    _add_eye_pass_options(s)
    s.add_argument("--no-render", action="store_true", help="solve only; write no image")
    s.add_argument(
        "--cache",
        metavar="DIR",
        help="form-factor cache, keyed by geometry and form-factor settings "
        "(default: $XDG_CACHE_HOME/diffrad/form-factors)",
    )
    s.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    s.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    s.add_argument("--overwrite", action="store_true", help="replace existing outputs in DIR")

    f = sub.add_parser(
        "form-factors",
        help="shape-level form-factor matrix",
        description="Print F_GH = (1/A_G) sum_{i in G} A_i sum_{j in H} F_ij for all shapes "
        "G, H. Works on scenes without emitters or sensors.",
    )
    f.add_argument("scene", help="Mitsuba 3 XML scene file")
    _add_common(f)
    f.add_argument("--json", action="store_true", help="print JSON instead of a table")

    r = sub.add_parser(
        "reference",
        help="path-traced reference of a scene (Mitsuba's path integrator)",
        description="Render the scene with Mitsuba's path tracer from its own sensor and film. "
        "Writes FILE.exr and a PNG preview beside it.",
    )
    r.add_argument("scene", help="Mitsuba 3 XML scene file")
    r.add_argument("--spp", type=_positive_int, required=True, metavar="N", help="samples/pixel")
    r.add_argument("--out", required=True, metavar="FILE.exr", help="output EXR")
    r.add_argument(
        "--max-depth", type=_depth, default=-1, metavar="D", help="path depth (-1: unbounded)"
    )
    r.add_argument("--sensor", type=_nonneg_int, default=0, metavar="I", help="sensor index")
    r.add_argument("--seed", type=_nonneg_int, default=1 << 20, metavar="S", help="random seed")
    r.add_argument("--overwrite", action="store_true", help="replace an existing FILE.exr")
    _add_common(r, geometry=False)

    v = sub.add_parser(
        "render",
        help="re-render a saved solution from a new viewpoint (no solve)",
        description="Render DIR/solution.npz of a previous 'diffrad solve' from the original "
        "scene's sensor, from another scene file's sensor, or from a look-at camera.",
    )
    v.add_argument("solution", metavar="SOLUTION_DIR", help="output directory of diffrad solve")
    v.add_argument("--out", required=True, metavar="FILE.exr", help="output EXR (PNG beside it)")
    v.add_argument("--sensor-from", metavar="SCENE.xml", help="take the sensor from this file")
    v.add_argument("--sensor", type=_nonneg_int, default=0, metavar="I", help="sensor index")
    v.add_argument(
        "--lookat", nargs=3, metavar=("ORIGIN", "TARGET", "UP"),
        help="perspective camera; each argument is x,y,z",
    )  # fmt: skip
    v.add_argument("--fov", type=_positive_float, default=39.3077, help="field of view, degrees")
    v.add_argument(
        "--resolution", nargs=2, type=_positive_int, metavar=("W", "H"),
        help="film size for --lookat (default: the original film's, else 256 256)",
    )  # fmt: skip
    v.add_argument("--spp", type=_positive_int, metavar="N", help="samples per pixel")
    v.add_argument("--flat", action="store_true", help="flat-shaded patches")
    _add_eye_pass_options(v)
    v.add_argument(
        "--max-bounces",
        type=_nonneg_int,
        metavar="N",
        help="specular bounces an eye ray may take (default: 32)",
    )
    v.add_argument("--seed", type=_nonneg_int, default=0, metavar="S", help="random seed")
    v.add_argument("--overwrite", action="store_true", help="replace an existing FILE.exr")
    _add_common(v, geometry=False)

    from ._fit import add_fit_parser  # imports this module's helpers: import late

    add_fit_parser(sub)

    c = sub.add_parser(
        "compare",
        help="error of an image against a reference",
        description="Relative MSE mean((a-b)^2/(b^2+eps)) with eps=1e-2, RMSE and mean "
        "relative error mean(|a-b|/(|b|+eps)) of A against the reference B.",
    )
    c.add_argument("a", metavar="A.exr", help="test image")
    c.add_argument("b", metavar="B.exr", help="reference image")
    c.add_argument("--json", action="store_true", help="print JSON")
    c.add_argument("--error-image", metavar="FILE.png", help="write a false-colour error image")
    c.add_argument("--overwrite", action="store_true", help="replace an existing error image")
    return parser


def _confirm_overwrite(paths: list[str], overwrite: bool) -> None:
    """Nothing a user wrote is replaced without --overwrite or a 'y' at an interactive prompt."""
    existing = [p for p in paths if os.path.exists(p)]
    if not existing or overwrite:
        return
    if sys.stdin.isatty() and sys.stderr.isatty():
        answer = input(f"diffrad: overwrite {', '.join(existing)}? [y/N] ").strip().lower()
        if answer in ("y", "yes"):
            return
    raise DiffradError(f"{existing[0]} exists; pass --overwrite to replace it")


def _write_image(exr: str, png: str, image) -> None:
    """The linear EXR and its sRGB PNG preview, creating the folder if needed."""
    from .._core import _imageio as io

    parent = os.path.dirname(exr)
    if parent:
        os.makedirs(parent, exist_ok=True)
    io.write_exr(exr, image)
    io.write_png(png, image)


class _Timer:
    def __init__(self):
        self.times: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def stage(self, name: str, fn, *args, **kwargs):
        import drjit as dr

        t = time.perf_counter()
        out = fn(*args, **kwargs)
        dr.sync_thread()  # Dr.Jit is asynchronous: finish the work before reading the clock
        self.times[name] = time.perf_counter() - t
        return out

    def total(self) -> dict:
        return {**self.times, "total": time.perf_counter() - self._t0}


def _apply_quality(args, scene) -> None:
    """Fill --max-edge and --rays from the --quality preset unless given explicitly."""
    from ._presets import quality

    preset = quality(args.quality)
    if args.max_edge is None:
        args.max_edge = scene.extent / preset.edge_fraction
    if args.rays is None:
        args.rays = preset.rays


def _form_factors(args, patches, method, options, timer, show):
    """Form factors from the cache (keyed by geometry and settings) or computed; (ff, cached)."""
    from .._formfactors._cache import default_cache_dir, geometry_key, load_cached, store_cached
    from .._formfactors._compute import compute_form_factors, effective_options

    cache_dir = None if args.no_cache else (args.cache or default_cache_dir())
    # The key includes the method's defaults: a changed default must not reuse old results.
    key = geometry_key(patches, method, effective_options(method, options))
    ff = load_cached(cache_dir, key) if cache_dir else None
    if ff is not None:
        timer.times["form_factors"] = 0.0
        return ff, True
    ff = timer.stage(
        "form_factors", compute_form_factors, patches, method=method, show_progress=show, **options
    )
    if cache_dir:
        store_cached(cache_dir, key, ff)
    return ff, False


def _cmd_solve(args) -> int:
    from .._core import _imageio as io
    from .._core._variant import set_variant
    from .._formfactors._cache import (
        SOLUTION_FILE,
        save_solution,
    )
    from .._patches._mesh import make_patches
    from .._render._eyepass import check_eye_pass
    from .._render._view import render
    from .._scene._load import load_scene
    from .._solvers._solve import solve
    from ._presets import quality
    from ._report import solve_report

    out = args.out
    files = {
        "report": os.path.join(out, "report.json"),
        "patches": os.path.join(out, "patches.ply"),
        "solution": os.path.join(out, SOLUTION_FILE),
    }
    if not args.no_render:
        files["exr"] = os.path.join(out, "radiosity.exr")
        files["png"] = os.path.join(out, "radiosity.png")
    if os.path.exists(out) and not os.path.isdir(out):
        raise DiffradError(f"--out {out}: exists and is not a directory")
    _confirm_overwrite(list(files.values()), args.overwrite)
    timer = _Timer()
    variant = set_variant(args.variant)
    show = not args.quiet
    scene = timer.stage("load", load_scene, args.scene, max_edge=args.max_edge,
                        edge_fraction=quality(args.quality).edge_fraction,
                        approximate_bsdf=args.approximate_bsdf)  # fmt: skip
    _apply_quality(args, scene)
    check_eye_pass(args.eye_pass, args.final_gather)  # before the expensive stages
    if not args.no_render:  # check the sensor before the expensive stages
        if not scene.sensors:
            raise DiffradError(f"{args.scene}: the scene has no sensor (pass --no-render)")
        if args.sensor >= len(scene.sensors):
            raise DiffradError(
                f"--sensor {args.sensor}: the scene has {len(scene.sensors)} sensor(s)"
            )
    patches = timer.stage("patches", make_patches, scene, max_edge=args.max_edge)
    method, ff_options = _ff_options(args)
    if args.frames and args.no_render:
        raise DiffradError("--frames needs images: drop --no-render")
    frame_dir = os.path.join(out, "frames")

    # How every image of this run is rendered (frames and the final one alike).
    view = {"sensor": args.sensor, "spp": args.spp, "smooth": not args.flat, "seed": args.seed,
            "final_gather": args.final_gather, "max_bounces": args.max_bounces,
            "eye_pass": args.eye_pass}  # fmt: skip

    def write_frame(name: str, radiosity) -> None:
        os.makedirs(frame_dir, exist_ok=True)
        img = render(patches, radiosity, scene.mi_scene, **view, show_progress=False)
        io.write_exr(os.path.join(frame_dir, name + ".exr"), img)
        io.write_png(os.path.join(frame_dir, name + ".png"), img)

    cached = False
    if args.solver == "progressive":
        if method != "raytrace":
            raise DiffradError(
                "--solver progressive traces its own rays: use --form-factors raytrace"
            )
        from .._solvers._progressive import progressive

        def shot_frame(frame):
            write_frame(f"shot_{frame.shots:06d}", frame.radiosity)
            write_frame(f"shot_{frame.shots:06d}_ambient", frame.with_ambient)

        ambient = {"cohen": True, "open": "open", "none": False}[args.ambient]
        overshoot = {"none": False, "gather": "gather", "ambient": "ambient"}[args.overshoot]
        ff = None
        solution = timer.stage(
            "solve", progressive, patches, tol=args.tol, max_shots=args.max_iter * patches.n,
            rays=args.rays, seed=args.seed, overshoot=overshoot, ambient=ambient,
            frames=args.frames, callback=shot_frame if args.frames else None,
            mirror_world=not args.no_mirror_world, show_progress=show,
            **({} if args.max_bounces is None else {"max_bounces": args.max_bounces}),
        )  # fmt: skip
    else:
        ff, cached = _form_factors(args, patches, method, ff_options, timer, show)
        solution = timer.stage(
            "solve", solve, patches, ff, method=args.solver, tol=args.tol,
            max_iter=args.max_iter, precision=args.precision, show_progress=show,
            frames=args.frames,
            callback=(lambda k, b: write_frame(f"iteration_{k:05d}", b)) if args.frames else None,
        )  # fmt: skip
    if solution.status == "no_emission":
        warnings.warn("the scene emits nothing: the radiosity is zero everywhere", stacklevel=1)
    elif solution.status != "converged":
        warnings.warn(
            f"{args.solver} stopped at --max-iter {args.max_iter} with relative residual "
            f"{solution.residual:.3g} > --tol {args.tol}",
            stacklevel=1,
        )
    os.makedirs(out, exist_ok=True)
    if not args.no_render:
        image = timer.stage(
            "render", render, patches, solution.radiosity, scene.mi_scene, **view,
            show_progress=show,
        )  # fmt: skip
        io.write_exr(files["exr"], image)
        io.write_png(files["png"], image)
    io.write_ply(files["patches"], patches, solution.radiosity)
    save_solution(files["solution"], patches, solution.radiosity, scene_path=args.scene)
    report = solve_report(
        scene_path=args.scene,
        variant=variant,
        patches=patches,
        ff=ff,
        solution=solution,
        options={"tol": args.tol, "max_iter": args.max_iter, "precision": args.precision},
        timings=timer.total(),
        outputs=files,
    )
    report["form_factors"]["cached"] = cached
    if not args.no_render:
        report["render"] = {k: view[k] for k in ("spp", "smooth", "final_gather", "eye_pass",
                                                 "max_bounces")}  # fmt: skip
    with open(files["report"], "w") as fh:
        json.dump(report, fh, indent=2)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        s = report["solver"]
        print(
            f"{patches.n} patches, {report['form_factors']['method']} {ff_options}; "
            f"{s['method']}: {s['iterations']} "
            f"iterations, residual {s['residual']:.2e}; {report['timings_s']['total']:.2f} s"
        )
        for key, path in files.items():
            print(f"  {key:8s} {path}")
    return 0


def _cmd_form_factors(args) -> int:
    from .._core._variant import set_variant
    from .._formfactors._compute import compute_form_factors
    from .._patches._mesh import make_patches
    from .._scene._load import load_scene
    from ._presets import quality

    set_variant(args.variant)
    scene = load_scene(args.scene, max_edge=args.max_edge,
                       edge_fraction=quality(args.quality).edge_fraction,
                       approximate_bsdf=args.approximate_bsdf)  # fmt: skip
    _apply_quality(args, scene)
    patches = make_patches(scene, max_edge=args.max_edge)
    method, ff_options = _ff_options(args)
    ff = compute_form_factors(patches, method=method, show_progress=not args.quiet, **ff_options)
    matrix = ff.grouped(patches)
    ids = list(patches.shape_ids)
    if args.json:
        print(
            json.dumps(
                {
                    "groups": ids,
                    "matrix": matrix.tolist(),
                    "row_sums": matrix.sum(axis=1).tolist(),
                    "patches": patches.n,
                    "method": ff.method,
                    **ff.options,
                }
            )
        )
        return 0
    width = max(8, *(len(i) for i in ids))
    print(" " * width + "".join(f"{i[:10]:>11s}" for i in ids))
    for i, row in zip(ids, matrix, strict=True):
        print(f"{i:<{width}s}" + "".join(f"{v:11.5f}" for v in row))
    return 0


def _cmd_reference(args) -> int:
    from .._core._variant import set_variant
    from .._render._view import render_reference
    from .._scene._load import load_mitsuba

    if not args.out.lower().endswith(".exr"):
        raise DiffradError(f"--out {args.out}: must end in .exr")
    png = args.out[:-4] + ".png"
    _confirm_overwrite([args.out, png], args.overwrite)
    set_variant(args.variant)
    # The path tracer handles more than radiosity does: load the file as Mitsuba would.
    mi_scene = load_mitsuba(args.scene)
    t = time.perf_counter()
    image = render_reference(
        mi_scene, spp=args.spp, max_depth=args.max_depth, sensor=args.sensor, seed=args.seed,
        show_progress=not args.quiet,
    )  # fmt: skip
    seconds = time.perf_counter() - t
    _write_image(args.out, png, image)
    print(f"{args.spp} spp in {seconds:.2f} s: {args.out}, {png}")
    return 0


def _vector(text: str, name: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise DiffradError(f"--lookat {name} {text!r}: expected x,y,z")
    return values


def _cmd_render(args) -> int:
    from .._core._variant import set_variant
    from .._formfactors._cache import load_solution
    from .._render._view import render
    from .._scene._load import load_mitsuba

    if not args.out.lower().endswith(".exr"):
        raise DiffradError(f"--out {args.out}: must end in .exr")
    if args.lookat and args.sensor_from:
        raise DiffradError("--lookat and --sensor-from exclude each other")
    png = args.out[:-4] + ".png"
    _confirm_overwrite([args.out, png], args.overwrite)
    set_variant(args.variant)
    import mitsuba as mi

    patches, radiosity, scene_path = load_solution(args.solution)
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
    t = time.perf_counter()
    image = render(patches, radiosity, source, sensor=args.sensor, spp=args.spp,
                   smooth=not args.flat, seed=args.seed, final_gather=args.final_gather,
                   max_bounces=args.max_bounces, eye_pass=args.eye_pass,
                   show_progress=not args.quiet)  # fmt: skip
    seconds = time.perf_counter() - t
    _write_image(args.out, png, image)
    print(f"rendered in {seconds:.2f} s: {args.out}, {png}")
    return 0


def _cmd_compare(args) -> int:
    from .._core._compare import compare_images, error_image, write_error_png
    from .._core._imageio import read_exr

    if args.error_image:
        _confirm_overwrite([args.error_image], args.overwrite)
    a, b = read_exr(args.a), read_exr(args.b)
    if a.shape != b.shape:
        raise DiffradError(
            f"{args.a} is {a.shape[1]}x{a.shape[0]}, {args.b} is {b.shape[1]}x{b.shape[0]}"
        )
    err = compare_images(a, b)
    if args.error_image:
        write_error_png(args.error_image, error_image(a, b))
    if args.json:
        print(json.dumps(err.as_dict()))
    else:
        print(
            f"relative MSE {err.relative_mse:.4e} (eps {err.epsilon:g}), RMSE {err.rmse:.4e}, "
            f"mean relative error {err.mean_relative_error:.4e}"
        )
    return 0


def _cmd_fit(args) -> int:
    from ._fit import cmd_fit

    return cmd_fit(args)


_COMMANDS = {
    "fit": _cmd_fit,
    "solve": _cmd_solve,
    "form-factors": _cmd_form_factors,
    "reference": _cmd_reference,
    "render": _cmd_render,
    "compare": _cmd_compare,
}


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"diffrad: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    warnings.showwarning = _show_warning
    try:
        args = build_parser().parse_args(argv)
        return _COMMANDS[args.command](args)
    except DiffradError as exc:
        msg = str(exc)
        print(msg if msg.startswith("diffrad") else f"diffrad: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # output piped into e.g. head, which stopped reading
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("diffrad: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print("diffrad: out of memory (try a larger --max-edge or fewer --rays)", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug, not bad input: still one line unless asked for more
        if os.environ.get("DIFFRAD_DEBUG"):
            raise
        first = (str(exc).strip().splitlines() or [""])[0]
        print(
            f"diffrad: internal error: {type(exc).__name__}: {first} "
            "(set DIFFRAD_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
