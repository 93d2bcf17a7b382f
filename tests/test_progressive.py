"""Southwell relaxation and progressive refinement: agreement with the direct solve, the
decrease of Southwell's residual, power conservation, the ambient term, frames, bad options.

Systems and error bounds (max norms over patches, per colour channel c; F >= 0 with rows
summing to <= 1 because a ray has at most one first hit; A = diag(area), the areas outside
solids, ``FormFactors.exposed_area``: the Cornell box's floor under its two boxes is not
shot from or to):

* ``columns="transpose"`` Southwell solves B = E + diag(rho) F B, the stored system. For any
  B with residual r = E + diag(rho) F B - B: ||B - B*||_inf <= ||r||_inf / (1 - rho_max).
* Shooting from the stored rows (Southwell ``reciprocity``, progressive refinement) solves
  B = E + diag(rho) F' B with F' = A^-1 F^T A (F'_ji = A_i F_ij / A_j), which differs from F
  by the Monte-Carlo non-reciprocity of the ray-traced F. Its rows need not sum to <= 1, so
  the inf-norm bound uses ||(I - diag(rho_c) F')^-1||_inf, computed from the dense inverse
  (n ~ 200: float64 inversion is accurate to ~1e-13 relative; a factor 1 + 1e-9 covers it).
* In power (A-weighted 1-norm) F' is a contraction: A diag(rho) F' A^-1 = diag(rho) F^T,
  whose columns sum to <= rho_max. So sum_j A_j |x_j| <= rho_max/(1-rho_max) sum_j A_j |r_j|
  for x = B - B* where r is progressive refinement's unshot radiosity (see the test).
* Progressive refinement traces, per shooter, the rays ``compute_form_factors`` traces for
  that patch with the same ``rays`` and ``seed``: its on-the-fly F is *exactly* the stored
  F of the same rays (tested bit for bit), so no Monte-Carlo error enters the comparison
  with the direct solve of that F'. Against another seed's F it would differ by the
  Monte-Carlo standard error of the form factors (test_formfactors bounds those).

Rounding: the host state is float64 (unit roundoff U64). Incremental updates add at most a
few U64 * max|B| per update; the slacks below allow 4 U64 (max E + max B) per update of a
patch (bounded by the number of steps or shots), far below the tolerances used.
"""

from __future__ import annotations

import math
from pathlib import Path

import howell  # tests/howell.py
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._tracing import Tracer
from diffrad._solvers._progressive import Frame, progressive, shooter_rays
from diffrad._solvers._southwell import reciprocal_form_factors, southwell

U64 = 2.0**-53
TOL = 1e-6
Z = 5.0  # standard errors for the Poisson bound on lost rays (as in test_formfactors)


def _box(tmp_path: Path, rho: float, emitting: tuple[str, ...]) -> str:
    """A closed box of six inward-facing rectangles, diffuse rho; faces in ``emitting`` emit
    radiance 1 (E = pi)."""
    path = tmp_path / "box.xml"
    path.write_text(howell.box_xml(rho, emitting))
    return str(path)


def _direct_error(patches, F: np.ndarray, B: np.ndarray, inv_norm: np.ndarray) -> np.ndarray:
    """Per channel bound on ||B - B*||_inf for the direct solution B of F, from its own
    residual (evaluated in float64 by this test) and ||(I - rho F)^-1||_inf."""
    r = np.abs(patches.emission + patches.reflectance * (F @ B) - B).max(axis=0)
    slack = 4 * (F.shape[0] + 3) * U64 * (patches.emission.max() + np.abs(B).max())
    return (r + slack) * inv_norm


def _inverse_norms(patches, F: np.ndarray) -> np.ndarray:
    """||(I - diag(rho_c) F)^-1||_inf per channel, from the dense float64 inverse."""
    eye = np.eye(F.shape[0])
    norms = [
        np.abs(np.linalg.inv(eye - patches.reflectance[:, c, None] * F)).sum(axis=1).max()
        for c in range(3)
    ]
    return np.array(norms) * (1 + 1e-9)


@pytest.fixture(scope="module")
def cornell(cornell_path):
    """The Cornell box at max_edge 1 (210 patches), F from 1024 rays, seed 0, and the direct
    solutions of F and F'."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=1.0)
    ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
    assert 100 <= patches.n <= 1000
    # Rows are (count / kept rays): 1 ulp of rounding per entry and per sum term.
    assert np.all(ff.row_sums() <= 1.0 + np.diff(ff.indptr) * 2.0**-52)
    assert patches.reflectance.max() < 1.0
    fr = reciprocal_form_factors(patches, ff)
    F, Fp = ff.to_dense(), fr.to_dense()
    area = ff.exposed_area(patches)
    assert area.sum() < patches.area.sum()  # the boxes stand on part of the floor
    np.testing.assert_allclose(Fp, (area[None, :] * F.T) / np.maximum(area, 1e-300)[:, None])
    direct = diffrad.solve(patches, ff, method="direct").radiosity
    direct_p = diffrad.solve(patches, fr, method="direct").radiosity
    norms = 1.0 / (1.0 - patches.reflectance.max(axis=0))  # rows of F sum to <= 1
    norms_p = _inverse_norms(patches, Fp)
    return {
        "patches": patches,
        "area": area,
        "ff": ff,
        "F": F,
        "F_p": Fp,
        "direct": direct,
        "direct_p": direct_p,
        "err": _direct_error(patches, F, direct, norms),
        "err_p": _direct_error(patches, Fp, direct_p, norms_p),
        "norms": norms,
        "norms_p": norms_p,
    }


# ---------------------------------------------------------------------------------------------
# 1. Southwell


@pytest.mark.parametrize("block", [1, 16])
@pytest.mark.parametrize("columns", ["transpose", "reciprocity"])
def test_southwell_agrees_with_direct(cornell, columns, block):
    patches = cornell["patches"]
    sol = southwell(patches, cornell["ff"], tol=TOL, block=block, columns=columns)
    assert sol.status == "converged" and sol.method == "southwell"
    B = sol.radiosity
    key = "" if columns == "transpose" else "_p"
    F, B_star = cornell["F" + key], cornell["direct" + key]
    # Its true residual (evaluated here in float64) meets the stopping rule up to the drift
    # of the incrementally updated residual: <= 4 U64 (max E + max B) per step.
    r = np.abs(patches.emission + patches.reflectance * (F @ B) - B).max(axis=0)
    e_max = patches.emission.max()
    drift = 4 * sol.iterations * block * U64 * (e_max + np.abs(B).max())
    assert r.max() <= TOL * e_max + drift, (r, TOL * e_max)
    assert sol.residual == pytest.approx(r.max() / e_max, rel=1e-6, abs=drift / e_max)
    # ||B - B*|| <= ||(I - rho F)^-1|| ||r||; B* itself is within err of the direct result.
    bound = cornell["norms" + key] * (r + drift) + cornell["err" + key]
    diff = np.abs(B - B_star).max(axis=0)
    assert np.all(diff <= bound), (diff, bound)
    # It stopped at the first recorded step meeting tol (history is max|r| / max E).
    assert sol.history[-1] <= TOL
    assert sol.sweeps == pytest.approx(sol.relaxations / patches.n)
    assert sol.relaxations == sol.iterations * block


def test_southwell_reciprocity_solves_fprime_not_f(cornell):
    """The reciprocity mode solves F' = A^-1 F^T A: its residual against the stored F is
    the Monte-Carlo non-reciprocity, not the tolerance. Checks that the two are told apart
    (and that residual_stored reports the stored-F residual)."""
    patches, ff = cornell["patches"], cornell["ff"]
    sol = southwell(patches, ff, tol=TOL)
    F = cornell["F"]
    B = sol.radiosity
    r = np.abs(patches.emission + patches.reflectance * (F @ B) - B).max()
    assert sol.residual_stored == pytest.approx(r / patches.emission.max(), rel=1e-9)
    # F' - F is non-zero MC noise (the test would be vacuous if the F were reciprocal).
    assert np.abs(cornell["F_p"] - F).max() > 1e-3
    assert sol.residual_stored > 100 * TOL


@pytest.mark.parametrize("block", [1, 8])
def test_southwell_power_residual_decreases(cornell, block):
    """Relaxing the k patches of largest unshot power P_i = A_i sum_c r_ic lowers the total
    by at least (1 - rho_max) sum of their P_i >= (1 - rho_max) k / n of the total (module
    docstring of diffrad._solvers._southwell), so every step contracts the total unshot power by
    1 - (1 - rho_max) k / n, up to float64 rounding of the sums (4 U64 n relative)."""
    patches = cornell["patches"]
    sol = southwell(patches, cornell["ff"], tol=TOL, block=block, record_every=1)
    p = np.array(sol.history_power)
    assert sol.status == "converged"
    assert len(p) == sol.iterations + 1 and p[0] == pytest.approx(1.0, rel=1e-12)
    rho_max = patches.reflectance.max()
    factor = 1.0 - (1.0 - rho_max) * block / patches.n
    rounding = 4 * patches.n * U64
    assert np.all(p[1:] <= p[:-1] * factor + rounding), np.max(p[1:] / p[:-1])
    # The max-norm residual (the stopping quantity) is recorded after every step; it stops at
    # the first one that meets tol.
    h = np.array(sol.history)
    assert h[-1] <= TOL < h[-2]


def test_southwell_max_iter_and_no_emission(cornell, tmp_path):
    patches, ff = cornell["patches"], cornell["ff"]
    sol = southwell(patches, ff, tol=1e-12, max_iter=1)
    assert sol.status == "max_iter" and not sol.converged
    assert sol.relaxations == patches.n  # max_iter is in sweeps of n relaxations
    dark = diffrad.make_patches(diffrad.load_scene(_box(tmp_path, 0.5, ())), max_edge=2.0)
    dff = diffrad.compute_form_factors(dark, rays=16, seed=0, show_progress=False)
    sol = southwell(dark, dff)
    assert sol.status == "no_emission" and sol.converged
    np.testing.assert_array_equal(sol.radiosity, 0.0)


# ---------------------------------------------------------------------------------------------
# 2. Progressive refinement against the direct solve


def test_shooter_rays_are_the_stored_rays(cornell):
    """Rays shot from any set of patches, in any order, are those of compute_form_factors
    with the same rays and seed: their hits reproduce the stored rows exactly."""
    patches, F = cornell["patches"], cornell["F"]
    tracer = Tracer(patches)
    exposure = cornell["ff"].exposed_share
    partly = np.flatnonzero((exposure > 0) & (exposure < 1))[0]  # a floor patch under a box
    ids = np.array([patches.n - 1, 7, 0, 123, 7, partly])
    rays = cornell["ff"].rays
    hit, _, _, buried = tracer.first_hit(shooter_rays(tracer, ids, rays, 0), details=True)
    hit = np.array(hit).reshape(len(ids), rays)
    buried = np.array(buried).reshape(len(ids), rays)
    assert 0 < buried[-1].sum() < rays
    for row, out, i in zip(hit, buried, ids, strict=True):
        kept = row[~out]
        counts = np.bincount(kept[kept >= 0], minlength=patches.n) / max(len(kept), 1)
        # Both are (integer count) / (rays not buried), the same float64 division.
        np.testing.assert_array_equal(counts, F[i])
    other = np.array(tracer.first_hit(shooter_rays(tracer, ids[:1], rays, 1)))
    assert np.any(other != hit[0])  # the seed changes the rays


@pytest.mark.parametrize(
    ("overshoot", "batch"),
    [(False, 16), (False, 1), ("gather", 16), ("ambient", 16)],
)
def test_progressive_agrees_with_direct(cornell, overshoot, batch):
    patches = cornell["patches"]
    ff = cornell["ff"]
    sol = progressive(
        patches, tol=TOL, rays=ff.rays, seed=ff.seed, batch=batch, overshoot=overshoot
    )
    assert sol.status == "converged" and sol.method == "progressive"
    B, dB, A = sol.radiosity, sol.unshot_radiosity, cornell["area"][:, None]
    # The stopping quantity, from the returned unshot radiosity.
    unshot = (A * np.abs(dB)).sum() / (A * patches.emission).sum()
    assert unshot == pytest.approx(sol.unshot, rel=1e-12) and unshot < TOL
    # B - dB is Southwell's iterate of F' and dB its residual: E + rho F'(B - dB) - (B - dB)
    # = dB, up to the rounding of the incremental updates (each patch is updated at most once
    # per batch: 4 U64 (max E + max B) per batch) and of this dense product.
    X = B - dB
    r = patches.emission + patches.reflectance * (cornell["F_p"] @ X) - X
    slack = 4 * (sol.batches + patches.n + 3) * U64 * (patches.emission.max() + np.abs(B).max())
    assert np.abs(r - dB).max() <= slack
    # B - B* = -(I - rho F')^-1 rho F' dB; in power, rho F^T has column sums <= rho_max:
    # sum_j A_j |B_j - B*_j| <= rho_max / (1 - rho_max) sum_j A_j |dB_j| (per channel), plus
    # the direct solution's own error (in power: sum A times its max-norm error).
    rho_max = patches.reflectance.max(axis=0)
    bound = rho_max / (1 - rho_max) * (A * np.abs(dB)).sum(axis=0)
    bound += A.sum() * cornell["err_p"] + slack * A.sum()
    err = (A * np.abs(B - cornell["direct_p"])).sum(axis=0)
    assert np.all(err <= bound), (err, bound)


# ---------------------------------------------------------------------------------------------
# 3. Power conservation


@pytest.fixture(scope="module")
def lit_box(tmp_path_factory):
    """A closed box, rho 0.5, lit by its whole top face (192 patches, 32 emitting)."""
    path = _box(tmp_path_factory.mktemp("lit"), 0.5, ("top",))
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=0.75)
    ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
    return patches, ff


def test_first_shot_conserves_power_in_closed_box(lit_box):
    """In a closed box every ray hits a front (except rays lost in float32 cracks, bounded as
    in test_formfactors), so the receivers of the first batch (all emitters) get, before
    reflectance, exactly the power shot: sum A E over the emitters."""
    patches, ff = lit_box
    emitters = np.flatnonzero(patches.emission.max(axis=1) > 0)
    sol = progressive(patches, max_shots=len(emitters), batch=len(emitters), rays=ff.rays)
    assert sol.shots == len(emitters) and sol.batches == 1
    A = patches.area[:, None]
    shot = (A * patches.emission).sum(axis=0)  # the emitters' whole power
    np.testing.assert_allclose(sol.shot_power, shot, rtol=4 * len(emitters) * U64)
    # Receivers: B - E = rho H / A, so H from the radiosity change alone.
    received = (A * (sol.radiosity - patches.emission) / patches.reflectance).sum(axis=0)
    rounding = 8 * patches.n * ff.rays * U64 * shot
    assert np.all(np.abs(received + sol.escaped_power - shot) <= rounding)
    # Lost rays: expected at most mu = 2 rays / min(A) ulp (total edge length); Poisson.
    tri = patches.vertices[patches.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * ff.rays / patches.area.min() * ulp * edges
    per_ray = (A[emitters] * patches.emission[emitters]).max(axis=0) / ff.rays
    assert np.all(sol.escaped_power <= (mu + Z * math.sqrt(mu)) * per_ray)
    assert np.all(np.abs(received - shot) <= (mu + Z * math.sqrt(mu)) * per_ray + rounding)


def test_first_shot_matches_stored_form_factors(cornell):
    """Cornell box (open): the light's rays that reach patch j carry sum_i A_i E_i F_ij, with
    F the stored form factors of the same rays; those that leave carry A_i E_i (1 - sum F_i.)."""
    patches, ff, F = cornell["patches"], cornell["ff"], cornell["F"]
    emitters = np.flatnonzero(patches.emission.max(axis=1) > 0)
    sol = progressive(patches, max_shots=len(emitters), batch=len(emitters), rays=ff.rays)
    P = cornell["area"][emitters, None] * patches.emission[emitters]  # (m, 3)
    expect = F[emitters].T @ P  # (n, 3) incident power
    scale = P.sum(axis=0)
    np.testing.assert_allclose(sol.incident_power, expect, rtol=0, atol=1e-12 * scale.max())
    lost = ((1 - F[emitters].sum(axis=1))[:, None] * P).sum(axis=0)
    np.testing.assert_allclose(sol.escaped_power, lost, rtol=1e-12, atol=1e-12 * scale.max())
    assert np.all(sol.escaped_power > 0)  # the box is open at the front


@pytest.mark.parametrize("overshoot", [False, "gather"])
def test_power_balance_over_a_run(cornell, overshoot):
    """emitted = absorbed sum (1 - rho) H + escaped + unshot sum A dB, exactly (float64
    rounding of sums over ~n rays * batches terms); with overshooting dB is signed."""
    patches = cornell["patches"]
    sol = progressive(patches, tol=1e-3, overshoot=overshoot)
    A = cornell["area"][:, None]
    absorbed = ((1 - patches.reflectance) * sol.incident_power).sum(axis=0)
    unshot = (A * sol.unshot_radiosity).sum(axis=0)
    total = sol.emitted_power
    np.testing.assert_allclose(absorbed + sol.escaped_power + unshot, total, rtol=1e-12)
    if overshoot:
        assert sol.unshot_radiosity.min() < 0  # it did overshoot
    else:
        assert sol.unshot_radiosity.min() >= 0


# ---------------------------------------------------------------------------------------------
# 4. The ambient term


@pytest.fixture(scope="module")
def furnace(tmp_path_factory):
    """A closed box, rho 0.5, every face emitting radiance 1: uniform rho and E."""
    path = _box(tmp_path_factory.mktemp("furnace"), 0.5, tuple(howell.BOX_FACES))
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=0.75)
    np.testing.assert_array_equal(patches.reflectance, 0.5)
    np.testing.assert_array_equal(patches.emission, patches.emission[0, 0])
    return patches


def test_ambient_gives_furnace_answer_before_first_shot(furnace):
    """Before any shot B = dB = E, so the display value is E + rho R sum A E / sum A with
    R = 1 / (1 - rho_avg): for uniform rho and E exactly E / (1 - rho). Float64: the area
    sums have relative error <= n U64, rho_avg too; 1 - rho_avg amplifies rho_avg's error
    by rho / (1 - rho): 4 n U64 / (1 - rho) covers them."""
    patches = furnace
    rho, E = 0.5, patches.emission[0, 0]
    sol = progressive(patches, max_shots=0)
    assert sol.status == "max_shots" and sol.shots == 0
    np.testing.assert_array_equal(sol.radiosity, patches.emission)  # nothing shot yet
    exact = E / (1 - rho)
    assert np.abs(sol.displayed - exact).max() <= 4 * patches.n * U64 / (1 - rho) * exact
    np.testing.assert_allclose(sol.ambient, E / (1 - rho), rtol=4 * patches.n * U64)
    off = progressive(patches, max_shots=0, ambient=False)
    np.testing.assert_array_equal(off.displayed, patches.emission)


def test_ambient_display_conserves_power_and_vanishes(furnace):
    """Closed box, uniform rho: a shot of power P moves rho (P - escaped) into sum A B and
    changes the unshot power by -P + rho (P - escaped), so sum A (B + rho ambient) with
    ambient = U / ((1 - rho) sum A) stays sum A E / (1 - rho) - rho / (1 - rho) escaped,
    exactly. And |ambient| <= R U_rel sum A E / sum A, which vanishes with the unshot power."""
    patches = furnace
    rho = 0.5
    A = patches.area[:, None]
    total_e = (A * patches.emission).sum(axis=0)
    frames: list[Frame] = []
    k = 40
    sol = progressive(patches, tol=TOL, batch=16, frames=k, callback=frames.append)
    assert sol.status == "converged"
    assert [f.shots for f in frames] == list(range(k, sol.shots + 1, k))
    emitted_sum = total_e.sum()
    for f in frames:
        shown = (A * f.with_ambient).sum(axis=0)
        expect = total_e / (1 - rho) - rho / (1 - rho) * f.escaped_power
        np.testing.assert_allclose(shown, expect, rtol=1e-12)
        np.testing.assert_array_equal(f.displayed, f.with_ambient)
        bound = rho / (1 - rho) * f.unshot * emitted_sum / patches.area.sum()
        assert np.abs(f.with_ambient - f.radiosity).max() <= bound * (1 + 1e-12)
    # Converged: the ambient is below the same bound with U_rel < tol.
    gap = np.abs(sol.displayed - sol.radiosity).max()
    assert gap <= rho / (1 - rho) * TOL * emitted_sum / patches.area.sum()
    assert frames[0].unshot > 100 * sol.unshot  # the bound did shrink along the run


def test_open_ambient_uses_measured_escape(cornell):
    """``ambient="open"``: e is the area-weighted escape fraction of the patches that have
    shot, here the light's 1 - sum_j F_ij of the stored F of the same rays; the term is
    (1 - e) sum dB A / sum A / (1 - (1 - e) rho_avg), Cohen's before any shot (e = 0), and
    never larger than Cohen's on the same state."""
    patches, F = cornell["patches"], cornell["F"]
    A = cornell["area"]
    emitters = np.flatnonzero(patches.emission.max(axis=1) > 0)
    rho_avg = (A[:, None] * patches.reflectance).sum(axis=0) / A.sum()
    before = progressive(patches, max_shots=0, ambient="open")
    cohen = progressive(patches, max_shots=0)
    assert before.escape == 0.0
    np.testing.assert_array_equal(before.ambient, cohen.ambient)
    m = len(emitters)
    sol = progressive(patches, max_shots=m, batch=m, ambient="open")
    e = 1 - (A[emitters] * F[emitters].sum(axis=1)).sum() / A[emitters].sum()
    assert sol.escape == pytest.approx(e, rel=1e-12) and 0 < e < 1
    U = (A[:, None] * sol.unshot_radiosity).sum(axis=0)
    expect = (1 - e) * U / A.sum() / (1 - (1 - e) * rho_avg)
    np.testing.assert_allclose(sol.ambient, expect, rtol=1e-12)
    np.testing.assert_allclose(sol.displayed, sol.radiosity + patches.reflectance * expect)
    # Same state (deterministic), Cohen's term: larger.
    same = progressive(patches, max_shots=m, batch=m)
    np.testing.assert_array_equal(same.radiosity, sol.radiosity)
    assert np.all(sol.ambient < same.ambient)


def test_open_ambient_is_cohens_in_closed_box(lit_box):
    """In a closed box only float32-crack rays escape (none at this size, checked), so the
    open-scene term equals Cohen's at every frame."""
    patches, ff = lit_box
    assert np.all(ff.row_sums() == 1.0)  # no lost rays with these rays and seed
    a, b = [], []
    progressive(patches, tol=1e-3, frames=32, callback=a.append, ambient="open")
    progressive(patches, tol=1e-3, frames=32, callback=b.append)
    assert len(a) == len(b) > 1
    for fa, fb in zip(a, b, strict=True):
        assert fa.escape == 0.0
        np.testing.assert_array_equal(fa.with_ambient, fb.with_ambient)


def test_frames_every_k_shots(cornell):
    patches = cornell["patches"]
    got = []
    sol = progressive(patches, tol=1e-2, batch=16, frames=5, ambient=False, callback=got.append)
    assert sol.shots > 5
    assert [f.shots for f in got] == list(range(5, sol.shots + 1, 5))  # batches cut at K
    assert all(f.displayed is f.radiosity for f in got)
    if sol.shots % 5 == 0:  # the last frame is the final state
        np.testing.assert_array_equal(got[-1].radiosity, sol.radiosity)
    plain = []
    run = progressive(patches, tol=1e-2, batch=16, callback=plain.append)  # one per batch
    assert [f.batches for f in plain] == list(range(1, run.batches + 1))
    assert plain[-1].shots == run.shots


# ---------------------------------------------------------------------------------------------
# 5. Options


def test_progressive_no_emission(tmp_path):
    dark = diffrad.make_patches(diffrad.load_scene(_box(tmp_path, 0.5, ())), max_edge=2.0)
    sol = progressive(dark)
    assert sol.status == "no_emission" and sol.converged and sol.shots == 0
    np.testing.assert_array_equal(sol.radiosity, 0.0)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"tol": 0.0}, "tol"),
        ({"tol": float("nan")}, "tol"),
        ({"max_shots": -1}, "max_shots"),
        ({"max_shots": 2.0}, "max_shots"),
        ({"rays": 0}, "rays"),
        ({"seed": -1}, "seed"),
        ({"batch": 0}, "batch"),
        ({"overshoot": "yes"}, "overshoot"),
        ({"overshoot": 1.5}, "overshoot"),
        ({"ambient": "closed"}, "ambient"),
        ({"frames": 4}, "callback"),
        ({"frames": 0, "callback": print}, "frames"),
    ],
)
def test_progressive_bad_options(furnace, options, match):
    with pytest.raises(diffrad.DiffradError, match=match):
        progressive(furnace, **options)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"tol": -1.0}, "tol"),
        ({"max_iter": 0}, "max_iter"),
        ({"block": 0}, "block"),
        ({"columns": "rows"}, "columns"),
    ],
)
def test_southwell_bad_options(lit_box, options, match):
    patches, ff = lit_box
    with pytest.raises(diffrad.DiffradError, match=match):
        southwell(patches, ff, **options)


# ---------------------------------------------------------------------------------------------
# 6. A finer Cornell box (~5 s)


def test_finer_cornell_box_agrees(cornell_path):
    """840 patches: Southwell (reciprocity, block 1) and progressive (overshoot) agree with
    the direct solve of F' by the bounds above."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=1024, seed=0, show_progress=False)
    fr = reciprocal_form_factors(patches, ff)
    Fp = fr.to_dense()
    B_star = diffrad.solve(patches, fr, method="direct").radiosity
    norms = _inverse_norms(patches, Fp)
    err_star = _direct_error(patches, Fp, B_star, norms)
    sw = southwell(patches, ff, tol=TOL)
    r = np.abs(patches.emission + patches.reflectance * (Fp @ sw.radiosity) - sw.radiosity)
    assert np.all(np.abs(sw.radiosity - B_star).max(axis=0) <= norms * r.max(axis=0) + err_star)
    pr = progressive(patches, tol=TOL, rays=1024, seed=0, overshoot=True)
    A = ff.exposed_area(patches)[:, None]
    rho_max = patches.reflectance.max(axis=0)
    bound = rho_max / (1 - rho_max) * (A * np.abs(pr.unshot_radiosity)).sum(axis=0)
    bound += A.sum() * err_star * 2
    assert np.all((A * np.abs(pr.radiosity - B_star)).sum(axis=0) <= bound)
