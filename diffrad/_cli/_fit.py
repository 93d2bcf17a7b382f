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
import copy
import json
import math
import os
import xml.etree.ElementTree as ET

from .._cli import (
    _confirm_overwrite,
    _nonneg_int,
    _positive_float,
    _positive_int,
    _Timer,
)
from .._core._errors import DiffradError

QUANTITIES = ("emission", "reflectance")
SOLVERS = ("levenberg-marquardt", "gauss-newton", "bfgs")  # = diffrad._fit.SOLVERS


def _fit_spec(text: str) -> tuple[str, tuple[str, ...]]:
    quantity, sep, ids = text.partition(":")
    if not sep or quantity not in QUANTITIES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected emission:ID[,ID...] or reflectance:ID[,ID...]"
        )
    names = tuple(i.strip() for i in ids.split(",") if i.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"{text!r}: no shape id after {quantity}:")
    return quantity, names


def add_fit_parser(subparsers) -> argparse.ArgumentParser:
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
        help="emission:ID[,ID...] or reflectance:ID[,ID...] (repeatable)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--solver",
        default="levenberg-marquardt",
        choices=SOLVERS,
        help="optimistix solver (default: levenberg-marquardt)",
    )
    p.add_argument(
        "--mask",
        action="append",
        metavar="MASK.png",
        help="pixel weights (grey, 0 = ignore): once for all sensors or once per sensor",
    )
    p.add_argument(
        "--max-edge",
        type=_positive_float,
        metavar="H",
        help="longest patch edge in scene units (default: scene diagonal / 16)",
    )
    p.add_argument(
        "--rays",
        type=_positive_int,
        default=1024,
        metavar="N",
        help="form-factor rays per patch (default: 1024)",
    )
    p.add_argument(
        "--seed",
        type=_nonneg_int,
        default=0,
        metavar="S",
        help="random seed of form factors and camera samples (default: 0)",
    )
    p.add_argument(
        "--spp",
        type=_positive_int,
        metavar="N",
        help="camera samples per pixel of the model image (default: the film's)",
    )
    p.add_argument("--flat", action="store_true", help="flat-shaded model images")
    p.add_argument(
        "--max-steps",
        type=_positive_int,
        default=100,
        metavar="K",
        help="optimiser step limit (default: 100)",
    )
    p.add_argument(
        "--rtol",
        type=_positive_float,
        default=1e-9,
        metavar="T",
        help="optimiser relative tolerance (default: 1e-9)",
    )
    p.add_argument(
        "--atol",
        type=_positive_float,
        default=1e-9,
        metavar="T",
        help="optimiser absolute tolerance (default: 1e-9)",
    )
    p.add_argument(
        "--approximate-bsdf",
        action="store_true",
        help="use a non-diffuse BSDF's diffuse albedo (with a warning)",
    )
    p.add_argument(
        "--variant",
        default="llvm_ad_rgb",
        metavar="V",
        help="Mitsuba variant: llvm_ad_rgb (CPU, default) or cuda_ad_rgb (GPU)",
    )
    p.add_argument("--json", action="store_true", help="print fit.json on stdout")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


# ---------------------------------------------------------------------------------------------
# fitted.xml


def _fmt(values) -> str:
    return ", ".join(f"{float(v):.9g}" for v in values)


def _set_property(parent: ET.Element, name: str, values) -> None:
    """Replace the child property ``name`` (rgb, spectrum, texture, float...) by an rgb."""
    index = len(parent)
    for k, child in enumerate(list(parent)):
        if child.get("name") == name:
            index = min(index, k)
            parent.remove(child)
    parent.insert(index, ET.Element("rgb", {"name": name, "value": _fmt(values)}))


def _diffuse_of(bsdf: ET.Element, sid: str, by_id: dict) -> ET.Element:
    """The diffuse BSDF element inside ``bsdf`` (itself, or a twosided's nested one)."""
    kind = bsdf.get("type")
    if kind == "diffuse":
        return bsdf
    if kind == "twosided":
        inner = [c for c in bsdf if c.tag in ("bsdf", "ref")]
        if len(inner) == 1:
            child = inner[0]
            if child.tag == "ref":
                raise DiffradError(
                    f"shape {sid!r}: its twosided BSDF refers to BSDF {child.get('id')!r}; "
                    "write it inline to fit the reflectance"
                )
            return _diffuse_of(child, sid, by_id)
    raise DiffradError(
        f"shape {sid!r}: BSDF type {kind!r} is not diffuse; its reflectance cannot be written "
        "to fitted.xml"
    )


class FittedScene:
    """The scene's XML with values substituted: the emitter radiance of a shape (added if it
    had none) and the reflectance of its diffuse BSDF. A BSDF shared through ``<ref>`` with
    other shapes is copied, so that only the fitted shape changes."""

    def __init__(self, path: str):
        try:
            parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
            self.tree = ET.parse(path, parser=parser)
        except (ET.ParseError, OSError) as exc:
            raise DiffradError(
                f"{path}: cannot parse the XML to write fitted.xml ({exc})"
            ) from None
        self.path = path
        self.root = self.tree.getroot()

    def _shape(self, sid: str) -> ET.Element:
        found = [e for e in self.root.iter("shape") if e.get("id") == sid]
        if not found:
            raise DiffradError(
                f'shape {sid!r} is not in {self.path} as <shape id="{sid}"> (an '
                "included file, or a shape without an id?); give it an id in the XML"
            )
        return found[0]

    def set_emission(self, sid: str, radiance) -> None:
        shape = self._shape(sid)
        emitters = [c for c in shape if c.tag == "emitter"]
        if emitters:
            emitter = emitters[0]
            if emitter.get("type") != "area":
                raise DiffradError(f"shape {sid!r}: emitter type {emitter.get('type')!r}")
        else:
            emitter = ET.SubElement(shape, "emitter", {"type": "area"})
        _set_property(emitter, "radiance", radiance)

    def set_reflectance(self, sid: str, rho) -> None:
        shape = self._shape(sid)
        by_id = {e.get("id"): e for e in self.root if e.tag == "bsdf" and e.get("id")}
        inline = [c for c in shape if c.tag == "bsdf"]
        refs = [c for c in shape if c.tag == "ref" and c.get("name") in (None, "bsdf")]
        if inline:
            bsdf = inline[0]
        elif refs:
            ref = refs[0]
            bid = ref.get("id")
            if bid not in by_id:
                raise DiffradError(f"shape {sid!r}: BSDF {bid!r} is not a top-level <bsdf>")
            users = [r for r in self.root.iter("ref") if r.get("id") == bid]
            bsdf = by_id[bid]
            if len(users) > 1:  # shared: this shape gets its own copy
                new_id, k = f"{bid}__{sid}", 1
                while new_id in by_id:
                    new_id, k = f"{bid}__{sid}_{k}", k + 1
                bsdf = copy.deepcopy(bsdf)
                bsdf.set("id", new_id)
                pos = list(self.root).index(by_id[bid])
                self.root.insert(pos + 1, bsdf)
                ref.set("id", new_id)
        else:
            raise DiffradError(f"shape {sid!r} has no BSDF in {self.path}")
        _set_property(_diffuse_of(bsdf, sid, by_id), "reflectance", rho)

    def write(self, out_path: str) -> None:
        """Write, with relative file names re-expressed relative to the new location."""
        src = os.path.dirname(os.path.abspath(self.path))
        dst = os.path.dirname(os.path.abspath(out_path))
        for e in self.root.iter("string"):
            if e.get("name") == "filename":
                value = e.get("value", "")
                if value and not os.path.isabs(value) and "$" not in value:
                    e.set("value", os.path.relpath(os.path.join(src, value), dst))
        ET.indent(self.tree, space="    ")
        self.tree.write(out_path, encoding="utf-8", xml_declaration=True)


# ---------------------------------------------------------------------------------------------


def _read_mask(path: str):
    import numpy as np
    from PIL import Image, UnidentifiedImageError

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


def cmd_fit(args) -> int:
    """Run ``diffrad fit`` (parsed by ``add_fit_parser``); returns the exit code."""
    import numpy as np

    from .._core import _imageio as io
    from .._core._compare import compare_images, error_image, write_error_png
    from .._core._variant import set_variant
    from .._formfactors._compute import compute_form_factors
    from .._inverse._fit import fit, fit_problem, model_images
    from .._patches._mesh import make_patches
    from .._scene._load import load_scene

    out = args.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise DiffradError(f"--out {out}: exists and is not a directory")
    wanted: dict[str, list[str]] = {"emission": [], "reflectance": []}
    for quantity, ids in args.fit:
        for sid in ids:
            if sid not in wanted[quantity]:
                wanted[quantity].append(sid)
    # Targets and masks are checked before anything expensive.
    targets = [io.read_exr(p) for p in args.target]
    for path, t in zip(args.target, targets, strict=True):
        bad = int(np.count_nonzero(~np.isfinite(t)))
        if bad:
            raise DiffradError(f"{path}: {bad} NaN or inf pixel value(s)")
    masks = [_read_mask(p) for p in (args.mask or [])]

    timer = _Timer()
    variant = set_variant(args.variant)
    scene = timer.stage(
        "load",
        load_scene,
        args.scene,
        max_edge=args.max_edge,
        approximate_bsdf=args.approximate_bsdf,
    )
    sensors = scene.sensors
    if not sensors:
        raise DiffradError(f"{args.scene}: the scene has no sensor to compare targets with")
    if len(targets) != len(sensors):
        raise DiffradError(
            f"{len(targets)} --target image(s) for {len(sensors)} sensor(s) in {args.scene}: "
            "give one per sensor, in the scene's order"
        )
    for k, (path, t, s) in enumerate(zip(args.target, targets, sensors, strict=True)):
        w, h = (int(c) for c in s.film().crop_size())
        if t.shape[:2] != (h, w):
            raise DiffradError(f"{path} is {t.shape[1]}x{t.shape[0]}, sensor {k} renders {w}x{h}")
    if masks and len(masks) not in (1, len(sensors)):
        raise DiffradError(f"{len(masks)} --mask images for {len(sensors)} sensor(s)")
    for k, m in enumerate(masks):
        w, h = (int(c) for c in sensors[min(k, len(sensors) - 1)].film().crop_size())
        if m.shape != (h, w):
            raise DiffradError(f"{args.mask[k]} is {m.shape[1]}x{m.shape[0]}, the film is {w}x{h}")
    ids = [s.id for s in scene.shapes]
    for quantity, names in wanted.items():
        for sid in names:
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

    files = {
        "report": os.path.join(out, "fit.json"),
        "scene": os.path.join(out, "fitted.xml"),
        "convergence": os.path.join(out, "convergence.csv"),
    }
    for k in range(len(sensors)):
        files.update(_image_names(out, k, len(sensors)))
    _confirm_overwrite(list(files.values()), args.overwrite)

    show = not args.quiet
    patches = timer.stage("patches", make_patches, scene, max_edge=args.max_edge)
    ff = timer.stage(
        "form_factors",
        compute_form_factors,
        patches,
        rays=args.rays,
        seed=args.seed,
        show_progress=show,
    )
    problem = timer.stage(
        "camera_weights",
        fit_problem,
        scene,
        patches=patches,
        form_factors=ff,
        spp=args.spp,
        smooth=not args.flat,
        seed=args.seed,
    )
    result = timer.stage(
        "fit",
        fit,
        problem,
        targets,
        fit_emission=wanted["emission"],
        fit_reflectance=wanted["reflectance"],
        solver=args.solver,
        mask=(masks if len(masks) > 1 else masks[0]) if masks else None,
        rtol=args.rtol,
        atol=args.atol,
        max_steps=args.max_steps,
    )
    radiosity, images = timer.stage("render", model_images, problem, result)

    os.makedirs(out, exist_ok=True)
    fitted = FittedScene(args.scene)
    for p in result.parameters:
        if p.quantity == "emission":
            fitted.set_emission(p.shape_id, np.array(p.value) / math.pi)
        else:
            fitted.set_reflectance(p.shape_id, p.value)
    fitted.write(files["scene"])
    errors = []
    for k, (img, target) in enumerate(zip(images, targets, strict=True)):
        names = _image_names(out, k, len(images))
        tag = "" if len(images) == 1 else f"_{k}"
        img32 = img.astype(np.float32)
        io.write_exr(names[f"fitted_exr{tag}"], img32)
        io.write_png(names[f"fitted_png{tag}"], img32)
        io.write_exr(names[f"residual_exr{tag}"], (target - img).astype(np.float32))
        write_error_png(names[f"residual_png{tag}"], error_image(img32, target))
        errors.append(compare_images(img32, target).as_dict())
    with open(files["convergence"], "w") as fh:
        fh.write("step,loss,loss_accepted,solves\n")
        for h in result.history:
            fh.write(f"{h.step},{h.loss!r},{h.loss_accepted!r},{h.solves}\n")

    report = {
        "scene": args.scene,
        "variant": variant,
        "targets": list(args.target),
        "masks": list(args.mask or []),
        "patches": patches.n,
        "form_factors": {"method": ff.method, "rays": ff.rays, "seed": ff.seed, "nnz": ff.nnz},
        "camera": [
            {"sensor": c.sensor, "spp": c.spp, "smooth": c.smooth, "nnz": c.nnz}
            for c in problem.cameras
        ],
        **result.as_dict(),
        "image_error": errors,
        "timings_s": timer.total(),
        "outputs": files,
    }
    for entry in report["parameters"]:
        if entry["quantity"] == "emission":  # the XML's area-light radiance L = E / pi
            entry["radiance"] = [v / math.pi for v in entry["value"]]
    with open(files["report"], "w") as fh:
        json.dump(report, fh, indent=2)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"{result.solver}: {result.status} after {result.iterations} steps, residual RMS "
            f"{result.residual_rms:.3e}, {result.seconds:.2f} s"
        )
        for p in result.parameters:
            v = ", ".join(f"{a:.6g} ± {b:.2g}" for a, b in zip(p.value, p.uncertainty, strict=True))
            print(f"  {p.shape_id:16s} {p.quantity:11s} {v}")
        for key, path in files.items():
            print(f"  {key:14s} {path}")
    return 0
