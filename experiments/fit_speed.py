"""Fitting speed (issue 14, item 4): ``diffrad fit`` against Mitsuba's ``prb`` + Adam, whole
processes, from the same wrong start to the same accuracy.

  .venv/bin/python -P experiments/fit_speed.py [--spp 1024] [--solvers default,l-bfgs-b]
      [--before-src DIR] [--repeats 1] [--mitsuba-seconds 420] [--out out/fit_speed]

In one run:
  * target: Mitsuba's path tracer (unbounded depth) of scenes/cornell_box.xml at ``--spp``
    (cached under --out: rendering is the slowest step here);
  * the wrong start: a copy of the scene with light radiance 8 grey (E = 8 pi) and red-wall
    reflectance 0.3 grey (wrong.xml);
  * diffrad: ``diffrad fit wrong.xml --target T --fit emission:light --fit
    reflectance:red-wall --no-cache`` as separate processes (wall clock around the
    subprocess), per solver; with a fresh XDG_CACHE_HOME (cold: no JAX compilation cache,
    no matplotlib font list) and then again with that cache warm. ``--before-src DIR`` (a
    checkout's root, e.g. ``git worktree add DIR COMMIT``) times the same commands on that
    source too, interleaved with this tree's round by round (the order alternating), and
    adds the medians and their ratios per solver;
  * accuracy: the max over RGB of |fit / truth - 1| over the light's radiance and the red
    wall's reflectance, truth the scene's own values; the level the baseline must reach is
    the worst such error of the diffrad runs (so no diffrad run is more accurate than the
    level it is compared at);
  * baseline: Mitsuba's ``prb`` + ``mi.ad.Adam`` on the same two parameters from the same
    start, in its own process (learning rate per parameter, decaying per iteration: see
    docs/benchmarks/fit_speed.md for those tried); its time is the process's wall clock
    until the first iteration at or below that level (optimistic for Mitsuba: it cannot
    know when to stop).

Writes results.json and results.md (the table) to --out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
LIGHT, WALL = "light", "red-wall"
L0, RHO0 = 8.0, 0.3  # the wrong start: radiance (E = 8 pi W/m^2) and reflectance, grey
STAGES = ("load", "patches", "form_factors", "camera_weights", "fit", "render")


def rel_err(value, truth) -> float:
    return float(np.max(np.abs(np.asarray(value) / np.asarray(truth) - 1)))


def truth_of(scene_path: str) -> dict:
    """The scene's own light radiance and red-wall reflectance (from its XML)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(scene_path).getroot()
    bsdfs = {b.get("id"): b for b in root if b.tag == "bsdf"}
    out = {}
    for shape in root.iter("shape"):
        if shape.get("id") == LIGHT:
            rgb = shape.find("emitter/rgb[@name='radiance']")
            out["radiance"] = [float(v) for v in rgb.get("value").split(",")]
        if shape.get("id") == WALL:
            ref = shape.find("ref")
            bsdf = bsdfs[ref.get("id")] if ref is not None else shape.find("bsdf")
            rgb = bsdf.find("rgb[@name='reflectance']")
            out["reflectance"] = [float(v) for v in rgb.get("value").split(",")]
    return out


# ---------------------------------------------------------------------------------------------
# The baseline, run as its own process (``--mitsuba-worker``)


def mitsuba_worker(args) -> None:
    """prb + Adam on the light's radiance and the red wall's reflectance from the wrong
    start; prints one JSON line: per iteration the seconds since the process started
    (``--t-launch``), the error and the values."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    from diffrad._core._imageio import read_exr

    truth = json.loads(args.truth)
    target = read_exr(args.target)
    scene = mi.load_file(args.scene, optimize=False)
    params = mi.traverse(scene)
    k_light = f"{LIGHT}.emitter.radiance.value"
    wall = [s for s in scene.shapes() if s.id() == WALL][0]
    k_wall = f"{wall.bsdf().id()}.reflectance.value"
    integrator = mi.load_dict({"type": "prb", "max_depth": -1})
    ref = mi.TensorXf(np.asarray(target, dtype=np.float32))
    # A learning rate per parameter: their scales differ by ~40x (radiance ~10, reflectance
    # ~0.1); both decay by --lr-decay per iteration (1: constant).
    lrs = {k_light: args.lr_radiance, k_wall: args.lr_reflectance}
    opt = mi.ad.Adam(lr=args.lr_radiance)
    opt[k_light] = mi.Color3f(params[k_light])
    opt[k_wall] = mi.Color3f(params[k_wall])
    opt.set_learning_rate(lrs)
    params.update(opt)
    dr.sync_thread()
    rows = []
    t_setup = time.time() - args.t_launch
    for it in range(args.mitsuba_iters):
        img = mi.render(scene, params, integrator=integrator, spp=args.mitsuba_spp, seed=it + 1)
        loss = dr.mean(dr.square(img - ref), axis=None)
        dr.backward(loss)
        opt.step()
        opt[k_light] = dr.maximum(opt[k_light], 0.0)
        opt[k_wall] = dr.clip(opt[k_wall], 0.0, 0.999)
        params.update(opt)
        opt.set_learning_rate({k: v * args.lr_decay ** (it + 1) for k, v in lrs.items()})
        L = np.array(params[k_light], dtype=np.float64).ravel()  # syncs
        rho = np.array(params[k_wall], dtype=np.float64).ravel()
        t = time.time() - args.t_launch
        err = max(rel_err(L, truth["radiance"]), rel_err(rho, truth["reflectance"]))
        rows.append({"t": t, "error": err, "radiance": L.tolist(), "reflectance": rho.tolist()})
        if t > args.mitsuba_seconds or err <= args.stop_level:
            break
    print(json.dumps({"setup_s": t_setup, "rows": rows}))


# ---------------------------------------------------------------------------------------------


def run_fit(cmd_prefix, scene, target, out, solver, env) -> dict:
    cmd = [*cmd_prefix, "fit", scene, "--target", target, "--fit", f"emission:{LIGHT}",
           "--fit", f"reflectance:{WALL}", "--out", out, "--no-cache", "--overwrite",
           "--quiet"]  # fmt: skip
    if solver != "default":
        cmd += ["--solver", solver]
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    report = json.load(open(os.path.join(out, "fit.json")))
    values = {(p["shape"], p["quantity"]): p for p in report["parameters"]}
    return {
        "wall_s": wall,
        "timings_s": report["timings_s"],
        "solver": report.get("solver", report.get("engine")),
        "iterations": report.get("iterations"),
        "radiance": values[(LIGHT, "emission")]["radiance"],
        "reflectance": values[(WALL, "reflectance")]["value"],
    }


def load() -> str:
    try:
        return open("/proc/loadavg").read().split()[0]
    except OSError:
        return "?"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--spp", type=int, default=1024, help="target spp")
    ap.add_argument("--solvers", default="default,l-bfgs-b")
    ap.add_argument("--before-src", help="source root of the code to compare against")
    ap.add_argument("--repeats", type=int, default=1, help="warm runs per configuration")
    ap.add_argument("--mitsuba-spp", type=int, default=16)
    ap.add_argument("--lr-radiance", type=float, default=0.5)
    ap.add_argument("--lr-reflectance", type=float, default=0.01)
    ap.add_argument("--lr-decay", type=float, default=0.99, help="lr factor per iteration")
    ap.add_argument("--mitsuba-iters", type=int, default=1000)
    ap.add_argument("--mitsuba-seconds", type=float, default=420.0)
    ap.add_argument("--skip-mitsuba", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "out" / "fit_speed"))
    # the baseline worker's own arguments
    ap.add_argument("--mitsuba-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--target", help=argparse.SUPPRESS)
    ap.add_argument("--truth", help=argparse.SUPPRESS)
    ap.add_argument("--t-launch", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--stop-level", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mitsuba_worker:
        sys.path.insert(0, str(ROOT))
        return mitsuba_worker(args)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    python = sys.executable
    truth = truth_of(args.scene)

    # -- target (cached) and the wrong start
    target = out / f"target_{args.spp}spp.exr"
    if not target.is_file():
        code = (
            "import sys, diffrad; from diffrad._core._imageio import write_exr; "
            "diffrad.set_variant('llvm_ad_rgb'); s = diffrad.load_scene(sys.argv[1]); "
            "write_exr(sys.argv[2], diffrad.render_reference(s.mi_scene, spp=int(sys.argv[3]), "
            "show_progress=False))"
        )
        t = time.perf_counter()
        subprocess.run([python, "-P", "-c", code, args.scene, str(target), str(args.spp)],
                       check=True, cwd=ROOT)  # fmt: skip
        print(f"target: {args.spp} spp in {time.perf_counter() - t:.1f} s", flush=True)
    wrong = out / "wrong.xml"
    code = (
        "import sys; from diffrad._cli._fitted_xml import FittedScene; "
        "f = FittedScene(sys.argv[1]); f.set_emission(sys.argv[3], (float(sys.argv[5]),) * 3); "
        "f.set_reflectance(sys.argv[4], (float(sys.argv[6]),) * 3); f.write(sys.argv[2])"
    )
    subprocess.run([python, "-P", "-c", code, args.scene, str(wrong), LIGHT, WALL, str(L0),
                    str(RHO0)], check=True, cwd=ROOT)  # fmt: skip

    # -- diffrad, per solver: cold JAX cache, then warm; with --before-src the two sources
    # interleaved (before, after; then after, before; ...), so that both see the same load
    sources = [("after", None)]
    if args.before_src:
        sources.insert(0, ("before", os.path.abspath(args.before_src)))
    runs = []
    prefix = [python, "-P", "-c", "import sys; from diffrad._cli import main; sys.exit(main())"]
    envs = {}
    for label, src in sources:
        env = dict(os.environ)
        if src:
            env["PYTHONPATH"] = src
        where = subprocess.run([python, "-P", "-c", "import diffrad; print(diffrad.__file__)"],
                               env=env, capture_output=True, text=True, check=True)  # fmt: skip
        print(f"{label}: diffrad from {where.stdout.strip()}", flush=True)
        if src and not where.stdout.strip().startswith(src):
            raise SystemExit(f"--before-src {src}: the child imports another diffrad")
        envs[label] = env
    for solver in args.solvers.split(","):
        caches = {label: tempfile.mkdtemp(prefix="fit_speed_cache_") for label, _ in sources}
        for k in range(1 + args.repeats):
            state = "cold" if k == 0 else "warm"
            for label, _ in sources if k % 2 == 0 else sources[::-1]:
                env_s = {**envs[label], "XDG_CACHE_HOME": caches[label]}
                d = str(out / f"fit_{label}_{solver}_{k}")
                row = {"load": load()}
                row.update(run_fit(prefix, str(wrong), str(target), d, solver, env_s))
                row.update(source=label, solver_arg=solver, jax_cache=state, round=k)
                row["error_radiance"] = rel_err(row["radiance"], truth["radiance"])
                row["error_reflectance"] = rel_err(row["reflectance"], truth["reflectance"])
                row["error"] = max(row["error_radiance"], row["error_reflectance"])
                runs.append(row)
                print(f"{label:6s} {solver:10s} {state}: {row['wall_s']:.2f} s, fit "
                      f"{row['timings_s'].get('fit', 0.0):.2f} s, error {row['error']:.3%} "
                      f"(load {row['load']})", flush=True)  # fmt: skip
        for cache in caches.values():
            shutil.rmtree(cache, ignore_errors=True)

    level = max(r["error"] for r in runs if r["source"] == "after")
    results = {"config": vars(args), "truth": truth, "runs": runs, "level": level}

    # -- baseline
    if not args.skip_mitsuba:
        cmd = [python, "-P", __file__, "--mitsuba-worker", "--scene", str(wrong), "--target",
               str(target), "--truth", json.dumps(truth), "--t-launch", repr(time.time()),
               "--stop-level", repr(level), "--mitsuba-spp", str(args.mitsuba_spp),
               "--lr-radiance", str(args.lr_radiance), "--lr-reflectance",
               str(args.lr_reflectance), "--lr-decay", str(args.lr_decay),
               "--mitsuba-iters", str(args.mitsuba_iters),
               "--mitsuba-seconds", str(args.mitsuba_seconds)]  # fmt: skip
        load_before = load()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if proc.returncode != 0:
            raise SystemExit(f"baseline failed:\n{proc.stderr[-3000:]}")
        base = json.loads(proc.stdout.strip().splitlines()[-1])
        rows = base["rows"]
        hit = next((r for r in rows if r["error"] <= level), None)
        base.update(load=load_before, iterations=len(rows), reached=hit is not None,
                    seconds=hit["t"] if hit else rows[-1]["t"], final=rows[-1])  # fmt: skip
        results["mitsuba"] = base
        print(f"prb + Adam: {'reached' if hit else 'did NOT reach'} {level:.3%} after "
              f"{len(rows)} iterations, {base['seconds']:.1f} s (load {load_before})",
              flush=True)  # fmt: skip

    (out / "results.json").write_text(json.dumps(results, indent=2))
    md = table(results)
    (out / "results.md").write_text(md)
    print(md)


def compare(runs) -> list[str]:
    """Per solver and JAX cache state: the medians of before's and after's rows (fit stage
    and whole process) and their ratio."""
    lines = [
        "| solver | JAX cache | rows each | fit s before | after | after / before "
        "| whole s before | after | after / before |",
        "|" + "---|" * 9,
    ]
    for solver, cache in dict.fromkeys((r["solver_arg"], r["jax_cache"]) for r in runs):
        rows = [r for r in runs if (r["solver_arg"], r["jax_cache"]) == (solver, cache)]
        cells = [solver, cache, str(len(rows) // 2)]
        for what in ("fit", "whole"):
            med = [
                statistics.median(
                    r["timings_s"].get("fit", 0.0) if what == "fit" else r["wall_s"]
                    for r in rows
                    if r["source"] == src
                )
                for src in ("before", "after")
            ]
            cells += [f"{med[0]:.2f}", f"{med[1]:.2f}", f"{med[1] / med[0]:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def table(results) -> str:
    base = results.get("mitsuba")
    ref = base["seconds"] if base else math.nan
    head = "| code | solver | JAX cache | load avg | whole process s | " + " | ".join(STAGES) + (
        " | other s | error | / prb+Adam |"
    )  # fmt: skip
    lines = [head, "|" + "---|" * (len(STAGES) + 8)]
    for r in results["runs"]:
        t = r["timings_s"]
        stages = [f"{t.get(s, 0.0):.2f}" for s in STAGES]
        other = r["wall_s"] - sum(t.get(s, 0.0) for s in STAGES)
        lines.append(
            f"| {r['source']} | {r['solver_arg']} ({r['solver']}) | {r['jax_cache']} | "
            f"{r['load']} | {r['wall_s']:.2f} | " + " | ".join(stages) + f" | {other:.2f} | "
            f"{r['error']:.3%} | {r['wall_s'] / ref:.3f}x |"
        )
    if base:
        mark = "" if base["reached"] else " (not reached: a lower bound)"
        lines.append(
            f"| Mitsuba prb + Adam | {base['iterations']} iterations, "
            f"{results['config']['mitsuba_spp']} spp | - | {base['load']} | "
            f"{base['seconds']:.2f}{mark} | "
            + " | ".join("-" for _ in STAGES)
            + f" | setup {base['setup_s']:.2f} | {base['final']['error']:.3%} | 1x |"
        )
    if any(r["source"] == "before" for r in results["runs"]):
        lines += ["", *compare(results["runs"])]
    lines.append("")
    lines.append(
        f"Accuracy level: {results['level']:.3%} (max over RGB of |value / truth - 1|, light "
        "radiance and red-wall reflectance; the worst of the 'after' diffrad runs). 'other': "
        "whole process minus the stages in fit.json (interpreter start, imports, I/O)."
    )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
