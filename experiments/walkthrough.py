"""A walkthrough of the living room (issue 28): one solve and N views from it against
Mitsuba's path tracer for the same N views at equal error.

    python experiments/walkthrough.py [--views 30] [--spp 256] [--table FILE.md]

The views: the scene's own camera turned about the vertical by up to ``--yaw`` degrees and
moved forward by up to ``--dolly`` metres, in N steps (view 0 is the scene's camera). They
are written as a copy of the scene file with N sensors (beside symlinks to its models and
textures), which serves three ways: as ``diffrad render --views`` file, as ``diffrad
reference --sensor K`` for references, and as the path tracer's cameras.

1. diffrad, as whole processes with cold caches (a fresh form-factor cache and Dr.Jit
   kernel cache, HOME and XDG_CACHE_HOME in a temporary folder): ``diffrad solve --no-render``
   at the defaults, then ``diffrad render --views`` at ``--spp`` (the solve's final gather).
2. Equal error, on the two views with references (view 0 and view N-1, ``--ref-spp``
   path-traced in two halves of independent seeds, cached under ``--refs`` as
   ``experiments/error_estimate.py`` caches them): the relative MSE of diffrad's images less
   the references' own noise; the path tracer's at ``--calib-spp`` on both views, and the spp
   at which it equals diffrad's on both, from the path tracer's 1/spp (it is unbiased: its
   relative MSE is its variance). The timed path-traced images of those two views check it.
3. The path tracer, one whole process (cold kernel cache) rendering all N views at that spp
   (``_render._passes.render_passes`` with Mitsuba's ``path``, unbounded depth, as
   ``diffrad reference``); with ``--pt-views checked`` only the two checked views, the
   other N - 2 counted at their mean time (an extrapolation, for when N views at equal
   error take too long for the machine).

Prints a markdown table: the wall times, the errors and the ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from diffrad._core._compare import REL_EPSILON, compare_images  # noqa: E402
from diffrad._core._imageio import read_exr  # noqa: E402

CLI = [sys.executable, "-m", "diffrad"]
SCENE = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"


def view_matrices(m0: np.ndarray, n: int, yaw: float, dolly: float) -> list[np.ndarray]:
    """N camera-to-world matrices: view k turned by yaw k / (N - 1) about the world's
    vertical and moved forward (horizontally) by dolly k / (N - 1)."""
    out = []
    forward = m0[:3, 2] * np.array([1.0, 0.0, 1.0])
    forward /= np.linalg.norm(forward)
    for k in range(n):
        t = k / max(n - 1, 1)
        a = math.radians(yaw * t)
        rot = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        m = m0.copy()
        m[:3, :3] = rot @ m0[:3, :3]
        m[:3, 3] = m0[:3, 3] + dolly * t * forward
        out.append(m)
    return out


def write_views_scene(folder: Path, n: int, yaw: float, dolly: float) -> Path:
    """A copy of the living room's scene file with N sensors (the first its own), and links
    to its models and textures so that its relative paths resolve."""
    text = SCENE.read_text()
    sensor = re.search(r"<sensor.*?</sensor>", text, re.S).group(0)
    matrix = re.search(r'<matrix value="([^"]+)"', sensor).group(1)
    m0 = np.array([float(x) for x in matrix.split()]).reshape(4, 4)
    sensors = [
        sensor.replace(matrix, " ".join(f"{x:.9g}" for x in m.ravel()))
        for m in view_matrices(m0, n, yaw, dolly)
    ]
    sensors[0] = sensor  # the scene's own camera, as written
    folder.mkdir(parents=True, exist_ok=True)
    for sub in ("models", "textures"):
        link = folder / sub
        if not link.exists():
            link.symlink_to(SCENE.parent / sub)
    path = folder / "scene.xml"
    path.write_text(text.replace(sensor, "\n".join(sensors)))
    return path


def reference(scene: Path, sensor: int, spp: int, refs: Path, name: str):
    """(mean, per-pixel variance of the mean) of two path-traced halves of independent seeds,
    cached (view 0 under error_estimate.py's own name for the scene's camera)."""
    halves = []
    for k in range(2):
        tag = "living-room" if sensor == 0 else f"{name}_view{sensor}"
        out = refs / f"{tag}_{spp // 2}spp_seed{k}.exr"
        if not out.exists():
            refs.mkdir(parents=True, exist_ok=True)
            print(f"reference {out.name} ...", flush=True)
            subprocess.run([*CLI, "reference", str(scene), "--sensor", str(sensor), "--spp",
                            str(spp // 2), "--out", str(out), "--seed", str((1 << 20) + k),
                            "--quiet"], check=True)  # fmt: skip
        halves.append(read_exr(str(out)).astype(np.float64))
    return 0.5 * (halves[0] + halves[1]), (0.5 * (halves[0] - halves[1])) ** 2


def measured_mse(image, ref, ref_var) -> float:
    """Relative MSE against the reference less the reference's own noise (as
    error_estimate.py): E (a - r)^2 = (a - truth)^2 + var(r) for an independent reference."""
    weight = 1.0 / (ref**2 + REL_EPSILON)
    raw = compare_images(np.asarray(image, np.float32), ref.astype(np.float32)).relative_mse
    return raw - float(np.mean(ref_var * weight))


def timed(argv, env) -> float:
    t = time.perf_counter()
    subprocess.run(argv, check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def cold_env(tmp: Path, tag: str) -> dict:
    """A fresh Dr.Jit kernel cache (it lives in $HOME/.drjit) and form-factor cache."""
    home = tmp / f"home_{tag}"
    home.mkdir()
    return {**os.environ, "HOME": str(home), "XDG_CACHE_HOME": str(home / "cache")}


def path_trace(scene: str, spp: int, out: str, sensors: str, seed: int) -> None:
    """The path tracer's walkthrough, in this process: load the scene once, render each
    sensor of ``sensors`` (comma-separated indices) at ``spp``, write view_NNN.exr."""
    import mitsuba as mi

    import diffrad
    from diffrad._core._imageio import write_exr
    from diffrad._render._passes import render_passes
    from diffrad._scene._load import load_mitsuba

    diffrad.set_variant("llvm_ad_rgb")
    mi_scene = load_mitsuba(scene)
    integrator = mi.load_dict({"type": "path", "max_depth": -1})
    times = []
    for k in (int(s) for s in sensors.split(",")):
        t = time.perf_counter()
        image = render_passes(mi_scene, integrator, mi_scene.sensors()[k], spp, seed=seed,
                              desc="path tracing", show_progress=False)  # fmt: skip
        times.append(time.perf_counter() - t)
        write_exr(os.path.join(out, f"view_{k:03d}.exr"), image)
    with open(os.path.join(out, "times.json"), "w") as fh:
        json.dump(times, fh)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=30)
    parser.add_argument("--spp", type=int, default=256, help="diffrad's spp per view")
    parser.add_argument("--yaw", type=float, default=30.0)
    parser.add_argument("--dolly", type=float, default=0.8)
    parser.add_argument("--ref-spp", type=int, default=1024)
    parser.add_argument("--calib-spp", type=int, default=64)
    parser.add_argument("--refs", type=Path, default=ROOT / "out" / "references")
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "walkthrough")
    parser.add_argument("--table", type=Path)
    parser.add_argument(
        "--pt-views", choices=("all", "checked"), default="all",
        help="path-trace all N views, or the two checked ones and take the others at their "
        "mean time (where N views at equal error take too long)",
    )  # fmt: skip
    parser.add_argument("--path-trace", nargs=4, metavar=("SCENE", "SPP", "OUT", "SENSORS"),
                        help=argparse.SUPPRESS)  # fmt: skip
    args = parser.parse_args()
    if args.path_trace:
        scene, spp, out, sensors = args.path_trace
        path_trace(scene, int(spp), out, sensors, seed=7)
        return
    n = args.views
    scene = write_views_scene(args.work / f"scene_{n}", n, args.yaw, args.dolly)
    checked = (0, n - 1)
    refs = {k: reference(scene, k, args.ref_spp, args.refs, f"walk{n}") for k in checked}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # 1. diffrad: one solve, N views.
        solution, views = tmp / "solution", tmp / "views"
        env = cold_env(tmp, "diffrad")
        t_solve = timed([*CLI, "solve", str(scene), "--out", str(solution), "--no-render",
                         "--quiet"], env)  # fmt: skip
        print(f"solve {t_solve:.1f} s", flush=True)
        t_views = timed([*CLI, "render", str(solution), "--views", str(scene), "--out",
                         str(views), "--spp", str(args.spp), "--quiet"], env)  # fmt: skip
        report = json.loads((views / "views.json").read_text())
        per_view = [v["seconds"] for v in report["views"]]
        print(f"render --views {t_views:.1f} s ({np.mean(per_view):.2f} s per view)", flush=True)
        ours = {k: measured_mse(read_exr(str(views / report["views"][k]["exr"])), *refs[k])
                for k in checked}  # fmt: skip
        # 2. The path tracer's equal-error spp from its error at calib-spp on both views.
        calib = tmp / "calib"
        calib.mkdir()
        sensors = ",".join(str(k) for k in checked)
        subprocess.run([sys.executable, __file__, "--path-trace", str(scene),
                        str(args.calib_spp), str(calib), sensors], check=True)  # fmt: skip
        pt_calib = {k: measured_mse(read_exr(str(calib / f"view_{k:03d}.exr")), *refs[k])
                    for k in checked}  # fmt: skip
        equal = max(math.ceil(args.calib_spp * pt_calib[k] / ours[k]) for k in checked)
        print(f"path tracer at {args.calib_spp} spp: {pt_calib}; diffrad: {ours}; equal error "
              f"at {equal} spp", flush=True)  # fmt: skip
        # 3. The path tracer's walkthrough at that spp, cold kernel cache: all N views, or
        # (--pt-views checked) the two checked ones, the other N - 2 at their mean time.
        pt = tmp / "pt"
        pt.mkdir()
        traced = range(n) if args.pt_views == "all" else checked
        t_pt = timed([sys.executable, __file__, "--path-trace", str(scene), str(equal), str(pt),
                      ",".join(str(k) for k in traced)], cold_env(tmp, "pt"))  # fmt: skip
        pt_times = json.loads((pt / "times.json").read_text())
        t_pt += (n - len(pt_times)) * float(np.mean(pt_times))
        pt_err = {k: measured_mse(read_exr(str(pt / f"view_{k:03d}.exr")), *refs[k])
                  for k in checked}  # fmt: skip
    total = t_solve + t_views
    rows += [
        f"Living room, {n} views (yaw up to {args.yaw:g} degrees, dolly up to "
        f"{args.dolly:g} m); diffrad at {args.spp} spp per view with the solve's final "
        f"gather; the path tracer at {equal} spp (equal error on views 0 and {n - 1}, from "
        f"{args.calib_spp} spp); references {args.ref_spp} spp.",
        "",
        "| | wall s | per view s | relative MSE view 0 | view " + f"{n - 1} |",
        "|---|---|---|---|---|",
        f"| diffrad solve (--no-render) | {t_solve:.1f} | | | |",
        f"| diffrad render --views | {t_views:.1f} | {np.mean(per_view):.2f} "
        f"| {ours[0]:.2e} | {ours[n - 1]:.2e} |",
        f"| diffrad total | {total:.1f} | | | |",
        f"| path tracer, {args.calib_spp} spp (calibration) | | "
        f"| {pt_calib[0]:.2e} | {pt_calib[n - 1]:.2e} |",
        f"| path tracer, {equal} spp{' (2 views timed)' if len(pt_times) < n else ''} "
        f"| {t_pt:.1f} | {np.mean(pt_times):.2f} "
        f"| {pt_err[0]:.2e} | {pt_err[n - 1]:.2e} |",
        "",
        f"Ratio diffrad / path tracer: {total / t_pt:.2f} (whole walkthrough, solve included), "
        f"{t_views / t_pt:.2f} (the renders alone); per view "
        f"{np.mean(per_view) / np.mean(pt_times):.2f}.",
    ]
    text = "\n".join(rows)
    print(text)
    if args.table:
        args.table.write_text(text + "\n")


if __name__ == "__main__":
    main()
