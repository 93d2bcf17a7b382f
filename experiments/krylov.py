"""Krylov solvers and ``--solver auto`` (issue 14): solve time and iterations per solver on
closed boxes of uniform reflectance 0.8, 0.99, 0.999 and 0.9999 (exact B = E / (1 - rho)), the
closed box at 0.8 and 0.999 lit by its ceiling only (no closed form; the harder Krylov case:
the furnace's first residual is an eigenvector of F, so Krylov methods converge in one step
there up to rounding), and the Cornell box; whole ``diffrad solve --no-render`` processes
with a cold form-factor cache; the effect of symmetrising F (``cg``) on B over 8 seeds; and
JAX's persistent compilation cache for a small fit. Prints markdown tables.

  .venv/bin/python experiments/krylov.py [--seeds 8] [--jacobi-cap 2000] [--skip-processes]
      [--skip-variance] [--skip-jax]

Every scene is at the defaults: max edge = scene diagonal / 16, 1024 rays per patch, tol
1e-6, float32 iterations. In-process times are the second of two solves (the first compiles
Dr.Jit's kernels; one solve where Jacobi and Gauss-Seidel run to the cap), with
dr.sync_thread() before each clock. Jacobi and Gauss-Seidel would need
~13,800 (rho 0.999) and ~138,000 (0.9999) sweeps, and in float32 cannot reach 1e-6 there at
all (their update stalls at float32 rounding of B ~ 1000 E): they run to ``--jacobi-cap``
sweeps and show how far they got. "error" is max |B - B*| / max B* against B* = E / (1 - rho)
for the furnaces and a float64 bicgstab solve to 1e-12 otherwise; "residual" is
max|S - (I - rho F) B| / max|S| against the stored F (cg solves the symmetrised one).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import drjit as dr
import numpy as np

import diffrad

ROOT = Path(__file__).resolve().parent.parent
CORNELL = ROOT / "scenes" / "cornell_box.xml"
EXE = [sys.executable, "-m", "diffrad"]  # the diffrad on sys.path (PYTHONPATH)
SOLVERS = ("jacobi", "gauss-seidel", "cg", "bicgstab", "auto")
SLOW = ("jacobi", "gauss-seidel")

_FACES = {
    "bottom": ("", (0, 0, -1)),
    "top": ('<rotate x="1" angle="180"/>', (0, 0, 1)),
    "left": ('<rotate y="1" angle="90"/>', (-1, 0, 0)),
    "right": ('<rotate y="1" angle="-90"/>', (1, 0, 0)),
    "front": ('<rotate x="1" angle="-90"/>', (0, -1, 0)),
    "back": ('<rotate x="1" angle="90"/>', (0, 1, 0)),
}


def box_xml(directory: Path, rho: float, lit: str | None = None) -> str:
    """A closed box of six inward rectangles of reflectance rho, all emitting L = 1 (a
    furnace) or only ``lit``."""
    emitter = '<emitter type="area"><rgb name="radiance" value="1.0"/></emitter>'
    shapes = "".join(
        f'<shape type="rectangle" id="{name}"><transform name="to_world">{rot}'
        f'<translate x="{t[0]}" y="{t[1]}" z="{t[2]}"/></transform><bsdf type="diffuse">'
        f'<rgb name="reflectance" value="{rho}"/></bsdf>'
        f"{emitter if lit is None or name == lit else ''}</shape>"
        for name, (rot, t) in _FACES.items()
    )
    path = directory / f"box_{rho}{'_' + lit if lit else ''}.xml"
    path.write_text(f'<scene version="3.0.0">{shapes}</scene>')
    return str(path)


def scenes(directory: Path) -> list[tuple[str, str, bool]]:
    """(label, path, furnace)."""
    out = [
        (f"furnace rho={rho}", box_xml(directory, rho), True) for rho in (0.8, 0.99, 0.999, 0.9999)
    ]
    for rho in (0.8, 0.999):
        out.append((f"box rho={rho}, ceiling light", box_xml(directory, rho, "top"), False))
    out.append(("Cornell box", str(CORNELL), False))
    return out


def capped(label: str) -> bool:
    """Scenes where Jacobi and Gauss-Seidel run to --jacobi-cap (rho >= 0.999)."""
    return "0.999" in label


def timed_solve(patches, ff, method, *, warm=True, **options):
    if warm:
        diffrad.solve(patches, ff, method=method, **options)  # compile the kernels
    dr.sync_thread()
    t = time.perf_counter()
    sol = diffrad.solve(patches, ff, method=method, **options)
    dr.sync_thread()
    return sol, time.perf_counter() - t


def in_process(label, path, furnace, cap):
    patches = diffrad.make_patches(diffrad.load_scene(path))
    ff = diffrad.compute_form_factors(patches, show_progress=False)
    if furnace:
        exact = patches.emission / (1 - patches.reflectance)
    else:
        exact = diffrad.solve(patches, ff, method="bicgstab", precision="float64", tol=1e-12)
        exact = exact.radiosity
    rows = []
    for method in SOLVERS:
        slow = method in SLOW and capped(label)  # one run: compiling is negligible there
        options = {"max_iter": cap} if slow else {}
        sol, seconds = timed_solve(patches, ff, method, warm=not slow, **options)
        err = float(np.abs(sol.radiosity - exact).max() / np.abs(exact).max())
        products = getattr(sol, "products", sol.iterations)
        rows.append((label, patches.n, sol.method, sol.status, sol.iterations, products,
                     sol.residual, err, seconds))  # fmt: skip
    return rows


def whole_process(label, path, solver, cap, workdir):
    cache = tempfile.mkdtemp(dir=workdir)  # cold form-factor cache
    argv = [*EXE, "solve", path, "--out",
            os.path.join(cache, "out"), "--no-render", "--quiet", "--json", "--cache",
            os.path.join(cache, "ff"), "--solver", solver]  # fmt: skip
    if solver in SLOW and capped(label):
        argv += ["--max-iter", str(cap)]
    t = time.perf_counter()
    out = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - t
    report = json.loads(out.stdout) if out.stdout.strip().startswith("{") else None
    return out.returncode, wall, report


def variance(directory: Path, seeds: int):
    """Relative RMS over patches of B's standard deviation over seeds (area-weighted), with
    the stored F (bicgstab) and the symmetrised one (cg), float64 to 1e-10; and each one's
    RMS error against a reference: 16384 rays with the stored F (its own noise is 1/4 of
    1024 rays')."""
    cases = [("furnace rho=0.8", box_xml(directory, 0.8)), ("Cornell box", str(CORNELL))]
    rows = []
    for label, path in cases:
        patches = diffrad.make_patches(diffrad.load_scene(path))
        a = patches.area[:, None]
        if label.startswith("furnace"):
            ref = patches.emission / (1 - patches.reflectance)
        else:
            ff_ref = diffrad.compute_form_factors(patches, rays=16384, seed=1000,
                                                  show_progress=False)  # fmt: skip
            ref = diffrad.solve(patches, ff_ref, method="bicgstab", precision="float64",
                                tol=1e-10).radiosity  # fmt: skip
        runs = {"stored F (bicgstab)": [], "symmetrised F (cg)": []}
        for seed in range(seeds):
            ff = diffrad.compute_form_factors(patches, seed=seed, show_progress=False)
            for key, method in (("stored F (bicgstab)", "bicgstab"), ("symmetrised F (cg)", "cg")):
                sol = diffrad.solve(patches, ff, method=method, precision="float64", tol=1e-10)
                runs[key].append(sol.radiosity)
        norm = np.sqrt(np.sum(a * ref**2))
        for key, bs in runs.items():
            bs = np.array(bs)
            spread = np.sqrt(np.sum(a * bs.var(axis=0))) / norm
            bias = np.sqrt(np.sum(a * (bs.mean(axis=0) - ref) ** 2)) / norm
            error = np.mean([np.sqrt(np.sum(a * (b - ref) ** 2)) / norm for b in bs])
            rows.append((label, patches.n, key, spread, bias, error))
    return rows


def jax_cache(workdir: Path):
    """A small fit (the Cornell box at 24 x 24 pixels, 840 patches, emission of the light) in
    three processes: cold cache, warm cache, cache off. Wall seconds and the fit's own time."""
    xml = CORNELL.read_text()
    for a, b in (('name="width" value="256"', 'name="width" value="24"'),
                 ('name="height" value="256"', 'name="height" value="24"'),
                 ('name="sample_count" value="64"', 'name="sample_count" value="4"')):  # fmt: skip
        xml = xml.replace(a, b)
    scene = workdir / "cornell_24.xml"
    scene.write_text(xml)
    common = ["--max-edge", "0.5", "--rays", "64", "--quiet"]
    subprocess.run([*EXE, "solve", str(scene), "--out",
                    str(workdir / "target"), *common, "--cache", str(workdir / "ff")],
                   check=True, capture_output=True)  # fmt: skip
    xdg = workdir / "xdg"
    rows = []
    for label, env_extra in (("cold cache", {}), ("warm cache", {}),
                             ("cache off", {"DIFFRAD_JAX_CACHE": "0"})):  # fmt: skip
        env = {**os.environ, "XDG_CACHE_HOME": str(xdg), **env_extra}
        argv = [*EXE, "fit", str(scene), "--target",
                str(workdir / "target" / "radiosity.exr"), "--fit", "emission:light", "--out",
                str(workdir / "fit"), "--overwrite", "--json", *common]  # fmt: skip
        t = time.perf_counter()
        out = subprocess.run(argv, capture_output=True, text=True, env=env, check=True)
        wall = time.perf_counter() - t
        report = json.loads(out.stdout)
        files = len(list((xdg / "diffrad" / "jax").glob("*"))) if (xdg / "diffrad").exists() else 0
        rows.append((label, wall, report.get("seconds", float("nan")), files))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--jacobi-cap", type=int, default=2000)
    ap.add_argument("--skip-processes", action="store_true")
    ap.add_argument("--skip-variance", action="store_true")
    ap.add_argument("--skip-jax", action="store_true")
    args = ap.parse_args()
    diffrad.set_variant("llvm_ad_rgb")
    os.environ.setdefault("XDG_CACHE_HOME", tempfile.mkdtemp())  # keep caches out of ~
    work = Path(tempfile.mkdtemp())
    cases = scenes(work)

    print("## In-process solves (second of two runs)\n")
    print("| scene | patches | method | status | iterations | products | residual | error "
          "| seconds |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    defaults = {}
    for label, path, furnace in cases:
        for row in in_process(label, path, furnace, args.jacobi_cap):
            lab, n, method, status, it, prod, res, err, sec = row
            print(f"| {lab} | {n} | {method} | {status} | {it} | {prod} | {res:.1e} | "
                  f"{err:.1e} | {sec:.3f} |", flush=True)  # fmt: skip
            if method.startswith("auto"):
                defaults[lab] = sec
    r = defaults["furnace rho=0.999"] / defaults["furnace rho=0.8"]
    print(
        f"\nAt the defaults (auto), the rho = 0.999 furnace solves in {r:.2f}x the time of "
        f"rho = 0.8 ({defaults['furnace rho=0.999']:.3f} s against "
        f"{defaults['furnace rho=0.8']:.3f} s); 0.9999: "
        f"{defaults['furnace rho=0.9999'] / defaults['furnace rho=0.8']:.2f}x; lit by the "
        "ceiling only (not an eigenvector start), rho = 0.999 in "
        f"{defaults['box rho=0.999, ceiling light'] / defaults['box rho=0.8, ceiling light']:.2f}"
        "x the time of rho = 0.8.\n"
    )

    if not args.skip_processes:
        print("## Whole `diffrad solve --no-render` processes (cold form-factor cache)\n")
        print("| scene | --solver | exit | method | status | iterations | residual | solve s "
              "| form factors s | process s |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|---|")
        walls = {}
        for label, path, _ in cases:
            for solver in SOLVERS:
                code, wall, rep = whole_process(label, path, solver, args.jacobi_cap, work)
                if rep is None:
                    print(f"| {label} | {solver} | {code} | - | - | - | - | - | - | {wall:.2f} |")
                    continue
                s, t = rep["solver"], rep["timings_s"]
                print(
                    f"| {label} | {solver} | {code} | {s['method']} | {s['status']} | "
                    f"{s['iterations']} | {s['residual']:.1e} | {t['solve']:.3f} | "
                    f"{t.get('form_factors', float('nan')):.2f} | {wall:.2f} |",
                    flush=True,
                )
                if solver == "auto":
                    walls[label] = (wall, t["solve"])
        w8, w999 = walls["furnace rho=0.8"], walls["furnace rho=0.999"]
        print(
            f"\nWhole process at the defaults: rho = 0.999 {w999[0]:.2f} s against rho = 0.8 "
            f"{w8[0]:.2f} s ({w999[0] / w8[0]:.2f}x); solve stage {w999[1]:.3f} s against "
            f"{w8[1]:.3f} s ({w999[1] / w8[1]:.2f}x).\n"
        )

    if not args.skip_variance:
        print(f"## Symmetrising F: B over {args.seeds} seeds (1024 rays, float64 to 1e-10)\n")
        print("| scene | patches | F | relative RMS spread over seeds | bias of the mean | "
              "mean RMS error |")  # fmt: skip
        print("|---|---|---|---|---|---|")
        for label, n, key, spread, bias, error in variance(work, args.seeds):
            print(f"| {label} | {n} | {key} | {spread:.2e} | {bias:.2e} | {error:.2e} |",
                  flush=True)  # fmt: skip
        print(
            "\nArea-weighted, relative to the reference's RMS: the exact E / (1 - rho) for "
            "the furnace, 16384 rays (seed 1000, stored F) for the Cornell box.\n"
        )

    if not args.skip_jax:
        print("## JAX persistent compilation cache: a small fit (`diffrad fit`, 840 patches)\n")
        print("| run | process s | fit s | files in the cache |")
        print("|---|---|---|---|")
        for label, wall, fit_s, files in jax_cache(work):
            print(f"| {label} | {wall:.2f} | {fit_s:.2f} | {files} |", flush=True)


if __name__ == "__main__":
    main()
