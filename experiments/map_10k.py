"""A per-patch emission map of about 10,000 unknowns (issue 29): the panel room's ceiling as
a mesh of Q x Q quads (2 Q^2 triangles; Q = 41: 3,362 triangles, 10,086 RGB unknowns), the
rest of the room at --max-edge 0.6, fitted from a uniform start with ``diffrad fit --fit
emission-map:ceiling`` as a whole process, and the table of its times.

  .venv/bin/python experiments/map_10k.py [--out DIR] [--quads 41] [--spp 256]
      [--extra "--emitter-columns rays ..."] [--label NAME]

Targets: Mitsuba ``path`` renders of the true scene (the ceiling's panel texture on the
mesh's uv). The start: the same ceiling glowing uniformly at the true mean radiance. Prints
one table row per run: unknowns, patches, the fit's iterations, solves, evaluations, its
stage times from fit.json and the whole process's wall time, the relative image error, and
the uptime load before and after; then (untimed) the held-back view: a third camera that
looks up at the ceiling and took no part in the fit, where Mitsuba path-traces the fitted
scene (fitted.xml) and the true scene at --spp against a reference of the true scene at
4 x --spp, and their relative MSEs (``diffrad compare``'s) and ratio.

  .venv/bin/python experiments/map_10k.py --held-back out/map_10k/fit_NAME   (only that)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
EXE = str(Path(sys.executable).with_name("diffrad"))

CEILING = re.compile(r'<shape type="rectangle" id="ceiling">.*?</shape>', re.S)


def ceiling_ply(path: Path, quads: int) -> int:
    """The panel room's ceiling (x in [-2, 2], y = 3, z in [-2.5, 2.5], facing down) as
    ``quads`` x ``quads`` quads with the rectangle's uv ((x + 1) / 2, (y + 1) / 2 in its
    local frame): an ASCII PLY; returns its triangle count."""
    t = np.linspace(-1.0, 1.0, quads + 1)
    lx, ly = np.meshgrid(t, t, indexing="xy")  # local rectangle coordinates
    verts = np.stack([2.0 * lx, np.full_like(lx, 3.0), 2.5 * ly], axis=-1).reshape(-1, 3)
    uv = np.stack([(lx + 1) / 2, (ly + 1) / 2], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(quads), np.arange(quads), indexing="xy")
    a = (j * (quads + 1) + i).ravel()
    b, c, d = a + 1, a + quads + 2, a + quads + 1
    # Counter-clockwise in the local (x, y): the normal is local +z, world -y (down).
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    lines = [
        "ply", "format ascii 1.0", f"element vertex {len(verts)}", "property float x",
        "property float y", "property float z", "property float u", "property float v",
        f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header",
    ]  # fmt: skip
    lines += [
        f"{x:.7g} {y:.7g} {z:.7g} {u:.7g} {v:.7g}"
        for (x, y, z), (u, v) in zip(verts, uv, strict=True)
    ]
    lines += [f"3 {p} {q} {r}" for p, q, r in faces]
    path.write_text("\n".join(lines) + "\n")
    return len(faces)


def scenes(out: Path, quads: int) -> tuple[Path, Path, int]:
    """(true scene, start scene, ceiling triangles) in ``out``."""
    tris = ceiling_ply(out / "ceiling.ply", quads)
    src = (ROOT / "scenes" / "panel_room.xml").read_text()
    texture = str(ROOT / "scenes" / "textures" / "ceiling_panels.exr")
    true_shape = (
        '<shape type="ply" id="ceiling"><string name="filename" value="ceiling.ply"/>'
        '<boolean name="face_normals" value="true"/><ref id="white"/>'
        '<emitter type="area"><texture type="bitmap" name="radiance">'
        f'<string name="filename" value="{texture}"/>'
        '<string name="filter_type" value="nearest"/></texture></emitter></shape>'
    )
    true_xml = out / "room_true.xml"
    true_xml.write_text(CEILING.sub(lambda _: true_shape, src))
    from diffrad._core._imageio import read_exr

    mean_l = float(read_exr(texture).astype(np.float64).mean())
    start_shape = re.sub(
        r'<texture type="bitmap" name="radiance">.*?</texture>',
        f'<rgb name="radiance" value="{mean_l:.6g}"/>',
        true_shape,
        flags=re.S,
    )
    start_xml = out / "room_start.xml"
    start_xml.write_text(CEILING.sub(lambda _: start_shape, src))
    return true_xml, start_xml, tris


def path_targets(true_xml: Path, out: Path, spp: int) -> list[str]:
    import mitsuba as mi

    from diffrad._core._imageio import write_exr
    from diffrad._core._variant import set_variant

    set_variant("llvm_ad_rgb")
    scene = mi.load_file(str(true_xml), optimize=False)
    paths = []
    for k in range(len(scene.sensors())):
        img = np.asarray(mi.render(scene, sensor=k, spp=spp, seed=k), dtype=np.float32)
        paths.append(str(out / f"target_{k}.exr"))
        write_exr(paths[-1], img)
    return paths


HELD_BACK = {
    "type": "perspective", "fov": 75.0,
    "film": {"type": "hdrfilm", "width": 160, "height": 120, "rfilter": {"type": "gaussian"}},
    "sampler": {"type": "independent"},
}  # fmt: skip


def held_back(fit_dir: Path, out: Path, spp: int) -> str:
    """The held-back view's row (module docstring): relative MSE of the fitted and of the
    true scene at ``spp`` against the true scene at 4 ``spp`` (cached in ``out``)."""
    import mitsuba as mi

    from diffrad._core._compare import compare_images
    from diffrad._core._imageio import read_exr, write_exr
    from diffrad._core._variant import set_variant

    set_variant("llvm_ad_rgb")
    sensor = mi.load_dict({**HELD_BACK, "to_world": mi.ScalarTransform4f().look_at(
        origin=[0.6, 1.1, 1.6], target=[-0.4, 3.0, -1.0], up=[0, 1, 0])})  # fmt: skip

    def render(xml: Path, n: int, seed: int) -> np.ndarray:
        scene = mi.load_file(str(xml), optimize=False)
        return np.asarray(mi.render(scene, sensor=sensor, spp=n, seed=seed), dtype=np.float64)

    ref_path = out / f"held_back_reference_{4 * spp}.exr"
    if not ref_path.exists():
        write_exr(str(ref_path), render(out / "room_true.xml", 4 * spp, 1000).astype(np.float32))
    ref = read_exr(str(ref_path)).astype(np.float64)
    fitted = compare_images(render(fit_dir / "fitted.xml", spp, 7), ref).relative_mse
    true = compare_images(render(out / "room_true.xml", spp, 7), ref).relative_mse
    return (f"| {fit_dir.name} | {spp} | {fitted:.3e} | {true:.3e} | {fitted / true:.2f} "
            f"| {os.getloadavg()[0]:.1f} |")  # fmt: skip


HELD_BACK_HEADER = (
    "| fit | spp | held-back view: fitted scene rel. MSE | true scene rel. MSE | ratio "
    "| load (1 min) |\n|---|---|---|---|---|---|"
)


def breakdown(start_xml: Path, targets: list[str], exact: bool, stage_iter: int) -> list[str]:
    """In process: what the fit's time goes to. The problem (patches, ray-traced F, camera
    weights), the exact map columns (``exact``), one objective evaluation (a primal and an
    adjoint solve, cold and warm-started), the data Hessian's probe estimate (a batched
    adjoint solve of 32 probes; its second call, reused), and one stage of the prior path
    (L-BFGS-B, ``stage_iter`` iterations at lambda_0), with solves and evaluations."""
    from diffrad._core._imageio import read_exr
    from diffrad._core._variant import set_variant

    set_variant("llvm_ad_rgb")
    import diffrad
    from diffrad._formfactors._exact import exact_columns
    from diffrad._inverse._fit import fit_problem
    from diffrad._inverse._mapfit import minimise, path_weights
    from diffrad._inverse._model import ForwardModel
    from diffrad._inverse._problem import check_masks, check_targets, unknowns
    from diffrad._inverse._unknowns import prior_kind

    rows = []

    def row(what, seconds, note=""):
        rows.append(f"| {what} | {seconds:.2f} | {note} | {os.getloadavg()[0]:.1f} |")
        print(rows[-1], flush=True)

    t = time.perf_counter()
    problem = fit_problem(diffrad.load_scene(str(start_xml)), max_edge=0.6)
    p = problem.patches
    row("patches, ray-traced F (1024 rays), camera weights", time.perf_counter() - t,
        f"{p.n} patches, F {problem.form_factors.nnz} entries")  # fmt: skip
    blocks, initial = unknowns(problem, emission_maps=["ceiling"])
    if exact:
        import dataclasses

        only = np.zeros(p.n, dtype=bool)
        only[blocks[0].entry_patch] = True
        t = time.perf_counter()
        ff = exact_columns(problem.form_factors, p, only)
        row("exact map columns (closed form)", time.perf_counter() - t, f"F {ff.nnz} entries")
        problem = dataclasses.replace(problem, form_factors=ff)
    imgs = check_targets(problem, [read_exr(t).astype(np.float64) for t in targets])
    masks = check_masks(problem, None)
    kinds = (prior_kind(blocks[0], "auto"),)
    e_ref = float(np.max(initial[0]))
    model = ForwardModel(problem, blocks, kinds, imgs, masks, np.zeros(len(imgs), bool), e_ref,
                         1e-8, np.random.default_rng(0))  # fmt: skip
    z = model.join(initial, np.ones(len(imgs)))
    for label in ("cold", "warm (z + 1%)"):
        t, solves = time.perf_counter(), model.solves
        model.objective(z, 0.0, "train")
        its = [st.iterations for st in model.solve.stats[solves:]]
        row(f"one objective evaluation, {label}", time.perf_counter() - t,
            f"primal + adjoint BiCGSTAB iterations {its}")  # fmt: skip
        z = z * 1.01
    for label in ("first", "second (reused)"):
        t, solves = time.perf_counter(), model.solves
        model.curvature(z)
        its = [st.iterations for st in model.solve.stats[solves:]]
        row(f"data Hessian diagonal, 32 probes, {label} call", time.perf_counter() - t,
            f"solves {len(its)}, iterations {its}")  # fmt: skip
    lam = path_weights(model, z)[0]
    t, solves, evals = time.perf_counter(), model.solves, model.evaluations
    _, status, nit, _ = minimise(model, z, lam, "train", stage_iter, "stage", False)
    row(f"one prior-path stage (lambda_0, at most {stage_iter} iterations)",
        time.perf_counter() - t, f"{nit} iterations, {model.evaluations - evals} evaluations, "
        f"{model.solves - solves} solves, {status}")  # fmt: skip
    return rows


def load() -> str:
    return os.getloadavg().__repr__()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/map_10k")
    ap.add_argument("--quads", type=int, default=41)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--extra", default="", help="more diffrad fit options (one string)")
    ap.add_argument("--label", default="")
    ap.add_argument("--profile", action="store_true", help="run the fit under py-spy")
    ap.add_argument(
        "--breakdown",
        action="store_true",
        help="in process: the time of each part of the fit (no whole fit)",
    )
    ap.add_argument("--exact", action="store_true", help="--breakdown with exact columns")
    ap.add_argument("--stage-iter", type=int, default=30)
    ap.add_argument("--held-back", metavar="FIT_DIR", help="only score FIT_DIR's held-back view")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.held_back:
        print(HELD_BACK_HEADER)
        print(held_back(Path(args.held_back), out, args.spp))
        return 0
    true_xml, start_xml, tris = scenes(out, args.quads)
    targets = sorted(str(p) for p in out.glob("target_*.exr"))
    stamp = out / f"targets_{args.quads}_{args.spp}.json"
    if not stamp.exists() or not targets:
        targets = path_targets(true_xml, out, args.spp)
        stamp.write_text(json.dumps(targets))
    if args.breakdown:
        print("| part | seconds | what | load (1 min) |\n|---|---|---|---|")
        breakdown(start_xml, targets, args.exact, args.stage_iter)
        return 0
    fit_dir = out / ("fit_" + (args.label or "default"))
    argv = [EXE, "fit", str(start_xml), *[a for t in targets for a in ("--target", t)],
            "--fit", "emission-map:ceiling", "--max-edge", "0.6", "--out", str(fit_dir),
            "--overwrite", "--quiet", "--no-cache", *shlex.split(args.extra)]  # fmt: skip
    if args.profile:
        argv = [str(Path(sys.executable).with_name("py-spy")), "record", "-o",
                str(out / f"profile_{args.label or 'default'}.txt"), "-f", "raw", "-r", "20",
                "--", *argv]  # fmt: skip
    before = os.getloadavg()
    t = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = os.getloadavg()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr[-3000:]}")
    r = json.loads((fit_dir / "fit.json").read_text())
    print(
        "| run | ceiling triangles | unknowns | patches | iterations | solves | evaluations "
        "| fit (s) | whole process (s) | relative error | status | load (1 min, before / after) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    print(f"| {args.label or 'default'} {args.extra} | {tris} | {r['unknowns']} | {r['patches']} "
          f"| {r['iterations']} | {r['solves']} | {r.get('evaluations')} | {r['seconds']:.1f} "
          f"| {wall:.1f} | {r['relative_error']:.3e} | {r['status']} "
          f"| {before[0]:.1f} / {after[0]:.1f} |", flush=True)  # fmt: skip
    print(HELD_BACK_HEADER)
    print(held_back(fit_dir, out, args.spp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
