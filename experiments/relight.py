"""Relighting a solved scene from its cached transport (issue 28, item 3).

The living room's environment map rotated by 90 degrees about the vertical and scaled by 2:
``diffrad solve`` of the changed file with the form-factor cache of the first solve (its F,
the error estimate's replica and coarse F are geometry alone, so none is traced again; the
direct light of the changed sky is) against a fresh solve of the changed file with a cold
cache. Whole processes, one after another in this run; the two changed images are compared
with each other (the relit solve is the fresh one with F read instead of traced, so its
error is the fresh solve's).

    python experiments/relight.py [--scene PATH] [--out docs/benchmarks/relight.md]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DIFFRAD = [sys.executable, "-c", "import sys; from diffrad._cli import main; sys.exit(main())"]
LIVING_ROOM = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"


def changed_scene(path: Path, folder: Path, *, angle: float, scale: float) -> Path:
    """A copy of ``path`` whose environment map is rotated about y by ``angle`` degrees and
    scaled by ``scale``; relative file names made absolute so it loads from ``folder``."""
    text = path.read_text()
    base = path.parent

    def absolute(m):
        name = m.group(2)
        return m.group(0) if os.path.isabs(name) else f'{m.group(1)}"{base / name}"'

    text = re.sub(r'(name="filename"\s+value=)"([^"]+)"', absolute, text)
    emitter = re.search(r'<emitter type="envmap"\s*>(.*?)</emitter>', text, re.S)
    if emitter is None:
        raise SystemExit(f"{path}: no envmap emitter to relight")
    body = emitter.group(1)
    body = body.replace("</transform>", f'\t<rotate y="1" angle="{angle:g}"/>\n\t\t</transform>',
                        1)  # fmt: skip
    body += f'\t<float name="scale" value="{scale:g}"/>\n\t'
    text = text[: emitter.start(1)] + body + text[emitter.end(1) :]
    out = folder / "scene_relit.xml"
    out.write_text(text)
    return out


def solve(scene: Path, out: Path, cache: Path, extra: list[str]) -> dict:
    t = time.perf_counter()
    cmd = [*DIFFRAD, "solve", str(scene), "--out", str(out), "--cache", str(cache), "--quiet",
           "--overwrite", *extra]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {done.returncode}\n{done.stderr[-2000:]}")
    report = json.loads((out / "report.json").read_text())
    return {"seconds": seconds, "report": report, "load": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=LIVING_ROOM)
    ap.add_argument("--angle", type=float, default=90.0)
    ap.add_argument("--scale", type=float, default=2.0)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks" / "relight.md")
    ap.add_argument("extra", nargs="*", help="options passed to every diffrad solve")
    args = ap.parse_args()
    from diffrad import compare_images
    from diffrad._core._imageio import read_exr

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        relit = changed_scene(args.scene, tmp, angle=args.angle, scale=args.scale)
        warm, cold = tmp / "cache_warm", tmp / "cache_cold"
        runs = {}
        print("first solve of the scene (cold cache) ...", flush=True)
        runs["first"] = solve(args.scene, tmp / "first", warm, args.extra)
        print(f"  {runs['first']['seconds']:.1f} s", flush=True)
        print("relit: the changed scene on the first solve's cache ...", flush=True)
        runs["relit"] = solve(relit, tmp / "relit", warm, args.extra)
        print(f"  {runs['relit']['seconds']:.1f} s", flush=True)
        print("fresh: the changed scene, cold cache ...", flush=True)
        runs["fresh"] = solve(relit, tmp / "fresh", cold, args.extra)
        print(f"  {runs['fresh']['seconds']:.1f} s", flush=True)
        a, b = (
            read_exr(str(tmp / "relit" / "radiosity.exr")),
            read_exr(str(tmp / "fresh" / "radiosity.exr")),
        )
        rel = compare_images(a, b).relative_mse
    ratio = runs["relit"]["seconds"] / runs["fresh"]["seconds"]
    stages = sorted({k for r in runs.values() for k in r["report"]["timings_s"]})
    lines = [
        "# Relighting from cached transport",
        "",
        f"`python experiments/relight.py` on `{args.scene.parent.name}`: its environment map "
        f"rotated by {args.angle:g} degrees and scaled by {args.scale:g}. Whole `diffrad solve` "
        "processes in one run, one after another, on this machine's 2 cores (load before "
        "each run in the table).",
        "",
        "| run | cache | wall s | load | form factors cached | estimated rel. MSE |",
        "|---|---|---|---|---|---|",
    ]
    for name, cache in (("first", "cold"), ("relit", "the first's"), ("fresh", "cold")):
        r = runs[name]
        est = (r["report"].get("estimated_error") or {}).get("image_rel_mse")
        lines.append(f"| {name} | {cache} | {r['seconds']:.1f} | {r['load']:.1f} | "
                     f"{r['report']['form_factors']['cached']} | "
                     f"{'-' if est is None else f'{est:.3g}'} |")  # fmt: skip
    lines += [
        "",
        f"Relit / fresh wall time: **{ratio:.2f}×**. Relative MSE between the relit and the "
        f"fresh image (compare's definition): {rel:.3g}.",
        "",
        "Seconds per stage (`report.json` `timings_s`):",
        "",
        "| stage | " + " | ".join(runs) + " |",
        "|---|" + "---|" * len(runs),
    ]
    for k in stages:
        lines.append(
            f"| {k} | "
            + " | ".join(f"{r['report']['timings_s'].get(k, 0.0):.1f}" for r in runs.values())
            + " |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
