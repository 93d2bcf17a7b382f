"""The command line: outputs, report contents, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_pixel_direct import SHADOWED_PLATE

import diffrad
from diffrad._cli import main
from diffrad._cli._common import RAY_BUDGET
from diffrad._core._imageio import read_exr, write_exr
from diffrad._pipeline._presets import DEFAULT_QUALITY, QUALITY

ROOT = Path(__file__).resolve().parent.parent

# Coarse settings: these tests check plumbing, not accuracy.
FAST = ["--max-edge", "0.5", "--rays", "64", "--quiet"]


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err):
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("diffrad")
    assert "Traceback" not in err


def test_solve_writes_outputs_and_report(tmp_path, capsys, cornell_path):
    out = tmp_path / "run"
    code, stdout, _ = _run(
        capsys, "solve", cornell_path, "--out", str(out), *FAST, "--spp", "4", "--json"
    )
    assert code == 0
    for name in ("report.json", "radiosity.exr", "radiosity.png", "patches.ply"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert json.loads(stdout) == report
    assert isinstance(report["patches"], int) and report["patches"] > 0
    assert {"load", "patches", "form_factors", "solve", "render", "total"} <= set(
        report["timings_s"]
    )
    assert report["solver"]["method"] in ("auto: jacobi", "auto: bicgstab")  # the default
    assert report["solver"]["status"] == "converged"
    # How each shape was modelled: the Cornell box is diffuse throughout.
    assert set(report["modelled"]["shapes"].values()) == {"diffuse"}
    assert set(report["modelled"]["shapes"]) == set(report["groups"])
    # The boxes are solids; the floor under them (two 0.6 x 0.6 footprints) is buried. Its
    # estimate sum_i A_i (buried rays / 64) has variance <= sum_i A_i^2 / (4 * 64) <= A_floor
    # max A_i / 256 = 4 * 0.125 / 256 (triangles of edge <= 0.5): 5 standard errors.
    assert report["modelled"]["solid_shapes"] == ["small-box", "large-box"]
    buried = report["modelled"]["buried_area"]
    assert abs(buried["floor"] - 2 * 0.6**2) <= 5 * math.sqrt(4 * 0.125 / 256)
    assert report["solver"]["residual"] <= 1e-6
    # Per-shape B, named (issue 27): "radiosity" is the whole-area mean (B times area is the
    # radiant power), "radiosity_exposed" the mean over the part outside solids. Both from the
    # saved patch values exactly as defined (float64 sums of the same numbers: 1e-12).
    saved = np.load(out / "solution.npz")
    b, area, shape = saved["radiosity"], saved["area"], saved["tri_shape"][saved["patch_tri"]]
    floor = report["groups"]["floor"]
    on_floor = shape == json.loads(str(saved["shape_ids"])).index("floor")
    whole = (b[on_floor] * area[on_floor, None]).sum(0) / area[on_floor].sum()
    np.testing.assert_allclose(floor["radiosity"], whole, rtol=1e-12)
    assert floor["exposed_area"] == pytest.approx(floor["area"] - buried["floor"], rel=1e-9)
    # The exposed mean leaves out the dark patches under the boxes: brighter than the whole.
    assert all(x > w for x, w in zip(floor["radiosity_exposed"], floor["radiosity"], strict=True))
    wall = report["groups"]["back"]  # nothing buried: both means are one
    assert wall["exposed_area"] == pytest.approx(wall["area"], rel=1e-12)
    np.testing.assert_allclose(wall["radiosity_exposed"], wall["radiosity"], rtol=1e-12)
    light = report["groups"]["light"]
    np.testing.assert_allclose(
        light["emission"], math.pi * np.array([18.387, 13.9873, 6.75357]), rtol=1e-6
    )
    assert light["area"] == pytest.approx(0.46 * 0.38, rel=1e-5)
    # B = E + rho * irradiance >= E componentwise, with equality nowhere lit.
    assert all(b >= e for b, e in zip(light["radiosity"], light["emission"], strict=True))
    assert set(report["groups"]) == {
        "light", "floor", "ceiling", "back", "green-wall", "red-wall", "small-box", "large-box",
    }  # fmt: skip
    image = read_exr(str(out / "radiosity.exr"))
    assert image.shape == (256, 256, 3) and np.all(np.isfinite(image))


def test_outputs_are_not_overwritten_without_asking(tmp_path, capsys, cornell_path):
    out = tmp_path / "run"
    args = ["solve", cornell_path, "--out", str(out), *FAST, "--no-render"]
    assert _run(capsys, *args)[0] == 0
    before = (out / "report.json").read_bytes()
    code, _, err = _run(capsys, *args)
    _one_line_error(code, err)
    assert "--overwrite" in err
    assert (out / "report.json").read_bytes() == before
    assert _run(capsys, *args, "--overwrite")[0] == 0


def test_form_factors_json_without_emitter_or_sensor(tmp_path, capsys):
    scene = tmp_path / "plates.xml"
    scene.write_text(
        '<scene version="3.0.0">'
        '<shape type="rectangle" id="bottom"><bsdf type="diffuse"/></shape>'
        '<shape type="rectangle" id="top"><transform name="to_world"><rotate x="1" angle="180"/>'
        '<translate z="1"/></transform><bsdf type="diffuse"/></shape></scene>'
    )
    code, out, _ = _run(
        capsys, "form-factors", str(scene), "--rays", "4096", "--max-edge", "1", "--json"
    )
    assert code == 0
    data = json.loads(out)
    assert data["groups"] == ["bottom", "top"]
    matrix = np.array(data["matrix"])
    assert matrix.shape == (2, 2)
    # Howell C-11 for 2 x 2 plates 1 apart (X = Y = 2): F = 0.41525. Each plate's 8 patches
    # x 4096 stratified rays: binomial std <= sqrt(F(1-F)/32768) = 2.7e-3; 5 sigma.
    assert matrix[0, 1] == pytest.approx(0.41525, abs=5 * 2.7e-3)
    assert matrix[0, 0] == 0.0  # a flat plate cannot see itself


def test_reference_and_compare(tmp_path, capsys, cornell_path):
    ref = tmp_path / "ref.exr"
    code, _, _ = _run(capsys, "reference", cornell_path, "--spp", "2", "--out", str(ref), "--quiet")
    assert code == 0 and ref.is_file() and (tmp_path / "ref.png").is_file()
    code, out, _ = _run(
        capsys, "compare", str(ref), str(ref), "--json", "--error-image", str(tmp_path / "e.png")
    )
    assert code == 0
    assert json.loads(out)["relative_mse"] == 0.0
    assert (tmp_path / "e.png").is_file()
    # An error image in a folder that does not exist yet: the folder is made, as for --out.
    new = tmp_path / "new" / "e.png"
    code, _, err = _run(capsys, "compare", str(ref), str(ref), "--error-image", str(new))
    assert code == 0 and new.is_file(), err


def _bad_scene(tmp_path, body):
    path = tmp_path / "bad.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


@pytest.mark.parametrize(
    "argv",
    [
        ["solve", "missing.xml", "--out", "OUT"],
        ["solve", "SCENE", "--out", "OUT", "--rays", "0"],
        ["solve", "SCENE", "--out", "OUT", "--rays", "many"],
        ["solve", "SCENE", "--out", "OUT", "--max-edge", "-1"],
        ["solve", "SCENE", "--out", "OUT", "--max-edge", "nan"],
        ["solve", "SCENE", "--out", "OUT", "--tol", "0"],
        ["solve", "SCENE", "--out", "OUT", "--solver", "magic"],
        ["solve", "SCENE", "--out", "OUT", "--variant", "scalar_spectral"],
        ["solve", "SCENE", "--out", "OUT", "--sensor", "3", "--rays", "16", "--max-edge", "1"],
        ["solve", "SCENE"],
        ["solve", "SCENE", "--out", "OUT", "--final-gather", "-1"],
        ["solve", "SCENE", "--out", "OUT", "--max-bounces", "x"],
        ["solve", "SCENE", "--out", "OUT", "--eye-pass", "mitsuba", "--final-gather", "4"],
        ["solve", "SCENE", "--out", "OUT", "--form-factors", "hemisphere", "--no-mirror-world"],
        ["reference", "SCENE", "--spp", "0", "--out", "x.exr"],
        ["reference", "SCENE", "--spp", "4", "--out", "x.png"],
        ["compare", "missing_a.exr", "missing_b.exr"],
        ["frobnicate"],
    ],
)
def test_bad_arguments(tmp_path, capsys, cornell_path, argv):
    argv = [a.replace("SCENE", cornell_path).replace("OUT", str(tmp_path / "o")) for a in argv]
    _one_line_error(*_run(capsys, *argv)[::2])


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("<shape type='rectangle'>", "cannot load scene"),
        ('<shape type="rectangle" id="mirror"><bsdf type="conductor"/></shape>', "no diffuse"),
        (
            '<shape type="rectangle" id="hot"><bsdf type="diffuse"><rgb name="reflectance" '
            'value="1.2"/></bsdf></shape>',
            "reflectance",
        ),  # fmt: skip
        (
            '<shape type="rectangle"/><emitter type="envmap" id="sky"><string name="filename" '
            'value="missing.exr"/></emitter>',
            "bad.xml",
        ),  # fmt: skip
    ],
)
def test_bad_scenes(tmp_path, capsys, body, needle):
    out = str(tmp_path / "o")
    code, _, err = _run(
        capsys, "solve", _bad_scene(tmp_path, body), "--out", out, *FAST, "--no-render"
    )
    _one_line_error(code, err)
    assert needle in err


def test_compare_rejects_mismatched_and_nonfinite_images(tmp_path, capsys):
    a, b, c = (str(tmp_path / n) for n in ("a.exr", "b.exr", "c.exr"))
    write_exr(a, np.ones((4, 5, 3), np.float32))
    write_exr(b, np.ones((5, 4, 3), np.float32))
    nan = np.ones((4, 5, 3), np.float32)
    nan[0, 0, 0] = np.nan
    write_exr(c, nan)
    _one_line_error(*_run(capsys, "compare", a, b)[::2])
    _one_line_error(*_run(capsys, "compare", c, a)[::2])
    not_exr = tmp_path / "x.exr"
    not_exr.write_text("not an image")
    _one_line_error(*_run(capsys, "compare", str(not_exr), a)[::2])


def test_console_script_exit_code(tmp_path):
    """The installed entry point, as a user runs it: exit 2 and a single stderr line."""
    exe = os.path.join(os.path.dirname(sys.executable), "diffrad")
    proc = subprocess.run([exe, "solve", str(tmp_path / "nope.xml"), "--out", str(tmp_path)],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "no such scene file" in proc.stderr
    help_text = subprocess.run([exe, "solve", "--help"], capture_output=True, text=True, check=True)
    for option in ("--max-edge", "--rays", "--solver", "--tol", "--max-iter", "--seed", "--spp",
                   "--variant", "--no-render", "--json"):  # fmt: skip
        assert option in help_text.stdout


def test_relighting_reuses_cached_form_factors(tmp_path, capsys, cornell_path):
    """Form factors depend on geometry alone: a change of emission re-solves from the cache."""
    brighter = tmp_path / "brighter.xml"
    text = open(cornell_path).read()
    assert "18.387, 13.9873, 6.75357" in text
    brighter.write_text(text.replace("18.387, 13.9873, 6.75357", "36.774, 27.9746, 13.50714"))
    cache = str(tmp_path / "cache")
    common = [*FAST, "--no-render", "--cache", cache, "--json"]
    reports = []
    for scene in (cornell_path, str(brighter)):
        code, out, _ = _run(
            capsys, "solve", scene, "--out", str(tmp_path / Path(scene).stem), *common
        )
        assert code == 0
        reports.append(json.loads(out))
    assert reports[0]["form_factors"]["cached"] is False
    assert reports[1]["form_factors"]["cached"] is True
    # B is linear in E: doubling every emission doubles B (float32 solve to tol 1e-6).
    for sid, group in reports[0]["groups"].items():
        np.testing.assert_allclose(reports[1]["groups"][sid]["radiosity"],
                                   2 * np.array(group["radiosity"]), rtol=1e-5)  # fmt: skip
    # New geometry (another max edge) must not hit the cache.
    code, out, _ = _run(capsys, "solve", cornell_path, "--out", str(tmp_path / "g"),
                        *common[:-1], "--max-edge", "0.4", "--json")  # fmt: skip
    assert code == 0 and json.loads(out)["form_factors"]["cached"] is False


def test_render_saved_solution_from_new_views(tmp_path, capsys, cornell_path):
    out = tmp_path / "run"
    assert _run(capsys, "solve", cornell_path, "--out", str(out), *FAST, "--spp", "4")[0] == 0
    same = tmp_path / "same.exr"
    assert _run(capsys, "render", str(out), "--out", str(same), "--spp", "4", "--quiet")[0] == 0
    # Same sensor, spp and seed: the re-render reproduces the solve's image (EXR is float32;
    # the film's threads may add splats in another order: a few float32 ulps, 8 * 2^-24).
    np.testing.assert_allclose(
        read_exr(str(same)), read_exr(str(out / "radiosity.exr")), rtol=5e-7, atol=1e-6
    )
    view = tmp_path / "view.exr"
    look = ["--lookat", "0.5,0.2,3", "0,0,0", "0,1,0", "--resolution", "64", "48"]
    code, _, _ = _run(
        capsys, "render", str(out), "--out", str(view), *look, "--spp", "4", "--quiet"
    )
    assert code == 0
    image = read_exr(str(view))
    assert image.shape == (48, 64, 3) and image.mean() > 0
    bad = [
        "render",
        str(out),
        "--out",
        str(tmp_path / "b.exr"),
        "--lookat",
        "1,2",
        "0,0,0",
        "0,1,0",
    ]
    _one_line_error(*_run(capsys, *bad)[::2])
    _one_line_error(*_run(capsys, "render", str(tmp_path), "--out", str(tmp_path / "c.exr"))[::2])


@pytest.mark.parametrize("solver", ["southwell", "progressive"])
def test_southwell_and_progressive_from_the_cli(tmp_path, capsys, cornell_path, solver):
    out = tmp_path / solver
    frames = ["--frames", "400"] if solver == "progressive" else []
    code, stdout, _ = _run(capsys, "solve", cornell_path, "--out", str(out), *FAST, "--spp", "2",
                           "--solver", solver, *frames, "--json")  # fmt: skip
    assert code == 0
    report = json.loads(stdout)
    assert report["solver"]["method"] == solver and report["solver"]["status"] == "converged"
    if solver == "progressive":
        assert report["form_factors"]["stored"] is False
        # Every 400 shots, one image without and one with the ambient term.
        assert (out / "frames" / "shot_000400.png").is_file()
        assert (out / "frames" / "shot_000400_ambient.png").is_file()
    code, _, err = _run(capsys, "solve", cornell_path, "--out", str(tmp_path / "x"), *FAST,
                        "--solver", "southwell", "--frames", "2")  # fmt: skip
    _one_line_error(code, err)


def test_specular_scene_solve_final_gather_and_render(tmp_path, capsys):
    scene = tmp_path / "specular.xml"
    scene.write_text((ROOT / "scenes" / "cornell_specular.xml").read_text())
    out = tmp_path / "run"
    code = _run(capsys, "solve", str(scene), "--out", str(out), *FAST, "--spp", "2",
                "--final-gather", "2")[0]  # fmt: skip
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["form_factors"]["mirror_world"] is True
    assert report["specular_objects"] == ["mirror-sphere", "glass-sphere"]
    assert report["render"]["final_gather"] == 2 and report["render"]["eye_pass"] == "auto"
    # A new view re-reads the specular objects from the scene file.
    again = tmp_path / "again.exr"
    assert _run(capsys, "render", str(out), "--out", str(again), "--spp", "2", "--quiet")[0] == 0
    img = read_exr(str(again))
    assert np.isfinite(img).all() and img.max() > 0
    mitsuba = tmp_path / "mitsuba.exr"
    argv = ["render", str(out), "--out", str(mitsuba), "--spp", "2", "--eye-pass", "mitsuba"]
    assert _run(capsys, *argv, "--quiet")[0] == 0
    assert np.isfinite(read_exr(str(mitsuba))).all()
    # The solution's specular objects come from the scene file: gone, the render says so.
    scene.unlink()
    code, _, err = _run(capsys, "render", str(out), "--out", str(tmp_path / "x.exr"),
                        "--sensor-from", str(ROOT / "scenes" / "cornell_box.xml"))  # fmt: skip
    _one_line_error(code, err)
    assert "specular objects" in err


def test_solve_traces_the_direct_light_of_a_point_light(tmp_path, capsys):
    """Point, spot, directional and environment emitters are solved, not refused: their
    direct light is a stage of its own (timed in the report)."""
    scene = _bad_scene(
        tmp_path,
        '<shape type="rectangle" id="plate"><bsdf type="diffuse"/></shape>'
        '<emitter type="point" id="bulb"><point name="position" x="0" y="0" z="1"/></emitter>',
    )
    out = tmp_path / "o"
    code, stdout, err = _run(capsys, "solve", scene, "--out", str(out), "--no-render",
                             "--json", "--quiet", "--light-samples", "8")  # fmt: skip
    assert code == 0, err
    report = json.loads(stdout)
    assert "direct_light" in report["timings_s"]
    assert report["groups"]["plate"]["radiosity"][0] > 0


def test_report_says_how_each_shape_was_modelled(tmp_path, capsys):
    """Rough-plastic boxes are split (patches of their diffuse lobe, the coating traced)."""
    scene = str(Path(__file__).resolve().parents[1] / "scenes" / "cornell_roughplastic.xml")
    out = tmp_path / "o"
    code, stdout, err = _run(capsys, "solve", scene, "--out", str(out), "--no-render",
                             "--json", "--quiet", "--rays", "32")  # fmt: skip
    assert code == 0, err
    shapes = json.loads(stdout)["modelled"]["shapes"]
    assert shapes["small-box"] == shapes["large-box"] == "split"
    assert shapes["floor"] == "diffuse"


def test_saved_solution_of_split_bsdfs_renders_as_solved(tmp_path, capsys):
    """A saved solution re-reads its split BSDFs from the scene file: ``diffrad render``
    of it reproduces the solve's own image (the same eye pass, passes and seeds)."""
    scene = str(Path(__file__).resolve().parents[1] / "scenes" / "cornell_roughplastic.xml")
    out = tmp_path / "o"
    code, _, err = _run(capsys, "solve", scene, "--out", str(out), "--rays", "32",
                        "--spp", "4", "--quiet")  # fmt: skip
    assert code == 0, err
    again = tmp_path / "again.exr"
    code, _, err = _run(capsys, "render", str(out), "--out", str(again), "--spp", "4", "--quiet")
    assert code == 0, err
    a, b = read_exr(str(out / "radiosity.exr")), read_exr(str(again))
    # Mitsuba's film adds samples in thread order: a few float32 ulps of the pixel values.
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def _small_film(tmp_path, scene: str) -> str:
    """The scene with a 16 x 16 film: a preset's whole pipeline (its final gather too) in
    about a second."""
    text = Path(scene).read_text()
    for size in ('name="width" value="256"', 'name="height" value="256"'):
        assert size in text
        text = text.replace(size, size.replace("256", "16"))
    tmp_path.mkdir(exist_ok=True)
    path = tmp_path / Path(scene).name
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("name", list(QUALITY))
def test_solve_uses_the_preset_table(tmp_path, capsys, cornell_path, name):
    """``--quality NAME`` (and the default, medium) solve with the table's patch size, rays,
    final gather and gather spp, and ``render`` of the solution follows them."""
    preset = QUALITY[name]
    scene = _small_film(tmp_path, cornell_path)
    out = tmp_path / name
    # The preset's settings as they are (its target's plan: tests/test_target.py).
    argv = ["solve", scene, "--out", str(out), "--quiet", "--json", "--target-error", "off"]
    code, stdout, err = _run(capsys, *argv, *([] if name == DEFAULT_QUALITY else
                                              ["--quality", name]))  # fmt: skip
    assert code == 0, err
    report = json.loads(stdout)
    assert report["quality"] == name
    extent = diffrad.load_scene(scene).extent
    assert report["max_edge"] == pytest.approx(extent / preset.edge_fraction, rel=1e-6)
    assert report["patches"] * preset.rays <= RAY_BUDGET  # no budget cap on the Cornell box
    assert report["form_factors"]["rays"] == preset.rays_for(preset.final_gather)
    # The preset's gather and spp, unless the error estimate found the plain patch view (at
    # the film's spp) better for this image: then it says so.
    by_view = report["render"].get("estimated_by_view")
    if by_view is not None and by_view["plain"] < by_view["final_gather"]:
        assert report["render"]["final_gather"] == 0 and report["render"]["spp"] is None
    else:
        assert report["render"]["final_gather"] == preset.final_gather
        assert report["render"]["spp"] == preset.spp
    if preset.final_gather:  # without its gather the patches are seen: the preset's plain rays
        plain = [*argv[:3], str(tmp_path / "plain"), *argv[4:], "--quality", name]
        code, stdout, err = _run(capsys, *plain, "--final-gather", "0", "--no-render")
        assert code == 0, err
        assert json.loads(stdout)["form_factors"]["rays"] == preset.rays_for(0)
    # render of the saved solution: the same gather and spp, hence the same image.
    again = tmp_path / "again.exr"
    code, stdout, err = _run(capsys, "render", str(out), "--out", str(again), "--quiet")
    assert code == 0, err
    assert ("final gather" in stdout) == bool(report["render"]["final_gather"])
    np.testing.assert_allclose(read_exr(str(again)), read_exr(str(out / "radiosity.exr")),
                               rtol=1e-5, atol=1e-6)  # fmt: skip


def test_explicit_options_win_over_the_preset(tmp_path, capsys, cornell_path):
    scene = _small_film(tmp_path, cornell_path)
    gathered = next((n for n, q in QUALITY.items() if q.final_gather), None)
    if gathered is None:
        pytest.skip("no preset sets a final gather")
    preset = QUALITY[gathered]
    common = ["--quality", gathered, "--max-edge", "0.5", "--rays", "64", "--quiet", "--json"]

    def render_block(*extra, scene=scene):
        code, stdout, err = _run(capsys, "solve", scene, "--out", str(tmp_path / "o"),
                                 "--overwrite", *common, *extra)  # fmt: skip
        assert code == 0, err
        report = json.loads(stdout)
        assert report["max_edge"] == 0.5 and report["form_factors"]["rays"] == 64
        return report["render"]

    assert render_block("--final-gather", "0")["final_gather"] == 0
    assert render_block("--final-gather", "0")["spp"] is None  # the film's, not the gather's
    block = render_block("--spp", "3")
    assert block["spp"] == 3  # given: kept, for the gather or the plain view alike
    by_view = block.get("estimated_by_view", {})
    plain_better = by_view and by_view["plain"] < by_view["final_gather"]
    assert block["final_gather"] == (0 if plain_better else preset.final_gather)
    assert render_block("--eye-pass", "mitsuba")["final_gather"] == 0
    # Rough coatings are Mitsuba's eye pass under auto: the preset's gather is not forced on.
    # Its plain view is compared with a one-ray gather by diffrad's pass, by their estimates.
    rough = _small_film(tmp_path / "rough", str(ROOT / "scenes" / "cornell_roughplastic.xml"))
    block = render_block(scene=rough)
    by_view = block["estimated_by_view"]
    gathered = by_view["final_gather"] <= by_view["plain"]  # a tie keeps the first, the gather
    assert block["final_gather"] == (1 if gathered else 0)
    assert block["eye_pass"] == ("diffrad" if gathered else "auto")
    # render: an explicit --final-gather 0 wins over the solve's gather.
    render_block()
    plain = tmp_path / "plain.exr"
    code, stdout, _ = _run(capsys, "render", str(tmp_path / "o"), "--out", str(plain),
                           "--final-gather", "0", "--quiet")  # fmt: skip
    assert code == 0 and "final gather" not in stdout


@pytest.mark.parametrize("direct", ["patch", "auto"])
def test_render_follows_the_solves_direct_light(tmp_path, capsys, direct):
    """``render`` of a solution draws the emitters' direct light as its solve did
    (report.json's ``direct``) unless told otherwise: the same image as the solve's, and
    another one with the other choice (the point light's shadow drawn per pixel or not)."""
    scene = tmp_path / "plate.xml"
    scene.write_text(SHADOWED_PLATE)
    out = tmp_path / "o"
    code, _, err = _run(capsys, "solve", str(scene), "--out", str(out), "--rays", "16",
                        "--max-edge", "0.5", "--spp", "16", "--direct", direct,
                        "--quiet")  # fmt: skip
    assert code == 0, err
    assert json.loads((out / "report.json").read_text())["render"]["direct"] == direct
    images = {}
    for name, extra in (("same", []), ("other", ["--direct", "auto" if direct == "patch"
                                                 else "patch"])):  # fmt: skip
        path = tmp_path / f"{name}.exr"
        code, _, err = _run(capsys, "render", str(out), "--out", str(path), "--spp", "16",
                            "--quiet", *extra)  # fmt: skip
        assert code == 0, err
        images[name] = read_exr(str(path))
    solved = read_exr(str(out / "radiosity.exr"))
    # The same passes and seeds: float32 film accumulation in thread order only.
    np.testing.assert_allclose(images["same"], solved, rtol=1e-5, atol=1e-6)
    # The shadow's edge lies inside patches: drawn per pixel it differs by far more.
    assert np.abs(images["other"] - solved).max() > 0.05 * solved.max()


def test_medium_preset_draws_a_lone_sky_on_coatings_at_the_pixel(tmp_path, capsys):
    """A coated (rough plastic) plate lit by a sky alone: the medium preset renders its
    coatings at sky_spp eye samples, where the sky is drawn at the pixel, with its sky
    gather over form factors of sky_rays rays (the patches carry only the indirect light);
    --direct patch keeps the coating spp, the plain rays and no gather."""
    q = QUALITY["medium"]
    scene = tmp_path / "sky.xml"
    scene.write_text(
        SHADOWED_PLATE.replace('<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>',
                               '<bsdf type="roughplastic"/>')
        .replace('<emitter type="point">', "<!--")
        .replace("</emitter>\n<emitter type=\"directional\">", "--><!--")
        .replace('<rgb name="irradiance" value="1"/></emitter>',
                 '--><emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>')
    )  # fmt: skip
    reports = {}
    for direct in ("auto", "patch"):
        out = tmp_path / direct
        code, _, err = _run(capsys, "solve", str(scene), "--out", str(out), "--max-edge", "0.5",
                            "--direct", direct, "--quiet")  # fmt: skip
        assert code == 0, err
        reports[direct] = json.loads((out / "report.json").read_text())
    assert reports["auto"]["render"]["spp"] == q.sky_spp
    assert reports["auto"]["form_factors"]["rays"] == q.sky_rays
    assert reports["auto"]["render"]["final_gather"] == q.sky_gather > 0
    assert reports["patch"]["render"]["spp"] == q.coating_spp
    assert reports["patch"]["form_factors"]["rays"] == q.plain_rays
    assert reports["patch"]["render"]["final_gather"] == 0
