"""A sunsky's sun and sky as two unknowns (``--fit emitter:ID``, ``ID.sun``, ``ID.sky``): each
part's light traced with the other's scale at 0, one scalar each (Mitsuba's ``sun_scale`` and
``sky_scale`` are floats), linear unknowns of the variable projection, written back by
fitted.xml.

Scene: a ground plate and a box under a sunsky (the sun at 58 degrees elevation), one 32 x 24
camera that sees the horizon's sky but not the sun. The fit is checked against its own model
(exact to the solves) and against Mitsuba's path tracer at the true scales (within the
targets' Monte-Carlo noise plus the radiosity model's own bias, measured on a reference of
more samples).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._cli import main
from diffrad._core._imageio import write_exr
from diffrad._inverse._unknowns import emitter_block, scale_lights

SUN, SKY = 0.6, 1.5  # the true scales (factors on the scene's sun_scale = sky_scale = 1)
MAX_EDGE, RAYS = 0.25, 128

CAMERA = (
    '<sensor type="perspective"><float name="fov" value="{fov}"/><transform name="to_world">'
    '<lookat origin="{origin}" target="{target}" up="0, 0, 1"/></transform>'
    '<film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/>'
    '</film><sampler type="independent"><integer name="sample_count" value="{spp}"/></sampler>'
    "</sensor>"
)
GROUND_AND_BOX = (
    '<shape type="rectangle" id="ground"><transform name="to_world"><scale value="2"/>'
    '</transform><bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.4, 0.3"/></bsdf>'
    '</shape><shape type="cube" id="box"><transform name="to_world"><scale value="0.3"/>'
    '<translate z="0.3"/></transform><bsdf type="diffuse"><rgb name="reflectance" value="0.7"/>'
    "</bsdf></shape>"
)
SUN_DIRECTION = (0.5, 0.3, 0.8)


def write_scene(
    path, *, sun=1.0, sky=1.0, origin="0, -2.6, 1.1", target="0, 0, 0.2", fov=60, spp=16
) -> str:
    """A ground plate and a box under a sunsky of scales ``sun`` and ``sky`` (id "sky")."""
    x, y, z = SUN_DIRECTION
    sunsky = (
        f'<emitter type="sunsky" id="sky"><vector name="sun_direction" x="{x}" y="{y}" '
        f'z="{z}"/><float name="sun_scale" value="{sun}"/><float name="sky_scale" '
        f'value="{sky}"/></emitter>'
    )
    camera = CAMERA.format(origin=origin, target=target, fov=fov, spp=spp)
    path.write_text(f'<scene version="3.0.0">{GROUND_AND_BOX}{sunsky}{camera}</scene>')
    return str(path)


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("sunsky") / "scene.xml")


@pytest.fixture(scope="module")
def problem(scene_path):
    return diffrad.fit_problem(diffrad.load_scene(scene_path), max_edge=MAX_EDGE, rays=RAYS)


def _model_image(problem, sun: float, sky: float) -> np.ndarray:
    """The model image at the scales (``scale_lights``: the parts' traced light scaled; the
    camera's sky scaled as the sky's)."""
    block = emitter_block(problem.patches, ["sky"], problem.area_emitters)
    lit = scale_lights(problem.patches, block, np.array([[sun] * 3, [sky] * 3]))
    exact = diffrad.solve(lit, problem.form_factors, tol=1e-13, precision="float64")
    cam = problem.cameras[0]
    return cam.image(exact.radiosity, background=False) + sky * cam.background


def test_the_parts_add_up_to_the_sunsky(problem):
    """The sun alone plus the sky alone is the sunsky's light: the traces are unbiased
    estimates of the same irradiance per patch, each patch's samples a stream of its own, so
    the per-patch differences d are independent across patches with mean 0: their mean lies
    within 4 of its standard errors, std(d) / sqrt(n), per channel."""
    block = emitter_block(problem.patches, ["sky"], problem.area_emitters)
    assert block.shape_ids == ("sky.sun", "sky.sky") and block.scalar.tolist() == [True, True]
    sun, sky = (p.irradiance for p in block.part_lights)
    d = sun + sky - problem.patches.irradiance
    assert np.all(np.abs(d.mean(axis=0)) <= 4 * d.std(axis=0) / np.sqrt(len(d)))
    assert sun.mean() > 2 * sky.mean() > 0  # a clear day: the sun is most of the light
    # The sky is bluer than the sun, and the sun's light is all in its shadow rays.
    assert sky[:, 2].sum() / sky[:, 0].sum() > sun[:, 2].sum() / sun[:, 0].sum()
    np.testing.assert_array_equal(block.part_lights[0].shadow, sun)


def test_the_scales_come_back_from_the_models_own_images(problem):
    """A target in the model's range: the two scales are linear unknowns (one least squares
    over the three channels' rows), so they come back to the solves' precision (1e-10
    relative, times the columns' conditioning: 1e-6 is ample) from the wrong start (1, 1);
    beside a reflectance (Gauss-Newton on the projected problem) too, and one part alone
    with the other held at the scene's scale."""
    target = _model_image(problem, SUN, SKY)
    assert problem.cameras[0].background.max() > 0.1  # the camera sees the sky
    res = diffrad.fit(problem, [target], fit_emitters=["sky"])
    assert res.converged and res.solver == "variable-projection"
    np.testing.assert_allclose(res.emitter("sky.sun"), [SUN] * 3, rtol=1e-6)
    np.testing.assert_allclose(res.emitter("sky.sky"), [SKY] * 3, rtol=1e-6)
    assert np.all(np.isfinite(res.uncertainty[0]))
    assert res.report(problem.patches)["unknowns"] == 2  # two scalars (it said 6)
    res = diffrad.fit(problem, [target], fit_emitters=["sky"], fit_reflectance=["box"],
                      initial_reflectance={"box": [0.3, 0.3, 0.3]})  # fmt: skip
    assert res.converged
    np.testing.assert_allclose(res.reflectance("box"), 0.7, rtol=1e-6)
    np.testing.assert_allclose(res.emitter("sky.sun"), [SUN] * 3, rtol=1e-6)
    np.testing.assert_allclose(res.emitter("sky.sky"), [SKY] * 3, rtol=1e-6)
    res = diffrad.fit(problem, [_model_image(problem, SUN, 1.0)], fit_emitters=["sky.sun"])
    assert res.blocks[0].shape_ids == ("sky.sun",) and not res.blocks[0].fixed_parts == ()
    np.testing.assert_allclose(res.emitter("sky.sun"), [SUN] * 3, rtol=1e-6)


def test_the_scales_and_reflectances_coupled_through_the_channels_converge(problem):
    """The tied scales couple the channels' reflectance steps: the ground's reflectance and
    the sun and sky trade off strongly (the ground is most of the lit area), and a step per
    channel with the scales held (coordinate descent) stopped after 100 steps with the sun
    2% off; the joint Gauss-Newton step over all channels converges from 0.3 to the model's
    own truth at the solves' precision (1e-6, as above), with the box beside it."""
    target = _model_image(problem, SUN, SKY)
    for shapes in (["ground"], ["box", "ground"]):
        res = diffrad.fit(problem, [target], fit_emitters=["sky"], fit_reflectance=shapes,
                          initial_reflectance={k: [0.3] * 3 for k in shapes})  # fmt: skip
        assert res.converged and res.iterations < 30, (shapes, res.status, res.iterations)
        np.testing.assert_allclose(res.reflectance("ground"), [0.5, 0.4, 0.3], rtol=1e-6)
        np.testing.assert_allclose(res.emitter("sky.sun"), [SUN] * 3, rtol=1e-6)
        np.testing.assert_allclose(res.emitter("sky.sky"), [SKY] * 3, rtol=1e-6)
        if "box" in shapes:
            np.testing.assert_allclose(res.reflectance("box"), 0.7, rtol=1e-6)


def _path_traced(path: str, spp: int, seed: int) -> np.ndarray:
    scene = mi.load_file(path, optimize=False)
    path_tracer = mi.load_dict({"type": "path"})  # (every bounce: what radiosity solves)
    img = mi.render(scene, integrator=path_tracer, spp=spp, seed=seed)
    return np.array(img, dtype=np.float64)[..., :3]


def test_the_scales_come_back_from_path_traced_images(problem, tmp_path):
    """Targets path-traced by Mitsuba at the true scales. The images are linear in the
    scales, so the fitted x is x* + A (t - m(x*)) with A = J^+ (J: the model's columns, the
    sun's and the sky's images; m(x*) the model at the truth). t - m(x*) is the targets'
    Monte-Carlo noise plus the model's bias: the bias's share b = A (t_ref - m(x*)) is
    measured on a reference of 8x the samples (other seeds), the noise's 1 sigma from the
    variance of two target renders of independent seeds, s^2 = diag(A V A^T). Each scale
    must lie within |b| + 3 sqrt(s^2 + s_ref^2) of the truth (s_ref = s / sqrt(8): the
    reference's own noise in b)."""
    true_path = write_scene(tmp_path / "true.xml", sun=SUN, sky=SKY)
    spp = 256
    t1, t2 = _path_traced(true_path, spp, 1), _path_traced(true_path, spp, 2)
    ref = _path_traced(true_path, 8 * spp, 3)
    cols = np.stack([(_model_image(problem, 1.0, 0.0)).ravel(),
                     (_model_image(problem, 0.0, 1.0)).ravel()], axis=1)  # fmt: skip
    A = np.linalg.pinv(cols)
    m_true = _model_image(problem, SUN, SKY).ravel()
    bias = A @ (ref.ravel() - m_true)
    var = 0.5 * (t1 - t2).ravel() ** 2  # per pixel value: E[(t1 - t2)^2] = 2 var
    s = np.sqrt((A * A) @ var)
    res = diffrad.fit(problem, [t1], fit_emitters=["sky"])
    got = np.array([res.emitter("sky.sun")[0], res.emitter("sky.sky")[0]])
    tol = np.abs(bias) + 3 * np.sqrt(s**2 * (1 + 1 / 8))
    print(f"fitted {got}, truth {[SUN, SKY]}, bias {bias}, noise 1 sigma {s}, tol {tol}")
    assert np.all(np.abs(got - [SUN, SKY]) <= tol)


def test_fitted_xml_holds_the_fitted_scales(problem, scene_path, tmp_path):
    """diffrad fit --fit emitter:sky writes both scales, and Mitsuba loads fitted.xml with
    them (float32: 1e-6 relative); a fit of one part writes that part's only."""
    target = tmp_path / "target.exr"
    write_exr(str(target), _model_image(problem, SUN, SKY).astype(np.float32))
    for spec, parts in (("emitter:sky", {"sun_scale": SUN, "sky_scale": SKY}),
                        ("emitter:sky.sky", {"sky_scale": None})):  # fmt: skip
        out = tmp_path / spec.replace(":", "_")
        code = main(["fit", scene_path, "--target", str(target), "--fit", spec, "--max-edge",
                     str(MAX_EDGE), "--rays", str(RAYS), "--out", str(out), "--quiet"])  # fmt: skip
        assert code == 0
        report = json.loads((out / "fit.json").read_text())
        got = {p["shape"]: p["value"] for p in report["parameters"]}
        if "sun_scale" in parts:  # float32 target: 1e-7 per pixel, a least-squares mean of it
            np.testing.assert_allclose(got["sky.sun"], [SUN] * 3, rtol=1e-5)
            np.testing.assert_allclose(got["sky.sky"], [SKY] * 3, rtol=1e-5)
        emitter = ET.parse(out / "fitted.xml").getroot().find("emitter[@id='sky']")
        written = {c.get("name"): float(c.get("value")) for c in emitter if c.tag == "float"}
        assert set(written) == {"sun_scale", "sky_scale"}  # (the scene's own, or the fit's)
        loaded = mi.load_file(str(out / "fitted.xml"), optimize=False)
        params = mi.traverse(next(e for e in loaded.emitters() if e.id() == "sky"))
        for name, part in (("sun_scale", "sky.sun"), ("sky_scale", "sky.sky")):
            expected = got[part][0] if part in got else 1.0
            assert written[name] == pytest.approx(expected, rel=1e-8)  # (9 digits written)
            assert params[name] == pytest.approx(expected, rel=1e-6)


def test_sunsky_refusals(problem, tmp_path):
    target = _model_image(problem, SUN, SKY)
    with pytest.raises(diffrad.DiffradError, match="no such emitter.*sky.sun"):
        diffrad.fit(problem, [target], fit_emitters=["sky.moon"])
    with pytest.raises(diffrad.DiffradError, match="emitter ids repeated"):
        diffrad.fit(problem, [target], fit_emitters=["sky", "sky.sun"])
    with pytest.raises(diffrad.DiffradError, match="sky.sun: a sunsky's sun and sky are one"):
        diffrad.fit(problem, [target], fit_emitters=["sky"], solver="l-bfgs-b")
    # A camera that sees the sun (58 degrees up; the view 30 degrees up, +-37 vertically) over
    # the ground: its view of the sun cannot be scaled apart from the sky's. (The disc is 3%
    # of a pixel here: 256 samples per pixel see it.)
    path = write_scene(
        tmp_path / "sun.xml",
        origin="-1, -0.6, 0.1",
        target="-0.5, -0.3, 0.437",
        fov=90,
        spp=256,
    )
    seen = diffrad.fit_problem(diffrad.load_scene(path), max_edge=0.5, rays=16)
    with pytest.raises(diffrad.DiffradError, match="sensor 0 sees sky.sun"):
        diffrad.fit(seen, [np.ones((24, 32, 3))], fit_emitters=["sky"])
    zero = write_scene(tmp_path / "zero.xml", sun=0.0)
    dark = diffrad.fit_problem(diffrad.load_scene(zero), max_edge=0.5, rays=16)
    with pytest.raises(diffrad.DiffradError, match="sky.sun: its sun_scale is 0"):
        diffrad.fit(dark, [np.ones((24, 32, 3))], fit_emitters=["sky.sun"])
    # The scene's emitter is as it was: its scales restored after the parts were traced.
    params = mi.traverse(problem.patches.lights[0])
    assert (params["sun_scale"], params["sky_scale"]) == (1.0, 1.0)


def test_a_part_that_the_sunsky_lacks_is_named_with_the_parts_it_has(scene_path, tmp_path, capsys):
    """--fit emitter:sky.moon: the emitter is there, so the one line names its parts (it
    said 'give it an id in the XML', which it has)."""
    target = tmp_path / "target.exr"
    write_exr(str(target), np.zeros((24, 32, 3), np.float32))
    code = main(["fit", scene_path, "--target", str(target), "--fit", "emitter:sky.moon",
                 "--out", str(tmp_path / "out"), "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "no part 'moon'" in err and "sky.sun, sky.sky" in err, err
