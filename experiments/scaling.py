"""Scaling study (issue 13, item 4): time, peak memory and error against the patch count,
flat (raytraced CSR) against hierarchical form factors.

  .venv/bin/python -P experiments/scaling.py [--scenes cornell living-room] [--max-n 1e6]
      [--methods raytrace hierarchical] [--divisions 8 16 32 64 128 256]
      [--budgets 16384 65536] [--rays 256] [--time-limit 300] [--mem-limit-gb 14]
      [--out out/scaling] [--docs] [--plot-only]

Every configuration is one ``diffrad solve SCENE --no-cache --quiet --final-gather 0`` run as
its own process (variant llvm_ad_rgb, the default): the plain radiosity view, so the error
is the solution's and not a final gather's. The Cornell box is meshed at --max-edge
diag/k for each k of --divisions (3360 (k/16)^2 patches) with --patches off (the default,
auto, would merge them toward 65536 above that count); the living room
(``../shared/real-scenes/living-room/scene.xml``, used by path) at each --patches budget of
--budgets. Both methods get the same --rays (flat: rays per patch; hierarchical: hemisphere
rays per patch for near pairs), so per-patch work is fixed and the scaling is the method's,
not the default ray budget's (which lowers --rays above 32768 patches).

Per run: wall time (parent clock, process start to exit), per-stage times (report.json),
peak resident memory of the whole process and of each stage, links or nonzeros, and the
relative MSE of radiosity.exr against one path-traced reference per scene (rendered once at
--ref-spp into --out and reused; ``diffrad compare --json`` scores it). Per-stage peaks: the
child is this script in ``--child`` mode, which runs diffrad's CLI in-process and, around
each ``Timer.stage`` of ``diffrad solve``, resets Linux's resident high-water mark
(/proc/self/clear_refs) and reads it (VmHWM) at the stage's end; the process peak is the
maximum of all those readings and of the child's own rusage at exit (os.wait4). A parent
thread also samples the child's VmRSS (every 0.2 s) to stop it above --mem-limit-gb (the
machine is shared).

A configuration whose wall time or peak memory, extrapolated as a power law from the two
largest runs of the same method and scene, exceeds --time-limit or --mem-limit-gb is not
started (recorded as skipped, with the prediction); a run past 1.5 x --time-limit is killed.
Results accumulate in OUT/results.json (a rerun reuses matching rows unless --fresh);
``--plot-only`` redraws the table and plots from it. Writes OUT/scaling.md and
OUT/scaling_{time,memory,error}.png; --docs copies them to docs/benchmarks/.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LIVING_ROOM = ROOT.parent / "shared" / "real-scenes" / "living-room" / "scene.xml"
SCENES = {"cornell": ROOT / "scenes" / "cornell_box.xml", "living-room": LIVING_ROOM}
STAGES = ("load", "patches", "direct_light", "form_factors", "solve", "render")
LABEL = {"raytrace": "flat (raytrace CSR)", "hierarchical": "hierarchical"}


# ----------------------------------------------------------------------------- child mode


def _hwm_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return 0


def _reset_hwm() -> None:
    with open("/proc/self/clear_refs", "w") as f:  # "5": high-water mark := resident now
        f.write("5")


def child(stats_path: str, argv: list[str]) -> int:
    """Run ``diffrad ARGV`` in this process, recording each stage's peak resident memory."""
    from diffrad._cli import _common
    from diffrad._cli._main import main

    t0 = time.perf_counter()
    peak = {"process": 0}  # kB
    open_stages: list[list] = []  # [name, running max kB]
    stages: dict[str, dict] = {}
    stage = _common.Timer.stage

    def checkpoint() -> int:
        """The high-water mark since the last reset, folded into every open stage."""
        kb = _hwm_kb()
        peak["process"] = max(peak["process"], kb)
        for s in open_stages:
            s[1] = max(s[1], kb)
        return kb

    def traced(self, name, fn, *args, **kwargs):
        checkpoint()
        _reset_hwm()
        open_stages.append([name, 0])
        start = time.perf_counter() - t0
        try:
            return stage(self, name, fn, *args, **kwargs)
        finally:
            checkpoint()
            _, kb = open_stages.pop()
            stages[name] = {
                "peak_mb": kb / 1024,
                "start_s": start,
                "end_s": time.perf_counter() - t0,
            }

    _common.Timer.stage = traced
    try:
        code = main(argv)
    finally:
        checkpoint()
        Path(stats_path).write_text(
            json.dumps({"peak_mb": peak["process"] / 1024, "stages": stages})
        )
    return code


# ---------------------------------------------------------------------------- parent side


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def run_child(argv: list[str], stats: Path, time_limit: float, mem_limit_mb: float) -> dict:
    """One ``diffrad`` command as its own process: wall time, peaks, exit status."""
    cmd = [sys.executable, "-P", str(Path(__file__).resolve()), "--child", str(stats), "--"]
    stats.unlink(missing_ok=True)
    t = time.perf_counter()
    proc = subprocess.Popen([*cmd, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    killed = {"why": None, "sampled_kb": 0}

    def watch():
        while proc.poll() is None:
            kb = _rss_kb(proc.pid)
            killed["sampled_kb"] = max(killed["sampled_kb"], kb)
            if kb > mem_limit_mb * 1024:
                killed["why"] = f"stopped above {mem_limit_mb / 1024:.0f} GB resident"
            elif time.perf_counter() - t > time_limit:
                killed["why"] = f"stopped after {time_limit:.0f} s"
            if killed["why"]:
                proc.kill()
                return
            time.sleep(0.2)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    stderr = proc.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t
    watcher.join()
    out = {
        "wall_s": wall,
        "returncode": proc.returncode,
        "load1": os.getloadavg()[0],
        "sampled_peak_mb": killed["sampled_kb"] / 1024,
    }
    child_stats = json.loads(stats.read_text()) if stats.is_file() else {}
    # ru_maxrss: the child's high-water mark since its last reset (kB on Linux).
    out["peak_mb"] = max(
        child_stats.get("peak_mb", 0.0), usage.ru_maxrss / 1024, killed["sampled_kb"] / 1024
    )
    out["stage_peaks_mb"] = {k: v["peak_mb"] for k, v in child_stats.get("stages", {}).items()}
    if killed["why"]:
        out["failure"] = killed["why"]
    elif proc.returncode != 0:
        lines = [ln for ln in stderr.splitlines() if ln.strip() and "warning" not in ln]
        out["failure"] = f"exit {proc.returncode}: " + (lines[-1] if lines else "")
    out["warnings"] = sorted({ln.strip() for ln in stderr.splitlines() if "warning" in ln})
    return out


def diffrad(*argv: str) -> list[str]:
    return [
        sys.executable,
        "-P",
        "-c",
        "import sys; from diffrad._cli import main; sys.exit(main())",
        *argv,
    ]


def reference(scene: str, path: Path, spp: int) -> dict:
    """The path-traced reference (rendered once), and an estimate of its own noise floor:
    a second render at spp/16 (another seed) scored against it has relative MSE about
    17 x the reference's own (variance ~ 1/spp), so floor ~ that / 17."""
    info_path = path.with_suffix(".json")
    if path.is_file() and info_path.is_file():
        return json.loads(info_path.read_text())
    info = {"spp": spp, "file": str(path)}
    for spp_i, out, seed in (
        (spp, path, 0),
        (spp // 16, path.with_name(path.stem + "_16th.exr"), 1),
    ):
        t = time.perf_counter()
        subprocess.run(
            diffrad(
                "reference",
                scene,
                "--spp",
                str(spp_i),
                "--out",
                str(out),
                "--seed",
                str(seed),
                "--overwrite",
                "--quiet",
            ),
            check=True,
        )
        info["seconds" if out == path else "seconds_16th"] = time.perf_counter() - t
    low = compare(path.with_name(path.stem + "_16th.exr"), path)
    info["noise_floor"] = low / 17
    info["load1"] = os.getloadavg()[0]
    info_path.write_text(json.dumps(info, indent=1))
    return info


def compare(image: Path, ref: Path) -> float:
    out = subprocess.run(
        diffrad("compare", str(image), str(ref), "--json"),
        check=True,
        capture_output=True,
        text=True,
    )
    return float(json.loads(out.stdout)["relative_mse"])


def predict(rows: list[dict], n: float, key: str) -> float | None:
    """``key`` at n from a power law through the two largest successful runs (None if <2)."""
    ok = sorted(
        (r for r in rows if "failure" not in r and "skipped" not in r), key=lambda r: r["patches"]
    )
    if len(ok) < 2:
        return None
    (n0, y0), (n1, y1) = [(r["patches"], r[key]) for r in ok[-2:]]
    if n1 <= n0:
        return None
    slope = math.log(y1 / y0) / math.log(n1 / n0)
    return y1 * (n / n1) ** max(slope, 1.0)


def configs(args) -> list[dict]:
    out = []
    for scene in args.scenes:
        for method in args.methods:
            if scene == "cornell":
                for k in args.divisions:
                    n = round(3360 * (k / 16) ** 2)  # the Cornell box's count at diag/k
                    if n <= args.max_n:
                        out.append(
                            {"scene": scene, "method": method, "divisions": k, "expected_n": n}
                        )
            else:
                for b in args.budgets:
                    out.append({"scene": scene, "method": method, "budget": b, "expected_n": None})
    return out


def key(c: dict) -> str:
    return f"{c['scene']}/{c['method']}/" + (
        f"diag{c['divisions']}" if "divisions" in c else f"patches{c['budget']}"
    )


def measure(args, out: Path, results: dict) -> None:
    from tqdm import tqdm

    from diffrad import load_scene, set_variant

    extents = {}
    todo = configs(args)
    refs = {}
    for scene in dict.fromkeys(c["scene"] for c in todo):
        spp = args.ref_spp[0] if scene == "cornell" else args.ref_spp[-1]
        print(f"reference for {scene} ({spp} spp) ...", flush=True)
        refs[scene] = reference(str(SCENES[scene]), out / f"reference_{scene}_{spp}spp.exr", spp)
        results["references"][scene] = refs[scene]
    bar = tqdm(todo, desc="solves", unit="run")
    for c in bar:
        k = key(c)
        bar.set_postfix_str(k)
        if k in results["runs"] and not args.fresh:
            continue
        scene = str(SCENES[c["scene"]])
        solve_dir = out / "runs" / k.replace("/", "_")
        argv = [
            "solve",
            scene,
            "--out",
            str(solve_dir),
            "--overwrite",
            "--no-cache",
            "--quiet",
            "--final-gather",
            "0",
            "--form-factors",
            c["method"],
            "--rays",
            str(args.rays),
            "--json",
        ]
        if "divisions" in c:
            if scene not in extents:
                set_variant()
                extents[scene] = float(load_scene(scene).extent)
            # --patches off: the default (auto) merges toward 65536 patches above that count
            argv += ["--max-edge", repr(extents[scene] / c["divisions"]), "--patches", "off"]
        else:
            argv += ["--patches", str(c["budget"])]
        row = {**c, "argv": ["diffrad", *argv], "started": time.strftime("%H:%M:%S")}
        git = ["git", "-C", str(ROOT)]
        row["commit"] = subprocess.run(
            [*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        row["diffrad_modified"] = subprocess.run(
            [*git, "status", "--porcelain", "diffrad"], capture_output=True, text=True
        ).stdout.split()[1::2]
        same = [
            r
            for r in results["runs"].values()
            if r["scene"] == c["scene"] and r["method"] == c["method"]
        ]
        n_guess = c["expected_n"]
        if n_guess is not None:
            t_pred, m_pred = predict(same, n_guess, "wall_s"), predict(same, n_guess, "peak_mb")
            reasons = []
            if t_pred and t_pred > args.time_limit:
                reasons.append(f"predicted {t_pred:.0f} s > {args.time_limit:.0f} s")
            if m_pred and m_pred > args.mem_limit_gb * 1024:
                reasons.append(f"predicted {m_pred / 1024:.1f} GB > {args.mem_limit_gb:g} GB")
            if reasons:
                results["runs"][k] = {**row, "patches": n_guess, "skipped": "; ".join(reasons)}
                save(out, results)
                continue
        row.update(
            run_child(
                argv, out / "child_stats.json", 1.5 * args.time_limit, args.mem_limit_gb * 1024
            )
        )
        report_path = solve_dir / "report.json"
        if "failure" not in row and report_path.is_file():
            report = json.loads(report_path.read_text())
            ff = report["form_factors"]
            row.update(
                patches=report["patches"],
                triangles=report["triangles"],
                timings_s=report["timings_s"],
                nnz=ff.get("nonzeros"),
                links=ff.get("links"),
                rays=ff.get("rays"),
                solver=report["solver"]["method"],
                iterations=report["solver"]["iterations"],
            )
            row["relative_mse"] = compare(
                solve_dir / "radiosity.exr", Path(refs[c["scene"]]["file"])
            )
        else:
            row["patches"] = n_guess
        results["runs"][k] = row
        save(out, results)
        tqdm.write(line(row))


def save(out: Path, results: dict) -> None:
    (out / "results.json").write_text(json.dumps(results, indent=1))


def line(r: dict) -> str:
    if "skipped" in r or "failure" in r:
        return f"{key(r)}: {r.get('skipped') or r.get('failure')}"
    return (
        f"{key(r)}: n={r['patches']} wall {r['wall_s']:.1f} s peak {r['peak_mb']:.0f} MB "
        f"relMSE {r['relative_mse']:.2e}"
    )


def fit(rows: list[dict], key_: str, min_n: float) -> float | None:
    """Log-log slope of ``key_`` against n over the successful runs with n >= min_n."""
    pts = [
        (r["patches"], r[key_])
        for r in rows
        if "wall_s" in r and "failure" not in r and r["patches"] >= min_n
    ]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def table(results: dict, min_fit_n: float) -> str:
    runs = list(results["runs"].values())
    lines = [
        "| scene | method | patches | links / nnz | wall (s) | "
        + " | ".join(
            f"{s} (s)" for s in ("patches", "direct_light", "form_factors", "solve", "render")
        )
        + " | peak (MB) | form-factor peak (MB) | solve peak (MB) | rel. MSE | load |",
        "|---|---|---:|---:|---:|" + "---:|" * 5 + "---:|---:|---:|---:|---:|",
    ]
    for r in sorted(runs, key=lambda r: (r["scene"], r["method"], r["patches"] or 0)):
        head = f"| {r['scene']} | {LABEL[r['method']]} | {r['patches'] or '?':} |"
        if "skipped" in r or "failure" in r:
            what = r.get("skipped") or r["failure"]
            extra = f" (after {r['wall_s']:.0f} s, {r['peak_mb']:.0f} MB)" if "wall_s" in r else ""
            lines.append(head + f" not run: {what}{extra} |" + " |" * 12)
            continue
        t, sp = r["timings_s"], r["stage_peaks_mb"]
        stage_t = " | ".join(
            f"{t[s]:.1f}" if s in t else "–"
            for s in ("patches", "direct_light", "form_factors", "solve", "render")
        )
        lines.append(
            head + f" {(r['links'] or r['nnz']):,} | {r['wall_s']:.1f} | {stage_t} | "
            f"{r['peak_mb']:.0f} | {sp.get('form_factors', float('nan')):.0f} | "
            f"{sp.get('solve', float('nan')):.0f} | {r['relative_mse']:.2e} | {r['load1']:.1f} |"
        )
    lines.append("")
    for scene in dict.fromkeys(r["scene"] for r in runs):
        for method in dict.fromkeys(r["method"] for r in runs):
            rows = [r for r in runs if r["scene"] == scene and r["method"] == method]
            if not rows:
                continue
            m, w = fit(rows, "peak_mb", min_fit_n), fit(rows, "wall_s", min_fit_n)
            if m is not None:
                top = sorted(
                    (r for r in rows if "wall_s" in r and "failure" not in r),
                    key=lambda r: r["patches"],
                )[-2:]
                m2, w2 = fit(top, "peak_mb", 0), fit(top, "wall_s", 0)
                lines.append(
                    f"- {scene}, {LABEL[method]}: peak memory ∝ n^{m:.2f}, "
                    f"wall time ∝ n^{w:.2f} (least squares over n ≥ {min_fit_n:g}); between "
                    f"the two largest runs (n = {top[0]['patches']:,}, {top[1]['patches']:,}): "
                    f"n^{m2:.2f}, n^{w2:.2f}"
                )
    return "\n".join(lines)


def plots(results: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in results["runs"].values() if "wall_s" in r and "failure" not in r]
    style = {"raytrace": ("tab:blue", "o"), "hierarchical": ("tab:red", "s")}
    line_ = {"cornell": "-", "living-room": "--"}
    paths = []
    specs = (
        ("time", "patches", "wall_s", "patches n", "wall time (s), whole process"),
        ("memory", "patches", "peak_mb", "patches n", "peak resident memory (MB)"),
        ("error", "wall_s", "relative_mse", "wall time (s)", "relative MSE vs path tracer"),
    )
    for name, xk, yk, xl, yl in specs:
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        for scene in line_:
            for method, (colour, marker) in style.items():
                rows = sorted(
                    (r for r in runs if r["scene"] == scene and r["method"] == method),
                    key=lambda r: r["patches"],
                )
                if not rows:
                    continue
                x, y = [r[xk] for r in rows], [r[yk] for r in rows]
                ax.plot(
                    x,
                    y,
                    line_[scene],
                    color=colour,
                    marker=marker,
                    label=f"{scene}, {LABEL[method]}",
                )
                if name == "error":
                    for r in rows:
                        ax.annotate(
                            f"{r['patches']:,}",
                            (r[xk], r[yk]),
                            fontsize=7,
                            textcoords="offset points",
                            xytext=(3, 3),
                        )
        if name == "memory":
            ax.axhline(4096, color="grey", lw=0.8, ls=":")
            ax.text(ax.get_xlim()[0], 4096, " 4 GB target", fontsize=7, va="bottom")
        for scene, info in results["references"].items():
            if name == "error" and "noise_floor" in info:
                ax.axhline(
                    info["noise_floor"],
                    color="grey",
                    lw=0.8,
                    ls=line_[scene],
                    label=f"{scene}: reference's own noise (estimate)",
                )
        ax.set(xscale="log", yscale="log", xlabel=xl, ylabel=yl)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / f"scaling_{name}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        sys.exit(child(sys.argv[2], sys.argv[4:]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument("--methods", nargs="+", choices=list(LABEL), default=list(LABEL))
    ap.add_argument("--max-n", type=float, default=1e6, help="largest Cornell patch count")
    ap.add_argument(
        "--divisions",
        type=int,
        nargs="+",
        default=[8, 16, 32, 64, 128, 256],
        help="Cornell box --max-edge diag/k",
    )
    ap.add_argument(
        "--budgets",
        type=int,
        nargs="+",
        default=[16384, 65536],
        help="living room --patches budgets",
    )
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument(
        "--ref-spp",
        type=int,
        nargs="+",
        default=[4096, 2048],
        help="reference spp: Cornell box [living room]",
    )
    ap.add_argument("--time-limit", type=float, default=300.0, help="seconds per solve")
    ap.add_argument("--mem-limit-gb", type=float, default=14.0)
    ap.add_argument("--fit-min-n", type=float, default=1e4, help="fit exponents over n >= this")
    ap.add_argument("--out", default=str(ROOT / "out" / "scaling"))
    ap.add_argument("--fresh", action="store_true", help="rerun rows already in results.json")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--docs", action="store_true", help="copy table and plots to docs/benchmarks")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    results = json.loads(path.read_text()) if path.is_file() else {"runs": {}, "references": {}}
    if not args.plot_only:
        results.setdefault(
            "uptime_before",
            subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
        )
        measure(args, out, results)
        results["uptime_after"] = subprocess.run(
            ["uptime"], capture_output=True, text=True
        ).stdout.strip()
        save(out, results)
    text = table(results, args.fit_min_n)
    (out / "scaling_table.md").write_text(text + "\n")
    print(text)
    pngs = plots(results, out)
    if args.docs:
        for p in [out / "scaling_table.md", *pngs]:
            shutil.copy(p, ROOT / "docs" / "benchmarks" / p.name)
    print(f"\nwrote {out / 'results.json'}, " + ", ".join(str(p) for p in pngs))


if __name__ == "__main__":
    main()
