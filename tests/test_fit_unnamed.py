"""``--fit emitter:TYPE`` for an emitter without an id (issue 29: the living room's envmap has
none, as scenes users bring often do): the scene's one emitter of that type without an id is
named by its type, in the fit and in fitted.xml; where two share the type, neither is.

Scene: a plate and a box under an unnamed envmap and two unnamed point lights, one 24 x 18
camera that sees the sky beside them; coarse patches and few rays (checked against its own
model)."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from test_fit_emitters import CAMERA, PLATE_AND_BOX, write_scene, write_sky

import diffrad
from diffrad._cli import main
from diffrad._core._imageio import write_exr
from diffrad._inverse._unknowns import emitter_block, emitter_ids, scale_lights

SKY = np.array([0.6, 0.9, 1.3])  # the envmap's true strength


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("unnamed")
    write_sky(tmp)
    body = (
        PLATE_AND_BOX + '<emitter type="point"><point name="position" x="0.4" y="0.3" z="0.9"/>'
        '<rgb name="intensity" value="1"/></emitter>'
        '<emitter type="point"><point name="position" x="-0.4" y="0.3" z="0.9"/>'
        '<rgb name="intensity" value="1"/></emitter>'
        '<emitter type="envmap"><string name="filename" value="sky.exr"/></emitter>' + CAMERA
    )
    return write_scene(tmp, body)


def test_an_unnamed_envmap_is_fitted_by_its_type(scene_path, tmp_path):
    problem = diffrad.fit_problem(diffrad.load_scene(scene_path), max_edge=0.25, rays=64)
    patches = problem.patches
    # The two points share their type: neither can be named; the envmap is "envmap".
    assert sorted(emitter_ids(patches.lights)) == ["", "", "envmap"]
    block = emitter_block(patches, ["envmap"], problem.area_emitters)
    lit = scale_lights(patches, block, SKY[None, :])
    exact = diffrad.solve(lit, problem.form_factors, tol=1e-13, precision="float64")
    cam = problem.cameras[0]
    target = cam.image(exact.radiosity, background=False) + SKY * cam.background
    path = tmp_path / "target.exr"
    write_exr(str(path), target.astype(np.float32))
    out = tmp_path / "fit"
    argv = ["fit", scene_path, "--target", str(path), "--fit", "emitter:envmap", "--out",
            str(out), "--max-edge", "0.25", "--rays", "64", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    (entry,) = json.loads((out / "fit.json").read_text())["parameters"]
    # A target in the model's range, written in float32: the linear strengths come back to
    # its rounding (2^-24 relative) and the solves' tolerance; 1e-6 with margin.
    np.testing.assert_allclose(entry["value"], SKY, rtol=1e-6)
    # fitted.xml scales that emitter's bitmap and leaves it without an id.
    root = ET.parse(out / "fitted.xml").getroot()
    (env,) = [e for e in root if e.tag == "emitter" and e.get("type") == "envmap"]
    assert env.get("id") is None
    assert env.find("string[@name='filename']").get("value") == "maps/envmap.envmap.exr"


def test_two_unnamed_emitters_of_one_type_cannot_be_named(scene_path, tmp_path, capsys):
    target = tmp_path / "t.exr"
    write_exr(str(target), np.ones((18, 24, 3), np.float32))
    argv = ["fit", scene_path, "--target", str(target), "--fit", "emitter:point", "--out",
            str(tmp_path / "fit"), "--max-edge", "0.25", "--rays", "64", "--quiet"]  # fmt: skip
    assert main(argv) == 2
    assert "give it an id in the XML" in capsys.readouterr().err
