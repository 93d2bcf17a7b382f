"""Why the panel room's per-patch emission map misses the panels' powers (issue 15): the fit's
linear problem written out, at the solver's optimum rather than where L-BFGS-B stops.

  .venv/bin/python -P experiments/panel_conditioning.py [--out DIR] [--spp 1024] [--gather 64]

With the reflectances known, the model image of each target is linear in the ceiling's
emission: image_k = s_k (A_k z + bg_k), z the 512 ceiling triangles' RGB emission. This script
builds A_k column by column (one batched radiosity solve per 64 triangles, then the gathered
camera model of ``diffrad fit --final-gather N``) for three form-factor matrices: ray-traced
with seeds 0 and 1, and seed 0 with the map's columns in closed form (``--emitter-columns
exact``). Then, per matrix:

- column noise: the rms relative change of each column's image sum between ray seeds;
- the exact non-negative least-squares optimum (exposure of target 1 free, by variable
  projection), unknowns per triangle (the map) and per panel (16 unknowns: the panels'
  outlines given), and the map with a total-variation prior solved by IRLS, each scored by
  the panels' powers against the truth.

Targets are Mitsuba path-traced images of the true scene (seeds 1000 + k, the second scaled
by 0.5), and, as a control, the model's own image of the true emission with no noise.
Writes DIR/panel_conditioning.md.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import mitsuba as mi  # noqa: E402
import scipy.linalg as sl  # noqa: E402
import scipy.optimize as so  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import diffrad  # noqa: E402
from diffrad._core._variant import set_variant  # noqa: E402
from diffrad._formfactors._exact import exact_columns  # noqa: E402
from diffrad._inverse._fit import fit_problem  # noqa: E402
from diffrad._inverse._model import ForwardModel as _Model  # noqa: E402
from diffrad._inverse._shapes import shape_map  # noqa: E402
from diffrad._inverse._unknowns import adjacency, make_block  # noqa: E402

SCENE = ROOT / "scenes" / "panel_room.xml"
MAX_EDGE = 0.6
EXPOSURE = 0.5
TV_DELTA = 1e-3  # IRLS smoothing of |t|, in W/m^2 (the panels' E are 10 to 25)


def columns(problem, block, targets):
    """(A_k (pixels, 3, G), bg_k (pixels, 3)) per target, and the targets' selected rows:
    the fit's own explicit Jacobian (``_Model._explicit_jacobian``: one batched solve of
    one right-hand side per ceiling triangle), which a fit builds by itself only up to
    EXPLICIT_MAX groups."""
    masks = [np.ones(t.shape[:2]) for t in targets]
    model = _Model(problem, [block], ["none"], targets, masks, np.array([False, True]), 1.0,
                   1e-10, np.random.default_rng(0))  # fmt: skip
    explicit = model.explicit or model._explicit_jacobian()
    A = [J.transpose(0, 2, 1) for _, J in explicit]  # (e_ref 1: z is E itself)
    return A, [c for c, _ in explicit], [t for _, t, _ in model.data]


def nnls_fit(A, bg, T, s1, lam=0.0, tv=None):
    """Per channel, min_z>=0 sum_k ||s_k (A_k z + bg_k) - t_k||^2 / N (+ lam TV by IRLS)."""
    s = (1.0, s1)
    N = sum(float((t * t).sum()) for t in T)
    g = A[0].shape[2]
    z, cost = np.zeros((g, 3)), 0.0
    for c in range(3):
        H = sum(sk**2 * (a[:, c].T @ a[:, c]) for a, sk in zip(A, s, strict=True)) / N
        b = sum(sk * (a[:, c].T @ (t[:, c] - sk * q[:, c]))
                for a, q, t, sk in zip(A, bg, T, s, strict=True)) / N  # fmt: skip

        def qp(Hm, b=b):
            L = np.linalg.cholesky(Hm + 1e-12 * np.trace(Hm) / len(Hm) * np.eye(len(Hm)))
            return so.nnls(L.T, sl.solve_triangular(L, b, lower=True), maxiter=50 * len(Hm))[0]

        x = qp(H)
        if lam > 0:
            D, length = tv
            for _ in range(100):  # IRLS: |t| majorised by t^2 / (2 |t0|) + |t0| / 2
                w = length / np.sqrt((D @ x) ** 2 + TV_DELTA**2)
                x_new = qp(H + lam * (D.T @ sp.diags(w) @ D).toarray())
                done = np.abs(x_new - x).max() <= 1e-5 * max(x.max(), 1e-30)
                x = x_new
                if done:
                    break
        z[:, c] = x
        cost += sum(float(np.sum((sk * (a[:, c] @ x + q[:, c]) - t[:, c]) ** 2))
                    for a, q, t, sk in zip(A, bg, T, s, strict=True))  # fmt: skip
    return z, cost


def fit(A, bg, T):
    """The optimum over the exposure of target 1 too (variable projection: 1-D bounded)."""
    r = so.minimize_scalar(lambda s1: nnls_fit(A, bg, T, s1)[1], bounds=(0.2, 1.0),
                           method="bounded", options={"xatol": 1e-6})  # fmt: skip
    return nnls_fit(A, bg, T, r.x)[0], r.x


def held_back(out: Path, panels: np.ndarray):
    """(relative MSE of the panel fit, of the true scene) on inverse_maps.py's held-back view
    at 64 spp against a 1024-spp reference of the true scene. In a process of its own: in
    this one, after the Jacobians' work, Mitsuba's area emitter crashed (segfault) twice."""
    from diffrad._core._imageio import write_exr

    # panels (16, 3) E in row-major (z, x) order, as the texture's rows and columns
    texture = (out / "panels_fitted.exr").resolve()
    write_exr(str(texture), (panels / np.pi).reshape(4, 4, 3).astype(np.float32))
    run = subprocess.run([sys.executable, "-P", __file__, "--held-back", str(texture)],
                         capture_output=True, text=True, check=True)  # fmt: skip
    # the last JSON list printed: Mitsuba's log colours can share its line
    return json.loads(re.findall(r"\[[^\[\]]*\]", run.stdout)[-1])


def held_back_errors(texture: Path):
    from diffrad._core._compare import compare_images

    sys.path.insert(0, str(ROOT / "experiments"))
    from inverse_maps import ROOMS, held_out_sensor

    mscene = mi.load_file(str(SCENE), optimize=False)
    out = texture.parent
    xml = SCENE.read_text().replace('value="textures/ceiling_panels.exr"', f'value="{texture}"')
    path = out / "panel_room_fitted.xml"
    path.write_text(xml.replace('value="textures/', f'value="{SCENE.parent}/textures/'))
    fitted = mi.load_file(str(path), optimize=False)
    sensor = held_out_sensor(mscene.sensors()[0], ROOMS["panels"].held_out)
    # 16 passes of 64 spp (seeds 100 + k): one pass of 1024 spp holds all its paths at once
    ref = np.mean([np.asarray(mi.render(mscene, sensor=sensor, spp=64, seed=100 + k),
                              dtype=np.float64) for k in range(16)], axis=0)  # fmt: skip
    errors = []
    for scene in (fitted, mscene):
        img = np.asarray(mi.render(scene, sensor=sensor, spp=64, seed=7), dtype=np.float64)
        errors.append(compare_images(img, ref).relative_mse)
    print(json.dumps(errors))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/panel_conditioning")
    ap.add_argument("--spp", type=int, default=1024, help="path-traced targets' spp")
    ap.add_argument("--gather", type=int, default=64, help="gather rays of the camera model")
    ap.add_argument("--rays", type=int, default=1024, help="form-factor rays")
    ap.add_argument("--held-back", type=Path, help=argparse.SUPPRESS)  # held_back's process
    args = ap.parse_args()
    if args.held_back:
        set_variant("llvm_ad_rgb")
        held_back_errors(args.held_back)
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    set_variant("llvm_ad_rgb")
    t0 = time.perf_counter()

    mscene = mi.load_file(str(SCENE), optimize=False)
    targets = [np.asarray(mi.render(mscene, sensor=k, spp=args.spp, seed=1000 + k),
                          dtype=np.float64) * (EXPOSURE if k else 1.0)
               for k in range(2)]  # fmt: skip
    true_p = diffrad.make_patches(diffrad.load_scene(str(SCENE)), max_edge=MAX_EDGE)
    # The start scene's patches (uniform ceiling): the same geometry and reflectances.
    scene = diffrad.load_scene(str(SCENE))
    p = diffrad.make_patches(scene, max_edge=MAX_EDGE)
    block = make_block(p, "emission", ["ceiling"], per_patch=True)
    z_true = true_p.emission[block.entry_patch]
    only = shape_map(p, ["ceiling"], front_only=True).mask
    c = p.centroid[block.entry_patch]
    panel = (np.clip(np.floor((c[:, 2] + 2.5) / 1.25), 0, 3) * 4
             + np.clip(np.floor((c[:, 0] + 2.0) / 1.0), 0, 3)).astype(int)  # fmt: skip
    area = block.group_area
    truth = np.bincount(panel, z_true.mean(1) * area, 16)
    lit = truth > 0
    i, j, length, _ = adjacency(p, block)
    D = sp.csr_matrix((np.r_[np.ones(len(i)), -np.ones(len(i))],
                       (np.r_[np.arange(len(i)), np.arange(len(i))], np.r_[i, j])),
                      shape=(len(i), block.groups))  # fmt: skip

    def score(z):
        P = np.bincount(panel, z.mean(1) * area, 16)
        rel = (P[lit] - truth[lit]) / truth[lit]
        return (f"{100 * np.abs(rel).mean():.1f}% / {100 * np.abs(rel).max():.1f}%; "
                f"{100 * P[~lit].sum() / truth.sum():.1f}%")  # fmt: skip

    variants = {}
    for name, seed, exact in (("rays, seed 0", 0, False), ("rays, seed 1", 1, False),
                              ("exact columns, seed 0", 0, True),
                              ("exact columns, seed 1", 1, True)):  # fmt: skip
        ff = diffrad.compute_form_factors(p, rays=args.rays, seed=seed, show_progress=False)
        if exact:
            ff = exact_columns(ff, p, only)
        problem = fit_problem(scene, patches=p, form_factors=ff, final_gather=args.gather,
                              emitters=["ceiling"], seed=seed)  # fmt: skip
        variants[name] = columns(problem, block, targets)
        print(f"{name}: columns built at {time.perf_counter() - t0:.0f} s", flush=True)

    a0, a1 = variants["rays, seed 0"][0], variants["rays, seed 1"][0]
    col = [(x.sum((0, 1)) - y.sum((0, 1))) / y.sum((0, 1)) for x, y in zip(a1, a0, strict=True)]
    noise = float(np.sqrt(np.mean(np.concatenate(col) ** 2)))
    lines = [
        "# The panel room's map fit, solved exactly (experiments/panel_conditioning.py)",
        "",
        f"Targets: Mitsuba path tracer at {args.spp} spp (seeds 1000, 1001; the second "
        f"scaled by {EXPOSURE}). Model: {p.n} patches, {args.rays} form-factor rays, gathered "
        f"camera model with {args.gather} rays; {block.groups} ceiling triangles x RGB.",
        "",
        f"Column noise: each ceiling triangle's image sum changes by {100 * noise:.1f}% rms "
        "between ray seeds 0 and 1 (exact columns: 0 by construction).",
        "",
        "Cells: lit panels' power error, mean / max; power put on the 9 off panels.",
        "",
        "| form factors | targets | map, no prior | map, TV 1e-9 | map, TV 1e-8 | 16 panels |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("rays, seed 0", "exact columns, seed 0"):
        A, bg, T = variants[name]
        # the same model with the other seed's noise, as a target without any noise of its own
        own = variants[name.replace("seed 0", "seed 1")]
        clean = [(np.einsum("pcg,gc->pc", a, z_true) + q) * s
                 for a, q, s in zip(own[0], own[1], (1.0, EXPOSURE), strict=True)]  # fmt: skip
        for label, tt in (("path tracer", T), ("the seed-1 model's image", clean)):
            z, s1 = fit(A, bg, tt)
            cells = [score(z)]
            for lam in (1e-9, 1e-8):  # TV at the exposure of the fit without it
                cells.append(score(nnls_fit(A, bg, tt, s1, lam, (D, length))[0]))
            # 16 unknowns: the panels' outlines given
            M = np.zeros((block.groups, 16))
            M[np.arange(block.groups), panel] = 1.0
            zp, _ = fit([np.einsum("pcg,gq->pcq", a, M) for a in A], bg, tt)
            cells.append(score(M @ zp))
            if label == "path tracer" and name == "rays, seed 0":
                held = held_back(out, zp)
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    lines += [
        "",
        "Held-back view (inverse_maps.py's third camera, not fitted): the 16-panel fit (rays, "
        "seed 0, path-traced targets) written as the ceiling's 4 x 4 texture and path-traced "
        f"at 64 spp, relative MSE against a {16 * 64}-spp reference of the true scene: "
        f"{held[0]:.3e}; the true scene at 64 spp: {held[1]:.3e}; ratio {held[0] / held[1]:.3f}.",
        "",
        f"Total {time.perf_counter() - t0:.0f} s.",
    ]
    text = "\n".join(lines)
    (out / "panel_conditioning.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
