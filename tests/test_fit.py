"""Inverse radiosity: the camera's pixel weights, fits from radiosity and path-traced targets,
and ``diffrad fit`` on the command line.

Scenes: the Cornell box at a 64 x 64 film and 16 spp (a small copy of scenes/cornell_box.xml),
coarse patches (max_edge 0.5: 840 patches) and 256 form-factor rays: these tests check the
inverse problem, not the forward model's accuracy.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import howell
import numpy as np
import pytest

import diffrad
import diffrad._inverse._fit
from diffrad._cli import main
from diffrad._cli._fitted_xml import FittedScene
from diffrad._core._imageio import read_exr, write_exr
from diffrad._inverse._fit import FitProblem, fit, fit_problem, model_images
from diffrad._render import _camera
from diffrad._render._camera import camera_weights

U32 = 2.0**-24  # float32 unit roundoff
FIT = dict(fit_emission=["light"], fit_reflectance=["red-wall"])
# A start far from the truth: E = (57.8, 43.9, 21.2) W/m^2, rho = (0.570, 0.043, 0.044).
START = dict(
    initial_emission={"light": [30.0, 30.0, 30.0]},
    initial_reflectance={"red-wall": [0.5, 0.5, 0.5]},
)


def _gamma(k: int, u: float = U32) -> float:
    assert k * u < 1
    return k * u / (1 - k * u)


def _small_xml(
    src: str,
    *,
    size: int = 64,
    spp: int = 16,
    rfilter: str = "gaussian",
    second_sensor: bool = False,
) -> str:
    xml = open(src).read()
    xml = xml.replace('name="width" value="256"', f'name="width" value="{size}"')
    xml = xml.replace('name="height" value="256"', f'name="height" value="{size}"')
    xml = xml.replace('name="sample_count" value="64"', f'name="sample_count" value="{spp}"')
    xml = xml.replace('<rfilter type="gaussian"/>', f'<rfilter type="{rfilter}"/>')
    if second_sensor:
        sensor = re.search(r"<sensor.*?</sensor>", xml, re.S).group(0)
        other = sensor.replace('id="camera"', 'id="camera2"').replace(
            'origin="0, 0, 3.9"', 'origin="0.6, 0.3, 3.9"'
        )
        xml = xml.replace(sensor, sensor + other)
    return xml


@pytest.fixture(scope="module")
def small(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("fit") / "cornell_64.xml"
    path.write_text(_small_xml(cornell_path))
    return str(path)


@pytest.fixture(scope="module")
def problem(small) -> FitProblem:
    scene = diffrad.load_scene(small)
    return fit_problem(scene, max_edge=0.5, rays=256)


@pytest.fixture(scope="module")
def truth(problem):
    return howell.light_and_red_wall(problem.patches)


def _exact_radiosity(problem):
    return diffrad.solve(problem.patches, problem.form_factors, method="direct").radiosity


# ---------------------------------------------------------------------------------------------
# Camera weights: image = P B reproduces diffrad.render


@pytest.mark.parametrize(
    ("rfilter", "spp", "smooth"),
    [
        ("gaussian", 16, True),  # the Cornell box's film
        ("gaussian", 16, False),  # flat shading
        ("tent", 100, True),  # two passes (64 + 36 spp), as render_passes splits them
        ("tent", 2, True),  # < 4 spp: Mitsuba's non-coalesced splatting
        ("box", 5, True),  # box filter: the sample lands on its own pixel
    ],
)
def test_camera_weights_reproduce_render(tmp_path, cornell_path, rfilter, spp, smooth):
    path = tmp_path / "scene.xml"
    path.write_text(_small_xml(cornell_path, size=48, spp=16, rfilter=rfilter))
    scene = diffrad.load_scene(str(path))
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    B = diffrad.solve(patches, ff, tol=1e-8).radiosity
    P = camera_weights(patches, scene.mi_scene, spp=spp, smooth=smooth, seed=3)
    image = P.image(B)
    render = diffrad.render(
        patches, B, scene.mi_scene, spp=spp, smooth=smooth, seed=3, show_progress=False
    )
    # Same samples, rays, hits and filter weights; only rounding differs. The render, in
    # float32: a sample's radiance sums <= 3 products of float32 vertex values (gamma_6
    # relative), a pixel sums N = spp_pass * (2r+1)^2 weighted non-negative samples and their
    # weights by atomic adds in any order (gamma_N each), then divides (u); the passes are
    # averaged in float64 and stored as float32 (u). P B is float64 (negligible).
    radius = {"gaussian": 2, "tent": 1, "box": 0}[rfilter]
    n = min(spp, 64) * (2 * radius + 1) ** 2
    bound = _gamma(6) + 2 * _gamma(n) + 3 * U32
    err = np.abs(image - render)
    assert np.all(err <= bound * np.abs(render) + 1e-30), (err / np.abs(render)).max()
    # ... and that is a real constraint: another seed's render differs by MC noise.
    other = diffrad.render(
        patches, B, scene.mi_scene, spp=spp, smooth=smooth, seed=4, show_progress=False
    )
    lit = render > 1e-3
    assert np.max(np.abs(other - render)[lit] / render[lit]) > 100 * bound


def test_fit_problem_has_weights_per_sensor(tmp_path, cornell_path):
    path = tmp_path / "two.xml"
    path.write_text(_small_xml(cornell_path, size=24, spp=4, second_sensor=True))
    scene = diffrad.load_scene(str(path))
    prob = fit_problem(scene, max_edge=0.5, rays=64)
    assert len(prob.cameras) == 2
    B = _exact_radiosity(prob)
    for k, cam in enumerate(prob.cameras):
        render = diffrad.render(prob.patches, B, scene.mi_scene, sensor=k, show_progress=False)
        bound = _gamma(6) + 2 * _gamma(4 * 25) + 3 * U32  # as above: 4 spp, gaussian
        np.testing.assert_allclose(cam.image(B), render, rtol=bound, atol=1e-30)
    assert not np.allclose(prob.cameras[0].image(B), prob.cameras[1].image(B))


# ---------------------------------------------------------------------------------------------
# Fits


def test_exact_recovery_from_a_radiosity_target(problem, truth, monkeypatch):
    """The target P B(theta*) lies in the model's range: the fit must return theta* up to
    the optimiser's tolerance (rtol 1e-9 on log E and logit rho) and the solves' (1e-10,
    amplified by the conditioning): 1e-6 relative is the requirement, with room to spare."""
    target = problem.cameras[0].image(_exact_radiosity(problem))
    # Repeated fits never trace the camera again.
    monkeypatch.setattr(_camera, "_replay_pass", _no_camera)
    monkeypatch.setattr(diffrad._inverse._fit, "camera_weights", _no_camera)
    res = fit(problem, [target], **FIT, **START)
    E, rho = truth
    assert res.status == "converged"
    np.testing.assert_allclose(res.emission("light"), E, rtol=1e-6)
    np.testing.assert_allclose(res.reflectance("red-wall"), rho, rtol=1e-6)
    assert res.iterations > 1 and res.solves > res.iterations
    assert res.history and res.history[-1].loss_accepted <= res.history[0].loss
    # A zero-residual fit has (numerically) zero uncertainty: s^2 ~ residual^2.
    assert max(max(p.uncertainty) for p in res.parameters) < 1e-6
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.status = "x"
    # The fitted patches reproduce the target.
    _, images = model_images(problem, res)
    assert np.abs(images[0] - target).max() <= 1e-6 * target.max()


def _no_camera(*args, **kwargs):
    raise AssertionError("the fit traced the camera again")


@pytest.mark.parametrize("solver", ["gauss-newton", pytest.param("bfgs", marks=pytest.mark.slow)])
def test_other_solvers_recover_too(problem, truth, solver):
    target = problem.cameras[0].image(_exact_radiosity(problem))
    res = fit(problem, [target], **FIT, **START, solver=solver)
    E, rho = truth
    assert res.converged, res.status
    np.testing.assert_allclose(res.emission("light"), E, rtol=1e-6)
    np.testing.assert_allclose(res.reflectance("red-wall"), rho, rtol=1e-6)


def test_recovery_from_the_float32_render_is_first_order_exact(problem, small, truth):
    """Target: ``diffrad.render`` itself (float32). Its deviation from P B(theta*) is rounding
    delta (see above); least squares moves the parameters by the first-order response
    J^+ delta (J: weighted Jacobian in theta at theta*), up to second order in |J^+ delta|."""
    import jax

    from diffrad._inverse._fit import _residual_jacobian

    scene = diffrad.load_scene(small)
    B = _exact_radiosity(problem)
    target = diffrad.render(problem.patches, B, scene.mi_scene, show_progress=False)
    res = fit(problem, [target], **FIT, **START)
    E, rho = truth
    theta_hat = np.concatenate([res.emission("light"), res.reflectance("red-wall")])
    theta = np.concatenate([E, rho])
    # J at theta*; the residual at theta* is -delta.
    h, w = target.shape[:2]
    data = (
        (
            jax.numpy.arange(h * w, dtype=jax.numpy.int32),
            jax.numpy.ones(h * w),
            jax.numpy.asarray(target.reshape(-1, 3), dtype=jax.numpy.float64),
        ),
    )
    from diffrad._inverse._jax import JaxModel

    model = JaxModel(problem, ["light"], ["red-wall"], [target])
    r0, J = (np.asarray(a) for a in _residual_jacobian(jax.numpy.asarray(theta), model, data, 3))
    predicted = -np.linalg.lstsq(J, r0, rcond=None)[0]
    # Second order: |Delta|^2 relative, Delta ~ 1e-6 here, plus the optimiser's stopping
    # rule: last step <= rtol |z| = 1e-9 |log E| or |logit rho| (<= 5): 1e-8 relative.
    assert np.all(np.abs(theta_hat - theta - predicted) <= 1e-8 * np.abs(theta))
    assert np.all(np.abs(theta_hat / theta - 1) <= 1e-5)


@pytest.mark.slow
def test_recovery_from_a_path_traced_target(problem, small, truth):
    """Target: Mitsuba's path tracer at 1024 spp. It differs from the radiosity image at the
    true parameters by d = T - P B(theta*) (model error of 840 patches and 256 rays, plus the
    target's noise), measured here. To first order the fit moves theta by J^+ d, so
    |theta_hat_k - theta*_k| <= ||row_k(J^+)||_2 ||d||_2 (Cauchy-Schwarz), the bound
    derived from the measured image error; 10 % is added for the second-order remainder,
    the relative parameter change being a few per cent."""
    import jax

    from diffrad._inverse._fit import _residual_jacobian
    from diffrad._inverse._jax import JaxModel

    scene = diffrad.load_scene(small)
    target = diffrad.render_reference(scene.mi_scene, spp=1024, show_progress=False)
    res = fit(problem, [target], **FIT, **START)
    assert res.converged
    E, rho = truth
    theta = np.concatenate([E, rho])
    theta_hat = np.concatenate([res.emission("light"), res.reflectance("red-wall")])
    h, w = target.shape[:2]
    data = (
        (
            jax.numpy.arange(h * w, dtype=jax.numpy.int32),
            jax.numpy.ones(h * w),
            jax.numpy.asarray(target.reshape(-1, 3), dtype=jax.numpy.float64),
        ),
    )
    model = JaxModel(problem, ["light"], ["red-wall"], [target])
    r0, J = (np.asarray(a) for a in _residual_jacobian(jax.numpy.asarray(theta), model, data, 3))
    pinv = np.linalg.pinv(J)
    d = -r0  # target - model at theta*
    bound = np.linalg.norm(pinv, axis=1) * np.linalg.norm(d)
    assert np.all(np.abs(theta_hat - theta) <= 1.1 * bound), (theta_hat - theta, bound)
    # The first-order prediction itself, to 10 % of the change plus the second-order term.
    predicted = pinv @ d
    assert np.all(np.abs(theta_hat - theta - predicted) <= 0.1 * np.abs(predicted) + 0.05 * bound)


# ---------------------------------------------------------------------------------------------
# Input checks


def test_bad_targets_and_ids(problem):
    good = problem.cameras[0].image(_exact_radiosity(problem))
    with pytest.raises(diffrad.DiffradError, match="1 sensor"):
        fit(problem, [good, good], **FIT)
    with pytest.raises(diffrad.DiffradError, match="renders 64x64"):
        fit(problem, [good[:32]], **FIT)
    bad = good.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(diffrad.DiffradError, match="NaN or inf"):
        fit(problem, [bad], **FIT)
    with pytest.raises(diffrad.DiffradError, match="unknown shape id 'lamp'"):
        fit(problem, [good], fit_emission=["lamp"])
    with pytest.raises(diffrad.DiffradError, match="nothing to fit"):
        fit(problem, [good])
    with pytest.raises(diffrad.DiffradError, match="--solver"):
        fit(problem, [good], **FIT, solver="adam")
    with pytest.raises(diffrad.DiffradError, match="excludes every pixel"):
        fit(problem, [good], **FIT, mask=np.zeros((64, 64)))
    with pytest.raises(diffrad.DiffradError, match="mask 0"):
        fit(problem, [good], **FIT, mask=np.ones((8, 8)))
    with pytest.raises(diffrad.DiffradError, match="reflectance"):
        fit(problem, [good], **FIT, initial_reflectance={"red-wall": [1.0, 0.5, 0.5]})


def test_mask_excludes_pixels(problem, truth):
    """Pixels with weight 0 do not count: corrupting them leaves the exact fit exact."""
    target = problem.cameras[0].image(_exact_radiosity(problem))
    mask = np.ones(target.shape[:2])
    mask[:, :20] = 0.0
    corrupted = target.copy()
    corrupted[:, :20] *= 3.0
    res = fit(problem, [corrupted], **FIT, **START, mask=mask)
    assert res.residuals == 3 * int(mask.sum())
    np.testing.assert_allclose(res.emission("light"), truth[0], rtol=1e-6)
    np.testing.assert_allclose(res.reflectance("red-wall"), truth[1], rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# The command line (``diffrad fit``)


@pytest.fixture
def cli(capsys):
    def run(*argv):
        code = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        return code, out, err

    return run


FAST = ["--max-edge", "0.5", "--rays", "64", "--quiet"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, cornell_path):
    """A 24 x 24 film at 4 spp and its radiosity target (the scene's own values)."""
    d = tmp_path_factory.mktemp("cli")
    scene_path = d / "cornell_24.xml"
    scene_path.write_text(_small_xml(cornell_path, size=24, spp=4))
    scene = diffrad.load_scene(str(scene_path))
    prob = fit_problem(scene, max_edge=0.5, rays=64)
    target = prob.cameras[0].image(_exact_radiosity(prob))
    write_exr(str(d / "target.exr"), target.astype(np.float32))
    return scene_path, d / "target.exr", target


def _one_line_error(code, err):
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("diffrad")


def test_cli_fit_writes_outputs_and_fitted_scene(cli, tiny, tmp_path):
    scene_path, target_path, target = tiny
    out = tmp_path / "fit"
    code, stdout, err = cli(
        "fit",
        scene_path,
        "--target",
        target_path,
        "--fit",
        "emission:light",
        "--fit",
        "reflectance:red-wall,floor",
        "--solver",
        "gauss-newton",
        "--out",
        out,
        *FAST,
        "--json",
    )
    assert code == 0, err
    for name in (
        "fit.json",
        "fitted.xml",
        "fitted.exr",
        "fitted.png",
        "residual.exr",
        "residual.png",
        "convergence.csv",
    ):
        assert (out / name).is_file(), name
    report = json.loads((out / "fit.json").read_text())
    assert json.loads(stdout) == report
    assert report["status"] == "converged"
    params = {(p["shape"], p["quantity"]): p for p in report["parameters"]}
    light_e = params[("light", "emission")]
    np.testing.assert_allclose(light_e["radiance"], [18.387, 13.9873, 6.75357], rtol=1e-5)
    np.testing.assert_allclose(
        params[("red-wall", "reflectance")]["value"],
        [0.570068, 0.0430135, 0.0443706],
        rtol=1e-5,
    )
    np.testing.assert_allclose(read_exr(str(out / "fitted.exr")), target, rtol=1e-5, atol=1e-7)
    lines = (out / "convergence.csv").read_text().splitlines()
    assert lines[0] == "step,loss,loss_accepted,solves" and len(lines) >= 2

    # fitted.xml loads, and holds the fitted values: the floor's own copy of the shared
    # "white" BSDF changed; the ceiling (also "white") did not.
    fitted = diffrad.load_scene(str(out / "fitted.xml"))
    patches = diffrad.make_patches(fitted, max_edge=0.5)
    orig = diffrad.make_patches(diffrad.load_scene(str(scene_path)), max_edge=0.5)
    for sid in ("light", "red-wall", "floor", "ceiling"):
        k = patches.shape_ids.index(sid)
        np.testing.assert_allclose(
            patches.reflectance[patches.shape == k],
            orig.reflectance[orig.shape == k],
            rtol=1e-5,
        )
        np.testing.assert_allclose(
            patches.emission[patches.shape == k], orig.emission[orig.shape == k], rtol=1e-5
        )
    xml = (out / "fitted.xml").read_text()
    assert 'id="white__floor"' in xml and xml.count('<ref id="white"') == 5


def test_cli_fitted_scene_edits(tmp_path, cornell_path):
    """Emission is written as radiance L = E / pi; a shape without an emitter gets one; a
    textured / spectral property is replaced by an rgb."""
    fs = FittedScene(cornell_path)
    fs.set_emission("back", (1.0, 2.0, 3.0))
    fs.set_emission("light", (4.0, 5.0, 6.0))
    fs.set_reflectance("red-wall", (0.1, 0.2, 0.3))
    fs.set_reflectance("floor", (0.4, 0.5, 0.6))
    path = tmp_path / "edited.xml"
    fs.write(str(path))
    scene = diffrad.load_scene(str(path))
    patches = diffrad.make_patches(scene, max_edge=1.0)

    def value(sid, what):
        k = patches.shape_ids.index(sid)
        arr = patches.emission if what == "E" else patches.reflectance
        return arr[(patches.shape == k) & (patches.patch_side > 0)][0]

    np.testing.assert_allclose(value("back", "E"), math.pi * np.array([1, 2, 3]), rtol=1e-6)
    np.testing.assert_allclose(value("light", "E"), math.pi * np.array([4, 5, 6]), rtol=1e-6)
    np.testing.assert_allclose(value("red-wall", "rho"), [0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_allclose(value("floor", "rho"), [0.4, 0.5, 0.6], rtol=1e-6)
    np.testing.assert_allclose(value("ceiling", "rho"), [0.885809, 0.698859, 0.666422], rtol=1e-6)
    with pytest.raises(diffrad.DiffradError, match="give it an id"):
        fs.set_emission("rectangle_3", (1, 1, 1))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--target", "SMALL"], "renders 24x24"),
        (["--target", "NAN"], "NaN or inf"),
        (["--target", "TARGET", "--target", "TARGET"], "2 --target image(s) for 1 sensor"),
        (["--target", "TARGET", "--fit", "emission:lamp"], "unknown shape id"),
        (["--target", "TARGET", "--fit", "colour:light"], "expected emission:ID"),
        (["--target", "MISSING"], "no such image"),
        (["--target", "TARGET", "--mask", "MASK"], "the film is 24x24"),
        (["--target", "TARGET", "--solver", "adam"], "invalid choice"),
    ],
)
def test_cli_fit_errors(cli, tiny, tmp_path, argv, needle):
    scene_path, target_path, target = tiny
    write_exr(str(tmp_path / "small.exr"), target[:12].astype(np.float32))
    nan = target.astype(np.float32).copy()
    nan[2, 2, 0] = np.inf
    write_exr(str(tmp_path / "nan.exr"), nan)
    from PIL import Image

    Image.fromarray(np.zeros((5, 7), dtype=np.uint8)).save(tmp_path / "mask.png")
    files = {
        "SMALL": tmp_path / "small.exr",
        "NAN": tmp_path / "nan.exr",
        "TARGET": target_path,
        "MISSING": tmp_path / "missing.exr",
        "MASK": tmp_path / "mask.png",
    }
    argv = [str(files.get(a, a)) for a in argv]
    if "--fit" not in argv:
        argv += ["--fit", "emission:light"]
    code, _, err = cli("fit", scene_path, *argv, "--out", tmp_path / "o", *FAST)
    _one_line_error(code, err)
    assert needle in err, err
    assert not (tmp_path / "o").exists()  # nothing written, nothing expensive done


def test_staged_fit_helpers(problem, truth):
    """``shape_pixels``: pixels whose value comes (>= 99 %) from one shape; ``with_values``:
    the problem with a fit's values substituted, sharing form factors and cameras."""
    target = problem.cameras[0].image(_exact_radiosity(problem))
    mask = problem.shape_pixels("red-wall")
    assert 0 < mask.sum() < mask.size
    # At most 1 % of those pixels' weights lie on other shapes (image of an indicator).
    p = problem.patches
    red = (p.shape == p.shape_ids.index("red-wall"))[:, None]
    cam = problem.cameras[0]
    share_other = cam.image(np.where(red, 0.0, 1.0) * np.ones((p.n, 3)))[mask]
    total = cam.image(np.ones((p.n, 3)))[mask]
    assert np.all(share_other <= (0.01 + 1e-12) * total)
    res = fit(
        problem, [target], fit_emission=["light"], **{"initial_emission": START["initial_emission"]}
    )
    staged = problem.with_values(res)
    assert staged.form_factors is problem.form_factors and staged.cameras is problem.cameras
    np.testing.assert_allclose(
        staged.patches.emission[(p.shape == p.shape_ids.index("light")) & (p.patch_side > 0)],
        np.broadcast_to(
            res.emission("light"),
            (int(((p.shape == p.shape_ids.index("light")) & (p.patch_side > 0)).sum()), 3),
        ),
    )
    res2 = fit(
        staged,
        [target],
        fit_reflectance=["red-wall"],
        mask=mask,
        initial_reflectance=START["initial_reflectance"],
    )
    np.testing.assert_allclose(res2.reflectance("red-wall"), truth[1], rtol=1e-6)
