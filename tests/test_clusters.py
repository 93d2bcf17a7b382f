"""Patches from clusters (``--patches``): small triangles merged into connected patches of
similar normal and about the target area; totals kept, furnace and closed forms still hold.

Rounding bounds: a sum of m positive float64 terms is within gamma_m = m u / (1 - m u) of
its exact value (u = 2^-53, Higham 2002, eq. 3.4). An area-weighted mean of m triangles'
values, sum(A_i x_i) / sum(A_i), is then within 2 gamma_m + 2 u of the exact mean (the
products, both sums and the division); a mean of equal values is that value to this bound.
"""

from __future__ import annotations

import json
import math

import howell  # tests/howell.py
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

import diffrad
from diffrad._cli import main
from diffrad._core._errors import DiffradError
from diffrad._core._imageio import read_exr
from diffrad._formfactors._tracing import OFFSET_ULPS
from diffrad._patches import _mesh
from diffrad._patches._clusters import MERGE_ANGLE, SMALL_FRACTION
from diffrad._solvers._saved import load_solution, save_solution

U64 = 2.0**-53
Z = 4.0  # standard errors per Monte-Carlo comparison (two-sided p < 6.4e-5)


def _gamma(m: int) -> float:
    return m * U64 / (1 - m * U64)


def _mean_tol(patches) -> float:
    """Relative rounding of the area-weighted means of ``patches`` (module docstring)."""
    return 2 * _gamma(int(np.diff(patches.patch_start).max())) + 2 * U64


def _sphere_and_plate(tmp_path) -> str:
    """A two-sided emitting sphere (curved: clusters are cut by the normal angle) over a
    textured-free plate; both finely meshed by --max-edge."""
    xml = (
        '<scene version="3.0.0">'
        '<shape type="sphere"><point name="center" x="0" y="0" z="1.5"/>'
        '<float name="radius" value="0.7"/>'
        '<bsdf type="twosided"><bsdf type="diffuse">'
        '<rgb name="reflectance" value="0.3, 0.6, 0.9"/></bsdf></bsdf>'
        '<emitter type="area"><rgb name="radiance" value="2, 1, 0.5"/></emitter></shape>'
        '<shape type="rectangle" id="floor"><transform name="to_world"><scale value="2"/>'
        "</transform>"
        '<bsdf type="diffuse"><rgb name="reflectance" value="0.8, 0.5, 0.2"/></bsdf></shape>'
        "</scene>"
    )
    path = tmp_path / "sphere_plate.xml"
    path.write_text(xml)
    return str(path)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """(unmerged, merged) patches of one scene at one --max-edge."""
    scene = diffrad.load_scene(_sphere_and_plate(tmp_path_factory.mktemp("clusters")))
    flat = diffrad.make_patches(scene, max_edge=0.1, budget="off")
    merged = diffrad.make_patches(scene, max_edge=0.1, budget=200)
    return flat, merged


def test_merging_happens_and_keeps_every_triangle(pair):
    flat, merged = pair
    assert merged.merged and not flat.merged
    assert merged.n < flat.n / 4  # far fewer patches: merging did something
    np.testing.assert_array_equal(merged.faces, flat.faces)  # exact geometry, all triangles
    patch, tri = merged.members()
    # Every (triangle, side) of the unmerged patches belongs to exactly one merged patch.
    assert len(tri) == flat.n
    side = merged.patch_side[patch]
    assert len(np.unique(tri * 2 + (side < 0))) == flat.n
    # The sides' lookups agree with membership.
    want = np.where(side > 0, merged.tri_front[tri], merged.tri_back[tri])
    np.testing.assert_array_equal(want, patch)
    # One shape per patch; the representative triangle is one of the patch's own.
    np.testing.assert_array_equal(merged.tri_shape[tri], merged.shape[patch])
    rep = np.zeros(merged.n, dtype=bool)
    rep[patch[tri == merged.patch_tri[patch]]] = True
    assert rep.all()
    assert merged.merged_triangles > 0


def test_merged_patches_conserve_area_and_weighted_values(pair):
    flat, merged = pair
    m = flat.n
    # Totals of m positive terms, each side summed in its own order: 2 gamma_m apart, plus
    # 3 roundings of each merged value (mean, division, product) on top.
    tol = 2 * _gamma(m) + 3 * U64
    assert merged.area.sum() == pytest.approx(flat.area.sum(), rel=tol)
    for k in range(len(flat.shape_ids)):
        a, b = flat.shape == k, merged.shape == k
        assert merged.area[b].sum() == pytest.approx(flat.area[a].sum(), rel=tol)
        for name in ("reflectance", "emission"):
            x = (getattr(flat, name)[a] * flat.area[a][:, None]).sum(axis=0)
            y = (getattr(merged, name)[b] * merged.area[b][:, None]).sum(axis=0)
            np.testing.assert_allclose(y, x, rtol=tol, atol=0)
    # Each merged area is the sum of its triangles' areas (m terms at most): gamma_m.
    patch, _ = merged.members()
    sums = np.bincount(patch, merged.member_area(), merged.n)
    np.testing.assert_allclose(merged.area, sums, rtol=_gamma(m), atol=0)
    # Uniform values stay uniform up to the mean's rounding.
    k = merged.shape_ids.index("floor")
    rho = flat.reflectance[flat.shape == k]
    assert np.all(rho == rho[0])
    assert np.abs(merged.reflectance[merged.shape == k] / rho[0] - 1).max() <= _mean_tol(merged)


def test_clusters_are_connected_small_and_within_the_angle(pair):
    flat, merged = pair
    patch, tri = merged.members()
    counts = np.diff(merged.patch_start)
    front = merged.patch_side[patch] > 0
    p, t = patch[front], tri[front]
    # Connected: triangles of one patch sharing an edge (by vertex position), one component
    # per patch.
    _, weld = np.unique(np.round(merged.vertices, 9), axis=0, return_inverse=True)
    f = weld.reshape(-1)[merged.faces[t]]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(t)), 3)
    key = edges[:, 0] * (weld.max() + 1) + edges[:, 1]
    order = np.lexsort((owner, key))
    key, owner = key[order], owner[order]
    same = (key[1:] == key[:-1]) & (p[owner[1:]] == p[owner[:-1]])
    g = sp.coo_matrix((np.ones(same.sum()), (owner[:-1][same], owner[1:][same])),
                      shape=(len(t), len(t)))  # fmt: skip
    count, label = csgraph.connected_components(g, directed=False)
    assert count == len(np.unique(p))
    assert np.all(np.bincount(label, minlength=count) == np.bincount(p)[np.unique(p)])
    # Merged triangles were small, and a merged patch is at most the target area (a sum of
    # areas below it, in float64: gamma_m relative slack).
    many = counts > 1
    small = np.repeat(many, counts)
    assert np.all(merged.member_area()[small] < SMALL_FRACTION * merged.target_area)
    assert merged.area[many].max() <= merged.target_area * (1 + _gamma(flat.n))
    # Normals: any two triangles of a patch within MERGE_ANGLE (the cones' bound), so also
    # each within it of the patch's mean normal. Float64 arccos near 20 degrees: 1e-9 rad.
    corners = merged.vertices[merged.faces[tri]]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    n = cross / np.linalg.norm(cross, axis=1, keepdims=True) * merged.patch_side[patch][:, None]
    cos_mean = np.einsum("kd,kd->k", n, merged.normal[patch])
    assert np.arccos(np.clip(cos_mean, -1, 1)).max() <= MERGE_ANGLE + 1e-9
    for k in np.flatnonzero(many & (merged.patch_side > 0)):
        nk = n[merged.patch_start[k] : merged.patch_start[k + 1]]
        assert np.arccos(np.clip(nk @ nk.T, -1, 1)).max() <= MERGE_ANGLE + 1e-9
    # The sphere's clusters are cut by the angle, the flat floor's only by the area.
    sphere = merged.shape == 0
    assert merged.area[sphere & many].mean() < 0.5 * merged.target_area


def test_sample_points_are_uniform_over_a_merged_patch(pair):
    _, merged = pair
    counts = np.diff(merged.patch_start)
    k = int(np.argmax(counts))  # the patch of most triangles
    s = 1 << 16
    u = np.random.default_rng(1).random((s, 3))
    x = merged.sample_points(np.full(s, k), u)
    tris = merged.patch_tris[merged.patch_start[k] : merged.patch_start[k + 1]]
    corners = merged.vertices[merged.faces[tris]]  # (t, 3, 3)
    # Each point lies on one of the patch's triangles: barycentrics in [0, 1] on its plane.
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    nrm = np.cross(e1, e2)
    d = x[:, None, :] - corners[None, :, 0]  # (s, t, 3)
    area2 = np.einsum("td,td->t", nrm, nrm)
    b1 = np.einsum("std,td->st", d, np.cross(e2, nrm)) / area2
    b2 = np.einsum("std,td->st", d, np.cross(nrm, e1)) / area2
    plane = np.abs(np.einsum("std,td->st", d, nrm)) / np.sqrt(area2)
    eps = 1e-9
    on = (b1 >= -eps) & (b2 >= -eps) & (b1 + b2 <= 1 + eps) & (plane <= eps)
    assert on.any(axis=1).all()
    # Triangle frequencies follow areas: binomial counts, Z standard errors each.
    hit = np.bincount(np.argmax(on, axis=1), minlength=len(tris))
    share = np.sqrt(area2) / np.sqrt(area2).sum()
    se = np.sqrt(s * share * (1 - share))
    assert np.all(np.abs(hit - s * share) <= Z * se + 1)


def test_furnace_is_exact_with_merged_patches(tmp_path):
    # Closed box, uniform rho and E: B = E / (1 - rho) whatever F, if every row of F sums to
    # 1, so merged patches' rays must start on their own triangles and see the box around.
    rho = 0.7
    path = tmp_path / "box.xml"
    path.write_text(howell.box_xml(rho, emitting=tuple(howell.BOX_FACES), radiance=1.0))
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.2, budget=96)
    assert patches.merged and np.diff(patches.patch_start).min() > 1
    ff = diffrad.compute_form_factors(patches, rays=512, seed=0, show_progress=False)
    flat = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.2, budget="off")
    E, rho = flat.emission[0, 0], flat.reflectance[0, 0]  # uniform, exactly (test_solvers)
    c = E / (1 - rho)
    tol = _mean_tol(patches)  # merged means of equal values
    np.testing.assert_allclose(patches.emission, E, rtol=tol, atol=0)
    np.testing.assert_allclose(patches.reflectance, rho, rtol=tol, atol=0)
    # Rays lost to float32 cracks at triangle edges (test_solvers' bound: mu = 2 rays / min
    # A ulp (total edge length), Poisson, 5 sigma; min A over the triangles a ray can start
    # on, since a merged patch's rays are spread over its triangles by area).
    delta = 1.0 - ff.row_sums()
    assert delta.min() >= 0.0
    tri = patches.vertices[patches.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * ff.rays / patches.area.min() * ulp * edges
    assert delta.sum() * ff.rays <= mu + 5 * np.sqrt(mu)
    sol = diffrad.solve(patches, ff, method="bicgstab", tol=1e-10, precision="float64")
    B = sol.radiosity
    # |B - c| <= lost light, d_i <= rho c (delta_i + rho max(delta) / (1 - rho)), plus the
    # solve's error ||r|| / (1 - rho) (r its float64 residual, 1e-10 max E; 1e-12 c for the
    # residual's own float64 evaluation over n terms), plus the means' rounding of E and rho,
    # tol (E + rho c) = tol 2 c E-ish, carried through the system by 1 / (1 - rho).
    leak = rho * c * (delta + rho * delta.max() / (1 - rho))
    r = patches.emission + patches.reflectance * (ff.to_dense() @ B) - B
    bound = leak[:, None] + (np.abs(r).max() + 1e-12 * c + tol * (E + rho * c)) / (1 - rho)
    assert np.all(np.abs(B - c) <= bound)
    assert np.abs(B - c).max() <= 1e-6 * c  # and the bound is sharp enough to mean something


def test_parallel_plates_from_merged_patches_match_howell(tmp_path):
    a = b = c = 1.0
    path = tmp_path / "plates.xml"
    path.write_text(howell.scene_xml(howell.parallel_rectangles_xml(a, b, c)))
    scene = diffrad.load_scene(str(path))
    # Diagonal / 16: 512 equal triangles per plate, merged to about 16 patches in all.
    patches = diffrad.make_patches(scene, max_edge=1.0001 * math.hypot(a, b) / 16, budget=16)
    assert patches.merged and np.diff(patches.patch_start).min() > 1
    one, two = patches.shape_ids.index("1"), patches.shape_ids.index("2")
    rays = 1 << 15
    ff = diffrad.compute_form_factors(patches, rays=rays, seed=5, show_progress=False)
    estimate = ff.grouped(patches)[one, two]
    # As test_formfactors' C-11: per-patch estimates of stratified area-uniform points (the
    # triangle chosen by area) and cosine rays are independent, each of variance at most
    # p (1 - p) / rays, so F_12 has standard error <= sqrt(F (1 - F) / N), N = rays / max w.
    # Ray origins sit up to eps above the plate: the truth lies in [F(c), F(c - eps)].
    v = patches.vertices
    extent = np.float32(np.abs(v - 0.5 * (v.min(axis=0) + v.max(axis=0))).max())
    eps = float(OFFSET_ULPS * np.spacing(extent))
    f_lo, f_hi = howell.parallel_rectangles(a, b, c), howell.parallel_rectangles(a, b, c - eps)
    area = patches.area[patches.shape == one]
    n_eff = rays / (area.max() / area.sum())
    se = math.sqrt(f_hi * (1 - f_hi) / n_eff)  # F = 0.2 < 1/2: p (1 - p) grows with F
    assert f_lo - Z * se <= estimate <= f_hi + Z * se, (estimate, f_lo, se)


def test_auto_merges_only_above_the_budget(cornell_path, monkeypatch):
    scene = diffrad.load_scene(cornell_path)
    flat = diffrad.make_patches(scene, budget="off")
    auto = diffrad.make_patches(scene)  # the default: below PATCH_BUDGET, untouched
    assert not auto.merged and auto.target_area is None
    for name in ("faces", "patch_tri", "area", "normal", "reflectance", "emission"):
        np.testing.assert_array_equal(getattr(auto, name), getattr(flat, name))
    given = sum(len(s.faces) * (2 if s.twosided else 1) for s in scene.shapes)
    # A mesh made fine by --max-edge is the resolution asked for: not merged back, however
    # many patches, while the scene's own triangles are fewer than the budget.
    monkeypatch.setattr(_mesh, "PATCH_BUDGET", given + 1)
    fine = diffrad.make_patches(scene, max_edge=0.1)
    assert fine.n > 10 * (given + 1) and not fine.merged
    # A scene that comes with more triangles than the budget is merged toward it.
    budget = given - 1
    monkeypatch.setattr(_mesh, "PATCH_BUDGET", budget)
    fine = diffrad.make_patches(scene, max_edge=0.1)
    assert fine.merged and fine.target_area == pytest.approx(flat.area.sum() / budget)
    assert fine.n < 0.5 * flat.n


def test_patch_count_splits_large_triangles(cornell_path):
    # Without --max-edge, N alone sets both ways: the Cornell box's large triangles are split
    # to about the target area (between 1/2 and 2 of it, for its right triangles).
    scene = diffrad.load_scene(cornell_path)
    for n in (200, 2000):
        p = diffrad.make_patches(scene, budget=n)
        assert 0.5 * n <= p.n <= 2 * n
        assert p.area.max() <= 2 * p.target_area * (1 + 1e-6)


def test_bad_budget_and_closed_forms_refuse(pair):
    for bad in (0, -3, "many", 2.5, True):
        with pytest.raises(DiffradError, match="^patches"):  # the library names the parameter
            _mesh.check_budget(bad)
    _, merged = pair
    for method in ("analytic", "disk"):
        with pytest.raises(DiffradError, match="^patches: .*use patches 'off'"):
            diffrad.compute_form_factors(merged, method=method, show_progress=False)


def test_saved_solution_keeps_the_clusters(pair, tmp_path):
    _, merged = pair
    path = str(tmp_path / "solution.npz")
    B = np.ones((merged.n, 3))
    save_solution(path, merged, B, scene_path=_sphere_and_plate(tmp_path))
    back, _, _ = load_solution(path)
    for name in ("patch_tris", "patch_start", "patch_tri", "area", "tri_front", "tri_back"):
        np.testing.assert_array_equal(getattr(back, name), getattr(merged, name))
    assert back.target_area == merged.target_area


def test_cli_reports_the_budget(tmp_path, capsys, cornell_path):
    out = tmp_path / "run"
    argv = ["solve", cornell_path, "--out", str(out), "--max-edge", "0.1", "--patches", "800",
            "--rays", "64", "--spp", "1", "--final-gather", "0", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    merging = report["patch_merging"]
    assert merging["option"] == 800
    assert merging["merged_triangles"] > 0 and merging["merged_patches"] > 0
    assert report["patches"] < merging["patches_unmerged"]
    # diffrad render reproduces the solve's own image from the saved clusters.
    again = tmp_path / "again.exr"
    argv = ["render", str(out), "--out", str(again), "--spp", "1", "--final-gather", "0"]
    assert main([*argv, "--quiet"]) == 0
    # Same sensor, spp and seed; EXR is float32 and the film's threads may add splats in
    # another order: a few float32 ulps (as test_cli's re-render).
    np.testing.assert_allclose(
        read_exr(str(again)), read_exr(str(out / "radiosity.exr")), rtol=5e-7, atol=1e-6
    )
    capsys.readouterr()
    # Bad values: one line naming the option, exit code 2.
    for bad in ("0", "lots"):
        code = main(["solve", cornell_path, "--out", str(tmp_path / "x"), "--patches", bad])
        err = capsys.readouterr().err
        assert code == 2 and "--patches" in err and len(err.strip().splitlines()) == 1


def test_sky_light_on_merged_patches_over_several_chunks(tmp_path, monkeypatch):
    # An upward plate under a constant sky of radiance L: H = pi L on every patch. Shadow-ray
    # origins and their cosines come from each merged patch's own triangles; small chunks
    # make the patches span several kernels.
    from diffrad._formfactors import _direct

    L = 1.5
    path = tmp_path / "sky.xml"
    path.write_text(
        '<scene version="3.0.0"><shape type="rectangle"><bsdf type="diffuse"/></shape>'
        f'<emitter type="constant"><rgb name="radiance" value="{L}"/></emitter></scene>'
    )
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.1, budget=20)
    assert patches.merged
    samples = 256
    monkeypatch.setattr(_direct, "CHUNK_RAYS", 5 * samples)  # 5 patches per chunk
    H = _direct.direct_irradiance(patches, samples=samples, show_progress=False)
    # test_lights' bound: the sphere sampled uniformly, each sample 4 pi L cos on the upper
    # half (0 below): sd = 4 pi L sqrt(1/6 - 1/16) per sample; 5 standard errors.
    sigma = 4 * math.pi * L * math.sqrt(1 / 6 - 1 / 16) / math.sqrt(samples)
    np.testing.assert_allclose(H, math.pi * L, atol=5 * sigma)
