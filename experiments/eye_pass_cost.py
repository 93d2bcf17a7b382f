"""The eye pass's fixed cost on the real scenes (issue 28, part 1), against the path tracer.

    python experiments/eye_pass_cost.py living=DIR staircase=DIR [--before SRC] [--spp 1]

DIR: a ``diffrad solve`` output of that scene (at the defaults). For each scene, as whole
processes with a cold Dr.Jit kernel cache (HOME in a fresh temporary folder, so $HOME/.drjit
is empty) in one run:

* Mitsuba's path tracer: ``diffrad reference SCENE --spp N`` (load, build, compile, render);
* ``diffrad render DIR --spp N --no-error-estimate`` of this checkout;
* with ``--before SRC`` the same render by the package in SRC (an export of an earlier
  commit, ``git archive COMMIT diffrad | tar -x -C SRC``, run from SRC so that its package
  is the one imported), the figure before the changes.

Then, in this process, the stages of one render of this checkout (``--stages``): loading the
solution, building the scene that the eye pass traces (the derived scene or the patch mesh,
the integrator, the texture detail), the first render pass (tracing the Python integrator,
LLVM compiling its kernels, running them: Dr.Jit's kernel history separates the three) and
a second pass, which reuses every kernel.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

REAL = ROOT.parent / "shared" / "real-scenes"
SCENES = {"living": REAL / "living-room" / "scene.xml",
          "staircase": REAL / "staircase" / "scene.xml"}  # fmt: skip


def cold_env(tmp: Path, tag: str) -> dict:
    home = Path(tempfile.mkdtemp(prefix=f"home_{tag}_", dir=tmp))
    return {**os.environ, "HOME": str(home), "XDG_CACHE_HOME": str(home / "cache")}


def timed(argv, env, cwd=ROOT) -> float:
    """Wall seconds of ``argv`` as a process; run in ``cwd``, whose diffrad ``-m`` imports
    (the first entry of sys.path, before the editable install's)."""
    t = time.perf_counter()
    subprocess.run(argv, check=True, env=env, cwd=cwd, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)  # fmt: skip
    return time.perf_counter() - t


def stages(solution: str, spp: int) -> dict:
    """Seconds of each stage of one render of ``solution`` in this process (module doc)."""
    import drjit as dr

    import diffrad
    from diffrad._render._pixel_direct import drawn_lights
    from diffrad._render._view import SolutionView
    from diffrad._scene._load import load_mitsuba
    from diffrad._solvers._saved import load_solution

    diffrad.set_variant("llvm_ad_rgb")
    out = {}
    t = time.perf_counter()
    patches, radiosity, scene_path = load_solution(solution)
    original = patches.mitsuba_owner or load_mitsuba(scene_path)
    out["load solution"] = time.perf_counter() - t
    sensor = original.sensors()[0]
    t = time.perf_counter()
    view = SolutionView(patches, radiosity, sensor)
    drawn = drawn_lights(patches, "auto", spp)  # as render's own choice at this spp
    view.integrator(tuple(drawn))
    dr.sync_thread()
    out["build (" + view.eye_pass + ")"] = time.perf_counter() - t
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    for k in (1, 2):
        dr.kernel_history()
        t = time.perf_counter()
        view.render(sensor, spp=spp, show_progress=False, drawn=drawn)
        dr.sync_thread()
        wall = time.perf_counter() - t
        history = [h for h in dr.kernel_history() if h["type"] == dr.KernelType.JIT]
        compile_s = sum(h.get("backend_time", 0.0) for h in history) / 1000
        run_s = sum(h.get("execution_time", 0.0) for h in history) / 1000
        out[f"pass {k}: wall"] = wall
        out[f"pass {k}: LLVM compile"] = compile_s
        out[f"pass {k}: kernels run"] = run_s
        out[f"pass {k}: tracing (Python) and the rest"] = wall - compile_s - run_s
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("solutions", nargs="+", metavar="NAME=DIR")
    parser.add_argument("--spp", type=int, default=1)
    parser.add_argument("--before", help="a folder holding an earlier diffrad package")
    parser.add_argument("--stages", action="store_true", help="only the in-process stages")
    args = parser.parse_args()
    solutions = dict(s.split("=", 1) for s in args.solutions)
    if args.stages:
        for name, solution in solutions.items():
            for stage, seconds in stages(solution, args.spp).items():
                print(f"| {name} | {stage} | {seconds:.2f} |", flush=True)
        return
    cli = [sys.executable, "-m", "diffrad"]
    rows = ["| scene | path tracer s | diffrad render s | before s | render - path tracer s "
            "| load (1 min) |", "|---|---|---|---|---|---|"]  # fmt: skip
    print("\n".join(rows), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, solution in solutions.items():
            scene = str(SCENES[name])
            loads = [os.getloadavg()[0]]
            pt = timed([*cli, "reference", scene, "--spp", str(args.spp), "--out",
                        str(tmp / f"{name}_pt.exr"), "--quiet"], cold_env(tmp, "pt"))  # fmt: skip
            render = [*cli, "render", solution, "--spp", str(args.spp), "--no-error-estimate",
                      "--quiet", "--overwrite"]  # fmt: skip
            loads.append(os.getloadavg()[0])
            ours = timed([*render, "--out", str(tmp / f"{name}.exr")], cold_env(tmp, "now"))
            before = "-"
            if args.before:
                loads.append(os.getloadavg()[0])
                before = timed([*render, "--out", str(tmp / f"{name}_before.exr")],
                               cold_env(tmp, "before"), cwd=args.before)  # fmt: skip
                before = f"{before:.1f}"
            load = "/".join(f"{x:.1f}" for x in loads)
            row = f"| {name} | {pt:.1f} | {ours:.1f} | {before} | {ours - pt:+.1f} | {load} |"
            rows.append(row)
            print(row, flush=True)
        print("\n| scene | stage | s |\n|---|---|---|", flush=True)
        for name, solution in solutions.items():  # one process per scene, cold kernel cache
            subprocess.run([sys.executable, __file__, f"{name}={solution}", "--stages", "--spp",
                            str(args.spp)], check=True, env=cold_env(tmp, "stages"))  # fmt: skip


if __name__ == "__main__":
    main()
