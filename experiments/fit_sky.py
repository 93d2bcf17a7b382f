"""A real scene's sky strength (issue 29): the living room's environment map scaled by an
unknown RGB factor, fitted with ``diffrad fit --fit emitter:ID`` from two path-traced views.

    python experiments/fit_sky.py [--factor 1.3 0.8 1.1] [--target-spp 1024] [--check-spp 256]
                                  [--ref-spp 2048] [--work out/fit_sky] [--table FILE.md]
                                  [--fit-options ...]

1. Scene copies under ``--work`` (links to the living room's models and textures; the shared
   folder is read-only): ``start/scene.xml``, the scene as given with two sensors (its own
   camera and one turned by ``--yaw`` degrees and moved forward by ``--dolly`` metres, as
   ``experiments/walkthrough.py`` makes them) and the id ``sky`` on its envmap (written
   before ``--fit emitter:envmap`` named the file's unnamed envmap by its type; the same
   values either way); ``true/scene.xml``, the same with the
   envmap's bitmap multiplied per channel by ``--factor`` (written as an EXR: Mitsuba's
   envmap takes one scalar ``scale``, not an RGB one); ``*/view3.xml``, the same scenes
   seen from a third camera (turned the other way, ``--yaw3``, ``--dolly3``).
2. The targets: the true scene's two views path-traced at ``--target-spp`` (``diffrad
   reference``: Mitsuba's ``path``, unbounded depth, the film's own box filter).
3. ``diffrad fit start/scene.xml --target ... --target ... --fit emitter:sky`` as a whole
   process (the start is the factor 1 of the file as given; the strengths are linear
   unknowns, so no start plays a part); its fit.json's values and 1-sigma against the truth.
   Then the same fit from the room's pixels alone (``--mask`` per sensor: the pixels whose
   camera rays all hit a surface with a diffuse lobe, ``room_masks``), which tests the
   radiosity model itself: the first fit rests mostly on the sky seen through the windows,
   which the model shows exactly (its loss is the plain squared error, and the sky is 10-35
   against 0.1-1 in the room).
4. The third view: the fitted scene (``fitted.xml`` with the third camera) and the true
   scene path-traced at ``--check-spp`` with the same seed, each against a ``--ref-spp``
   reference of the true scene's third view made of two halves of independent seeds, whose
   own noise is subtracted (as ``experiments/error_estimate.py`` does).

Path-traced images are cached under ``--work`` (delete them to re-render); the fit and the
fitted scene's render always run. Prints a markdown table (and writes it to ``--table``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import numpy as np  # noqa: E402
from walkthrough import measured_mse, view_matrices  # noqa: E402

from diffrad._core._compare import REL_EPSILON  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402

CLI = [sys.executable, "-m", "diffrad"]
SCENE = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"
SKY = "sky"  # the id given to the scene's envmap


def _sensor_with(sensor: str, matrix: np.ndarray) -> str:
    old = re.search(r'<matrix value="([^"]+)"', sensor).group(1)
    return sensor.replace(old, " ".join(f"{x:.9g}" for x in matrix.ravel()))


def cameras(yaw: float, dolly: float, yaw3: float, dolly3: float) -> tuple[str, list[str]]:
    """The scene's sensor block and three sensor blocks: its own camera, the second and the
    third view (walkthrough.py's turn about the vertical and move forward)."""
    text = SCENE.read_text()
    sensor = re.search(r"<sensor.*?</sensor>", text, re.S).group(0)
    m0 = np.array([float(x) for x in re.search(r'<matrix value="([^"]+)"', sensor).group(1)
                   .split()]).reshape(4, 4)  # fmt: skip
    second = view_matrices(m0, 2, yaw, dolly)[1]
    third = view_matrices(m0, 2, yaw3, dolly3)[1]
    return sensor, [sensor, _sensor_with(sensor, second), _sensor_with(sensor, third)]


def write_scene(folder: Path, sensors: list[str], envmap: str) -> Path:
    """A copy of the living room with the given sensor blocks in place of its own, its envmap
    named ``SKY`` and reading ``envmap`` (relative to the copy), links to models/textures."""
    text = SCENE.read_text()
    own = re.search(r"<sensor.*?</sensor>", text, re.S).group(0)
    text = text.replace(own, "\n".join(sensors))
    text, n = re.subn(r'<emitter type="envmap" >', f'<emitter type="envmap" id="{SKY}">', text)
    assert n == 1, "the living room's envmap was not found"
    text = text.replace('value="textures/Sky 19.exr"', f'value="{envmap}"')
    folder.mkdir(parents=True, exist_ok=True)
    for sub in ("models", "textures"):
        link = folder / sub
        if not link.exists():
            link.symlink_to(SCENE.parent / sub)
    path = folder / f"scene{len(sensors)}.xml" if len(sensors) != 2 else folder / "scene.xml"
    path.write_text(text)
    return path


def scaled_sky(path: Path, factor) -> None:
    """The living room's sky bitmap times ``factor`` per channel, as a float32 RGB EXR
    (written here with Mitsuba's Bitmap, independently of fitted.xml's writer)."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    src = mi.Bitmap(str(SCENE.parent / "textures" / "Sky 19.exr"))
    rgb = np.array(src.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, False))
    out = (rgb * np.asarray(factor, np.float32)).astype(np.float32)
    mi.Bitmap(out, mi.Bitmap.PixelFormat.RGB).write(str(path))


def with_camera(scene: Path, camera: str, out: Path) -> Path:
    """``scene`` (a file written by ``write_scene`` or diffrad's fitted.xml) with its sensors
    replaced by ``camera``, in the same folder (so that its relative paths hold)."""
    text = scene.read_text()
    blocks = list(re.finditer(r"<sensor.*?</sensor>", text, re.S))
    text = text[: blocks[0].start()] + camera + text[blocks[-1].end() :]
    out.write_text(text)
    return out


def trace(scene: Path, spp: int, out: Path, *, sensor: int = 0, seed: int = 0) -> dict:
    """``diffrad reference`` as a whole process, cached: {"seconds", "load"} of the run that
    made ``out`` (kept beside it as OUT.json)."""
    side = out.with_suffix(".json")
    if out.exists() and side.exists():
        return json.loads(side.read_text())
    t = time.perf_counter()
    subprocess.run([*CLI, "reference", str(scene), "--spp", str(spp), "--sensor", str(sensor),
                    "--seed", str(seed), "--out", str(out), "--quiet", "--overwrite"],
                   check=True)  # fmt: skip
    run = {"seconds": time.perf_counter() - t, "load": os.getloadavg()[0], "spp": spp}
    side.write_text(json.dumps(run))
    print(f"  {out.name}: {spp} spp in {run['seconds']:.1f} s (load {run['load']:.1f})",
          flush=True)  # fmt: skip
    return run


def run_fit(start: Path, targets, out: Path, options) -> dict:
    """``diffrad fit START --target ... --fit emitter:sky --out OUT`` as a whole process,
    cached (OUT/run.json: its command line, wall s and load): {"seconds", "load", "value"
    (3,), "sigma" (3,), "report" (fit.json)}."""
    argv = [*CLI, "fit", str(start), *(a for t in targets for a in ("--target", str(t))),
            "--fit", f"emitter:{SKY}", "--out", str(out), "--quiet", *options]  # fmt: skip
    cached = out / "run.json"
    if cached.exists() and json.loads(cached.read_text())["argv"] == argv[1:]:
        run = json.loads(cached.read_text())
    else:
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        proc = subprocess.run(argv, capture_output=True, text=True)
        seconds = time.perf_counter() - t
        print(proc.stdout, proc.stderr[-3000:], sep="\n", flush=True)
        proc.check_returncode()
        run = {"argv": argv[1:], "seconds": seconds, "load": os.getloadavg()[0]}
        cached.write_text(json.dumps(run))
    run["report"] = json.loads((out / "fit.json").read_text())
    (entry,) = [p for p in run["report"]["parameters"] if p["quantity"] == "emitter"]
    run["value"], run["sigma"] = np.array(entry["value"]), np.array(entry["uncertainty"])
    return run


def room_masks(scene: Path, folder: Path, samples: int = 16) -> list[Path]:
    """Per sensor of ``scene``, a PNG mask of the pixels whose ``samples`` jittered camera
    rays all hit a surface with a diffuse lobe and no null or delta one: the room, lit by
    the sky only through the radiosity model. Off: the sky seen through the windows, the
    mirror, the glass, the steel and the plants' alpha-masked leaves."""
    import drjit as dr
    import mitsuba as mi
    from PIL import Image

    mi.set_variant("llvm_ad_rgb")
    ms = mi.load_file(str(scene))
    paths = []
    for k, sensor in enumerate(ms.sensors()):
        w, h = (int(c) for c in sensor.film().crop_size())
        n = w * h * samples
        pix = np.arange(n) // samples
        jit = np.random.default_rng(k).random((2, n))
        pos = mi.Point2f((pix % w + jit[0]) / w, (pix // w + jit[1]) / h)
        ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
        si = ms.ray_intersect(ray)
        flags = dr.select(si.is_valid(), si.bsdf(ray).flags(), 0)
        good = (si.is_valid() & mi.has_flag(flags, mi.BSDFFlags.DiffuseReflection)
                & ~mi.has_flag(flags, mi.BSDFFlags.Null)
                & ~mi.has_flag(flags, mi.BSDFFlags.Delta))  # fmt: skip
        ok = np.array(good).reshape(h, w, samples).all(axis=2)
        paths.append(folder / f"room_mask_{k}.png")
        Image.fromarray((ok * 255).astype(np.uint8)).save(paths[-1])
        print(f"  {paths[-1].name}: {100 * ok.mean():.1f}% of the pixels", flush=True)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--factor", type=float, nargs=3, default=[1.3, 0.8, 1.1])
    parser.add_argument("--target-spp", type=int, default=1024)
    parser.add_argument("--check-spp", type=int, default=256)
    parser.add_argument("--ref-spp", type=int, default=2048, help="in two halves")
    parser.add_argument("--yaw", type=float, default=30.0)
    parser.add_argument("--dolly", type=float, default=0.8)
    parser.add_argument("--yaw3", type=float, default=-20.0)
    parser.add_argument("--dolly3", type=float, default=0.4)
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "fit_sky")
    parser.add_argument("--table", type=Path)
    parser.add_argument("--no-variants", dest="variants", action="store_false",
                        help="only the fit from all pixels (not the fewer-pixel ones)")  # fmt: skip
    parser.add_argument("--fit-options", nargs=argparse.REMAINDER, default=[],
                        help="extra diffrad fit options (default: none)")  # fmt: skip
    args = parser.parse_args()
    factor = np.array(args.factor)
    work = args.work

    # 1. The scenes.
    _, sensors = cameras(args.yaw, args.dolly, args.yaw3, args.dolly3)
    start = write_scene(work / "start", sensors[:2], "textures/Sky 19.exr")
    sky = work / "true" / "sky_true.exr"
    sky.parent.mkdir(parents=True, exist_ok=True)
    if not sky.exists():
        scaled_sky(sky, factor)
    true = write_scene(work / "true", sensors[:2], sky.name)
    true3 = with_camera(true, sensors[2], work / "true" / "view3.xml")

    # 2. The targets, and the third view's reference and the true scene's check render.
    renders = {}
    targets = [work / "true" / f"target_view{k}_{args.target_spp}spp.exr" for k in (0, 1)]
    for k, path in enumerate(targets):
        renders[f"target, view {k}"] = trace(true, args.target_spp, path, sensor=k, seed=k + 1)
    half = args.ref_spp // 2
    halves = [work / "true" / f"ref_view3_{half}spp_seed{k}.exr" for k in (0, 1)]
    for k, path in enumerate(halves):
        renders[f"reference half {k}, view 3"] = trace(true3, half, path, seed=(1 << 20) + k)
    check_true = work / "true" / f"view3_{args.check_spp}spp.exr"
    renders["true scene, view 3"] = trace(true3, args.check_spp, check_true, seed=99)

    # 3. The fit, as a whole process, on the scene with its strength as given; then the same
    # from fewer pixels: without those that show a glossy surface (--skip-glossy), the
    # room's alone (masks: no sky), and the room's without the glossy ones.
    masks = [a for m in room_masks(start, work / "start") for a in ("--mask", str(m))]
    variants = {"all pixels": ("fit", [])}
    if args.variants:
        variants |= {
            "--skip-glossy": ("fit_skip_glossy", ["--skip-glossy"]),
            "room (mask)": ("fit_room", masks),
            "room (mask), --skip-glossy": ("fit_room_skip_glossy", [*masks, "--skip-glossy"]),
        }
    fits = {name: run_fit(start, targets, work / folder, [*args.fit_options, *options])
            for name, (folder, options) in variants.items()}  # fmt: skip
    main_fit = fits["all pixels"]

    # 4. The fitted scene from the third view, same spp and seed as the true scene's.
    fit_dir = work / "fit"
    fitted3 = with_camera(fit_dir / "fitted.xml", sensors[2], fit_dir / "fitted_view3.xml")
    check_fit = fit_dir / f"view3_{args.check_spp}spp.exr"
    renders["fitted scene, view 3"] = trace(fitted3, args.check_spp, check_fit, seed=99)
    h0, h1 = (read_exr(str(p)).astype(np.float64) for p in halves)
    ref, ref_var = 0.5 * (h0 + h1), (0.5 * (h0 - h1)) ** 2
    ref_noise = float(np.mean(ref_var / (ref**2 + REL_EPSILON)))
    err_true = measured_mse(read_exr(str(check_true)), ref, ref_var)
    err_fit = measured_mse(read_exr(str(check_fit)), ref, ref_var)

    extra = " " + " ".join(args.fit_options) if args.fit_options else ""
    rows = [
        f"Living room, envmap scaled by {tuple(args.factor)} per channel; targets: views 0 and 1 "
        f"path-traced at {args.target_spp} spp; `diffrad fit --fit emitter:{SKY}{extra}` from "
        "the file's own strength (1, 1, 1), as whole processes. Error: fitted / true - 1; "
        "error / 1σ of fit.json's Gauss-Newton 1σ.",
        "",
        "| pixels fitted | pixels (view 0, 1) | R | G | B | error / 1σ (R, G, B) "
        "| relative image error | wall s (load) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, run in fits.items():
        v, sg, rep = run["value"], run["sigma"], run["report"]
        err = v / factor - 1
        rows.append(
            f"| {name} | {', '.join(str(n) for n in rep['pixels_fitted'])} | "
            + " | ".join(f"{v[i]:.4f} ({100 * err[i]:+.2f}%)" for i in range(3))
            + " | "
            + ", ".join(f"{(v[i] - factor[i]) / sg[i]:+.1f}" for i in range(3))
            + f" | {rep['relative_error']:.3e} | {run['seconds']:.1f} ({run['load']:.1f}) |"
        )
    rep = main_fit["report"]
    rows += [
        "",
        f"Third view (yaw {args.yaw3:g}°, dolly {args.dolly3:g} m), path-traced at "
        f"{args.check_spp} spp (seed 99) against a {args.ref_spp}-spp reference of the true "
        f"scene in two halves (its own noise, {ref_noise:.2e}, subtracted):",
        "",
        "| scene | relative MSE | ratio to the true scene's |",
        "|---|---|---|",
        f"| true | {err_true:.3e} | 1 |",
        f"| fitted (all pixels) | {err_fit:.3e} | {err_fit / err_true:.3f} |",
        "",
        f"The fit from all pixels: {main_fit['seconds']:.1f} s as a whole process (stages: "
        + ", ".join(f"{k} {v:.1f}" for k, v in rep["timings_s"].items())
        + f"), {rep['patches']} patches, {rep['iterations']} iterations.",
        "Path tracing, `diffrad reference` as whole processes (s at load): "
        + ", ".join(f"{k} {r['spp']} spp {r['seconds']:.1f} ({r['load']:.1f})"
                    for k, r in renders.items()) + ".",
    ]  # fmt: skip
    text = "\n".join(rows)
    print(text)
    if args.table:
        args.table.write_text(text + "\n")


if __name__ == "__main__":
    main()
