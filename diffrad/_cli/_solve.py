"""``diffrad solve``: a scene solved, rendered from its sensor and reported."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import tempfile
import warnings
from io import StringIO

import numpy as np

from .._core import _imageio as io
from .._core._errors import DiffradError
from .._core._memory import peak_memory_bytes
from .._core._variant import set_variant
from .._formfactors._arealight import DEFAULT_AREA_SAMPLES, area_light_irradiance
from .._patches._mesh import make_patches
from .._patches._refine import split_with_parents
from .._render._camera import seen_patches
from .._render._error import (
    SolutionTerms,
    cheap_plain_view,
    image_error,
    shape_sigma,
    solution_terms,
)
from .._render._eyepass import check_eye_pass
from .._render._target import plan_for_target
from .._render._view import render
from .._scene._load import load_scene
from .._solvers._adaptive import DEFAULT_GRADIENT, min_area_for, refinement_marks
from .._solvers._progressive import progressive
from .._solvers._saved import SOLUTION_FILE, save_solution
from .._solvers._solution import DEFAULT_MAX_ITER
from .._solvers._solve import SOLVERS, solve
from ._budget import check_run_size, output_bytes
from ._common import (
    Parser,
    Timer,
    add_cache_options,
    add_eye_pass_options,
    add_light_options,
    add_max_bounces,
    add_run_options,
    add_scene_options,
    apply_budget,
    apply_gather,
    apply_quality,
    direct_light,
    form_factor_options,
    form_factors,
    nonneg_int,
    open_unit_float,
    positive_int,
    relative_jump,
    spp_count,
    write_error,
    write_image,
)
from ._outputs import OutputSet
from ._presets import quality
from ._report import solve_report

EXIT_UNCONVERGED = 3  # the solve missed --tol within the derived iteration limit


def add_parser(sub) -> None:
    p = sub.add_parser(
        "solve",
        help="solve a scene and render it from its own sensor",
        description="Solve B = E + rho F B and write DIR/report.json, DIR/radiosity.exr, "
        "DIR/radiosity.png and DIR/patches.ply.",
    )
    p.add_argument("scene", help="Mitsuba 3 XML scene file")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_scene_options(p)
    add_light_options(p)
    add_max_bounces(p)
    add_run_options(p)
    p.add_argument(
        "--solver",
        default="auto",
        choices=SOLVERS,
        help="auto (default: jacobi at low reflectance, else bicgstab), jacobi, block "
        "gauss-seidel, direct (dense float64, small scenes), bicgstab (Krylov, F as stored), "
        "cg (conjugate gradients on the symmetrised F: a different system), southwell (relax "
        "the largest residual), or progressive (shooting, form factors traced on the fly: "
        "O(n) memory)",
    )
    p.add_argument(
        "--frames",
        type=positive_int,
        metavar="K",
        help="write DIR/frames/ images every K iterations (progressive: every K shots, with "
        "and without the ambient term)",
    )
    p.add_argument(
        "--ambient",
        choices=("cohen", "open", "none"),
        default="open",
        help="progressive: ambient term for display: 'open' (default) is Cohen et al.'s 1988 "
        "term corrected for the light that escapes an open scene (equal in closed scenes); "
        "'cohen' is the original",
    )
    p.add_argument(
        "--overshoot",
        choices=("none", "gather", "ambient"),
        default="none",
        help="progressive: over-relaxation of each shot",
    )
    p.add_argument(
        "--tol",
        type=open_unit_float,
        default=1e-6,
        metavar="T",
        help="stop at relative residual max|S - (I - rho F) B| / max|S| <= T (jacobi, "
        "gauss-seidel: of the previous iterate, max|B_new - B| / max|S|) (default: 1e-6)",
    )
    p.add_argument(
        "--max-iter",
        type=positive_int,
        default=None,
        metavar="K",
        help="iteration cap; an unconverged solve then warns and exits 0 (default: derived "
        f"from the scene's reflectance; a solve that misses --tol exits {EXIT_UNCONVERGED})",
    )
    p.add_argument(
        "--precision",
        default="float32",
        choices=("float32", "float64"),
        help="iterative solver precision (default: float32)",
    )
    p.add_argument(
        "--spp",
        type=spp_count,
        metavar="N",
        help="samples per pixel (default: the --quality preset's with its final gather, else "
        "the film's)",
    )
    p.add_argument(
        "--sensor", type=nonneg_int, default=0, metavar="I", help="sensor index (default: 0)"
    )
    p.add_argument(
        "--flat", action="store_true", help="flat-shaded patches instead of Gouraud (smooth)"
    )
    add_eye_pass_options(
        p,
        "the --quality preset's, where diffrad's eye pass renders: not with --eye-pass "
        "mitsuba, nor for rough or glossy objects under --eye-pass auto; without specular "
        "objects and coatings, dropped where the error estimate finds the plain view better",
    )
    p.add_argument("--no-render", action="store_true", help="solve only; write no image")
    p.add_argument(
        "--target-error",
        type=open_unit_float,
        metavar="E",
        help="choose --spp, --rays and --max-edge (those not given) for an estimated image "
        "relative MSE of E at the least predicted time, from a pilot run at --quality draft "
        "(report.json target_error)",
    )
    p.add_argument(
        "--no-error-estimate",
        action="store_true",
        help="skip the error estimate (report.json's estimated_error, error_estimate.png and "
        ".exr: a replica with other seeds, a solve at twice the patch edge and 6 renders at "
        "1/32 of the samples)",
    )
    p.add_argument(
        "--refine",
        type=nonneg_int,
        default=0,
        metavar="K",
        help="adaptive refinement: K rounds of splitting the patches that straddle a shadow "
        "edge or whose radiosity jumps to a neighbour's by more than --refine-gradient, "
        "then solving again (default: 0, none)",
    )
    p.add_argument(
        "--refine-where",
        choices=("seen", "all"),
        default="seen",
        help="--refine splits only patches the sensor sees (seen: the default when rendering; "
        "light reaching them from unseen ones is solved on the coarser mesh) or any (all)",
    )
    p.add_argument(
        "--refine-gradient",
        type=relative_jump,
        default=DEFAULT_GRADIENT,
        metavar="G",
        help=f"relative jump of radiosity between neighbours that --refine splits "
        f"(default: {DEFAULT_GRADIENT})",
    )
    p.add_argument(
        "--area-lights",
        choices=("rays", "sampled"),
        default="rays",
        help="how light emitted by area emitters reaches the patches: by the form-factor rays "
        "that hit them (rays, the default), or by --area-light-samples shadow rays per patch "
        "to points on the emitters (sampled: far less noise in the plain view; F then carries "
        "only reflected light; not with specular objects)",
    )
    p.add_argument(
        "--area-light-samples",
        type=positive_int,
        default=DEFAULT_AREA_SAMPLES,
        metavar="N",
        help=f"--area-lights sampled: shadow rays per patch (default: {DEFAULT_AREA_SAMPLES})",
    )
    add_cache_options(p)
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in DIR")


# Every output `diffrad solve` can write, relative to --out (``OutputSet``: those a run with
# --overwrite does not write are stale and removed).
OUTPUTS = {
    "report": "report.json",
    "patches": "patches.ply",
    "solution": SOLUTION_FILE,
    "exr": "radiosity.exr",
    "png": "radiosity.png",
    "frames": "frames",
    "error_png": "error_estimate.png",
    "error_exr": "error_estimate.exr",
}


def run(args) -> int:
    names = {k: OUTPUTS[k] for k in ("report", "patches", "solution")}
    if not args.no_render:
        names.update(exr=OUTPUTS["exr"], png=OUTPUTS["png"])
        if not args.no_error_estimate:
            names.update(error_png=OUTPUTS["error_png"], error_exr=OUTPUTS["error_exr"])
    if args.frames:
        names["frames"] = OUTPUTS["frames"]
    with OutputSet(args.out, names.values(), overwrite=args.overwrite,
                   possible=OUTPUTS.values()) as outputs:  # fmt: skip
        return _run(args, outputs, names)


def _run(args, outputs: OutputSet, names: dict) -> int:
    out = args.out
    files = {k: outputs.final(n) for k, n in names.items() if k != "frames"}
    timer = Timer()
    target = None
    if args.target_error is not None:
        if args.no_error_estimate or args.no_render:
            raise DiffradError("--target-error: needs the error estimate of an image (drop "
                               "--no-error-estimate and --no-render)")  # fmt: skip
        target = timer.stage("target", _plan_target, args)
    variant = set_variant(args.variant)
    show = not args.quiet
    scene = timer.stage("load", load_scene, args.scene, max_edge=args.max_edge,
                        edge_fraction=quality(args.quality).edge_fraction,
                        approximate_bsdf=args.approximate_bsdf)  # fmt: skip
    apply_quality(args, scene)
    check_run_size(args, scene)
    check_eye_pass(args.eye_pass, args.final_gather)  # before the expensive stages
    args.direct = args.direct or "auto"
    if not args.no_render:  # check the sensor before the expensive stages
        if not scene.sensors:
            raise DiffradError(f"{args.scene}: the scene has no sensor (pass --no-render)")
        if args.sensor >= len(scene.sensors):
            raise DiffradError(
                f"--sensor {args.sensor}: the scene has {len(scene.sensors)} sensor(s)"
            )
    patches = timer.stage("patches", make_patches, scene, max_edge=args.max_edge,
                          budget=args.patches)  # fmt: skip
    chosen_gather = args.final_gather is None  # the preset's: the estimate may drop it
    chosen_spp = args.spp is None
    apply_gather(args, patches, args.quality)  # before the rays: a gather hides their noise
    apply_budget(args, patches)
    if args.frames and args.no_render:
        raise DiffradError("--frames needs images: drop --no-render")
    outputs.check_free_space(output_bytes(patches, None if args.no_render else scene.sensors[
        args.sensor]))  # fmt: skip
    patches = direct_light(args, patches, timer, show)
    method, ff_options = form_factor_options(args)

    # How every image of this run is rendered (frames and the final one alike).
    view = {"sensor": args.sensor, "spp": args.spp, "smooth": not args.flat, "seed": args.seed,
            "final_gather": args.final_gather, "max_bounces": args.max_bounces,
            "eye_pass": args.eye_pass, "direct": args.direct}  # fmt: skip

    def write_frame(name: str, radiosity) -> None:
        img = render(patches, radiosity, scene.mi_scene, **view, show_progress=False)
        frame = outputs.path(f"{OUTPUTS['frames']}/{name}")
        write_image(frame + ".exr", frame + ".png", img)

    cached = False
    refinement: list[dict] = []
    sampled = args.area_lights == "sampled"
    if sampled and (args.solver == "progressive" or patches.specular or patches.glossy):
        raise DiffradError(
            "--area-lights sampled: not with --solver progressive, specular objects or glossy "
            "coatings (light by mirrors, glass and coatings needs the form-factor rays)"
        )
    partial = None  # patches whose area-light shadow rays are partly blocked

    def solve_patches(patches, ff, **options):
        """The solve; with --area-lights sampled, B = E + R with R = rho H + rho F R and H
        the area lights' direct irradiance by shadow and cosine rays (``_arealight``)."""
        nonlocal partial
        if not sampled:
            return timer.stage("solve", solve, patches, ff, **options)
        H, partial = timer.stage("area_lights", area_light_irradiance, patches,
                                 samples=args.area_light_samples, seed=args.seed)  # fmt: skip
        if patches.irradiance is not None:
            H = H + patches.irradiance
        reflected = dataclasses.replace(patches, emission=np.zeros_like(patches.emission),
                                        irradiance=H)  # fmt: skip
        sol = timer.stage("solve", solve, reflected, ff, **options)
        return dataclasses.replace(sol, radiosity=sol.radiosity + patches.emission)

    if args.refine and args.solver == "progressive":
        raise DiffradError("--refine needs stored form factors: not with --solver progressive")
    if args.solver == "progressive":
        if method != "raytrace":
            raise DiffradError(
                "--solver progressive traces its own rays: use --form-factors raytrace"
            )

        def shot_frame(frame):
            write_frame(f"shot_{frame.shots:06d}", frame.radiosity)
            write_frame(f"shot_{frame.shots:06d}_ambient", frame.with_ambient)

        ambient = {"cohen": True, "open": "open", "none": False}[args.ambient]
        overshoot = {"none": False, "gather": "gather", "ambient": "ambient"}[args.overshoot]
        ff = None
        solution = timer.stage(
            "solve", progressive, patches, tol=args.tol,
            max_shots=(args.max_iter or DEFAULT_MAX_ITER) * patches.n,
            rays=args.rays, seed=args.seed, overshoot=overshoot, ambient=ambient,
            frames=args.frames, callback=shot_frame if args.frames else None,
            mirror_world=not args.no_mirror_world, show_progress=show,
            **({} if args.max_bounces is None else {"max_bounces": args.max_bounces}),
        )  # fmt: skip
    else:
        if sampled and args.frames:
            raise DiffradError("--area-lights sampled: --frames shows no reflected-only frames")
        ff, cached = form_factors(args, patches, method, ff_options, timer, show)
        solution = solve_patches(
            patches, ff, method=args.solver, tol=args.tol, max_iter=args.max_iter,
            precision=args.precision, show_progress=show, frames=args.frames,
            callback=(lambda k, b: write_frame(f"iteration_{k:05d}", b)) if args.frames else None,
        )  # fmt: skip
        min_area = min_area_for(patches)
        seen = None  # traced once: a child of an unseen patch is unseen, of a seen one may be
        if args.refine and args.refine_where == "seen" and not args.no_render:
            seen = timer.stage("refine", seen_patches, patches, scene.mi_scene,
                               sensor=args.sensor)  # fmt: skip
        for k in range(args.refine):
            marks = timer.stage("refine", refinement_marks, patches, solution.radiosity,
                                min_area=min_area, gradient=args.refine_gradient,
                                seed=args.seed + k, shadow=partial)  # fmt: skip
            if seen is not None:
                marks &= seen
            refinement.append({"round": k + 1, "split": int(marks.sum())})
            if not marks.any():
                break
            patches, parent = split_with_parents(patches, marks)
            if seen is not None:
                seen = seen[parent]
            patches = direct_light(args, patches, timer, show)
            ff, cached = form_factors(args, patches, method, ff_options, timer, show)
            solution = solve_patches(
                patches, ff, method=args.solver, tol=args.tol, max_iter=args.max_iter,
                precision=args.precision, show_progress=show,
            )  # fmt: skip
    unconverged = None
    # Jacobi and Gauss-Seidel stop on their update, which float32 rounding of B can shrink
    # below --tol (to 0 at a float32 fixed point) while the residual of B stays above it.
    rounded = (
        solution.status == "converged"
        and solution.method in ("jacobi", "gauss-seidel")
        and solution.residual > args.tol
    )
    if solution.status == "no_emission":
        warnings.warn("the scene emits nothing: the radiosity is zero everywhere", stacklevel=1)
    elif solution.status != "converged" or rounded:
        # The residual of the system solved (cg: the symmetrised one), as the stopping rule.
        reached = getattr(solution, "system_residual", solution.residual)
        why = {
            "max_iter": f"at --max-iter {args.max_iter}"
            if args.max_iter
            else "at the iteration limit derived from the scene",
            "stagnated": "(stagnated: the residual stopped decreasing)",
            "indefinite": "(indefinite: the symmetrised system is not positive definite)",
            "converged": "(its update met --tol, the rounding of B left its residual above: "
            "try --solver bicgstab)",
        }.get(solution.status, f"({solution.status})")
        unconverged = (
            f"{solution.method} stopped {why} after {solution.iterations} iterations with "
            f"relative residual {reached:.3g} > --tol {args.tol:g}"
        )
        if args.max_iter is not None:
            warnings.warn(unconverged, stacklevel=1)
    terms = None
    if not args.no_error_estimate:
        terms = timer.stage("error_estimate", _solution_terms, args, scene, patches, ff,
                            solution, sampled)  # fmt: skip
    estimate = choice = None
    if not args.no_render:
        film_spp = scene.sensors[args.sensor].sampler().sample_count()
        image = timer.stage(
            "render", render, patches, solution.radiosity, scene.mi_scene, **view,
            show_progress=show,
        )  # fmt: skip
        if terms is not None:
            estimate = timer.stage("error_estimate", image_error, patches, solution.radiosity,
                                   terms, scene.mi_scene, view=view,
                                   spp=view["spp"] or film_spp, image=image)  # fmt: skip
            plain = {**view, "final_gather": 0, "spp": None if chosen_spp else view["spp"]}
            if chosen_gather and view["final_gather"] and cheap_plain_view(patches):
                # The preset's gather against the plain patch view, by their estimates: where
                # light arrives indirectly the gather's noise can exceed the patches' error.
                shown = timer.stage("render", render, patches, solution.radiosity,
                                    scene.mi_scene, **plain, show_progress=show)  # fmt: skip
                other = timer.stage("error_estimate", image_error, patches,
                                    solution.radiosity, terms, scene.mi_scene, view=plain,
                                    spp=plain["spp"] or film_spp, image=shown)  # fmt: skip
                choice = {"final_gather": estimate.image_rel_mse, "plain": other.image_rel_mse}
                if other.image_rel_mse < estimate.image_rel_mse:
                    image, estimate, view = shown, other, plain
            if estimate.error_image is not None:
                write_error(outputs.path(names["error_png"]), outputs.path(names["error_exr"]),
                            estimate.error_image)  # fmt: skip
        write_image(outputs.path(names["exr"]), outputs.path(names["png"]), image)
    io.write_ply(outputs.path(names["patches"]), patches, solution.radiosity)
    extras = {} if terms is None else terms.arrays()
    save_solution(outputs.path(names["solution"]), patches, solution.radiosity,
                  scene_path=args.scene, approximate_bsdf=args.approximate_bsdf,
                  extras=extras)  # fmt: skip
    report = solve_report(
        scene_path=args.scene,
        variant=variant,
        patches=patches,
        ff=ff,
        solution=solution,
        options={
            "tol": args.tol,
            "max_iter": args.max_iter,
            "precision": args.precision,
            "patches": args.patches,
        },  # fmt: skip
        timings=timer.total(),
        outputs=files,
    )
    report["form_factors"]["cached"] = cached
    report["area_lights"] = {"method": args.area_lights}
    if sampled:
        report["area_lights"]["samples"] = args.area_light_samples
    if args.refine:
        counts = np.bincount(patches.shape, minlength=len(patches.shape_ids))
        report["refinement"] = {
            "rounds": refinement,
            "gradient": args.refine_gradient,
            "where": args.refine_where,
            "patches_per_shape": dict(zip(patches.shape_ids, counts.tolist(), strict=True)),
        }
    report["quality"] = args.quality  # render's default final gather follows it
    if not args.no_render:
        report["render"] = {k: view[k] for k in ("spp", "smooth", "final_gather", "eye_pass",
                                                 "direct", "max_bounces")}  # fmt: skip
        report["render"]["film_spp"] = film_spp
        if choice is not None:  # the estimated relative MSE of each candidate image
            report["render"]["estimated_by_view"] = choice
    if terms is not None:
        report["estimated_error"] = (
            estimate.as_dict()
            if estimate is not None
            else {"image_rel_mse": None, "per_shape": shape_sigma(patches, terms.noise),
                  "terms": {}, "notes": [*terms.notes, "image: not rendered"]}
        )  # fmt: skip
    if target is not None:
        reached = None if estimate is None else estimate.image_rel_mse
        met = reached is not None and reached <= args.target_error
        report["target_error"] = {**target, "met": met}
        if not met:
            warnings.warn(
                f"--target-error {args.target_error:g}: estimated {reached} "
                f"(predicted {target['plan']['predicted_rel_mse']:.3g})",
                stacklevel=1,
            )
    report["memory"] = {**args.run_estimate, "peak_bytes": peak_memory_bytes()}
    report = outputs.commit(report)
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
    if unconverged is not None and args.max_iter is None:
        print(
            f"diffrad: {unconverged}; the outputs in {out} are unconverged (give --max-iter "
            "to accept them)",
            file=sys.stderr,
        )
        return EXIT_UNCONVERGED
    return 0


def _solution_terms(args, scene, patches, ff, solution, sampled: bool) -> SolutionTerms:
    """The replica and the coarse solution behind the error estimate (``_render._error``),
    traced as this run traced its own."""
    if args.solver == "progressive" or sampled:
        why = "--solver progressive" if args.solver == "progressive" else "--area-lights sampled"
        return SolutionTerms(notes=(f"solution, discretisation: not estimated with {why}",))
    bounces = {} if args.max_bounces is None else {"max_bounces": args.max_bounces}
    return solution_terms(
        scene, patches, ff, solution.radiosity, max_edge=patches.max_edge,
        budget=args.patches, light_samples=args.light_samples, seed=args.seed,
        solve_options={"method": args.solver, "tol": args.tol, "precision": args.precision,
                       "max_iter": args.max_iter},  # fmt: skip
        direct_options=bounces,
    )  # fmt: skip


# The pilot's options: the user's own of these are passed on (and kept by the plan).
_PILOT_OPTIONS = ("--rays", "--spp", "--max-edge", "--patches", "--final-gather", "--variant",
                  "--eye-pass", "--direct", "--max-bounces", "--light-samples", "--cache",
                  "--solver", "--precision", "--form-factors", "--sensor")  # fmt: skip


def _plan_target(args) -> dict:
    """--target-error: a pilot run at --quality draft (in this process, outputs in a
    temporary folder), then the plan (``_render._target``) applied to ``args``."""
    pilot = ["solve", args.scene, "--quality", "draft", "--json", "--quiet",
             "--seed", str(args.seed + 1)]  # fmt: skip
    for flag in _PILOT_OPTIONS:
        value = getattr(args, flag[2:].replace("-", "_"), None)
        if value is not None and not (flag == "--patches" and value == "auto"):
            pilot += [flag, str(value)]
    pilot += ["--no-cache"] if args.no_cache else []
    parser = Parser(prog="diffrad")
    add_parser(parser.add_subparsers(dest="command", parser_class=Parser))
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(StringIO()) as out:
        code = run(parser.parse_args([*pilot, "--out", os.path.join(tmp, "pilot")]))
    if code not in (0, EXIT_UNCONVERGED):
        raise DiffradError(f"--target-error: the pilot run ended with exit code {code}")
    report = json.loads(out.getvalue())
    timings, rendered = report["timings_s"], report["render"]
    trace = sum(timings.get(k, 0.0) for k in ("direct_light", "form_factors", "solve",
                                               "error_estimate"))  # fmt: skip
    times = {"render": timings.get("render", 0.0), "trace": trace,
             "other": timings["total"] - trace - timings.get("render", 0.0)}  # fmt: skip
    fixed = tuple(knob for knob, given in (("spp", args.spp), ("rays", args.rays),
                  ("patches", args.max_edge if args.patches == "auto" else args.patches))
                  if given is not None)  # fmt: skip
    if report["estimated_error"]["image_rel_mse"] is None:
        why = "; ".join(report["estimated_error"]["notes"])
        raise DiffradError(f"--target-error: the pilot's image has no error estimate ({why})")
    terms = report["estimated_error"]["terms"]
    plan = plan_for_target(
        args.target_error, terms=terms, times=times,
        spp=rendered["spp"] or rendered["film_spp"], rays=report["form_factors"]["rays"],
        max_edge=report["max_edge"], fixed=fixed,
    )  # fmt: skip
    args.spp, args.rays = plan.spp, plan.rays
    if "patches" not in fixed:
        args.max_edge = plan.max_edge
    args.final_gather = rendered["final_gather"]  # the pilot's view: gather or patches
    return {
        "target": args.target_error,
        "pilot": {
            "estimated_rel_mse": report["estimated_error"]["image_rel_mse"],
            "terms": terms,
            "times_s": times,
            "spp": rendered["spp"],
            "film_spp": rendered["film_spp"],
            "rays": report["form_factors"]["rays"],
            "max_edge": report["max_edge"],
            "final_gather": rendered["final_gather"],
        },  # fmt: skip
        "plan": plan.as_dict(),
    }
