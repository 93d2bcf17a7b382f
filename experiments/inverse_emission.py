"""Inverse emission (issue 5): recover the Cornell box light's RGB emission and the red wall's
reflectance from path-traced targets, beside Mitsuba's own inverse rendering.

  .venv/bin/python experiments/inverse_emission.py [--size 256] [--spps 16,64,256,1024]
      [--max-edge H] [--rays N] [--camera-spp N] [--out out/inverse_emission]

In one run:
  * targets: Mitsuba's path tracer (``diffrad.render_reference``, unbounded depth) at each
    spp of ``--spps``, on the scene's own sensor and film;
  * diffrad: ``fit`` (Levenberg-Marquardt) of light emission + red-wall reflectance to each
    target, from the same start (E = 30 W/m^2 grey, rho = 0.5 grey); errors against the
    scene's true values, iterations, time; plus an emission-only fit of the 256-spp target
    (the same unknowns as the baseline);
  * baseline: Mitsuba's ``prb`` integrator with ``mi.ad.Adam`` on the light's radiance,
    fitted to the same 256-spp target from the same start: emission error per iteration and
    the time to 1 % (max over RGB of the relative error).

Writes results.json, results.md (the table) and inverse_emission.png to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import diffrad  # noqa: E402

LIGHT, WALL = "light", "red-wall"
E0 = 30.0  # W/m^2, grey: the start of every fit (the truth is (57.8, 43.9, 21.2))
RHO0 = 0.5


def resized_scene(src: str, size: int | None, dst: str) -> str:
    xml = open(src).read()
    if size:
        xml = xml.replace('name="width" value="256"', f'name="width" value="{size}"')
        xml = xml.replace('name="height" value="256"', f'name="height" value="{size}"')
    with open(dst, "w") as f:
        f.write(xml)
    return dst


def rel_err(value, truth) -> float:
    return float(np.max(np.abs(np.asarray(value) / np.asarray(truth) - 1)))


def mitsuba_baseline(scene_path, target, truth_L, *, spp, lr, max_iters, max_seconds, seed=1000):
    """prb + Adam on the light's radiance from L0 = E0 / pi; (times, errors, values)."""
    import drjit as dr
    import mitsuba as mi

    scene = mi.load_file(scene_path, optimize=False)
    params = mi.traverse(scene)
    key = f"{LIGHT}.emitter.radiance.value"
    integrator = mi.load_dict({"type": "prb", "max_depth": -1})
    ref = mi.TensorXf(np.asarray(target, dtype=np.float32))
    opt = mi.ad.Adam(lr=lr)
    opt[key] = mi.Color3f(*(E0 / math.pi,) * 3)
    params.update(opt)
    dr.sync_thread()
    times, errors, values = [], [], []
    t0 = time.perf_counter()
    for it in range(max_iters):
        img = mi.render(scene, params, integrator=integrator, spp=spp, seed=seed + it)
        loss = dr.mean(dr.square(img - ref), axis=None)
        dr.backward(loss)
        opt.step()
        opt[key] = dr.maximum(opt[key], 0.0)
        params.update(opt)
        value = np.array(params[key], dtype=np.float64).ravel()  # syncs
        times.append(time.perf_counter() - t0)
        errors.append(rel_err(value, truth_L))
        values.append(value.tolist())
        if times[-1] > max_seconds:
            break
        if len(errors) >= 20 and max(errors[-20:]) <= 0.01:  # within 1 % for 20 in a row
            break
    return times, errors, values


def first_below(times, errors, level):
    for t, e in zip(times, errors, strict=True):
        if e <= level:
            return t
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell_box.xml"))
    ap.add_argument("--size", type=int, default=256, help="film width = height (pixels)")
    ap.add_argument("--spps", default="16,64,256,1024", help="target sample counts")
    ap.add_argument("--max-edge", type=float, default=None, help="patch size (default: diag/16)")
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--camera-spp", type=int, default=None, help="model image spp (film's)")
    ap.add_argument("--solver", default="levenberg-marquardt")
    ap.add_argument("--rtol", type=float, default=1e-6, help="optimiser rtol = atol")
    ap.add_argument("--mitsuba-spp", type=int, default=16)
    ap.add_argument("--mitsuba-lr", type=float, default=0.25)
    ap.add_argument("--mitsuba-iters", type=int, default=400)
    ap.add_argument("--mitsuba-seconds", type=float, default=900.0)
    ap.add_argument("--skip-mitsuba", action="store_true")
    ap.add_argument("--reuse-targets", action="store_true", help="read cached targets")
    ap.add_argument("--out", default=str(ROOT / "out" / "inverse_emission"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    spps = [int(s) for s in args.spps.split(",")]

    diffrad.set_variant("llvm_ad_rgb")
    import drjit as dr

    from diffrad._inverse._fit import fit, fit_problem

    scene_path = resized_scene(args.scene, args.size, os.path.join(args.out, "scene.xml"))
    scene = diffrad.load_scene(scene_path)
    results: dict = {"config": vars(args), "device": "CPU (llvm_ad_rgb)"}

    # -- targets (cached in --out: rendering 1024 spp is the slowest step here)
    from diffrad._core._imageio import read_exr, write_exr

    targets, target_times = {}, {}
    for k, spp in enumerate(spps):
        seed = (1 << 20) + 7919 * k
        cached = os.path.join(args.out, f"target_{args.size}px_{spp}spp_seed{seed}.exr")
        t = time.perf_counter()
        if args.reuse_targets and os.path.isfile(cached):
            targets[spp] = read_exr(cached)
        else:
            targets[spp] = diffrad.render_reference(
                scene.mi_scene, spp=spp, seed=seed, show_progress=False
            )
            write_exr(cached, targets[spp])
        target_times[spp] = time.perf_counter() - t
        print(f"target {spp:5d} spp: {target_times[spp]:.1f} s", flush=True)
    results["target_seconds"] = target_times

    # -- diffrad: setup once (patches, form factors, camera weights: smooth and flat)
    timings = {}
    t = time.perf_counter()
    patches = diffrad.make_patches(scene, max_edge=args.max_edge)
    timings["patches"] = time.perf_counter() - t
    t = time.perf_counter()
    ff = diffrad.compute_form_factors(patches, rays=args.rays, show_progress=False)
    dr.sync_thread()
    timings["form_factors"] = time.perf_counter() - t
    problems = {}
    for shading in ("smooth", "flat"):
        t = time.perf_counter()
        problems[shading] = fit_problem(
            scene,
            patches=patches,
            form_factors=ff,
            spp=args.camera_spp,
            smooth=shading == "smooth",
        )
        timings[f"camera_weights_{shading}"] = time.perf_counter() - t
    light = patches.shape == patches.shape_ids.index(LIGHT)
    wall = patches.shape == patches.shape_ids.index(WALL)
    E_true = patches.emission[light & (patches.patch_side > 0)][0]
    rho_true = patches.reflectance[wall][0]
    results["truth"] = {"emission": E_true.tolist(), "reflectance": rho_true.tolist()}
    results["setup_s"] = timings
    results["patches"] = patches.n
    results["form_factor_nnz"] = ff.nnz
    print(f"{patches.n} patches, {ff.nnz} form factors; setup {timings}", flush=True)
    tol = dict(rtol=args.rtol, atol=args.rtol, solver=args.solver)
    joint = dict(
        fit_emission=[LIGHT],
        fit_reflectance=[WALL],
        initial_emission={LIGHT: [E0] * 3},
        initial_reflectance={WALL: [RHO0] * 3},
        **tol,
    )
    emission = dict(fit_emission=[LIGHT], initial_emission={LIGHT: [E0] * 3}, **tol)
    reflectance = dict(fit_reflectance=[WALL], initial_reflectance={WALL: [RHO0] * 3}, **tol)

    def staged(problem, target):
        """E from all pixels; then rho from the wall's own pixels with that E."""
        r1 = fit(problem, target, **emission)
        mask = problem.shape_pixels(WALL)
        r2 = fit(problem.with_values(r1), target, mask=mask, **reflectance)
        return r1, r2

    # Warm-up: JAX compiles the optimiser once per problem structure and options; the
    # compile time is reported apart, the fits below reuse it. The emission-only structure
    # (the baseline's unknowns) is timed on its own.
    t = time.perf_counter()
    fit(problems["smooth"], targets[spps[0]], **emission)
    results["compile_emission_s"] = time.perf_counter() - t
    t = time.perf_counter()
    for problem in problems.values():
        fit(problem, targets[spps[0]], **joint)
        staged(problem, targets[spps[0]])
    results["compile_s"] = time.perf_counter() - t + results["compile_emission_s"]

    rows = []
    for spp in spps:
        res = fit(problems["smooth"], targets[spp], **joint)
        row = {
            "spp": spp,
            "joint": {
                "status": res.status,
                "iterations": res.iterations,
                "seconds": res.seconds,
                "emission": res.emission(LIGHT).tolist(),
                "reflectance": res.reflectance(WALL).tolist(),
                "emission_error": rel_err(res.emission(LIGHT), E_true),
                "reflectance_error": rel_err(res.reflectance(WALL), rho_true),
                "emission_sigma": list(res.parameters[0].uncertainty),
                "reflectance_sigma": list(res.parameters[1].uncertainty),
            },
        }
        for shading, problem in problems.items():
            r1, r2 = staged(problem, targets[spp])
            row[f"staged_{shading}"] = {
                "status": [r1.status, r2.status],
                "iterations": r1.iterations + r2.iterations,
                "seconds": r1.seconds + r2.seconds,
                "emission_seconds": r1.seconds,
                "emission_iterations": r1.iterations,
                "emission": r1.emission(LIGHT).tolist(),
                "reflectance": r2.reflectance(WALL).tolist(),
                "emission_error": rel_err(r1.emission(LIGHT), E_true),
                "reflectance_error": rel_err(r2.reflectance(WALL), rho_true),
                "emission_sigma": list(r1.parameters[0].uncertainty),
                "reflectance_sigma": list(r2.parameters[0].uncertainty),
            }
        rows.append(row)
        print(
            f"diffrad {spp:5d} spp: "
            + ", ".join(
                f"{k} E {v['emission_error']:.4f} rho {v['reflectance_error']:.4f} "
                f"({v['iterations']} it, {v['seconds']:.1f} s)"
                for k, v in row.items()
                if k != "spp"
            ),
            flush=True,
        )
    results["diffrad"] = rows

    # Emission only (the baseline's unknowns) on the 256-spp target: stage 1 above.
    ref_spp = 256 if 256 in targets else max(targets)
    row = next(r for r in rows if r["spp"] == ref_spp)["staged_smooth"]
    setup = timings["patches"] + timings["form_factors"] + timings["camera_weights_smooth"]
    results["diffrad_emission_only"] = {
        "spp": ref_spp,
        "iterations": row["emission_iterations"],
        "fit_seconds": row["emission_seconds"],
        "setup_seconds": setup,
        "compile_seconds": results["compile_emission_s"],
        "emission": row["emission"],
        "emission_error": row["emission_error"],
    }

    # -- Mitsuba's own inverse rendering on the same target
    if not args.skip_mitsuba:
        L_true = E_true / math.pi
        times, errors, values = mitsuba_baseline(
            scene_path,
            targets[ref_spp],
            L_true,
            spp=args.mitsuba_spp,
            lr=args.mitsuba_lr,
            max_iters=args.mitsuba_iters,
            max_seconds=args.mitsuba_seconds,
        )
        t1 = first_below(times, errors, 0.01)
        above = [k for k, e in enumerate(errors) if e > 0.01]
        settled = None if not above else above[-1] + 1  # index from which it stays <= 1 %
        t_stay = times[settled] if settled is not None and settled < len(times) else None
        results["mitsuba"] = {
            "spp_per_iteration": args.mitsuba_spp,
            "lr": args.mitsuba_lr,
            "iterations": len(times),
            "seconds": times[-1],
            "time_to_1pct": t1,
            "iterations_to_1pct": None if t1 is None else times.index(t1) + 1,
            "time_to_stay_1pct": t_stay,
            "iterations_to_stay_1pct": None if t_stay is None else settled + 1,
            "final_error": errors[-1],
            "best_error": min(errors),
            "times": times,
            "errors": errors,
            "final_radiance": values[-1],
        }
        print(
            f"mitsuba prb+Adam: {len(times)} it in {times[-1]:.1f} s, 1% at {t1}, final "
            f"error {errors[-1]:.4f}",
            flush=True,
        )

    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    write_table(results, os.path.join(args.out, "results.md"))
    plot(results, os.path.join(args.out, "inverse_emission.png"))
    print(open(os.path.join(args.out, "results.md")).read())


def write_table(r: dict, path: str) -> None:
    c = r["config"]
    lines = [
        f"Cornell box, {c['size']}x{c['size']} film, {r['patches']} patches, {c['rays']} "
        f"rays, {c['solver']}; {r['device']}. Errors: max over RGB of |fit / truth - 1|.",
        f"Setup once (s): {json.dumps({k: round(v, 2) for k, v in r['setup_s'].items()})}; "
        f"JAX compile of the fits (once): {r['compile_s']:.1f} s.",
        "",
        "| target spp | joint: E | joint: rho | staged: E | staged: rho | staged flat: E |"
        " staged flat: rho | iterations (joint / staged) | fit s (joint / staged) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in r["diffrad"]:
        j, s, f = row["joint"], row["staged_smooth"], row["staged_flat"]
        lines.append(
            f"| {row['spp']} | {100 * j['emission_error']:.2f} % | "
            f"{100 * j['reflectance_error']:.2f} % | {100 * s['emission_error']:.2f} % | "
            f"{100 * s['reflectance_error']:.2f} % | {100 * f['emission_error']:.2f} % | "
            f"{100 * f['reflectance_error']:.2f} % | {j['iterations']} / {s['iterations']} | "
            f"{j['seconds']:.1f} / {s['seconds']:.1f} |"
        )
    e = r["diffrad_emission_only"]
    lines += [
        "",
        "joint: light E and red-wall rho together, all pixels. staged: E from all pixels, "
        "then rho from the red wall's own pixels (``FitProblem.shape_pixels``) with that E. "
        "smooth/flat: the model image's shading (Gouraud is diffrad.render's default).",
        "",
        f"Emission only, {e['spp']}-spp target: error {100 * e['emission_error']:.2f} %, "
        f"{e['iterations']} iterations, fit {e['fit_seconds']:.1f} s (+ setup "
        f"{e['setup_seconds']:.1f} s; + JAX compile of this fit {e['compile_seconds']:.1f} s "
        "on a first run).",
    ]
    if "mitsuba" in r:
        m = r["mitsuba"]
        t1, ts = m["time_to_1pct"], m["time_to_stay_1pct"]
        reached = (
            f"first within 1 % after {m['iterations_to_1pct']} iterations, {t1:.1f} s; "
            if t1
            else "never within 1 %; "
        ) + (
            f"within 1 % from then on after {m['iterations_to_stay_1pct']} iterations, {ts:.1f} s; "
            if ts
            else "does not stay within 1 %; "
        )
        lines.append(
            f"Mitsuba prb + Adam (lr {m['lr']}, {m['spp_per_iteration']} spp/iteration), same "
            f"target and start: {reached}{m['iterations']} iterations in {m['seconds']:.1f} s, "
            f"final error {100 * m['final_error']:.2f} %."
        )
        for name, tm in (("first within 1 %", t1), ("staying within 1 %", ts)):
            if tm:
                total = e["fit_seconds"] + e["setup_seconds"]
                lines.append(
                    f"Speed-up, Mitsuba {name} over diffrad: {tm / e['fit_seconds']:.1f}x (fit "
                    f"only), {tm / total:.1f}x (fit + setup), "
                    f"{tm / (total + e['compile_seconds']):.1f}x (fit + setup + compile)."
                )
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def plot(r: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    spp = [row["spp"] for row in r["diffrad"]]
    ax = axes[0]
    for key, style in (("joint", "-"), ("staged_smooth", "--"), ("staged_flat", ":")):
        for q, marker, color, name in (
            ("emission_error", "o", "C0", "light E"),
            ("reflectance_error", "s", "C1", "red-wall rho"),
        ):
            ax.loglog(
                spp,
                [100 * row[key][q] for row in r["diffrad"]],
                marker + style,
                color=color,
                label=f"{name}, {key}",
            )
    ax.axhline(1, color="grey", lw=0.8, ls="--")
    ax.axhline(2, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("target samples per pixel")
    ax.set_ylabel("max RGB relative error (%)")
    ax.set_title("diffrad fit vs target noise")
    ax.legend(fontsize=7)
    ax = axes[1]
    if "mitsuba" in r:
        m = r["mitsuba"]
        ax.semilogy(m["times"], [100 * e for e in m["errors"]], label="Mitsuba prb + Adam")
    e = r["diffrad_emission_only"]
    ax.semilogy([e["fit_seconds"]], [100 * e["emission_error"]], "o", label="diffrad (fit)")
    ax.semilogy(
        [e["fit_seconds"] + e["setup_seconds"]],
        [100 * e["emission_error"]],
        "s",
        label="diffrad (setup + fit)",
    )
    ax.axhline(1, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("seconds")
    ax.set_ylabel("light emission error (%)")
    ax.set_title(f"emission fit, {e['spp']}-spp target")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
