"""``diffrad fit``: per-shape emission / reflectance from target images of the scene's sensors.

    diffrad fit SCENE --target IMG.exr [--target ...] --fit emission:ID[,ID...]
                [--fit reflectance:ID[,ID...]] [--solver S] [--mask MASK.png] --out DIR

Writes DIR/fit.json, DIR/fitted.xml (the input scene with the fitted values substituted),
DIR/fitted.{exr,png} (the fitted radiosity image), DIR/residual.{exr,png} (target - fitted,
and its false-colour relative squared error) and DIR/convergence.csv (loss per optimiser
step). With several sensors the images are numbered: fitted_0.exr, residual_0.png, ...
Bad input ends in one line on stderr and exit code 2 (``diffrad.DiffradError``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import warnings

import numpy as np
from PIL import Image, UnidentifiedImageError

from .._core import _imageio as io
from .._core._atomic import atomic_file
from .._core._compare import compare_images, error_image, write_error_png
from .._core._errors import DiffradError
from .._core._variant import set_variant
from .._formfactors._exact import MAX_PAIRS, exact_columns, within_budget
from .._inverse._distributed import MIN_COLUMNS, SolveCluster, solves_on_cluster
from .._inverse._fit import SOLVERS, fit, fit_problem, model_images
from .._inverse._mapfit import EXPOSURES
from .._inverse._problem import check_masks, check_targets, glossy_free_masks
from .._inverse._shapes import shape_map
from .._inverse._unknowns import PRIORS
from .._patches._mesh import make_patches
from .._pipeline._presets import quality
from .._scene._emitters import BITMAP, kind_of
from .._scene._load import load_scene
from ._cluster import add_cluster_options, cluster_client_from_args
from ._common import (
    Timer,
    add_cache_options,
    add_light_options,
    add_run_options,
    add_scene_options,
    apply_budget,
    apply_quality,
    direct_light,
    form_factor_options,
    form_factors,
    open_unit_float,
    positive_float,
    positive_int,
    spp_count,
    uint32_int,
    write_image,
)
from ._fitted_maps import map_files, write_maps
from ._fitted_xml import FittedScene
from ._outputs import OutputSet

QUANTITIES = ("emission", "reflectance", "emission-map", "reflectance-map", "emitter")
EMITTER_COLUMNS = ("exact", "rays")
MAP_CHECK = "diffrad-map-check.exr"  # the texture a map puts in place, in the early XML check


def nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{value} must be a finite number >= 0")
    return value


def _fit_spec(text: str) -> tuple[str, tuple[str, ...], dict]:
    """(quantity, shape ids, {id: (columns, rows)} of the ids given a texel grid as ID@WxH)."""
    quantity, sep, ids = text.partition(":")
    if not sep or quantity not in QUANTITIES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected emission:ID[,ID...], reflectance:ID[,ID...], "
            "emission-map:ID[@WxH][,ID...], reflectance-map:ID[@WxH][,ID...] or emitter:ID[,ID...]"
        )
    names, grids = [], {}
    for item in (i.strip() for i in ids.split(",")):
        if not item:
            continue
        sid, at, grid = item.partition("@")
        names.append(sid)
        if not at:
            continue
        if not quantity.endswith("-map"):
            raise argparse.ArgumentTypeError(f"{text!r}: a texel grid (@WxH) is for maps only")
        size = re.fullmatch(r"([1-9][0-9]*)x([1-9][0-9]*)", grid)
        if not size:
            raise argparse.ArgumentTypeError(
                f"{item!r}: expected ID@WxH, W and H the grid's positive columns and rows"
            )
        grids[sid] = (int(size[1]), int(size[2]))
    if not names:
        raise argparse.ArgumentTypeError(f"{text!r}: no shape id after {quantity}:")
    return quantity, tuple(names), grids


# Outputs besides the per-sensor images and the map files (``OutputSet``: with --overwrite,
# these and the files the earlier fit.json names are stale where this fit does not write them).
FIT_OUTPUTS = ("fit.json", "fitted.xml", "convergence.csv", "maps")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``fit`` subcommand to ``diffrad``'s subparsers."""
    p = subparsers.add_parser(
        "fit",
        help="fit shapes' emission / reflectance to target images (inverse radiosity)",
        description="Fit per-shape emission E (area lights: radiance L = E / pi) and/or "
        "diffuse reflectance so that the scene's radiosity images match the targets, one "
        "linear EXR per sensor in the scene's sensor order. Writes DIR/fit.json, "
        "DIR/fitted.xml, DIR/fitted.{exr,png}, DIR/residual.{exr,png} and "
        "DIR/convergence.csv.",
    )
    p.add_argument("scene", help="Mitsuba 3 XML scene file")
    p.add_argument(
        "--target",
        action="append",
        required=True,
        metavar="IMG.exr",
        help="target image of a sensor (repeat once per sensor, in order)",
    )
    p.add_argument(
        "--fit",
        action="append",
        required=True,
        type=_fit_spec,
        metavar="WHAT:ID[,ID...]",
        help="emission:ID[,ID...] or reflectance:ID[,ID...] (one RGB value per shape), "
        "emission-map:ID[,ID...] or reflectance-map:ID[,ID...] (one per patch: a map fit, "
        "matrix-free L-BFGS-B; written to fitted.xml as bitmap textures); ID@WxH: one per "
        "cell of a W x H texel grid on the shape's uv instead (e.g. a ceiling of 4 x 4 "
        "panels: ceiling@4x4); emitter:ID[,ID...]: the RGB strength of an area, point, "
        "spot, directional, constant or envmap emitter, by its id, or by its type where it is "
        "the scene's one emitter of that type without an id (emitter:envmap); a sunsky's "
        "sun and sky, one scalar each (its sun_scale and sky_scale): emitter:ID both, "
        "emitter:ID.sun or emitter:ID.sky one (repeatable)",
    )
    p.add_argument(
        "--exposure",
        choices=EXPOSURES,
        default="fixed",
        help="free: fit one exposure scale per target (photographs, whose scale in "
        "W/m^2/sr is unknown; target 0's stays 1 when every light is fitted); implies the "
        "map-fit engine (default: fixed)",
    )
    p.add_argument(
        "--prior",
        choices=PRIORS,
        default="auto",
        help="prior on maps: smooth (Dirichlet energy over adjacent patches), sparse "
        "(area-weighted L1), tv (total variation: edge-length-weighted jumps, for piecewise "
        "constant maps such as panels and windows) or none; auto: sparse on emission maps, "
        "smooth on reflectance maps (default: auto)",
    )
    p.add_argument(
        "--prior-weight",
        type=nonnegative_float,
        metavar="W",
        help="weight of the prior against the relative squared image error (default: "
        "chosen by hold-out validation of 1 pixel in 8, over 1, 0.1, ..., 1e-10)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--solver",
        choices=SOLVERS,
        help="variable-projection: per-shape values without JAX (emission by non-negative "
        "least squares, Gauss-Newton in the reflectances, each colour channel on its own); "
        "levenberg-marquardt, gauss-newton or bfgs: optimistix on the JAX bridge; l-bfgs-b: "
        "matrix-free on adjoint gradients, the one for maps, --exposure free, --final-gather "
        "and hierarchical form factors (default: variable-projection where it applies, else "
        "l-bfgs-b)",
    )
    p.add_argument(
        "--mask",
        action="append",
        metavar="MASK.png",
        help="pixel weights (grey, 0 = ignore): once for all sensors or once per sensor",
    )
    add_scene_options(p)
    add_light_options(p)
    add_cache_options(p)
    p.add_argument(
        "--spp",
        type=spp_count,
        metavar="N",
        help="camera samples per pixel of the model image (default: the film's)",
    )
    p.add_argument("--flat", action="store_true", help="flat-shaded model images")
    p.add_argument(
        "--final-gather",
        type=uint32_int,
        default=0,
        metavar="N",
        help="model images as a final gather of N rays per camera sample (the solution "
        "gathered at each sample's point: no patch-constant light, so less model error "
        "against photographs and path-traced targets); implies the map-fit engine; 0: the "
        "patch view (default: 0)",
    )
    p.add_argument(
        "--emitter-columns",
        choices=EMITTER_COLUMNS,
        default="exact",
        help="form factors toward the patches of an emission map: exact (Lambert's closed "
        "form with shadow-ray visibility, so no patch of the map looks brighter or darker "
        "than it is by the luck of its rays) or rays (the ray-traced F as it is); exact "
        "needs --form-factors raytrace and no specular objects (default: exact)",
    )
    p.add_argument(
        "--max-steps",
        type=positive_int,
        metavar="K",
        help="optimiser step limit (default: 100; 500 L-BFGS-B iterations for a map fit)",
    )
    p.add_argument(
        "--rtol",
        type=open_unit_float,
        default=1e-9,
        metavar="T",
        help="optimiser relative tolerance (default: 1e-9)",
    )
    p.add_argument(
        "--atol",
        type=positive_float,
        default=1e-9,
        metavar="T",
        help="optimiser absolute tolerance (default: 1e-9)",
    )
    p.add_argument(
        "--skip-glossy",
        action="store_true",
        help="leave out the pixels that show a glossy (split) surface, directly or through "
        "mirrors and glass: the model shows its diffuse lobe only, not what its coating "
        "reflects (on top of any --mask)",
    )
    p.add_argument("--json", action="store_true", help="print fit.json on stdout")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in DIR")
    add_run_options(p)
    add_cluster_options(p, what=f"solve the fit's batched solves of at least {MIN_COLUMNS} "
                        "right-hand sides (emitter columns, Hessian probes) in blocks of "
                        "columns on", reads_scene=False)  # fmt: skip
    return p


def _read_mask(path: str):
    if not os.path.isfile(path):
        raise DiffradError(f"{path}: no such mask image")
    try:
        with Image.open(path) as im:
            grey = np.asarray(im.convert("L"), dtype=np.float64) / 255.0
    except (UnidentifiedImageError, OSError) as exc:
        raise DiffradError(f"{path}: not a readable image ({exc})") from None
    return grey


def _image_names(out: str, k: int, count: int) -> dict:
    tag = "" if count == 1 else f"_{k}"
    return {
        f"fitted_exr{tag}": os.path.join(out, f"fitted{tag}.exr"),
        f"fitted_png{tag}": os.path.join(out, f"fitted{tag}.png"),
        f"residual_exr{tag}": os.path.join(out, f"residual{tag}.exr"),
        f"residual_png{tag}": os.path.join(out, f"residual{tag}.png"),
    }


def run(args) -> int:
    """Run ``diffrad fit`` (parsed by ``add_parser``); returns the exit code."""
    with contextlib.ExitStack() as stack:  # holds the output folder's lock (``OutputSet``)
        return _run(args, stack)


def _run(args, stack: contextlib.ExitStack) -> int:
    out = args.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise DiffradError(f"--out {out}: exists and is not a directory")
    wanted: dict[str, list[str]] = {q: [] for q in QUANTITIES}
    grids: dict[str, dict] = {q: {} for q in QUANTITIES}  # per map: {id: (columns, rows)}
    for quantity, ids, grid in args.fit:
        for sid in ids:
            if sid not in wanted[quantity]:
                wanted[quantity].append(sid)
            if grids[quantity].setdefault(sid, grid.get(sid)) != grid.get(sid):
                raise DiffradError(f"--fit {quantity}:{sid}: given twice, with different grids")
    client = stack.enter_context(cluster_client_from_args(args))
    targets = [io.read_exr(p) for p in args.target]
    masks = [_read_mask(p) for p in (args.mask or [])]

    timer = Timer()
    variant = set_variant(args.variant)
    scene = timer.stage("load", load_scene, args.scene, max_edge=args.max_edge,
                        edge_fraction=quality(args.quality).edge_fraction,
                        approximate_bsdf=args.approximate_bsdf)  # fmt: skip
    apply_quality(args, scene)
    sensors = scene.sensors
    if not sensors:
        raise DiffradError(f"{args.scene}: the scene has no sensor to compare targets with")
    if len(targets) != len(sensors):
        raise DiffradError(
            f"{len(targets)} --target image(s) for {len(sensors)} sensor(s) in {args.scene}: "
            "give one per sensor, in the scene's order"
        )
    # Targets and masks are checked before anything expensive.
    films = [tuple(int(c) for c in s.film().crop_size())[::-1] for s in sensors]
    targets = check_targets(films, targets, names=args.target)
    masks = check_masks(films, masks or None, names=args.mask)
    ids = [s.id for s in scene.shapes]
    for quantity, names in wanted.items():
        for sid in names if quantity != "emitter" else ():
            if sid not in ids:
                raise DiffradError(
                    f"--fit {quantity}:{sid}: unknown shape id; the scene has {', '.join(ids)}"
                )
    # The XML edit is tried before the fit, so that an unwritable scene fails early.
    xml_check = FittedScene(args.scene)
    for sid in wanted["emission"]:
        xml_check.set_emission(sid, (1.0, 1.0, 1.0))
    for sid in wanted["reflectance"]:
        xml_check.set_reflectance(sid, (0.5, 0.5, 0.5))
    # Emitters whose strength is a bitmap (an envmap): fitted.xml writes it scaled, to a file.
    envmaps = {eid: os.path.join("maps", f"{eid}.envmap.exr") for eid in wanted["emitter"]
               if kind_of(xml_check.emitter_type(eid)).strength == BITMAP}  # fmt: skip
    for quantity in ("emission", "reflectance"):
        twice = sorted(set(wanted[quantity]) & set(wanted[f"{quantity}-map"]))
        if twice:
            raise DiffradError(
                f"--fit: the {quantity} of {', '.join(twice)} is asked for as a value and a map"
            )
    mapped = wanted["emission-map"] + wanted["reflectance-map"]
    for sid in mapped:
        if sid in (os.curdir, os.pardir) or os.sep in sid or (os.altsep and os.altsep in sid):
            raise DiffradError(f"--fit ...-map:{sid}: a mapped shape's id names its files")
    for sid in wanted["emission-map"]:
        xml_check.set_emission(sid, texture=MAP_CHECK)
    for sid in wanted["reflectance-map"]:
        xml_check.set_reflectance(sid, texture=MAP_CHECK)
    for sid in dict.fromkeys(mapped):
        xml_check.check_textures(sid, MAP_CHECK)
    if args.final_gather and args.flat:
        raise DiffradError("--final-gather shows gathered light, not shading: drop --flat")

    files = {
        "report": os.path.join(out, "fit.json"),
        "scene": os.path.join(out, "fitted.xml"),
        "convergence": os.path.join(out, "convergence.csv"),
    }
    for k in range(len(sensors)):
        files.update(_image_names(out, k, len(sensors)))
    files.update({f"{eid}.envmap": os.path.join(out, rel) for eid, rel in envmaps.items()})
    written = list(files.values()) + map_files(out, wanted["emission-map"],
                                               wanted["reflectance-map"])  # fmt: skip
    # Written in place (fitted.xml refers to the maps and the scene's files by relative
    # paths), each file atomically, under the folder's lock, fit.json last naming the set.
    outputs = stack.enter_context(OutputSet(
        out, [os.path.relpath(p, out) for p in written], overwrite=args.overwrite,
        possible=FIT_OUTPUTS, report="fit.json", staged=False,
    ))  # fmt: skip

    show = not args.quiet
    patches = timer.stage("patches", make_patches, scene, max_edge=args.max_edge,
                          budget=args.patches)  # fmt: skip
    apply_budget(args, patches)
    patches = direct_light(args, patches, timer, show)
    method, ff_options = form_factor_options(args)
    if client is not None and method == "hierarchical":
        flag = "--workers" if args.workers else "--scheduler"
        raise DiffradError(f"{flag}: the fit's solves run on a cluster with F as a matrix, "
                           "not --form-factors hierarchical")  # fmt: skip
    ff, _ = form_factors(args, patches, method, ff_options, timer, show)
    ff = _exact_emitters(args, patches, ff, wanted["emission-map"], timer, show)
    problem = timer.stage(
        "camera_weights",
        fit_problem,
        scene,
        patches=patches,
        form_factors=ff,
        spp=args.spp,
        smooth=not args.flat,
        seed=args.seed,
        final_gather=args.final_gather,
        emitters=wanted["emission"] + wanted["emission-map"],
        show_progress=show,
    )
    if args.skip_glossy:
        masks = [m * g for m, g in zip(masks, glossy_free_masks(problem), strict=True)]
        if not any(np.any(m > 0) for m in masks):
            raise DiffradError("--skip-glossy: every pixel shows a glossy surface")
    cluster = SolveCluster(client) if client is not None else None
    stack.enter_context(solves_on_cluster(cluster))  # (None: every solve in this process)
    result = timer.stage(
        "fit", fit, problem, targets, fit_emission=wanted["emission"],
        fit_reflectance=wanted["reflectance"], fit_emitters=wanted["emitter"],
        emission_maps=grids["emission-map"],
        reflectance_maps=grids["reflectance-map"], solver=args.solver, mask=masks,
        exposure=args.exposure, prior=args.prior, prior_weight=args.prior_weight,
        rtol=args.rtol, atol=args.atol, max_steps=args.max_steps, seed=args.seed,
        show_progress=show,
    )  # fmt: skip
    radiosity, images = timer.stage("render", model_images, problem, result)

    os.makedirs(out, exist_ok=True)
    errors = _write_images(out, images, targets)
    fitted = FittedScene(args.scene)
    for p in result.parameters:
        if p.quantity == "emission":
            fitted.set_emission(p.shape_id, np.array(p.value) / math.pi)
        elif p.quantity == "emitter":
            fitted.scale_emitter(p.shape_id, p.value, bitmap=envmaps.get(p.shape_id), out=out)
        else:
            fitted.set_reflectance(p.shape_id, p.value)
    mapped = any(b.per_patch for b in result.blocks)
    map_paths = write_maps(out, patches, result, fitted) if mapped else {}
    with atomic_file(files["scene"]) as tmp:
        fitted.write(tmp)
    with atomic_file(files["convergence"]) as tmp, open(tmp, "w") as fh:
        fh.write("step,loss,loss_accepted,solves\n")
        for h in result.history:
            fh.write(f"{h.step},{h.loss!r},{h.loss_accepted!r},{h.solves}\n")
    report = {
        **_report_head(args, variant, patches, ff, problem),
        **result.report(patches),
        "pixels_fitted": [int(np.count_nonzero(m > 0)) for m in masks],
        "image_error": errors,
        "timings_s": timer.total(),
        "outputs": {**files, **map_paths},
    }
    if cluster is not None:  # (a fit in this process has no such entry)
        report["cluster"] = cluster.report()
    for entry in report["parameters"]:
        if entry["quantity"] == "emission":  # the XML's area-light radiance L = E / pi
            entry["radiance"] = [v / math.pi for v in entry["value"]]
    report = outputs.commit(report)  # fit.json, last of the set
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{result.solver}: {result.status} after {result.iterations} iterations, "
          f"{result.solves} solves, relative error {result.relative_error:.3e}, "
          f"{result.seconds:.2f} s")  # fmt: skip
    if mapped:
        print(f"  prior {result.prior} weight {result.prior_weight:g}")
    for p in result.parameters:
        v = ", ".join(f"{a:.6g} ± {b:.2g}" for a, b in zip(p.value, p.uncertainty, strict=True))
        print(f"  {p.shape_id:16s} {p.quantity:11s} {v}")
    for row in report["shapes"] if mapped else []:
        key = "power" if "power" in row else "mean"
        print(f"  {row['shape']:16s} {row['quantity']:16s} {key} "
              + ", ".join(f"{a:.6g}" for a in row[key]))  # fmt: skip
    if result.exposure_fitted.any():
        print("  exposure " + ", ".join(f"{e:.6g}" for e in result.exposure))
    for note in result.notes:
        print(f"  note: {note}")
    for key, path in {**files, **map_paths}.items():
        print(f"  {key:14s} {path}")
    return 0


def _exact_emitters(args, patches, ff, ids, timer, show):
    """F with the emission maps' columns in closed form (``_formfactors._exact``), where
    ``--emitter-columns exact`` asks for it and the form factors allow it."""
    if not ids or args.emitter_columns != "exact" or ff.method == "analytic":
        return ff  # (analytic: every column is in closed form already)
    if ff.method != "raytrace" or patches.specular:  # (hierarchical F is not a matrix)
        why = "specular objects" if patches.specular else f"--form-factors {ff.method}"
        warnings.warn(f"--emitter-columns exact skipped ({why}): the emission maps' form "
                      "factors stay as computed", stacklevel=1)  # fmt: skip
        return ff
    only = shape_map(patches, ids, front_only=True).mask
    if not within_budget(only):
        warnings.warn(f"--emitter-columns exact skipped: {int(only.sum())} map patches x "
                      f"{patches.n} patches exceed {MAX_PAIRS} pairs; the emission maps' form "
                      "factors stay ray-traced", stacklevel=1)  # fmt: skip
        return ff
    return timer.stage("exact_columns", exact_columns, ff, patches, only, show_progress=show)


def _report_head(args, variant, patches, ff, problem) -> dict:
    return {
        "scene": args.scene,
        "variant": variant,
        "targets": list(args.target),
        "masks": list(args.mask or []),
        "skip_glossy": bool(args.skip_glossy),
        "patches": patches.n,
        "form_factors": {
            "method": ff.method,
            "rays": ff.rays,
            "seed": ff.seed,
            "nnz": ff.nnz,
            "exact_columns": ff.options.get("exact_columns", 0),
        },
        "camera": [
            {"sensor": c.sensor, "spp": c.spp, "smooth": c.smooth, "nnz": c.nnz}
            | ({"final_gather": g.rays, "nnz": g.nnz} if g is not None else {})
            for c, g in zip(
                problem.cameras, problem.gathers or [None] * len(problem.cameras), strict=True
            )  # fmt: skip
        ],
    }


def _write_images(out: str, images, targets) -> list[dict]:
    """fitted and residual images per sensor; returns their errors against the targets."""
    errors = []
    for k, (img, target) in enumerate(zip(images, targets, strict=True)):
        names = _image_names(out, k, len(images))
        tag = "" if len(images) == 1 else f"_{k}"
        img32 = img.astype(np.float32)
        write_image(names[f"fitted_exr{tag}"], names[f"fitted_png{tag}"], img32)
        io.write_exr(names[f"residual_exr{tag}"], (target - img).astype(np.float32))
        write_error_png(names[f"residual_png{tag}"], error_image(img32, target))
        errors.append(compare_images(img32, target).as_dict())
    return errors
