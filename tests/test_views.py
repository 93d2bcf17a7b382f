"""Walkthroughs: ``diffrad render SOLUTION --views FILE`` (``_render/_views``, ``SolutionView``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import drjit as dr
import numpy as np
import pytest

from diffrad._cli import main
from diffrad._core._errors import DiffradError
from diffrad._core._imageio import read_exr

ROOT = Path(__file__).resolve().parent.parent
CORNELL = ROOT / "scenes" / "cornell_box.xml"
# Coarse settings: these tests check plumbing and identities, not accuracy.
FAST = ["--max-edge", "0.5", "--rays", "64", "--quiet"]
# The Cornell box's own camera, as a JSON view (its sensor: lookat, fov, fov_axis).
OWN = {"origin": [0, 0, 3.9], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 39.3077,
       "fov_axis": "smaller", "name": "own"}  # fmt: skip
OTHER = {"origin": [0.5, 0.2, 3], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 39.3077,
         "fov_axis": "smaller"}  # fmt: skip
# Mitsuba's film adds samples in thread order: a few float32 ulps of the pixel values
# (8 * 2^-24 relative; absolute near black), as test_cli's re-render check.
ULPS = {"rtol": 5e-7, "atol": 1e-6}


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err, *names):
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for name in names:
        assert name in lines[0], lines[0]


def _sensor_xml(origin: str) -> str:
    """The Cornell box's own <sensor> element with its look-at origin replaced."""
    text = CORNELL.read_text()
    sensor = re.search(r"<sensor.*?</sensor>", text, re.S).group(0)
    return sensor.replace('origin="0, 0, 3.9"', f'origin="{origin}"')


@pytest.fixture(scope="module")
def solution(tmp_path_factory):
    """A solved Cornell box with an 8-ray final gather (diffrad's eye pass), 4 spp."""
    out = tmp_path_factory.mktemp("views") / "sol"
    assert main(["solve", str(CORNELL), "--out", str(out), *FAST, "--spp", "4"]) == 0
    return out


def test_views_render_the_scenes_own_camera_as_plain_render(tmp_path, capsys, solution):
    """View 0 of an XML file holding the scene's own sensor is the plain render of the same
    solution (same sensor, spp and seed: the same samples), and a JSON file of the same two
    cameras gives the same images (its look-at is built as Mitsuba's XML parser builds it)."""
    plain = tmp_path / "plain.exr"
    code, _, err = _run(capsys, "render", solution, "--out", plain, "--no-error-estimate",
                        "--quiet")  # fmt: skip
    assert code == 0, err
    xml = tmp_path / "views.xml"
    xml.write_text('<scene version="3.0.0">\n' + _sensor_xml("0, 0, 3.9") + "\n"
                   + _sensor_xml("0.5, 0.2, 3").replace('id="camera"', 'id="side"')
                   + "\n</scene>\n")  # fmt: skip
    js = tmp_path / "views.json"
    js.write_text(json.dumps([OWN, OTHER]))
    for views, out in ((xml, tmp_path / "x"), (js, tmp_path / "j")):
        code, stdout, err = _run(capsys, "render", solution, "--views", views, "--out", out,
                                 "--quiet")  # fmt: skip
        assert code == 0, err
        assert "view 1:" in stdout and " s per view" in stdout
    report = json.loads((tmp_path / "x" / "views.json").read_text())
    assert [v["exr"] for v in report["views"]] == ["view_000_camera.exr", "view_001_side.exr"]
    assert all(v["seconds"] > 0 and v["spp"] == 4 for v in report["views"])
    assert set(report["output_set"]["files"]) == {
        f"view_00{k}_{n}.{e}" for k, n in ((0, "camera"), (1, "side")) for e in ("exr", "png")
    }
    ref = read_exr(str(plain))
    x0, x1 = (read_exr(str(tmp_path / "x" / f)) for f in ("view_000_camera.exr",
                                                          "view_001_side.exr"))  # fmt: skip
    j0, j1 = (read_exr(str(tmp_path / "j" / f)) for f in ("view_000_own.exr", "view_001.exr"))
    np.testing.assert_allclose(x0, ref, **ULPS)
    np.testing.assert_allclose(j0, x0, **ULPS)
    np.testing.assert_allclose(j1, x1, **ULPS)
    assert np.abs(x1 - x0).mean() > 1e-2 * x0.mean()  # the second camera is another view


def test_views_reuse_the_scene_and_its_kernels(solution):
    """Views after the first compile nothing: the second camera's kernels are the first's
    (the same hashes: nothing of a sensor is baked into them)."""
    from diffrad._render._view import SolutionView
    from diffrad._render._views import load_views
    from diffrad._solvers._saved import load_solution

    patches, radiosity, _ = load_solution(str(solution))
    base = patches.mitsuba_owner.sensors()[0] if patches.mitsuba_owner else None
    path = solution.parent / "two.json"
    path.write_text(json.dumps([OWN, OTHER]))
    views = load_views(str(path), base)
    view = SolutionView(patches, radiosity, views[0].sensor, final_gather=8)
    assert view.trace is not None  # diffrad's eye pass with a gather: the case that recompiled
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        hashes = []
        for v in views:
            dr.kernel_history()  # (reading it clears it)
            view.render(v.sensor, spp=2, show_progress=False)
            dr.sync_thread()
            hashes.append({k["hash"] for k in dr.kernel_history()
                           if k["type"] == dr.KernelType.JIT})  # fmt: skip
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert hashes[1] <= hashes[0], (hashes[0], hashes[1])


def _bad(tmp_path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


GOOD = {"origin": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 40}


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("{not json", "not valid JSON"),
        ('{"origin": [0, 0, 1]}', "JSON list of views"),
        ("[]", "holds no view"),
        (json.dumps([GOOD, 3]), "view 1: must be an object"),
        (json.dumps([GOOD, {**GOOD, "orign": [1, 2, 3]}]), "view 1: unknown key 'orign'"),
        (json.dumps([{k: v for k, v in GOOD.items() if k != "fov"}]), "view 0: missing 'fov'"),
        (json.dumps([{**GOOD, "target": [0, 0]}]), "'target' must be a list of 3"),
        (json.dumps([{**GOOD, "target": [0, 0, 3]}]), "must be distinct points"),
        (json.dumps([{**GOOD, "up": [0, 0, 1]}]), "parallel to the view direction"),
        (json.dumps([{**GOOD, "fov": 180}]), "'fov' 180"),
        (json.dumps([{**GOOD, "fov": "wide"}]), "'fov' must be a number"),
        (json.dumps([GOOD, {**GOOD, "name": "hall", "width": 0}]), "view 1 'hall': 'width'"),
        (json.dumps([{**GOOD, "spp": 2.5}]), "'spp' must be a positive integer"),
        (json.dumps([{**GOOD, "fov_axis": "z"}]), "'fov_axis' 'z'"),
    ],
)
def test_bad_json_views_name_the_file_and_entry(tmp_path, text, says):
    from diffrad._render._views import load_views

    path = _bad(tmp_path, "v.json", text)
    with pytest.raises(DiffradError, match=re.escape(says)) as err:
        load_views(path)
    assert path in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("<scene version='3.0.0'><sensor", "not valid XML"),
        ("<scene version='3.0.0'><shape type='sphere'/></scene>", "no <sensor> element"),
        ("<bsdf type='diffuse'/>", "root element must be <scene> or <sensor>"),
        (
            "<scene version='3.0.0'><sensor type='perspective'/>"
            "<sensor type='nonesuch' id='bad'/></scene>",
            "view 1 'bad':",
        ),
        (
            "<scene version='3.0.0'><sensor type='perspective'>"
            "<float name='fov' value='$fov'/></sensor></scene>",
            "view 0:",
        ),
    ],
)
def test_bad_xml_views_name_the_file_and_entry(tmp_path, variant, text, says):
    from diffrad._render._views import load_views

    path = _bad(tmp_path, "v.xml", text)
    with pytest.raises(DiffradError, match=re.escape(says)) as err:
        load_views(path)
    assert path in str(err.value) and "\n" not in str(err.value)


def test_xml_views_take_the_files_defaults(tmp_path, variant):
    from diffrad._render._views import load_views

    text = ("<scene version='3.0.0'><default name='w' value='24'/><sensor type='perspective'>"
            "<film type='hdrfilm'><integer name='width' value='$w'/>"
            "<integer name='height' value='12'/></film></sensor></scene>")  # fmt: skip
    path = _bad(tmp_path, "v.xml", text)
    (view,) = load_views(path)
    assert tuple(view.sensor.film().size()) == (24, 12) and view.spp is None


def test_bad_views_on_the_command_line(tmp_path, capsys, solution):
    good = _bad(tmp_path, "good.json", json.dumps([GOOD]))
    bad = _bad(tmp_path, "bad.json", json.dumps([GOOD, {**GOOD, "fov": 0}]))
    out = tmp_path / "out"
    _one_line_error(*_run(capsys, "render", solution, "--views", bad, "--out", out)[::2],
                    bad, "view 1")  # fmt: skip
    assert not out.exists()  # refused before any output
    _one_line_error(*_run(capsys, "render", solution, "--views", tmp_path / "none.json",
                          "--out", out)[::2], "none.json")  # fmt: skip
    _one_line_error(*_run(capsys, "render", solution, "--views", good, "--out", out,
                          "--lookat", "1,2,3", "0,0,0", "0,1,0")[::2], "--lookat")  # fmt: skip
    _one_line_error(*_run(capsys, "render", solution, "--views", good, "--out",
                          tmp_path / "a.exr")[::2], "a folder")  # fmt: skip


@pytest.mark.slow
def test_views_on_two_local_workers_are_the_in_process_images(tmp_path, capsys, solution):
    """``--views FILE --workers 2``: one task per view, each worker rendering and writing its
    views; every image is the in-process one (same sensor, spp and seed) and views.json
    names the workers."""
    js = tmp_path / "views.json"
    js.write_text(json.dumps([OWN, OTHER, {**OTHER, "origin": [-0.5, 0.2, 3]}]))
    here, there = tmp_path / "here", tmp_path / "there"
    code, _, err = _run(capsys, "render", solution, "--views", js, "--out", here, "--quiet")
    assert code == 0, err
    code, stdout, err = _run(capsys, "render", solution, "--views", js, "--out", there,
                             "--workers", "2", "--quiet")  # fmt: skip
    assert code == 0, err
    assert "worker(s)" in stdout
    report = json.loads((there / "views.json").read_text())
    assert len(report["views"]) == 3 and 1 <= len(report["workers"]) <= 2
    for row in report["views"]:
        assert row["worker"] in report["workers"] and row["seconds"] > 0
        np.testing.assert_allclose(read_exr(str(there / row["exr"])),
                                   read_exr(str(here / row["exr"])), **ULPS)  # fmt: skip


def test_workers_without_views_name_the_flag(tmp_path, capsys, solution):
    code, _, err = _run(capsys, "render", solution, "--out", tmp_path / "a.exr", "--workers",
                        "2")  # fmt: skip
    _one_line_error(code, err, "--workers", "--views")
