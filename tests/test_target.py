"""Settings for an error target (``_render._target``, ``diffrad solve --target-error``)."""

from __future__ import annotations

import json

import howell
import numpy as np
import pytest
from test_error_estimate import SENSOR

from diffrad._cli import main
from diffrad._core._errors import DiffradError
from diffrad._render._error import at_spp, for_image
from diffrad._render._target import RAY_EXPONENT, plan_for_target

PILOT = {"spp": 4, "rays": 256, "max_edge": 0.4}
TIMES = {"render": 1.0, "trace": 1.0, "other": 0.5}


@pytest.mark.parametrize(
    ("terms", "knob"),
    [
        ({"eye": 4e-3, "solution": 1e-5, "discretisation": 1e-5}, "spp"),
        ({"eye": 1e-5, "solution": 4e-3, "discretisation": 1e-5}, "rays"),
        ({"eye": 1e-5, "solution": 1e-5, "discretisation": 4e-3}, "patches"),
    ],
)
def test_the_plan_buys_the_largest_term_down(terms, knob):
    plan = plan_for_target(1e-3, terms=terms, times=TIMES, **PILOT)
    assert plan.predicted <= 1e-3
    assert set(plan.steps) == {knob}  # the other terms are far below the target already
    m = {k: 2 ** plan.steps.count(k) for k in ("spp", "rays", "patches")}
    # The prediction is the model's: each term scaled by its knob's doubling.
    model = (terms["eye"] / m["spp"] + terms["solution"] * m["rays"] ** -RAY_EXPONENT
             + terms["discretisation"] / m["patches"])  # fmt: skip
    assert plan.predicted == pytest.approx(model, rel=1e-12)
    assert plan.spp == 4 * m["spp"] and plan.rays == 256 * m["rays"]
    assert plan.max_edge == pytest.approx(0.4 / m["patches"] ** 0.5, rel=1e-12)
    # The fewest doublings that meet the target: one fewer would not.
    fewer = {**m, knob: m[knob] // 2}
    short = (terms["eye"] / fewer["spp"] + terms["solution"] * fewer["rays"] ** -RAY_EXPONENT
             + terms["discretisation"] / fewer["patches"])  # fmt: skip
    assert short > 1e-3


def test_a_plain_views_discretisation_against_its_gather_is_planned_as_discretisation():
    """A pilot's plain view estimated against its gather (``discretisation_by_gather``): the
    plan buys that term down by patches, as it does the coarse meshes' term."""
    noise = {"eye": 1e-5, "solution": 1e-5}
    plan = plan_for_target(1e-3, terms={**noise, "discretisation_by_gather": 4e-3},
                           times=TIMES, **PILOT)  # fmt: skip
    assert plan == plan_for_target(1e-3, terms={**noise, "discretisation": 4e-3}, times=TIMES,
                                   **PILOT)  # fmt: skip
    assert set(plan.steps) == {"patches"}


def test_the_plan_keeps_fixed_knobs_and_stops_where_nothing_helps():
    terms = {"eye": 4e-3, "solution": 1e-5, "discretisation": 1e-5}
    plan = plan_for_target(1e-3, terms=terms, times=TIMES, fixed=("spp",), **PILOT)
    assert plan.spp == 4 and "spp" not in plan.steps
    assert plan.predicted > 1e-3  # the eye's noise is what remains, and spp is fixed
    assert len(plan.steps) <= 24
    met = plan_for_target(1e-2, terms=terms, times=TIMES, **PILOT)
    assert met.steps == () and met.spp == 4  # the pilot meets it already
    with pytest.raises(DiffradError, match="target"):
        plan_for_target(0.0, terms=terms, times=TIMES, **PILOT)


def test_solve_to_a_target_error(tmp_path, capsys):
    path = tmp_path / "box.xml"
    rho = {"bottom": 0.7, "top": 0.5, "left": 0.8, "right": 0.3, "front": 0.6, "back": 0.75}
    path.write_text(howell.box_xml(rho, ("top",), 1.0).replace("</scene>", SENSOR + "</scene>"))
    out = tmp_path / "run"
    code = main(["solve", str(path), "--out", str(out), "--target-error", "5e-3", "--quiet",
                 "--no-cache", "--rays", "64"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    target = report["target_error"]
    assert target["target"] == 5e-3 and target["plan"]["rays"] == 64  # --rays stays as given
    assert report["form_factors"]["rays"] == 64
    assert report["render"]["spp"] == target["plan"]["spp"]
    assert report["max_edge"] == pytest.approx(target["plan"]["max_edge"], rel=1e-9)
    assert target["met"] == (report["estimated_error"]["image_rel_mse"] <= 5e-3)
    code = main(["solve", str(path), "--out", str(tmp_path / "x"), "--target-error", "2",
                 "--quiet"])  # fmt: skip
    assert code == 2 and "--target-error" in capsys.readouterr().err
    code = main(["solve", str(path), "--out", str(tmp_path / "x"), "--target-error", "bogus",
                 "--quiet"])  # fmt: skip
    err = capsys.readouterr().err  # the words it takes, not only "a number"
    assert code == 2 and "'bogus' is not a number, quality or off" in err


def test_the_run_after_the_pilot_reads_its_form_factors(cornell_path):
    """The pilot traces with the run's seed: where the plan keeps its rays and patch edge,
    the run reads the pilot's F (and the estimate's replica and coarse F) from the cache,
    here a temporary one since the caller gave none; where the plan changes them, it traces.
    The plan counts that reuse: doubling spp alone costs no tracing."""
    from diffrad import Settings, solve_scene

    run = solve_scene(cornell_path, Settings(target_error=2e-3), cache=False,
                      show_progress=False)  # fmt: skip
    steps = set(run.target["plan"]["steps"])
    assert run.cached == (not steps & {"rays", "patches"}), steps
    cheap = plan_for_target(1e-3, terms={"eye": 4e-3, "solution": 1e-5, "discretisation": 0},
                            times=TIMES, reused=True, **PILOT)  # fmt: skip
    assert cheap.seconds == pytest.approx(TIMES["render"] * cheap.spp / PILOT["spp"]
                                          + TIMES["other"])  # fmt: skip


def _box(tmp_path) -> str:
    path = tmp_path / "box.xml"
    rho = {"bottom": 0.7, "top": 0.5, "left": 0.8, "right": 0.3, "front": 0.6, "back": 0.75}
    path.write_text(howell.box_xml(rho, ("top",), 1.0).replace("</scene>", SENSOR + "</scene>"))
    return str(path)


def _with_target(monkeypatch, goal: float) -> None:
    import dataclasses

    from diffrad._pipeline import _presets

    medium = dataclasses.replace(_presets.QUALITY["medium"], target=goal)
    monkeypatch.setitem(_presets.QUALITY, "medium", medium)


# The view (a 4-ray gather at the film's 8 spp, whose noise dominates this box's estimate);
# samples, rays and patches are the preset's to choose.
_FIXED = {"final_gather": 4}


def test_a_preset_run_that_meets_its_target_is_the_result(tmp_path, monkeypatch):
    from diffrad import Settings, solve_scene

    path = _box(tmp_path)
    plain = solve_scene(path, Settings(target_error=None, **_FIXED), cache=False,
                        show_progress=False)  # fmt: skip
    assert plain.target is None
    _with_target(monkeypatch, 0.5)  # far above any estimate of this box
    run = solve_scene(path, Settings(**_FIXED), cache=False, show_progress=False)
    assert run.target == {"target": 0.5, "from": "quality medium", "met": True,
                          "escalated": False}  # fmt: skip
    # The preset's own run, nothing added: the same samples and image (the film's threads
    # may add splats in another order: a few float32 ulps, 8 * 2^-24).
    assert run.settings.spp == plain.settings.spp and run.view == plain.view
    np.testing.assert_allclose(run.image, plain.image, rtol=5e-7, atol=1e-6)


def test_a_preset_run_that_misses_its_target_renders_its_solution_at_the_planned_samples(
    tmp_path, monkeypatch
):
    """The preset's run is the pilot: its estimate above the target, the plan (samples
    alone: the eye's noise dominates) renders the same solution again at the planned spp,
    with the view's seed, so that ``render`` of the solution reproduces the image."""
    from diffrad import Settings, render, solve_scene

    path = _box(tmp_path)
    first = solve_scene(path, Settings(target_error=None, **_FIXED), cache=False,
                        show_progress=False)  # fmt: skip
    assert first.error.terms["eye"] > 0.9 * first.error.image_rel_mse, first.error.terms
    goal = first.error.image_rel_mse / 3
    _with_target(monkeypatch, goal)
    run = solve_scene(path, Settings(**_FIXED), cache=False, show_progress=False)
    t = run.target
    assert t["escalated"] and set(t["plan"]["steps"]) == {"spp"}
    assert t["pilot"]["estimated_rel_mse"] == pytest.approx(first.error.image_rel_mse)
    assert run.settings.spp == t["plan"]["spp"] > (first.view["spp"] or first.film_spp)
    # The same solution (float32 F and solve: their parallel sums' order varies between
    # runs, some ulps of B), rendered again.
    np.testing.assert_allclose(run.radiosity, first.radiosity, rtol=1e-5, atol=1e-7)
    again = render(run.patches, run.radiosity, run.scene.mi_scene, spp=run.settings.spp,
                   seed=run.settings.seed, final_gather=4, show_progress=False)  # fmt: skip
    # The film's threads may add splats in another order: a few float32 ulps (8 * 2^-24).
    np.testing.assert_allclose(again, run.image, rtol=5e-7, atol=1e-6)
    # The estimate's draws are the preset run's: the eye term at the new samples is theirs
    # scaled by the samples (independent eye samples), the others as they were, each mean
    # weighted by the new image's pixels. ``first`` made the same draws (same seeds) of a B
    # that differs from this run's in float32 ulps (F's parallel sums): 1e-3 relative.
    before = first.view["spp"] or first.film_spp
    expected = at_spp(first.error, before, run.settings.spp, run.image)
    assert set(run.error.terms) == set(expected.terms)
    for name, value in expected.terms.items():
        assert run.error.terms[name] == pytest.approx(value, rel=1e-3, abs=1e-12), name
    unscaled = for_image(first.error, run.image).terms["eye"]
    assert run.error.terms["eye"] < 0.6 * unscaled  # the samples at least doubled
    assert any("scaled" in n for n in run.error.notes)


def test_a_preset_target_does_not_plan_around_settings_given_by_hand(tmp_path, monkeypatch):
    from diffrad import Settings, solve_scene

    _with_target(monkeypatch, 1e-9)  # missed by any run
    run = solve_scene(_box(tmp_path), Settings(rays=64, **_FIXED), cache=False,
                      show_progress=False)  # fmt: skip
    assert run.target["met"] is False and run.target["escalated"] is False
    assert "rays given" in run.target["why"] and "plan" not in run.target
    assert run.settings.rays == 64


def test_the_target_setting_takes_numbers_quality_and_off():
    from diffrad import OptionError, Settings

    assert Settings().target_error == "quality"
    assert Settings(target_error="off").target_error is None
    assert Settings(target_error=1e-3).explicit_target == 1e-3
    assert Settings(target_error="quality").explicit_target is None
    with pytest.raises(OptionError, match="target_error"):
        Settings(target_error="best")
    with pytest.raises(OptionError, match="target_error"):
        Settings(target_error=1.5)


def test_a_render_continued_past_its_passes_is_the_render_at_the_total(tmp_path):
    """More samples of an image whose passes are full (``skip_passes``): the first render's
    passes are the first passes of the larger one (the same pass seeds), so the two, weighted
    by their samples, are the render at the total (what the preset's plan of more samples
    adds without rendering the first samples again)."""
    import diffrad
    from diffrad._render._passes import PASS_SPP
    from diffrad._render._view import SolutionView

    scene = diffrad.load_scene(_box(tmp_path))
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=32, seed=0, show_progress=False)
    b = diffrad.solve(patches, ff, show_progress=False).radiosity
    sensor = scene.mi_scene.sensors()[0]
    view = SolutionView(patches, b, sensor, final_gather=1)
    first = view.render(sensor, spp=PASS_SPP, seed=3, show_progress=False)
    rest, samples = view.render(sensor, spp=3 * PASS_SPP, seed=3, show_progress=False,
                                skip_passes=1, return_samples=True)  # fmt: skip
    whole = view.render(sensor, spp=3 * PASS_SPP, seed=3, show_progress=False)
    assert (samples == 2 * PASS_SPP).all()
    joined = (first.astype(np.float64) + 2 * rest) / 3
    # float32 images: each rounded once (2^-24 relative), the film's splats in any order.
    np.testing.assert_allclose(joined, whole, rtol=5e-7, atol=1e-6)
    other = view.render(sensor, spp=2 * PASS_SPP, seed=4, show_progress=False)
    assert np.abs((first + 2 * other) / 3 - whole).max() > 1e-3  # other seeds: not the same


def test_a_preset_plan_of_more_rays_or_patches_makes_the_run_again(tmp_path, monkeypatch):
    """The plain patch view's error is the solution's noise and the mesh's bias, not eye
    noise: the plan buys rays or patches, and the run is made again with them (the preset
    run's view kept, its time counted as the target's, the settings as the user gave them)."""
    from diffrad import Settings, solve_scene

    path = _box(tmp_path)
    given = Settings(final_gather=0)
    first = solve_scene(path, given.replace(target_error=None), cache=False,
                        show_progress=False)  # fmt: skip
    _with_target(monkeypatch, first.error.image_rel_mse / 3)
    run = solve_scene(path, given, cache=False, show_progress=False)
    t = run.target
    assert t["escalated"] and set(t["plan"]["steps"]) & {"rays", "patches"}, t["plan"]
    assert run.given == given and run.view["final_gather"] == 0
    assert run.form_factors.options["rays"] == t["plan"]["rays"]
    assert run.patches.max_edge == pytest.approx(t["plan"]["max_edge"], rel=1e-9)
    # The preset's run (the pilot) is counted: its total is the target stage's.
    assert t["pilot"]["estimated_rel_mse"] == pytest.approx(first.error.image_rel_mse, rel=0.05)
    assert run.timings["target"] > 0
    assert run.timings["total"] >= run.timings["target"] + run.timings["form_factors"]
    # What the plan bought shows in the run's own estimate (its terms fall with rays as
    # rays^-1.25 and with patches as 1/patches: at least one doubling is well past the
    # estimates' own spread of ~10-20%).
    assert run.error.image_rel_mse < 0.8 * first.error.image_rel_mse


def test_more_samples_of_a_preset_run_continue_its_passes(tmp_path, monkeypatch):
    """The preset's image at a multiple of PASS_SPP (its passes full): the plan's samples
    add only the passes after them, and the joined image is the render of the solution at
    the planned samples with the view's seed."""
    from diffrad import Settings, render, solve_scene
    from diffrad._render._passes import PASS_SPP
    from diffrad._render._view import SolutionView

    path = tmp_path / "box.xml"
    rho = {"bottom": 0.7, "top": 0.5, "left": 0.8, "right": 0.3, "front": 0.6, "back": 0.75}
    sensor = SENSOR.replace('name="sample_count" value="8"', f'name="sample_count" '
                            f'value="{PASS_SPP}"').replace('value="96"', 'value="32"')  # fmt: skip
    path.write_text(howell.box_xml(rho, ("top",), 1.0).replace("</scene>", sensor + "</scene>"))
    given = Settings(final_gather=1)  # the film's spp: a one-ray gather's noise dominates
    first = solve_scene(str(path), given.replace(target_error=None), cache=False,
                        show_progress=False)  # fmt: skip
    assert (first.view["spp"] or first.film_spp) == PASS_SPP
    skipped = []
    full = SolutionView.render

    def spy(self, *args, skip_passes=0, **kwargs):
        skipped.append(skip_passes)
        return full(self, *args, skip_passes=skip_passes, **kwargs)

    monkeypatch.setattr(SolutionView, "render", spy)
    _with_target(monkeypatch, first.error.image_rel_mse / 3)
    run = solve_scene(str(path), given, cache=False, show_progress=False)
    assert set(run.target["plan"]["steps"]) == {"spp"} and run.settings.spp > PASS_SPP
    assert 1 in skipped  # the plan's render left out the first render's pass
    again = render(run.patches, run.radiosity, run.scene.mi_scene, spp=run.settings.spp,
                   seed=run.settings.seed, final_gather=1, show_progress=False)  # fmt: skip
    # float32 images, the first rounded once more before joining; the film's splats in any
    # order: a few float32 ulps.
    np.testing.assert_allclose(run.image, again, rtol=1e-6, atol=2e-6)


def test_a_preset_plan_scales_the_render_of_the_image_view_alone(tmp_path, monkeypatch):
    """Where the preset's run compared candidate views (the gather against the plain view),
    its render stage holds every candidate's render; the plan keeps the image's view, so
    what its samples cost is that view's render alone (it over-predicted before, and so
    bought too little within its time cap)."""
    from diffrad import Settings, solve_scene

    path = _box(tmp_path)
    alone = solve_scene(path, Settings(target_error=None), cache=False, show_progress=False)
    assert alone.view_estimates is not None and len(alone.view_estimates) == 2  # compared
    _with_target(monkeypatch, 1e-9)  # missed by any run: a plan is made from the same run
    pilot = solve_scene(path, Settings(), cache=False, show_progress=False).target["pilot"]
    assert 0 < pilot["view_render_s"] < pilot["times_s"]["render"]
