"""The error estimate (``_render._error``, issue 27): each noise term against the spread of
independent runs, no error where there is none (the furnace), and the CLI's outputs."""

from __future__ import annotations

import json

import howell
import numpy as np
import pytest

import diffrad
from diffrad._cli import main
from diffrad._core._imageio import read_exr
from diffrad._render._error import (
    SolutionTerms,
    _estimate,
    against_gather,
    for_image,
    image_error,
    shape_sigma,
    solution_terms,
)

SENSOR = (
    '<sensor type="perspective"><float name="fov" value="70"/><transform name="to_world">'
    '<lookat origin="0, -0.9, 0.2" target="0, 1, -0.3" up="0, 0, 1"/></transform>'
    '<sampler type="independent"><integer name="sample_count" value="8"/></sampler>'
    '<film type="hdrfilm"><integer name="width" value="96"/><integer name="height" value="96"/>'
    '<rfilter type="gaussian"/></film></sensor>'
)


def _scene(tmp_path, reflectance, emitting, name="box.xml") -> str:
    xml = howell.box_xml(reflectance, emitting, 1.0).replace("</scene>", SENSOR + "</scene>")
    path = tmp_path / name
    path.write_text(xml)
    return str(path)


@pytest.fixture(scope="module")
def lit_box(tmp_path_factory):
    """A closed box lit by its ceiling, walls of different reflectance: indirect light
    everywhere, so every stage's noise shows."""
    rho = {"bottom": 0.7, "top": 0.5, "left": 0.8, "right": 0.3, "front": 0.6, "back": 0.75}
    path = _scene(tmp_path_factory.mktemp("lit"), rho, ("top",))
    scene = diffrad.load_scene(path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    return scene, patches


def _block_mean_se(values: np.ndarray, block: int = 8) -> tuple[float, float]:
    """Mean of a per-pixel map and its standard error from block means: pixels share samples
    through the reconstruction filter, blocks of ``block`` pixels hardly do."""
    h, w = (s - s % block for s in values.shape[:2])
    blocks = values[:h, :w].reshape(h // block, block, w // block, block, -1).mean(axis=(1, 3, 4))
    return float(values.mean()), float(blocks.std(ddof=1) / np.sqrt(blocks.size))


def test_the_eye_term_is_the_spread_of_independent_renders(lit_box):
    scene, patches = lit_box
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    b = diffrad.solve(patches, ff, show_progress=False).radiosity
    spp, view = 32, {"final_gather": 4}
    renders = np.array([diffrad.render(patches, b, scene.mi_scene, spp=spp, seed=k, **view,
                                       show_progress=False)
                        for k in range(8)], np.float64)  # fmt: skip
    image = renders.mean(axis=0)
    weight = 1.0 / (image**2 + 1e-2)
    measured, se_m = _block_mean_se(renders.var(axis=0, ddof=1) * weight)
    none = SolutionTerms()  # the eye term alone
    eye = []  # the estimate from several seeds of its own renders: its mean and spread
    for seed in range(4):
        est = image_error(patches, b, none, scene.mi_scene, view=view, spp=spp, image=image,
                          seed=100 * seed)  # fmt: skip
        eye.append(est.terms["eye"])
    # The estimate's renders take spp / 32 = 1 sample: the variance of one render at 32 spp is
    # theirs / 32 for independent samples. Both sides are means of noisy per-pixel values: 5
    # standard errors of their difference (block means for the measured side, the spread of
    # the four estimates for the other).
    se_e = np.std(eye, ddof=1) / np.sqrt(len(eye))
    assert abs(np.mean(eye) - measured) <= 5 * np.hypot(se_m, se_e), (eye, measured)
    assert measured > 0


def test_the_noise_draw_has_the_variance_of_independent_solves(lit_box):
    scene, patches = lit_box
    solutions = []
    for seed in range(6):
        ff = diffrad.compute_form_factors(patches, rays=64, seed=seed, show_progress=False)
        solutions.append(diffrad.solve(patches, ff, show_progress=False).radiosity)
    solutions = np.array(solutions)
    spread = solutions.var(axis=0, ddof=1)  # per patch and channel, 5 degrees of freedom
    draws = []
    for seed in range(6):  # the draw of each run: (B - b) / sqrt(2), b another seed's replica
        ff = diffrad.compute_form_factors(patches, rays=64, seed=seed, show_progress=False)
        terms = solution_terms(scene, patches, ff, solutions[seed], max_edge=0.5, budget="off",
                               light_samples=None, seed=seed, solve_options={})  # fmt: skip
        draws.append(terms.noise**2)
    draws = np.array(draws)  # 6 draws of 1 degree of freedom each
    w = patches.area[:, None]
    measured = float((spread * w).sum())
    per_draw = (draws * w).sum(axis=(1, 2))  # independent across draws (seeds k, k + offset)
    estimated = float(per_draw.mean())
    # Standard errors that carry the patches' correlations (through the solve, across the
    # channels of one ray): the draws' spread, and the jackknife over seeds of the measured
    # variance. 5 standard errors of the difference.
    se_est = per_draw.std(ddof=1) / np.sqrt(len(per_draw))
    k = len(solutions)
    loo = [float((np.delete(solutions, i, axis=0).var(axis=0, ddof=1) * w).sum()) for i in range(k)]
    se_meas = np.sqrt((k - 1) / k * np.sum((np.array(loo) - np.mean(loo)) ** 2))
    assert abs(estimated - measured) <= 5 * np.hypot(se_est, se_meas), (estimated, measured)


def test_fewer_coarse_rays_leave_the_discretisation_product_unbiased(lit_box, monkeypatch):
    """Given B, (B - C)(B - C') has the expectation (B - E C)^2 whatever C's and C''s own
    noise, as long as the two are independent: the coarse solves at half the rays give the
    product at full rays, in the mean over seeds (a shared draw, C' = C, would add C's
    variance: 0.38 against 0.23 here at half the rays, some 20 standard errors)."""
    from diffrad._render import _error

    scene, patches = lit_box
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    b = diffrad.solve(patches, ff, show_progress=False).radiosity
    w = patches.area[:, None]
    means, rays_seen = {}, {}
    for fraction in (1, 2):
        monkeypatch.setattr(_error, "COARSE_FRACTION", fraction)
        products, seen = [], []
        for s in range(12):

            def traced(p, method, options, s=s, seen=seen):
                seen.append((p.n, options["rays"]))  # each run's own seeds: 7919 s apart
                options = {**options, "seed": options["seed"] + 7919 * s}
                return diffrad.compute_form_factors(p, method=method, show_progress=False,
                                                    **options)  # fmt: skip

            t = solution_terms(scene, patches, ff, b, max_edge=0.5, budget="off",
                               light_samples=None, seed=s, solve_options={},
                               form_factors=traced)  # fmt: skip
            products.append(float(((b - t.coarse) * (b - t.coarse2) * w).sum()))
        products = np.array(products)
        means[fraction] = (products.mean(), products.std(ddof=1) / np.sqrt(len(products)))
        rays_seen[fraction] = {r for n, r in seen if n < patches.n}  # the coarse solves'
    assert rays_seen == {1: {64}, 2: {32}}, rays_seen
    (m1, se1), (m2, se2) = means[1], means[2]
    # 12 independent seeds per side: 5 standard errors of the difference.
    assert abs(m2 - m1) <= 5 * np.hypot(se1, se2), means


def test_the_plain_views_bias_against_a_gather_is_unbiased():
    """``against_gather`` on synthetic images of known bias b: a plain view T + b + s_I + n_I,
    a gather T + s_G + n_G (solution noises s correlated, as one B seen two ways; eye noises n
    of known variance), with unbiased per-pixel eye variances and solution draws as
    ``image_error`` makes them: its term's mean is the weighted mean of b^2."""
    rng = np.random.default_rng(20261225)
    shape = (128, 128, 3)
    truth = rng.uniform(0.2, 1.0, shape)
    y, x = np.mgrid[0:128, 0:128] / 128.0
    bias = (0.04 * np.sin(6 * x) * np.cos(4 * y))[..., None] * np.ones(3)
    s_i = rng.normal(0.0, 0.02, shape)
    s_g = 0.5 * s_i + rng.normal(0.0, 0.01, shape)
    eye_i, eye_g = 0.01, 0.05  # the gather's eye noise swamps the bias, as it does on pane_wall

    def spread(sigma):  # an unbiased one-degree-of-freedom estimate of sigma^2 per pixel
        return 0.5 * (rng.normal(0, sigma, shape) - rng.normal(0, sigma, shape)) ** 2

    def draws(s):  # the two seeds' images of the noise draw: s and their own render noise
        return (s + rng.normal(0, 0.01, shape), s + rng.normal(0, 0.01, shape))

    plain = truth + bias + s_i + rng.normal(0, eye_i, shape)
    gather = truth + s_g + rng.normal(0, eye_g, shape)
    weight = 1.0 / (plain**2 + 1e-2)

    def estimate(image, eye, s):
        d = draws(s)
        terms = {"eye": spread(eye), "solution": d[0] * d[1], "discretisation": 0 * image}
        pixels = {"image": image, "weight": weight, "terms": terms, "draws": d}
        return _estimate(pixels, {}, ())

    got = against_gather(estimate(plain, eye_i, s_i), estimate(gather, eye_g, s_g))
    assert set(got.terms) == {"eye", "solution", "discretisation_by_gather"}
    term = got.pixels["terms"]["discretisation_by_gather"] * weight
    expected = float(np.mean(bias**2 * weight))
    # Pixels are independent here: 5 standard errors of the per-pixel mean.
    se = term.std(ddof=1) / np.sqrt(term.size)
    assert abs(term.mean() - expected) <= 5 * se, (term.mean(), expected, se)
    assert se < 0.2 * expected  # the test can tell the bias from zero


def test_an_estimate_reweighted_for_its_image_is_the_estimate_made_with_it(lit_box):
    """``for_image``: an estimate whose weights came from another image (a candidate view not
    rendered yet), given its own image, equals the estimate made with that image (the draws
    are the same seeds' renders)."""
    scene, patches = lit_box
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    b = diffrad.solve(patches, ff, show_progress=False).radiosity
    terms = solution_terms(scene, patches, ff, b, max_edge=0.5, budget="off",
                           light_samples=None, seed=0, solve_options={})  # fmt: skip
    view = {"final_gather": 0}
    image = diffrad.render(patches, b, scene.mi_scene, spp=64, show_progress=False)
    other = 0.5 * image + 0.1  # another image of the scene, as weights only
    direct = image_error(patches, b, terms, scene.mi_scene, view=view, spp=64, image=image)
    guessed = image_error(patches, b, terms, scene.mi_scene, view=view, spp=64, image=other)
    assert guessed.image_rel_mse != pytest.approx(direct.image_rel_mse, rel=1e-3)
    again = for_image(guessed, image)
    # The two calls render the same samples, but the film adds them with float32 atomics in
    # the threads' order: pixels agree to float32 rounding of a few hundred additions, the
    # terms (differences of nearby renders) to about 1e-5 relative.
    assert again.image_rel_mse == pytest.approx(direct.image_rel_mse, rel=1e-5)
    assert again.terms == pytest.approx(direct.terms, rel=1e-4)


def test_the_views_compared_are_independent_images(tmp_path, lit_box, monkeypatch):
    """The gather and the plain view, at equal spp with one seed, would share their pixel
    samples and so their eye noise, which ``against_gather`` takes as independent: the plain
    view is rendered for the comparison with other seeds, and again with the view's seed
    where it wins (so that ``diffrad render`` of the solution gives the same image)."""
    from diffrad._pipeline._settings import Settings
    from diffrad._render._view import SolutionView

    rendered = []  # (final gather, seed, spp) of each full render (not the estimate's draws)
    full = SolutionView.render

    def spy(self, sensor, *, spp=None, seed=0, show_progress=True, drawn=None, desc="render",
            **more):  # fmt: skip
        if drawn is None:  # the estimate's draws pass the image's drawn lights
            rendered.append((self.final_gather, seed, spp))
        return full(self, sensor, spp=spp, seed=seed, show_progress=show_progress, drawn=drawn,
                    desc=desc, **more)  # fmt: skip

    monkeypatch.setattr(SolutionView, "render", spy)
    path = _scene(tmp_path, 0.6, ("top",), "seeds.xml")
    settings = Settings(max_edge=0.5, rays=64, spp=4, seed=3)  # the gather's spp = the plain's
    run = diffrad.solve_scene(path, settings, cache=False, show_progress=False)
    assert set(run.view_estimates) == {"final_gather", "plain"}
    (gather, g_seed, g_spp), (plain, p_seed, p_spp) = rendered[:2]
    assert gather > 0 and plain == 0 and g_spp == p_spp == 4
    assert g_seed == 3 and p_seed != 3
    if run.view["final_gather"] == 0:
        assert rendered[2:] == [(0, 3, 4)]
        assert set(run.error.terms) == {"eye", "solution", "discretisation_by_gather"}
    else:
        assert rendered[2:] == []


def test_the_furnace_has_no_estimated_error(tmp_path):
    """Closed box, uniform rho and E: B = E / (1 - rho) on every patch whatever the mesh and
    the rays (every row of F sums to 1), and the patch view is flat: every term is zero. (A
    final gather would not be: its light samples and gather rays vary even here.)"""
    path = _scene(tmp_path, 0.5, tuple(howell.BOX_FACES))
    scene = diffrad.load_scene(path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=64, seed=0, show_progress=False)
    b = diffrad.solve(patches, ff, show_progress=False).radiosity
    terms = solution_terms(scene, patches, ff, b, max_edge=0.5, budget="off",
                           light_samples=None, seed=0, solve_options={})  # fmt: skip
    view = {"final_gather": 0}
    image = diffrad.render(patches, b, scene.mi_scene, spp=8, **view, show_progress=False)
    est = image_error(patches, b, terms, scene.mi_scene, view=view, spp=8, image=image)
    # B = 2E (E = pi): float32 solves and renders of exact values, relative 1e-6 per pixel;
    # squared, 1e-12.
    assert est.image_rel_mse <= 1e-10, est.terms
    sigma = shape_sigma(patches, terms.noise)
    assert max(max(s) for s in sigma.values()) <= 1e-5 * 2 * np.pi


def test_solve_and_render_write_their_estimates(tmp_path, lit_box, capsys):
    scene, _ = lit_box
    out = tmp_path / "run"
    path = _scene(tmp_path, 0.6, ("top",), "cli.xml")
    args = ["solve", path, "--out", str(out), "--max-edge", "0.5", "--rays", "64", "--spp", "4",
            "--quiet", "--no-cache"]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    est = report["estimated_error"]
    # The plain patch view, where chosen over the gather, has its discretisation measured
    # against the gather (``against_gather``); the gather has the coarse meshes' term.
    plain = report["render"]["final_gather"] == 0
    disc = "discretisation_by_gather" if plain else "discretisation"
    assert set(est["terms"]) == {"eye", "solution", disc}
    assert est["image_rel_mse"] == pytest.approx(sum(est["terms"].values()), rel=1e-12)
    assert set(est["per_shape"]) == set(report["groups"])
    assert all(len(s) == 3 and min(s) >= 0 for s in est["per_shape"].values())
    assert (out / "error_estimate.png").is_file() and (out / "error_estimate.exr").is_file()
    # The preset's gather and the plain patch view, each estimated: the image is the lower.
    by_view = report["render"]["estimated_by_view"]
    best = min(by_view, key=by_view.get)
    assert (report["render"]["final_gather"] == 0) == (best == "plain")
    if best == "final_gather":  # the image compared is the image kept
        assert est["image_rel_mse"] == by_view[best]
    # (A plain view that wins is rendered again with the run's seed, and its estimate takes
    # that image's pixels as weights: the same draws, other weights.)
    error = read_exr(str(out / "error_estimate.exr"))[..., 0]
    # The map's mean is the estimate, less the negative per-pixel values clipped to zero.
    assert error.mean() >= est["image_rel_mse"] - 1e-9
    view = tmp_path / "view.exr"
    assert main(["render", str(out), "--out", str(view), "--quiet"]) == 0
    assert "estimated relative MSE" in capsys.readouterr().out
    assert (tmp_path / "view.error.png").is_file()
    # Without the estimate: nothing of it is written.
    plain = tmp_path / "plain"
    assert main([*args[:3], str(plain), *args[4:], "--no-error-estimate"]) == 0
    report = json.loads((plain / "report.json").read_text())
    assert "estimated_error" not in report and not (plain / "error_estimate.png").exists()


def test_the_eye_term_takes_each_pixels_own_samples(lit_box):
    """An adaptive image's samples differ per pixel: the eye variance of a pixel falls as its
    own count (the estimate's renders stay uniform, so the same draws serve any map)."""
    scene, patches = lit_box
    ff = diffrad.compute_form_factors(patches, rays=32, seed=0, show_progress=False)
    b = diffrad.solve(patches, ff, show_progress=False).radiosity
    view, spp = {"final_gather": 2}, 64
    uniform = image_error(patches, b, SolutionTerms(), scene.mi_scene, view=view, spp=spp)
    h, w = uniform.error_image.shape
    counts = np.full((h, w), spp)
    counts[:, : w // 2] = 4 * spp  # the left half at four times the samples
    mapped = image_error(patches, b, SolutionTerms(), scene.mi_scene, view=view, spp=spp,
                         samples=counts)  # fmt: skip
    # The same draws (same seeds): the right half as it was, the left's / 4. The draws are
    # float32 films whose splats add in any order (a few ulps of each pixel, which the
    # squared difference of two close draws magnifies per pixel): compared as half means.
    right, left = slice(w // 2, None), slice(None, w // 2)
    r_u, l_u = (float(uniform.error_image[:, h_].mean()) for h_ in (right, left))
    r_m, l_m = (float(mapped.error_image[:, h_].mean()) for h_ in (right, left))
    assert r_m == pytest.approx(r_u, rel=1e-4)
    assert l_m == pytest.approx(l_u / 4, rel=1e-4)
