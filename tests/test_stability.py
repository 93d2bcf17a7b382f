"""Numerical stability at the extremes (issue 6): reflectance near 1, huge dynamic range of
emission and patch area, nearly touching surfaces, scenes far from the origin, precision."""

from __future__ import annotations

import math

import numpy as np
import pytest

import diffrad
from diffrad import DiffradError

EPS32 = float(np.finfo(np.float32).eps)


def _closed_box(rho: float, radiance: float, transform: str = "", sid: str = "box") -> str:
    """A cube with inward normals: every ray from inside hits a front face (row sums 1)."""
    return (
        f'<shape type="cube" id="{sid}"><boolean name="flip_normals" value="true"/>'
        f'<transform name="to_world">{transform}</transform>'
        f'<bsdf type="diffuse"><rgb name="reflectance" value="{rho}"/></bsdf>'
        f'<emitter type="area"><rgb name="radiance" value="{radiance}"/></emitter></shape>'
    )


def _load(tmp_path, body: str, max_edge: float, rays: int = 64):
    path = tmp_path / "scene.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=max_edge)
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    return patches, ff


@pytest.mark.parametrize("rho", [0.9, 0.99, 0.999])
def test_high_reflectance_converges_in_log_tol_over_log_rho(tmp_path, rho):
    patches, ff = _load(tmp_path, _closed_box(rho, 1.0), max_edge=1.0)
    assert np.all(ff.row_sums() == 1.0)  # closed: every one of the 64 rays per patch hits
    tol = 1e-6
    sol = diffrad.solve(patches, ff, method="jacobi", tol=tol, max_iter=50_000, precision="float64")
    assert sol.status == "converged"
    # Furnace: B_k = E (1 + rho + ... + rho^k), so the update max|B_k+1 - B_k| / E = rho^(k+1)
    # and Jacobi stops after exactly ceil(ln tol / ln rho) iterations, i.e. ~ ln(1/tol)/(1-rho).
    expected = math.ceil(math.log(tol) / math.log(rho))
    assert abs(sol.iterations - expected) <= 1  # +-1: rho^k == tol up to float64 rounding
    # E / (1 - rho) with E = pi L, L = 1, and rho as Mitsuba stores it (float32).
    exact = patches.emission / (1 - patches.reflectance)
    # The remaining error is the tail E rho^(k+1) / (1 - rho) <= tol * E / (1 - rho).
    np.testing.assert_allclose(sol.radiosity, exact, rtol=tol)


def test_reflectance_above_0999_warns(tmp_path):
    patches, ff = _load(tmp_path, _closed_box(0.9995, 1.0), max_edge=1.0)
    with pytest.warns(UserWarning, match="0.9995 > 0.999"):
        sol = diffrad.solve(patches, ff, method="jacobi", max_iter=10)
    assert sol.status == "max_iter"  # stops at the cap instead of hanging
    import warnings

    patches, ff = _load(tmp_path, _closed_box(0.99, 1.0), max_edge=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        diffrad.solve(patches, ff)


def test_reflectance_above_one_is_refused(tmp_path):
    # Reflectance 1 is accepted on loading (whether the system has a solution is decided on
    # F: _solvers/_convergence.py); above 1 is not physical (Mitsuba refuses an RGB one).
    with pytest.raises(DiffradError, match=r"scene.xml: .*reflectance .*\[0, 1\]"):
        _load(tmp_path, _closed_box(1.01, 1.0), max_edge=1.0)


def test_no_emission_gives_zeros(tmp_path):
    body = _closed_box(0.5, 1.0).replace(
        '<emitter type="area"><rgb name="radiance" value="1.0"/></emitter>', ""
    )
    patches, ff = _load(tmp_path, body, max_edge=1.0)
    sol = diffrad.solve(patches, ff)
    assert sol.status == "no_emission" and np.all(sol.radiosity == 0)


def test_emission_dynamic_range_1e6_to_1e3(tmp_path):
    # Two closed boxes far apart: each is a furnace of its own, B = E / (1 - rho).
    rho = 0.5
    body = _closed_box(rho, 1e6 / math.pi, sid="bright") + _closed_box(
        rho, 1e-3 / math.pi, '<translate x="10"/>', sid="dim"
    )
    patches, ff = _load(tmp_path, body, max_edge=1.0)
    sol = diffrad.solve(patches, ff, method="jacobi", tol=1e-6)
    bright = patches.shape == 0
    # Both rooms converge like rho^k, so the stopping rule (relative to max E = 1e6) leaves
    # each with relative error <= tol / (1 - rho); float32 adds ~ iterations * eps32.
    bound = 1e-6 / (1 - rho) + sol.iterations * EPS32
    exact = patches.emission / (1 - patches.reflectance)  # rho as stored: float32
    np.testing.assert_allclose(sol.radiosity[bright], exact[bright], rtol=bound)
    np.testing.assert_allclose(sol.radiosity[~bright], exact[~bright], rtol=bound)


def test_patch_areas_from_1e8_to_1e4_in_one_scene(tmp_path):
    # A closed box whose faces are two triangles of 1e4 each, holding a cube whose faces are
    # two triangles of 1e-8 each, both emitting and reflecting alike: still a furnace, so
    # B = E / (1 - rho) everywhere, and every ray must hit a front face: a leak through or
    # past the tiny cube shows as a row sum < 1.
    rho = 0.6
    big = _closed_box(rho, 1.0, '<scale value="70.7107"/>', sid="room")
    tiny = (
        '<shape type="cube" id="speck"><transform name="to_world"><scale value="7.07107e-5"/>'
        f'<translate x="10" y="-20" z="7"/></transform><bsdf type="diffuse"><rgb '
        f'name="reflectance" value="{rho}"/></bsdf><emitter type="area"><rgb name="radiance" '
        'value="1.0"/></emitter></shape>'
    )
    patches, ff = _load(tmp_path, big + tiny, max_edge=1000.0, rays=4096)
    # float32 vertices near y=-20 (ulp 1.9e-6) on edges of 1.4e-4: up to ~1.3% per edge.
    assert patches.area.min() == pytest.approx(1e-8, rel=0.03)
    assert patches.area.max() == pytest.approx(1e4, rel=1e-3)
    rows = ff.row_sums()
    speck = patches.shape == 1
    # No ray from the speck may leak: its rays start 32 ulps off faces 1.4e-4 wide.
    assert np.all(rows[speck] == 1.0), rows[speck].min()
    # The room's rays may only get lost through Embree's ulp-wide cracks at shared edges
    # (Mitsuba builds a non-watertight Embree scene): expected count <= 2 * ray-end density
    # (rays / min room patch area) * ulp * edge length, Poisson; see test_formfactors.
    room = ~speck
    tri = patches.vertices[patches.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * 4096 / patches.area[room].min() * ulp * edges
    lost = room.sum() * 4096 - rows[room].sum() * 4096
    assert lost <= mu + 5 * math.sqrt(mu), (lost, mu)
    sol = diffrad.solve(patches, ff, method="jacobi", precision="float64")
    # Jacobi's tail after stopping at tol 1e-6 is <= 1e-6 * B (see the test above).
    exact = patches.emission / (1 - patches.reflectance)
    np.testing.assert_allclose(sol.radiosity, exact, rtol=1e-6)


@pytest.mark.parametrize("gap", [1e-3, 1e-5])
def test_parallel_plates_nearly_touching_do_not_leak(tmp_path, gap):
    # Plate 1 faces plate 2 at distance gap; plate 3 hides behind plate 2. A ray that starts
    # past plate 2 (an origin offset larger than the gap) would reach plate 3.
    def plate(sid, z):
        return (
            f'<shape type="rectangle" id="{sid}"><bsdf type="diffuse"/><transform '
            f'name="to_world"><rotate x="1" angle="180"/><translate z="{z}"/></transform></shape>'
        )

    body = '<shape type="rectangle" id="1"><bsdf type="diffuse"/></shape>'
    patches, ff = _load(tmp_path, body + plate("2", gap) + plate("3", 2 * gap), 0.5, rays=256)
    F = ff.grouped(patches)
    assert F[0, 2] == 0.0  # hidden: any ray reaching it leaked through plate 2
    # Howell C-11 for 2 x 2 plates at distance gap; binomial std over 8 x 256 rays.
    from howell import parallel_rectangles

    exact = parallel_rectangles(2, 2, gap)
    assert F[0, 1] == pytest.approx(exact, abs=5 * math.sqrt(exact * (1 - exact) / 2048) + 1e-12)


def test_far_from_origin_gives_the_same_answer(tmp_path, cornell_path):
    import dataclasses
    import re

    text = open(cornell_path).read()
    # Move every shape (not the camera) by 1e5 along x.
    moved = re.sub(
        r"(<shape[^>]*>\s*<transform name=\"to_world\">)(.*?)(</transform>)",
        lambda m: m.group(1) + m.group(2) + '<translate x="100000"/>' + m.group(3),
        text,
        flags=re.S,
    )
    assert moved.count('translate x="100000"') == 8
    path = tmp_path / "far.xml"
    path.write_text(moved)
    far = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.5)
    # Mitsuba stores the moved vertices in float32 (ulp 2^-7 at 1e5), so the far scene is the
    # Cornell box up to that rounding. The same rounded geometry shifted back (exactly, in
    # float64) must give bit-identical form factors: the tracer works in a frame centred on
    # the scene. Tracing float32 coordinates at 1e5 directly would not.
    here = dataclasses.replace(far, vertices=far.vertices - [1e5, 0.0, 0.0])
    original = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=0.5)
    np.testing.assert_allclose(here.vertices, original.vertices, atol=2.0**-7)
    f_far = diffrad.compute_form_factors(far, rays=256, show_progress=False)
    f_here = diffrad.compute_form_factors(here, rays=256, show_progress=False)
    np.testing.assert_array_equal(f_far.indptr, f_here.indptr)
    np.testing.assert_array_equal(f_far.indices, f_here.indices)
    np.testing.assert_array_equal(f_far.values, f_here.values)
    b_far = diffrad.solve(far, f_far, method="jacobi").radiosity
    b_here = diffrad.solve(here, f_here, method="jacobi").radiosity
    # The solve adds each row with atomic scatter-adds on two threads, in varying order:
    # each row sum may round differently, by at most (row length) * eps32 relative, and the
    # differences propagate through the iteration with gain <= 1 / (1 - rho_max).
    m = np.diff(f_far.indptr).max()
    bound = m * float(np.finfo(np.float32).eps) / (1 - far.reflectance.max())
    np.testing.assert_allclose(b_far, b_here, rtol=bound, atol=bound * b_here.max())


def test_float32_and_float64_solutions_agree(cornell_path):
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=256, show_progress=False)
    b32 = diffrad.solve(patches, ff, method="jacobi", precision="float32", tol=1e-7)
    b64 = diffrad.solve(patches, ff, method="jacobi", precision="float64", tol=1e-7)
    # Each Jacobi sweep rounds once per term in float32; errors contract by rho_max per
    # sweep, so the steady-state difference is about eps32 * max|B| / (1 - rho_max) (x4 for
    # the row sums' accumulation), plus both solvers' tol-level truncation.
    rho = patches.reflectance.max()
    scale = np.abs(b64.radiosity).max()
    bound = 4 * EPS32 * scale / (1 - rho) + 2e-7 * patches.emission.max() / (1 - rho)
    assert np.abs(b32.radiosity - b64.radiosity).max() <= bound
