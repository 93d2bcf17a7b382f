"""Gradients of the radiosity solve: the implicit dr.CustomOp (adjoint solve) against AD
unrolled through K Jacobi iterations (issue 5). Prints a table, writes a plot.

  .venv/bin/python experiments/adjoint_vs_unrolled.py [--max-edge 0.25] [--rays 256]

Loss L = sum(w * B) for a fixed random w on the Cornell box, gradients with respect to E and
rho per patch, float32 and float64. For each method: wall time of forward + backward, peak
resident-memory growth during it, and the relative 1-norm error of dL/dE and dL/drho against
the float64 implicit gradient solved to 1e-12.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from _bench import peak_rss_mb, reset_peak_rss  # noqa: E402

import diffrad  # noqa: E402


def gradients(op, w, E, rho, **kw):
    import drjit as dr

    from diffrad._inverse._model import radiosity

    def a3(a):
        return op.Array3(*np.asarray(a, dtype=np.float64).T)

    E_, rho_ = a3(E), a3(rho)
    dr.enable_grad(E_, rho_)
    B = radiosity(E_, rho_, op, **kw)
    wd = a3(w)
    dr.backward(dr.sum(wd.x * B.x + wd.y * B.y + wd.z * B.z))
    gE, grho = dr.grad(E_), dr.grad(rho_)
    dr.eval(gE, grho)
    dr.sync_thread()

    def host(x):
        return np.array(x, dtype=np.float64).reshape(3, -1).T

    return host(gE), host(grho)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-edge", type=float, default=0.25)
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument("--out", default=str(ROOT / "out" / "adjoint_vs_unrolled"))
    args = ap.parse_args()
    diffrad.set_variant("llvm_ad_rgb")
    from diffrad._solvers._operator import RadiosityOperator

    scene = diffrad.load_scene(str(ROOT / "scenes" / "cornell_box.xml"))
    patches = diffrad.make_patches(scene, max_edge=args.max_edge)
    ff = diffrad.compute_form_factors(patches, rays=args.rays, show_progress=False)
    E, rho = patches.emission, patches.reflectance
    w = np.random.default_rng(0).random((patches.n, 3))
    ops = {p: RadiosityOperator(ff, precision=p) for p in ("float32", "float64")}
    ref_E, ref_rho = gradients(ops["float64"], w, E, rho, tol=1e-12)

    def run(precision, **kw):
        gradients(ops[precision], w, E, rho, **kw)  # compile once, time the second run
        reset_peak_rss()
        base = peak_rss_mb()
        t = time.perf_counter()
        gE, grho = gradients(ops[precision], w, E, rho, **kw)
        seconds = time.perf_counter() - t
        err_E = np.abs(gE - ref_E).sum() / np.abs(ref_E).sum()
        err_rho = np.abs(grho - ref_rho).sum() / np.abs(ref_rho).sum()
        return seconds, peak_rss_mb() - base, err_E, err_rho

    rows = []
    for precision in ("float32", "float64"):
        tol = 1e-6 if precision == "float32" else 1e-10
        rows.append((precision, f"implicit, tol {tol:g}", *run(precision, tol=tol)))
        for k in (4, 8, 16, 32, 64, 128):
            rows.append((precision, f"unrolled, K = {k}",
                         *run(precision, method="unrolled", iterations=k)))  # fmt: skip

    print(f"\n{patches.n} patches, {ff.nnz} non-zeros, max rho {rho.max():.3f}")
    print("\n| precision | method | forward + backward s | peak RSS growth MB | "
          "rel. error dL/dE | rel. error dL/drho |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for p, m, s, mb, eE, er in rows:
        print(f"| {p} | {m} | {s:.3f} | {mb:.0f} | {eE:.2e} | {er:.2e} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Path(args.out).mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6), dpi=110)
    for p in ("float32", "float64"):
        un = [r for r in rows if r[0] == p and r[1].startswith("unrolled")]
        ks = [int(r[1].split("= ")[1]) for r in un]
        ax[0].semilogy(ks, [r[4] for r in un], "o-", label=f"unrolled {p}")
        imp = next(r for r in rows if r[0] == p and r[1].startswith("implicit"))
        ax[0].axhline(max(imp[4], 1e-17), ls="--", lw=0.8, label=f"implicit {p}",
                      color="tab:blue" if p == "float32" else "tab:orange")  # fmt: skip
        ax[1].plot(ks, [r[2] for r in un], "o-", label=f"unrolled {p}")
        ax[1].axhline(imp[2], ls="--", lw=0.8, label=f"implicit {p}")
    ax[0].set_xlabel("K (Jacobi iterations recorded)")
    ax[0].set_ylabel("relative error of dL/dE")
    ax[1].set_xlabel("K")
    ax[1].set_ylabel("forward + backward (s)")
    for a in ax:
        a.legend(fontsize=7)
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(Path(args.out) / "adjoint_vs_unrolled.png")
    print(f"\nwrote {Path(args.out) / 'adjoint_vs_unrolled.png'}")


if __name__ == "__main__":
    main()
