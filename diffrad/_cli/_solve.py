"""``diffrad solve``: a scene solved, rendered from its sensor and reported."""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np

from .._core import _imageio as io
from .._core._errors import DiffradError
from .._core._memory import peak_memory_bytes
from .._core._variant import set_variant
from .._formfactors._arealight import DEFAULT_AREA_SAMPLES
from .._pipeline._run import solve_scene
from .._render._error import shape_sigma
from .._solvers._adaptive import DEFAULT_GRADIENT
from .._solvers._saved import SOLUTION_FILE, save_solution
from .._solvers._solve import SOLVERS
from ._budget import output_bytes
from ._cluster import add_cluster_options, cluster_client_from_args
from ._common import (
    add_cache_options,
    add_eye_pass_options,
    add_light_options,
    add_max_bounces,
    add_run_options,
    add_scene_options,
    cache_of,
    error_target,
    nonneg_int,
    open_unit_float,
    positive_int,
    relative_jump,
    settings_from_args,
    spp_count,
    write_error,
    write_image,
)
from ._outputs import OutputSet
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
        type=error_target,
        default="quality",
        metavar="E|quality|off",
        help="choose --spp, --rays and --max-edge (those not given) for an estimated image "
        "relative MSE of E at the least predicted time, from a pilot run at --quality draft; "
        "quality (the default): the --quality preset's target, planned from the preset's own "
        "run where that misses it; off: the preset's settings as they are "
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
    add_cluster_options(p, what="trace the form factors and the direct light on")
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
    files = {k: outputs.final(n) for k, n in names.items() if k != "frames"}
    settings = settings_from_args(args)
    if args.frames and args.no_render:
        raise DiffradError("--frames needs images: drop --no-render")
    variant = set_variant(args.variant)

    def before_work(scene, patches):
        sensor = None if args.no_render else scene.sensors[args.sensor]
        outputs.check_free_space(output_bytes(patches, sensor))

    def write_frame(name: str, image) -> None:
        frame = outputs.path(f"{OUTPUTS['frames']}/{name}")
        write_image(frame + ".exr", frame + ".png", image)

    with cluster_client_from_args(args) as client:
        run = solve_scene(args.scene, settings, cache=cache_of(args),
                          show_progress=not args.quiet, frames=args.frames,
                          on_frame=write_frame if args.frames else None,
                          on_patches=before_work, cluster=client)  # fmt: skip
    s, patches, solution = run.settings, run.patches, run.solution
    unconverged = None
    if solution.status == "no_emission":
        warnings.warn("the scene emits nothing: the radiosity is zero everywhere", stacklevel=1)
    elif not run.met_tol:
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
    if run.image is not None:
        if run.error is not None and run.error.error_image is not None:
            write_error(outputs.path(names["error_png"]), outputs.path(names["error_exr"]),
                        run.error.error_image)  # fmt: skip
        write_image(outputs.path(names["exr"]), outputs.path(names["png"]), run.image)
    io.write_ply(outputs.path(names["patches"]), patches, solution.radiosity)
    extras = {} if run.terms is None else run.terms.arrays()
    save_solution(outputs.path(names["solution"]), patches, solution.radiosity,
                  scene_path=args.scene, approximate_bsdf=args.approximate_bsdf,
                  extras=extras)  # fmt: skip
    report = solve_report(
        scene_path=args.scene,
        variant=variant,
        patches=patches,
        ff=run.form_factors,
        solution=solution,
        options={
            "tol": s.tol,
            "max_iter": s.max_iter,
            "precision": s.precision,
            "patches": s.patches,
        },  # fmt: skip
        timings=run.timings,
        outputs=files,
    )
    report["form_factors"]["cached"] = run.cached
    report["area_lights"] = {"method": s.area_lights}
    if s.area_lights == "sampled":
        report["area_lights"]["samples"] = s.area_light_samples
    if s.refine:
        counts = np.bincount(patches.shape, minlength=len(patches.shape_ids))
        report["refinement"] = {
            "rounds": list(run.refinement),
            "gradient": s.refine_gradient,
            "where": s.refine_where,
            "patches_per_shape": dict(zip(patches.shape_ids, counts.tolist(), strict=True)),
        }
    report["quality"] = s.quality  # render's default final gather follows it
    if run.image is not None:
        report["render"] = {
            k: run.view[k]
            for k in ("spp", "smooth", "final_gather", "eye_pass", "direct", "max_bounces")
        }
        report["render"]["film_spp"] = run.film_spp
        if run.view_estimates is not None:  # the estimated relative MSE of each candidate
            report["render"]["estimated_by_view"] = run.view_estimates
    if run.terms is not None:
        report["estimated_error"] = (
            run.error.as_dict()
            if run.error is not None
            else {"image_rel_mse": None, "per_shape": shape_sigma(patches, run.terms.noise),
                  "terms": {}, "notes": [*run.terms.notes, "image: not rendered"]}
        )  # fmt: skip
    if run.target is not None:
        report["target_error"] = run.target
        if not run.target["met"] and "plan" in run.target and "why" in run.target:
            warnings.warn(f"--quality {run.settings.quality}'s target "
                          f"{run.target['target']:g}: {run.target['why']}",
                          stacklevel=1)  # fmt: skip
        elif not run.target["met"] and "plan" in run.target:
            reached = None if run.error is None else run.error.image_rel_mse
            asked = f"--target-error {run.target['target']:g}"
            if "from" in run.target:
                asked = f"--quality {run.settings.quality}'s target {run.target['target']:g}"
            warnings.warn(
                f"{asked}: estimated {reached} "
                f"(predicted {run.target['plan']['predicted_rel_mse']:.3g})",
                stacklevel=1,
            )
    report["memory"] = {**run.run_estimate, "peak_bytes": peak_memory_bytes(),
                        "peak_bytes_by_stage": run.stage_peaks}  # fmt: skip
    report = outputs.commit(report)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        sv = report["solver"]
        print(
            f"{patches.n} patches, {report['form_factors']['method']} "
            f"{s.form_factor_options()}; {sv['method']}: {sv['iterations']} "
            f"iterations, residual {sv['residual']:.2e}; {report['timings_s']['total']:.2f} s"
        )
        for key, path in files.items():
            print(f"  {key:8s} {path}")
    if unconverged is not None and args.max_iter is None:
        print(
            f"diffrad: {unconverged}; the outputs in {args.out} are unconverged (give "
            "--max-iter to accept them)",
            file=sys.stderr,
        )
        return EXIT_UNCONVERGED
    return 0
