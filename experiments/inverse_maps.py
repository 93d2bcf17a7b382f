"""Maps as unknowns (issue 15): recover known maps from path-traced images, check the fitted
scene on a view that was not fitted, and time a large reflectance map.

  .venv/bin/python experiments/inverse_maps.py [--out DIR] [--spp 256]
      [--part panels|panes|large|all] [--grids patch,layout,...]

panels, panes: a room whose emitter is a grid of cells, some lit (bitmap radiance, nearest
  filtering): scenes/panel_room.xml (a ceiling of 4 x 4 panels, 7 lit; the panels' edges
  are the mesh's) and scenes/pane_wall.xml (a wall of 3 x 2 panes, 4 lit in colour; the
  panes cut through the mesh's quads). Two path-traced targets of the room's sensors
  (neither sees the emitter; the second is scaled by 0.5, an unknown exposure), a start
  scene whose emitter glows uniformly, and `diffrad fit --fit emission-map:ID[@WxH]
  --exposure free [--rays N]` as a whole process, once per map resolution of --grids
  (patch: per triangle; layout: the emitter's own cells). Per cell: fitted power (sum E A
  over the cell's patches of fitted.xml, loaded back by diffrad) against the truth.
  Held-back view: fitted.xml and the true scene path-traced from a third camera at the same
  spp, each scored against a 16x-spp reference of the true scene.
large: the Cornell box with a checkerboard floor and back wall (reflectance textures), both
  fitted as reflectance maps (`reflectance-map:floor,back`) from a uniform grey start:
  2 x 2048 patches x RGB = 12,288 unknowns, whole-process wall time, and the recovered
  maps' per-patch error.

Writes DIR/inverse_maps_PART.md (tables) and DIR/ROOM/cells_GRID.png (true, fitted, error
per cell).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import mitsuba as mi  # noqa: E402

from diffrad._core._compare import compare_images  # noqa: E402
from diffrad._core._imageio import write_exr  # noqa: E402
from diffrad._core._variant import set_variant  # noqa: E402

EXE = str(Path(sys.executable).with_name("diffrad"))
EXPOSURE = 0.5  # the second target's (unknown) exposure


@dataclass(frozen=True)
class Room:
    """A scene whose emitter ``shape`` is a grid of lit and dark cells (its bitmap radiance
    ``texture``, nearest filtered), seen by two sensors that do not show it."""

    name: str
    scene: Path
    shape: str
    texture: Path
    max_edge: float  # m
    held_out: dict  # the third camera's origin, target and fov (not fitted)


ROOMS = {
    # 512 ceiling triangles (16 x 16 quads): 32 per panel, their edges on the panels'.
    "panels": Room("panel room", ROOT / "scenes" / "panel_room.xml", "ceiling",
                   ROOT / "scenes" / "textures" / "ceiling_panels.exr", 0.6,
                   {"origin": [-1.8, 1.3, 2.3], "target": [1.6, 0.9, -2.0], "fov": 36.0}),
    # 512 wall triangles (16 x 16 quads): the 3 pane columns cut through quads. The held-
    # back camera sees the panes themselves.
    "panes": Room("pane wall", ROOT / "scenes" / "pane_wall.xml", "panes",
                  ROOT / "scenes" / "textures" / "wall_panes.exr", 0.5,
                  {"origin": [2.3, 1.5, 1.8], "target": [-2.5, 1.2, -1.0], "fov": 40.0}),
}  # fmt: skip


def run(argv: list[str]) -> float:
    t = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t


def render(scene, sensor, spp: int, seed: int = 0) -> np.ndarray:
    return np.asarray(mi.render(scene, sensor=sensor, spp=spp, seed=seed), dtype=np.float64)


def held_out_sensor(film_of, held_out: dict):
    film = film_of.film()
    w, h = (int(c) for c in film.crop_size())
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": held_out["fov"],
            "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(
                origin=held_out["origin"], target=held_out["target"], up=[0, 1, 0]
            ),
            "film": {"type": "hdrfilm", "width": w, "height": h, "rfilter": {"type": "gaussian"}},
        }
    )


def true_powers(room: Room, area: float) -> np.ndarray:
    """(rows, columns, 3) power of each cell of the true emitter: pi L times the cell's area
    (a rectangle's uv is affine: each of the W x H cells has 1 / (W H) of ``area``)."""
    from diffrad._core._imageio import read_exr

    radiance = read_exr(str(room.texture)).astype(np.float64)
    rows, columns = radiance.shape[:2]
    return np.pi * radiance * area / (rows * columns)


def _overlap(n_from: int, n_to: int) -> np.ndarray:
    """(n_to, n_from) length of [i, i+1) / n_from within [j, j+1) / n_to, over [0, 1)."""
    a = np.arange(n_from + 1) / n_from
    b = np.arange(n_to + 1) / n_to
    lo = np.maximum(b[:-1, None], a[None, :-1])
    hi = np.minimum(b[1:, None], a[None, 1:])
    return np.clip(hi - lo, 0.0, None)


def grid_powers(texture: str, shape: tuple[int, int], area: float) -> np.ndarray:
    """(rows, columns, 3) power of each true cell under a fitted W' x H' radiance texture on
    the same uv: its texels integrated over the cells' uv rectangles, exactly."""
    from diffrad._core._imageio import read_exr

    radiance = read_exr(texture).astype(np.float64)
    ov = _overlap(radiance.shape[0], shape[0])  # rows (v)
    ou = _overlap(radiance.shape[1], shape[1])  # columns (u)
    return np.pi * area * np.einsum("jr,rcx,ic->jix", ov, radiance, ou)


def cell_powers(xml: str, room: Room) -> dict:
    """Power (``powers``: rows x columns x RGB) per true cell of the emitter of a fitted
    scene whose patches are uniform (a per-triangle map: a PLY with atlas uv): sum over its
    front patches of E A times the share of the patch in the cell, by 1024 points per
    triangle under the true shape's uv map (a rectangle's is affine: fitted by least
    squares); with the true emitter's triangle count and area.

    In a process of its own: Mitsuba's renders in the same process as diffrad's patch work
    segfault (measured here: two renders, make_patches, a third render)."""
    argv = [sys.executable, "-P", __file__, "--cell-powers", xml, room.name]
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"cell powers of {xml} failed:\n{proc.stderr[-3000:]}")
    # The last line is the JSON (Mitsuba's log colours may share its start).
    last = proc.stdout.strip().splitlines()[-1]
    out = json.loads(last[last.index("{") :])
    out["powers"] = np.array(out["powers"])
    return out


def _cell_powers_here(xml: str, room: Room) -> dict:
    from diffrad._core._imageio import read_exr
    from diffrad._patches._mesh import make_patches, triangle_points
    from diffrad._scene._load import load_scene

    rows, columns = read_exr(str(room.texture)).shape[:2]
    ref = make_patches(load_scene(str(room.scene)), max_edge=room.max_edge)
    tri = np.flatnonzero(ref.tri_shape == ref.shape_ids.index(room.shape))
    corners = ref.faces[tri].ravel()
    affine, *_ = np.linalg.lstsq(
        np.c_[ref.vertices[corners], np.ones(len(corners))], ref.uv[corners], rcond=None
    )
    front = (ref.shape == ref.shape_ids.index(room.shape)) & (ref.patch_side > 0)
    result = {"triangles": len(tri), "area": float(ref.area[front].sum())}
    p = make_patches(load_scene(xml), max_edge=room.max_edge)
    m = np.flatnonzero((p.shape == p.shape_ids.index(room.shape)) & (p.patch_side > 0))
    bary = triangle_points(1024)
    pts = np.einsum("sk,nkd->nsd", bary, p.vertices[p.faces[p.patch_tri[m]]])  # (n, S, 3)
    uv = np.c_[pts.reshape(-1, 3), np.ones(pts.shape[0] * pts.shape[1])] @ affine
    i = np.clip(np.floor(uv[:, 0] * columns).astype(int), 0, columns - 1)
    j = np.clip(np.floor(uv[:, 1] * rows).astype(int), 0, rows - 1)
    share = (p.emission[m] * p.area[m][:, None] / len(bary)).repeat(len(bary), axis=0)
    out = np.zeros((rows, columns, 3))
    np.add.at(out, (j, i), share)
    result["powers"] = out.tolist()
    return result


def part_room(room: Room, out: Path, spp: int, rays: int, extra: list[str],
              grids: list[str]) -> list[str]:  # fmt: skip
    """``room`` fitted once per map resolution in ``grids`` ("patch": one unknown per
    emitter triangle; "WxH": per texel of a W x H grid), from the same targets."""
    out = out / room.name.replace(" ", "_")
    out.mkdir(parents=True, exist_ok=True)
    scene = mi.load_file(str(room.scene), optimize=False)
    targets = []
    for k in range(2):
        img = render(scene, k, spp, seed=k) * (EXPOSURE if k == 1 else 1.0)
        path = out / f"target_{k}.exr"
        write_exr(str(path), img.astype(np.float32))
        targets.append(str(path))
    true_cells = cell_powers(str(room.scene), room)  # (its powers: the patches' view)
    truth = true_powers(room, true_cells["area"])  # (rows, columns, 3)
    grey = truth.mean(axis=2)
    lit = grey > 0
    n_rows, n_cols = grey.shape
    emitter_tris = true_cells["triangles"]
    # The start: the same room with the emitter glowing uniformly at the true mean radiance.
    mean_l = grey.sum() / (np.pi * true_cells["area"])
    start = re.sub(
        r'<texture type="bitmap" name="radiance">.*?</texture>',
        f'<rgb name="radiance" value="{mean_l:.6g}"/>',
        room.scene.read_text(),
        flags=re.S,
    )
    start_xml = out / "start.xml"
    start_xml.write_text(start)

    # Held-back view: each fitted scene and the true one at the same spp, against a 16x
    # reference of the true scene.
    sensor = held_out_sensor(scene.sensors()[0], room.held_out)
    test_spp = 64
    ref = render(scene, sensor, 16 * test_spp, seed=100)
    e_true = compare_images(render(scene, sensor, test_spp, seed=7), ref).relative_mse
    write_exr(str(out / "held_out_reference.exr"), ref.astype(np.float32))

    rows, cell_rows, argv = [], [], []
    # What patches of the true emission hold per cell: where the cells cut through
    # triangles, the patches' means spread light over the cell edges, a per-triangle map's
    # floor.
    floor = (true_cells["powers"].mean(axis=2) - grey) / np.where(lit, grey, 1.0)
    rows.append(
        f"| (true emission, per patch) | - | {100 * np.abs(floor[lit]).mean():.1f}% / "
        f"{100 * np.abs(floor[lit]).max():.1f}% | - "
        f"| {100 * true_cells['powers'].mean(axis=2)[~lit].sum() / grey.sum():.2f}% "
        "| - | - | - | - |"
    )
    # "layout": the emitter's own cells (a user who knows the layout, not which are lit);
    # "layout2": each cell halved both ways.
    layout = {"layout": f"{n_cols}x{n_rows}", "layout2": f"{2 * n_cols}x{2 * n_rows}"}
    for grid in (layout.get(g, g) for g in grids):
        spec = room.shape if grid == "patch" else f"{room.shape}@{grid}"
        fit_dir = out / f"fit_{grid}"
        argv = [EXE, "fit", str(start_xml), "--target", targets[0], "--target", targets[1],
                "--fit", f"emission-map:{spec}", "--exposure", "free", "--max-edge",
                str(room.max_edge), "--rays", str(rays), "--out", str(fit_dir), "--overwrite",
                "--quiet", "--no-cache", *extra]  # fmt: skip
        wall = run(argv)
        report = json.loads((fit_dir / "fit.json").read_text())
        if grid == "patch":
            fitted = cell_powers(str(fit_dir / "fitted.xml"), room)["powers"]
        else:  # the fitted texture itself, on the emitter's own uv
            fitted = grid_powers(str(fit_dir / "maps" / f"{room.shape}.emission.exr"),
                                 grey.shape, true_cells["area"])  # fmt: skip
        rel = (fitted.mean(axis=2) - grey) / np.where(lit, grey, 1.0)
        channel = np.abs(fitted - truth)[lit] / np.where(truth[lit] > 0, truth[lit], np.inf)
        fit_scene = mi.load_file(str(fit_dir / "fitted.xml"), optimize=False)
        e_fit = compare_images(render(fit_scene, sensor, test_spp, seed=7), ref).relative_mse
        _plot_panels(out / f"cells_{grid}.png", grey, fitted.mean(axis=2))
        rows.append(
            f"| {grid} | {report['unknowns']} | {100 * np.abs(rel[lit]).mean():.1f}% / "
            f"{100 * np.abs(rel[lit]).max():.1f}% | {100 * channel.max():.1f}% "
            f"| {100 * fitted.mean(axis=2)[~lit].sum() / grey.sum():.2f}% "
            f"| {report['exposure'][1]:.4f} | {report['prior']} {report['prior_weight']:.2g} "
            f"| {e_fit / e_true:.3f} | {wall:.1f} |"
        )
        cell_rows.append(f"| {grid} | " + " | ".join(f"{100 * r:+.1f}%" for r in rel[lit]) + " |")
        print(rows[-1], flush=True)
    names = [f"({j}, {i})" for j, i in zip(*np.nonzero(lit), strict=True)]
    return [
        f"## {room.name.capitalize()}: an emission map from two views that do not show it",
        "",
        f"`{' '.join(Path(a).name if '/' in a else a for a in argv)}` (the last run; the "
        "others differ in the `--fit` grid only)",
        "",
        f"Scene `{room.scene.relative_to(ROOT)}`: the emitter `{room.shape}` is {n_cols} x "
        f"{n_rows} cells, {int(lit.sum())} lit; {emitter_tris} triangles at max edge "
        f"{room.max_edge} m. Targets: Mitsuba `path` (max_depth -1) at {spp} spp, the second "
        f"scaled by {EXPOSURE} (an unknown exposure, fitted). Map resolution: patch = one "
        "unknown RGB per emitter triangle; WxH = per texel of a W x H grid on its uv. Cell "
        "powers: true, pi L times the cell's area; fitted, a grid map's texture integrated "
        "over the cells' uv, or a per-triangle map's patches (sum E A, split between cells "
        "by 1024 points per triangle). Held-back view: camera at "
        f"{room.held_out['origin']} towards {room.held_out['target']}, not fitted; "
        f"fitted.xml and the true scene at {test_spp} spp against a {16 * test_spp}-spp "
        f"reference of the true scene (the true scene scores {e_true:.3e}). Wall: the whole "
        "`diffrad fit` process (cold form factors, --no-cache).",
        "",
        "| map | unknowns | lit cells' power error, mean / max | worst channel of a lit cell "
        "| power on the dark cells | exposure 1 (true 0.5) | prior, weight | held-back ratio "
        "| wall (s) |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Each lit cell's power error (row, column; row 0 at v = 0):",
        "",
        "| map | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
        *cell_rows,
        "",
    ]


def _plot_panels(path: Path, truth, fitted):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(11, 3.4))
    vmax = max(truth.max(), fitted.max())
    for a, data, title in ((ax[0], truth, "true power (W)"), (ax[1], fitted, "fitted (W)")):
        im = a.imshow(data, vmin=0, vmax=vmax, cmap="inferno")
        a.set_title(title)
        fig.colorbar(im, ax=a)
    im = ax[2].imshow(fitted - truth, cmap="coolwarm", vmin=-0.1 * vmax, vmax=0.1 * vmax)
    ax[2].set_title("fitted - true (W)")
    fig.colorbar(im, ax=ax[2])
    for a in ax:
        a.set_xlabel("cell column (u)")
        a.set_ylabel("cell row (v)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


LARGE_TEXTURE = (
    '<texture type="checkerboard" name="reflectance">'
    '<rgb name="color0" value="0.75, 0.7, 0.6"/><rgb name="color1" value="0.2, 0.25, 0.3"/>'
    '<transform name="to_uv"><scale x="4" y="4"/></transform></texture>'
)


def part_large(out: Path, spp: int) -> list[str]:
    """Cornell box, checkerboard floor and back wall, reflectance maps of both."""
    xml = (ROOT / "scenes" / "cornell_box.xml").read_text()
    true_xml = out / "cornell_checker.xml"
    start_xml = out / "cornell_grey.xml"
    text = xml
    for sid in ("floor", "back"):
        pattern = rf'(<shape[^>]*id="{sid}"[^>]*>.*?)<ref id="[^"]*"/>'
        if not re.search(pattern, text, flags=re.S):
            raise SystemExit(f"cornell_box.xml: shape {sid} has no <ref> BSDF to replace")
        text = re.sub(pattern, rf'\1<bsdf type="diffuse">{LARGE_TEXTURE}</bsdf>', text,
                      count=1, flags=re.S)  # fmt: skip
    true_xml.write_text(text)
    start_xml.write_text(
        text.replace(LARGE_TEXTURE, '<rgb name="reflectance" value="0.5, 0.5, 0.5"/>')
    )
    scene = mi.load_file(str(true_xml), optimize=False)
    target = out / "cornell_checker_target.exr"
    write_exr(str(target), render(scene, 0, spp).astype(np.float32))
    fit_dir = out / "large_fit"
    max_edge = "0.09"  # 2048 triangles on each of the two walls
    argv = [EXE, "fit", str(start_xml), "--target", str(target), "--fit",
            "reflectance-map:floor,back", "--max-edge", max_edge, "--rays", "256",
            "--out", str(fit_dir), "--overwrite", "--quiet", "--no-cache"]  # fmt: skip
    wall = run(argv)
    report = json.loads((fit_dir / "fit.json").read_text())
    lines = [
        "## A large reflectance map: Cornell box, checkerboard floor and back wall",
        "",
        f"`{' '.join(Path(a).name if '/' in a else a for a in argv)}`",
        "",
        f"Target: Mitsuba `path` at {spp} spp. Patches: {report['patches']}; unknowns "
        f"{report['unknowns']}. Whole process (cold form-factor cache, camera weights, fit, "
        f"outputs): {wall:.1f} s; fit {report['seconds']:.1f} s, {report['iterations']} "
        f"iterations, {report['solves']} solves, status {report['status']}, prior "
        f"{report['prior']} weight {report['prior_weight']:.3g} "
        f"({report['prior_weight_rule']}); image relative error "
        f"{report['relative_error']:.3e}.",
        "",
        "| shape | mean fitted reflectance (RGB) | true mean (checkerboard) |",
        "|---|---|---|",
    ]
    # Per patch: the fitted map against the true texture's mean over each patch (diffrad's
    # own 16-point average of the checkerboard, on the same patches).
    from diffrad._inverse._unknowns import make_block
    from diffrad._patches._mesh import make_patches
    from diffrad._scene._load import load_scene

    truth = make_patches(load_scene(str(true_xml)), max_edge=float(max_edge))
    fitted = make_patches(load_scene(str(fit_dir / "fitted.xml")), max_edge=float(max_edge))
    per_patch = []
    for sid in ("floor", "back"):
        b_true = make_block(truth, "reflectance", [sid], per_patch=True)
        b_fit = make_block(fitted, "reflectance", [sid], per_patch=True)
        err = np.abs(b_fit.mean(fitted.reflectance, fitted) - b_true.mean(truth.reflectance, truth))
        per_patch.append((sid, np.median(err), np.percentile(err, 90)))
    true_mean = (np.array([0.75, 0.7, 0.6]) + np.array([0.2, 0.25, 0.3])) / 2
    for row in report["shapes"]:
        lines.append(
            f"| {row['shape']} | {', '.join(f'{v:.3f}' for v in row['mean'])} | "
            f"{', '.join(f'{v:.3f}' for v in true_mean)} |"
        )
    lines += [
        "",
        "Per patch, |fitted - true| (the true texture averaged over each patch): "
        + "; ".join(f"{sid}: median {m:.3f}, 90th percentile {q:.3f}" for sid, m, q in per_patch)
        + ".",
        "",
    ]
    return lines


def main() -> int:
    if sys.argv[1:2] == ["--cell-powers"]:  # the child of ``cell_powers``
        set_variant("llvm_ad_rgb")
        room = next(r for r in ROOMS.values() if r.name == sys.argv[3])
        print(json.dumps(_cell_powers_here(sys.argv[2], room)))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/inverse_maps")
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--part", choices=("panels", "panes", "large", "all"), default="all")
    ap.add_argument("--rays", type=int, default=1024, help="form-factor rays of the panel fit")
    ap.add_argument(
        "--final-gather",
        type=int,
        default=0,
        help="the panel fit's camera model: N gather rays per sample (0: plain)",
    )
    ap.add_argument("--prior", default="auto", help="the panel fit's map prior")
    ap.add_argument("--form-factors", default="raytrace", help="the panel fit's form factors")
    ap.add_argument(
        "--grids",
        default="patch,layout",
        help="comma-separated map resolutions of the room fits: patch (per triangle), WxH, "
        "layout (the emitter's own cell grid) or layout2 (its cells halved both ways)",
    )
    args = ap.parse_args()
    grids = [g.strip() for g in args.grids.split(",") if g.strip()]
    for g in grids:
        if g not in ("patch", "layout", "layout2") and not re.fullmatch(
            r"[1-9][0-9]*x[1-9][0-9]*", g
        ):
            ap.error(f"--grids: {g!r} is not patch, layout, layout2 or WxH")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    set_variant("llvm_ad_rgb")
    lines = ["# Maps as unknowns (issue 15)", ""]
    extra = ["--final-gather", str(args.final_gather), "--prior", args.prior,
             "--form-factors", args.form_factors]  # fmt: skip
    for name in ("panels", "panes"):
        if args.part in (name, "all"):
            lines += part_room(ROOMS[name], out, args.spp, args.rays, extra, grids)
    if args.part in ("large", "all"):
        lines += part_large(out, args.spp)
    text = "\n".join(lines)
    (out / f"inverse_maps_{args.part}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
