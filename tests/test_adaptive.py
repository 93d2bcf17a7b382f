"""Adaptive sampling of the eye pass (``_render/_adaptive``): the budget, the floor, the seed,
the allocation's optimum, and the image's mean against a uniform high-spp render."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._render._adaptive import (
    MIN_ADAPTIVE_SPP,
    allocate,
    floor_spp,
    pilot_spp,
    render_adaptive,
    render_counts,
)
from diffrad._render._passes import PASS_SPP, render_passes
from diffrad._render._view import SolutionView

SIZE = 40  # film side, pixels: small films keep each render well under a second


def _camera(rfilter: str, spp: int = 64):
    """The Cornell box's own view on a small film with ``rfilter``."""
    return mi.load_dict({
        "type": "perspective", "fov": 39.3077, "fov_axis": "smaller",
        "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3.9], target=[0, 0, 0],
                                                   up=[0, 1, 0]),
        "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE, "rfilter": {"type": rfilter}},
        "sampler": {"type": "independent", "sample_count": spp},
    })  # fmt: skip


@pytest.fixture(scope="module")
def solved(cornell_path):
    scene = diffrad.load_scene(cornell_path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    return patches, diffrad.solve(patches, ff, show_progress=False).radiosity


@pytest.fixture(scope="module")
def plain(solved):
    """A coarse Cornell box solution's patch view (noise where pixels cover edges):
    (view, its integrator)."""
    view = SolutionView(*solved, _camera("box"))
    return view, view.integrator(())


@pytest.fixture(scope="module")
def gathered(solved):
    """The same seen through a 1-ray final gather (noise in every pixel, most where the
    gather sees the light)."""
    view = SolutionView(*solved, _camera("box"), final_gather=1)
    return view, view.integrator(())


def test_allocate_uniform_score_gives_uniform_counts():
    counts = allocate(np.full(100, 3.7), 100 * 37, 4)
    assert np.all(counts == 37)
    # A budget that does not divide: counts one apart, the total exact.
    counts = allocate(np.full(100, 3.7), 100 * 37 + 13, 4)
    assert counts.sum() == 100 * 37 + 13 and counts.max() - counts.min() == 1
    assert np.all(allocate(np.zeros(50), 50 * 8, 2) == 8)  # no variance seen: uniform


def test_allocate_is_the_constrained_optimum():
    # n_i ~ sqrt(score_i) above the floor: scores 1 and 16 take counts 1 : 4.
    score = np.array([1.0] * 50 + [16.0] * 50)
    counts = allocate(score, 50 * 10 + 50 * 40, 1)
    assert np.all(counts[:50] == 10) and np.all(counts[50:] == 40)
    # Pixels whose share falls under the floor hold it; the others split the rest in sqrt.
    score = np.array([0.0] * 10 + [1.0] * 10 + [4.0] * 10)
    counts = allocate(score, 600, 5)
    assert np.all(counts[:10] == 5)
    assert counts.sum() == 600
    assert counts[20:].sum() == pytest.approx(2 * counts[10:20].sum(), abs=10)
    with pytest.raises(diffrad.DiffradError):
        allocate(score, 100, 5)  # 30 pixels x 5 > 100


def test_uniform_counts_are_mitsubas_render(plain):
    """Equal counts through diffrad's wavefront are Mitsuba's own render sample for sample
    (same sampler stream, rays, filter and splat), up to float32 summation order. (At 128
    spp the two passes hold the same samples as Mitsuba's, but Mitsuba develops each pass
    by its own weights: another mean where a sample splats into its neighbour.)"""
    view, integrator = plain
    for rfilter, spp in (("box", 16), ("gaussian", 16)):
        cam = _camera(rfilter, spp=spp)
        ours, passes = render_counts(view.scene, integrator, cam, np.full(SIZE * SIZE, spp),
                                     seed=5)  # fmt: skip
        assert passes == -(-spp // PASS_SPP)
        theirs = render_passes(view.scene, integrator, cam, spp, seed=5, desc="",
                               show_progress=False)  # fmt: skip
        np.testing.assert_allclose(ours[..., :3], theirs, rtol=1e-5, atol=1e-5 * theirs.max())


def test_budget_floor_and_seed(plain):
    view, integrator = plain
    cam = _camera("gaussian")
    spp, pixels = 64, SIZE * SIZE
    a = render_adaptive(view.scene, integrator, cam, spp, seed=3, show_progress=False)
    assert a.pilot_spp == pilot_spp(spp)
    assert a.pilot_spp * pixels + a.samples.sum() == spp * pixels  # the budget, exactly
    assert a.samples.min() >= floor_spp(spp)
    assert a.samples.max() > 2 * np.median(a.samples)  # the counts did adapt
    b = render_adaptive(view.scene, integrator, cam, spp, seed=3, show_progress=False)
    np.testing.assert_array_equal(a.samples, b.samples)
    # The film adds samples in thread order, in float32: a pixel of n samples in one pass
    # rounds by up to n ulps (n: hundreds here), as Mitsuba's own film does.
    np.testing.assert_allclose(a.image, b.image, rtol=1e-4, atol=1e-6)
    c = render_adaptive(view.scene, integrator, cam, spp, seed=4, show_progress=False)
    assert not np.array_equal(a.image, c.image)


def test_below_the_minimum_is_uniform(plain):
    view, integrator = plain
    spp = MIN_ADAPTIVE_SPP - 1
    a = render_adaptive(view.scene, integrator, _camera("box"), spp, seed=0,
                        show_progress=False)  # fmt: skip
    assert a.pilot_spp == 0 and np.all(a.samples == spp)


@pytest.mark.parametrize(
    ("fixture", "rfilter"), [("gathered", "box"), ("plain", "box"), ("plain", "gaussian")]
)
def test_adaptive_mean_is_the_uniform_mean(request, fixture, rfilter):
    """The adaptive image at 256 spp against the same solution at 2048 spp uniform: the mean
    over pixels of their difference is within 4 standard errors of zero, with each pixel's
    variance v_i / n_i + v_i / 2048 (v_i, the per-sample variance, from a 256-spp moments
    render). With the box filter n_i is the pixel's own count; with the Gaussian a pixel
    averages its neighbours' samples too, so v_i / n_i overstates its variance (a looser
    bound). A pilot's samples kept in the image (which weights a pilot that drew high values
    less) or counts whose density the filter did not undo would shift this mean. (Per pixel,
    z-scores are no test: where the gather rarely meets the light, the moments render's v_i
    is often far too small.)"""
    view, integrator = request.getfixturevalue(fixture)
    cam = _camera(rfilter)
    a = render_adaptive(view.scene, integrator, cam, 256, seed=11, show_progress=False)
    ref = render_passes(view.scene, integrator, cam, 2048, seed=12, desc="", show_progress=False)
    moments, _ = render_counts(view.scene, integrator, cam, np.full(SIZE * SIZE, 256), seed=13)
    v = np.clip(moments[..., 3:6] - moments[..., :3] ** 2, 0.0, None) * 256 / 255
    variance = v / a.samples[..., None] + v / 2048
    diff = a.image.astype(np.float64) - ref
    sigma = np.sqrt(variance.sum()) / diff.size
    assert abs(diff.mean()) < 4 * sigma, (diff.mean(), sigma)
    # The bound is not vacuous: a 2% brighter image falls outside it.
    assert abs((1.02 * a.image - ref).mean()) > 4 * sigma


def test_view_returns_the_sample_map(plain):
    view, _ = plain
    cam = _camera("box", spp=32)
    image, samples = view.render(cam, show_progress=False, adaptive=True, return_samples=True)
    assert image.shape == (SIZE, SIZE, 3) and samples.shape == (SIZE, SIZE)
    assert samples.sum() == (32 - pilot_spp(32)) * SIZE * SIZE
    assert view.last_samples is samples
    uniform = view.render(cam, show_progress=False)
    assert np.all(view.last_samples == 32) and uniform.shape == image.shape


def test_cli_render_adaptive(tmp_path, capsys, cornell_path):
    from diffrad._cli import main

    sol = tmp_path / "sol"
    fast = ["--max-edge", "0.5", "--rays", "64", "--final-gather", "0", "--quiet"]
    assert main(["solve", cornell_path, "--out", str(sol), *fast, "--no-render"]) == 0
    capsys.readouterr()
    out = tmp_path / "a.exr"
    argv = ["render", str(sol), "--out", str(out), "--adaptive", "--no-error-estimate"]
    assert main([*argv, "--spp", "32", "--quiet"]) == 0
    assert "adaptive: 4-" in capsys.readouterr().out and out.is_file()  # floor_spp(32) = 4
    assert main([*argv, "--spp", "8", "--quiet", "--overwrite"]) == 0
    assert "uniform (adaptive from 16 spp)" in capsys.readouterr().out
