"""Emitters' strengths as unknowns (``--fit emitter:ID``): a point light's, an environment
map's and an area light's RGB scale, linear unknowns of the variable projection, written back
by fitted.xml.

Scene: a plate and a box under a point light, an area light and a non-uniform environment
map, one 24 x 18
camera that sees the sky beside them; coarse patches and few rays (the fit is checked against
its own model, not the model's accuracy).
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import diffrad
from diffrad._cli import main
from diffrad._core._imageio import read_exr, write_exr
from diffrad._inverse._fit import model_images
from diffrad._inverse._model import ForwardModel
from diffrad._inverse._unknowns import emitter_block, make_block, scale_lights

# The true strengths (factors on the scene's own radiances)
LAMP, SKY, GLOW = np.array([2.0, 1.5, 0.5]), np.array([0.6, 0.9, 1.3]), np.array([0.7, 1.1, 1.6])
IDS = ["lamp", "sky", "glow"]


# One 24 x 18 camera that sees the plate, the box and the sky beside them.
CAMERA = (
    '<sensor type="perspective"><float name="fov" value="70"/>'
    '<transform name="to_world"><lookat origin="0.6, -1.4, 1.2" target="0, 0, 0.1" '
    'up="0, 0, 1"/></transform><film type="hdrfilm"><integer name="width" value="24"/>'
    '<integer name="height" value="18"/></film><sampler type="independent">'
    '<integer name="sample_count" value="4"/></sampler></sensor>'
)


# A plate and a box under them: what the scenes of these tests light.
PLATE_AND_BOX = (
    '<shape type="rectangle" id="plate"><bsdf type="diffuse">'
    '<rgb name="reflectance" value="0.5, 0.4, 0.3"/></bsdf></shape>'
    '<shape type="cube" id="box"><transform name="to_world"><scale value="0.25"/>'
    '<translate z="0.25"/></transform><bsdf type="diffuse">'
    '<rgb name="reflectance" value="0.7"/></bsdf></shape>'
)


def write_sky(tmp) -> None:
    """``tmp``/sky.exr: an 8 x 16 environment map, coloured and brighter towards one pole."""
    v = np.linspace(0.2, 1.0, 8)[:, None] * np.ones((8, 16))
    sky = np.stack([np.full((8, 16), 0.8), v, 1.2 - v], axis=2)
    write_exr(str(tmp / "sky.exr"), sky.astype(np.float32))


def write_scene(tmp, body: str) -> str:
    path = tmp / "scene.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("emitters")
    write_sky(tmp)
    body = (
        PLATE_AND_BOX
        + '<emitter type="point" id="lamp"><point name="position" x="0.4" y="0.3" z="0.9"/>'
        '<rgb name="intensity" value="3, 3, 3"/></emitter>'
        '<emitter type="envmap" id="sky"><string name="filename" value="sky.exr"/></emitter>'
        '<shape type="rectangle" id="panel"><boolean name="flip_normals" value="true"/>'
        '<transform name="to_world"><scale value="0.2"/><translate x="-0.4" z="1.0"/>'
        '</transform><bsdf type="diffuse"><rgb name="reflectance" value="0.2"/></bsdf>'
        '<emitter type="area" id="glow"><rgb name="radiance" value="4, 3, 2"/></emitter></shape>'
        + CAMERA
    )
    return write_scene(tmp, body)


@pytest.fixture(scope="module")
def problem(scene_path):
    return diffrad.fit_problem(diffrad.load_scene(scene_path), max_edge=0.25, rays=64)


def _target(problem):
    """The model image with the lamp and the sky at their true strengths (``scale_lights``:
    the same traced light, scaled; the sky the camera sees scaled as the sky's)."""
    patches = problem.patches
    block = emitter_block(patches, IDS, problem.area_emitters)
    lit = scale_lights(patches, block, np.stack([LAMP, SKY, GLOW]))
    exact = diffrad.solve(lit, problem.form_factors, tol=1e-13, precision="float64")
    cam = problem.cameras[0]
    return cam.image(exact.radiosity, background=False) + SKY * cam.background


def test_point_light_and_sky_strengths_are_recovered(problem):
    """A target in the model's range: the strengths are linear unknowns (least squares on
    their columns, one batched solve), so they come back to the solves' precision (1e-10
    relative, amplified by the columns' conditioning: 1e-6 is ample), from the scene's own
    strengths as start; the reflectance fitted beside them too (Gauss-Newton on the
    projected problem)."""
    target = _target(problem)
    assert problem.cameras[0].background.max() > 0.1  # the camera sees the sky
    res = diffrad.fit(problem, [target], fit_emitters=IDS)
    assert res.converged and res.solver == "variable-projection" and res.solves == 1
    for eid, truth in zip(IDS, (LAMP, SKY, GLOW), strict=True):
        np.testing.assert_allclose(res.emitter(eid), truth, rtol=1e-6)
    _, images = model_images(problem, res)
    np.testing.assert_allclose(images[0], target, rtol=1e-6, atol=1e-9 * target.max())
    res = diffrad.fit(problem, [target], fit_emitters=IDS, fit_reflectance=["box"],
                      initial_reflectance={"box": [0.3, 0.3, 0.3]})  # fmt: skip
    assert res.converged
    np.testing.assert_allclose(res.reflectance("box"), 0.7, rtol=1e-6)
    for eid, truth in zip(IDS, (LAMP, SKY, GLOW), strict=True):
        np.testing.assert_allclose(res.emitter(eid), truth, rtol=1e-6)


def test_bad_emitter_ids(problem):
    target = _target(problem)
    with pytest.raises(diffrad.DiffradError, match="no such emitter"):
        diffrad.fit(problem, [target], fit_emitters=["sun"])
    with pytest.raises(diffrad.DiffradError, match="variable-projection or l-bfgs-b"):
        diffrad.fit(problem, [target], fit_emitters=["lamp"], solver="gauss-newton")
    with pytest.raises(diffrad.DiffradError, match="fitted twice"):
        diffrad.fit(problem, [target], fit_emitters=["glow"], fit_emission=["panel"])


def test_cli_writes_the_strengths_back(problem, scene_path, tmp_path):
    """fitted.xml holds the fitted strengths: the point light's intensity and the area
    light's radiance times their scales, the envmap a bitmap scaled per channel (float32
    EXR: 1e-6 relative)."""
    target = tmp_path / "target.exr"
    write_exr(str(target), _target(problem).astype(np.float32))
    out = tmp_path / "fit"
    code = main(["fit", scene_path, "--target", str(target), "--fit", "emitter:lamp,sky,glow",
                 "--max-edge", "0.25", "--rays", "64", "--out", str(out), "--quiet"])  # fmt: skip
    assert code == 0
    report = json.loads((out / "fit.json").read_text())
    got = {p["shape"]: np.array(p["value"]) for p in report["parameters"]}
    # The target was stored as float32: 1e-7 relative per pixel, a least-squares mean of it.
    np.testing.assert_allclose(got["lamp"], LAMP, rtol=1e-5)
    np.testing.assert_allclose(got["sky"], SKY, rtol=1e-5)
    np.testing.assert_allclose(got["glow"], GLOW, rtol=1e-5)
    root = ET.parse(out / "fitted.xml").getroot()
    lamp = next(e for e in root.iter("emitter") if e.get("id") == "lamp")
    intensity = [float(v) for v in lamp.find("rgb[@name='intensity']").get("value").split(",")]
    np.testing.assert_allclose(intensity, 3 * got["lamp"], rtol=1e-8)  # (9 digits written)
    glow = next(e for e in root.iter("emitter") if e.get("id") == "glow")
    radiance = [float(v) for v in glow.find("rgb[@name='radiance']").get("value").split(",")]
    np.testing.assert_allclose(radiance, [4, 3, 2] * got["glow"], rtol=1e-8)
    sky = next(e for e in root.iter("emitter") if e.get("id") == "sky")
    bitmap = sky.find("string[@name='filename']").get("value")
    original = read_exr(os.path.join(os.path.dirname(scene_path), "sky.exr"))
    np.testing.assert_allclose(read_exr(str(out / bitmap)), original * got["sky"], rtol=1e-6)
    diffrad.load_scene(str(out / "fitted.xml"))  # and Mitsuba loads it


def test_the_map_model_differentiates_the_strengths(problem):
    """``ForwardModel`` with an emitter block beside a reflectance map and a free exposure:
    its adjoint gradient against central differences (error O(h^2) ~ 1e-10 relative, plus
    the solves' 1e-13 residual over h: 1e-8; 1e-6 leaves a margin of 100), and its JVP as the
    gradient's transpose (both exact up to the solves: 1e-9)."""
    p = problem.patches
    blocks = (emitter_block(p, IDS, problem.area_emitters),
              make_block(p, "reflectance", ["plate"], per_patch=True))  # fmt: skip
    masks = [np.ones(c.shape) for c in problem.cameras]
    model = ForwardModel(problem, blocks, ("none", "none"), [_target(problem)], masks,
                         np.ones(1, bool), 1.0, 1e-13, np.random.default_rng(0))  # fmt: skip
    z = model.join([np.full((3, 3), 0.8), blocks[1].mean(p.reflectance, p)], np.array([1.2]))
    f, g = model.objective(z, 0.0, "all")
    values, s = model.split(z)
    r = model.images(*model.solution(values), s)[0] - model.data[0][1]
    rng, h = np.random.default_rng(3), 1e-5
    for _ in range(2):
        v = rng.normal(size=z.shape)
        fd = (model.objective(z + h * v, 0.0, "all")[0]
              - model.objective(z - h * v, 0.0, "all")[0]) / (2 * h)  # fmt: skip
        assert abs(fd - g @ v) <= 1e-6 * max(abs(fd), abs(g @ v))
        lhs = float(np.sum(r * model.jvp(z, v)[0])) / model.norm
        assert abs(lhs - g @ v) <= 1e-9 * max(abs(lhs), abs(g @ v))


def test_l_bfgs_b_recovers_the_strengths(problem):
    """The images are linear in the strengths, so the L-BFGS-B fit's error is exactly
    J^+ r (J the images' Jacobian in the strengths, by nine JVPs; r the fit's residual
    image): |x - x*| <= |r| / sigma_min(J), whatever made the optimiser stop."""
    target = _target(problem)
    res = diffrad.fit(problem, [target], fit_emitters=IDS, solver="l-bfgs-b")
    assert res.solver == "l-bfgs-b" and res.converged, res.status
    got = np.stack([res.emitter(i) for i in IDS])
    _, images = model_images(problem, res)
    masks = [np.ones(c.shape) for c in problem.cameras]
    block = emitter_block(problem.patches, IDS, problem.area_emitters)
    model = ForwardModel(problem, (block,), ("none",), [target], masks, np.zeros(1, bool), 1.0,
                         1e-13, np.random.default_rng(0))  # fmt: skip
    z = got.ravel()
    J = np.stack([model.jvp(z, e)[0].ravel() for e in np.eye(z.size)], axis=1)
    bound = np.linalg.norm(images[0] - target) / np.linalg.svd(J, compute_uv=False).min()
    truth = np.stack([LAMP, SKY, GLOW])
    assert np.linalg.norm(got - truth) <= 1.01 * bound + 1e-9 * np.linalg.norm(truth)
    # ... and the fit went to the solves' precision: on a target in the model's range it
    # stops once sqrt(relative error) <= 100 x the solves' 1e-8 (``minimise``'s precise stop)
    assert res.relative_error <= (100 * 1e-8) ** 2
