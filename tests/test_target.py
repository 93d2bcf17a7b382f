"""Settings for an error target (``_render._target``, ``diffrad solve --target-error``)."""

from __future__ import annotations

import json

import howell
import pytest
from test_error_estimate import SENSOR

from diffrad._cli import main
from diffrad._core._errors import DiffradError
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
