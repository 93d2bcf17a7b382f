"""The library settings (issue 27, item 3): every option declared and checked once in
``diffrad.Settings``, the presets and ``auto`` choices in the library, and
``diffrad.solve_scene`` giving what ``diffrad solve`` gives with the same options. Library
errors name the parameter; the command line names the flag."""

from __future__ import annotations

import json
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from test_cli import _one_line_error, _run

import diffrad
from diffrad import OptionError, Settings, solve_scene
from diffrad._pipeline._policy import MIN_RAYS, RAY_BUDGET, rays_for, view_for
from diffrad._pipeline._presets import QUALITY

# (settings, the parameter the error must name)
BAD = [
    ({"rays": 0}, "rays"),
    ({"rays": True}, "rays"),  # a bool is not a count
    ({"rays": 2.5}, "rays"),
    ({"tol": 1.0}, "tol"),
    ({"tol": float("nan")}, "tol"),
    ({"max_edge": float("inf")}, "max_edge"),
    ({"patches": 0}, "patches"),
    ({"patches": "many"}, "patches"),
    ({"seed": 1 << 32}, "seed"),
    ({"spp": 0}, "spp"),
    ({"refine_gradient": 2.0}, "refine_gradient"),
    ({"quality": "best"}, "quality"),
    ({"solver": "newton"}, "solver"),
    ({"form_factors": "magic"}, "form_factors"),
    ({"eye_pass": "mine"}, "eye_pass"),
    ({"smooth": "yes"}, "smooth"),
    ({"target_error": 0.0}, "target_error"),
    # Settings that do not go together.
    ({"eye_pass": "mitsuba", "final_gather": 4}, "final_gather"),
    ({"solver": "progressive", "form_factors": "hemicube"}, "solver"),
    ({"solver": "progressive", "refine": 1}, "refine"),
    ({"solver": "progressive", "area_lights": "sampled"}, "area_lights"),
    ({"target_error": 1e-3, "render": False}, "target_error"),
    ({"form_factors": "hemicube", "shadow_rays": 4}, "shadow_rays"),
    ({"form_factors": "raytrace", "resolution": 64}, "resolution"),
]


@pytest.mark.parametrize(("given", "parameter"), BAD)
def test_a_bad_setting_names_its_parameter(given, parameter):
    with pytest.raises(OptionError) as info:
        Settings(**given)
    assert info.value.parameter == parameter
    assert str(info.value).startswith(parameter)
    assert "--" not in str(info.value)  # the library does not speak in flags


def test_the_command_line_names_the_flag_of_a_library_error(capsys):
    # Checked by Settings (not by argparse): the message names the flag, not the parameter.
    code, _, err = _run(capsys, "solve", "scenes/cornell_box.xml", "--out", "unused",
                        "--form-factors", "hemicube", "--shadow-rays", "4")  # fmt: skip
    _one_line_error(code, err)
    assert "--shadow-rays: does not apply" in err and "shadow_rays" not in err
    code, _, err = _run(capsys, "solve", "scenes/cornell_box.xml", "--out", "unused",
                        "--solver", "progressive", "--refine", "1")  # fmt: skip
    _one_line_error(code, err)
    assert err.startswith("diffrad: --refine 1: needs stored form factors")


def test_settings_are_frozen_and_checked_on_replace():
    s = Settings(rays=64)
    with pytest.raises(AttributeError):
        s.rays = 8
    with pytest.raises(OptionError, match="^rays"):
        s.replace(rays=-1)


def test_the_presets_choose_the_view_from_the_materials(cornell_path):
    """The medium preset's gather where diffrad's eye pass renders the patches; no gather
    where an object is rough and Mitsuba's path tracer renders it; the coating's samples and
    no gather where diffrad's pass samples a coating; a given gather wins."""
    diffrad.set_variant("llvm_ad_rgb")
    q = QUALITY["medium"]
    box = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=0.5)
    assert view_for(Settings(), box) == (q.final_gather, q.spp, None)
    assert view_for(Settings(spp=3), box) == (q.final_gather, 3, None)
    assert view_for(Settings(final_gather=0), box) == (0, None, None)
    rough = diffrad.load_scene("scenes/rough_objects.xml")
    rough_patches = diffrad.make_patches(rough, max_edge=rough.extent / 4)
    assert view_for(Settings(), rough_patches) == (0, None, None)
    assert rough_patches.glossy  # its floor is a coated (split) BSDF
    assert view_for(Settings(eye_pass="diffrad"), rough_patches) == (0, q.coating_spp, None)


def test_the_ray_budget_is_the_library_s_and_says_when_it_cuts():
    preset = QUALITY["medium"].rays_for(0)
    many = SimpleNamespace(n=RAY_BUDGET // MIN_RAYS)  # the budget leaves MIN_RAYS per patch
    with pytest.warns(diffrad.OptionWarning, match=f"^rays: {MIN_RAYS} per patch, not .*"
                                                   f"{preset}"):  # fmt: skip
        assert rays_for(Settings(final_gather=0), many) == MIN_RAYS
    few = SimpleNamespace(n=RAY_BUDGET // preset)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert rays_for(Settings(final_gather=0), few) == preset
    assert rays_for(Settings(rays=5000, final_gather=0), many) == 5000  # given: kept


def test_solve_scene_gives_what_solve_gives(tmp_path, capsys, cornell_path):
    """The same options through the library and the command line: the same resolved
    settings, the same patches and B. B is compared to float32 summation order, not bit for
    bit: the form-factor rays' hits are added by atomic scatters whose order varies between
    runs (|dB| / B about 1e-8 measured; 1e-5 bounds 256 reordered float32 additions, 256 x
    2^-24 = 1.5e-5, at a few ulps per Krylov step)."""
    argv = ["--quality", "draft", "--no-error-estimate", "--seed", "3", "--no-cache"]
    code, _, _ = _run(capsys, "solve", cornell_path, "--out", str(tmp_path / "cli"), "--quiet",
                      *argv)  # fmt: skip
    assert code == 0
    report = json.loads((tmp_path / "cli" / "report.json").read_text())
    saved = np.load(tmp_path / "cli" / "solution.npz")
    run = solve_scene(cornell_path, Settings(quality="draft", error_estimate=False, seed=3),
                      cache=False, show_progress=False)  # fmt: skip
    assert run.patches.n == report["patches"] == len(saved["radiosity"])
    assert run.settings.rays == report["form_factors"]["rays"]
    assert run.view["final_gather"] == report["render"]["final_gather"]
    assert run.view["spp"] == report["render"]["spp"]
    np.testing.assert_allclose(run.radiosity, saved["radiosity"], rtol=1e-5, atol=1e-7)
    assert run.image is not None and run.image.shape[-1] == 3
    assert run.met_tol and run.error is None  # the estimate was off


def test_library_errors_of_a_run_name_the_parameter(cornell_path):
    with pytest.raises(OptionError) as info:
        solve_scene(cornell_path, Settings(quality="draft", sensor=4), cache=False,
                    show_progress=False)  # fmt: skip
    assert info.value.parameter == "sensor" and "1 sensor" in str(info.value)
    with pytest.raises(OptionError, match="^settings"):
        solve_scene(cornell_path, {"rays": 8}, cache=False, show_progress=False)


def test_a_second_run_on_the_same_geometry_traces_no_form_factors(tmp_path, monkeypatch):
    """F and the error estimate's replica and coarse F are geometry alone: all go through
    the cache, so a run again (new lights, say) computes none of them, and its B is the
    first run's to float32 solve rounding (the same F read back)."""
    import diffrad._pipeline._run as run_module

    calls = []
    real = run_module.compute_form_factors

    def counted(*args, **kwargs):
        calls.append(kwargs.get("seed"))
        return real(*args, **kwargs)

    monkeypatch.setattr(run_module, "compute_form_factors", counted)
    settings = Settings(quality="draft", render=False)
    first = solve_scene("scenes/cornell_box.xml", settings, cache=tmp_path, show_progress=False)
    assert len(calls) == 4  # F, the replica and the two coarse meshes, each its own seed
    assert len(set(calls)) == 4
    assert len(list(tmp_path.glob("*.npz"))) == 4
    calls.clear()
    again = solve_scene("scenes/cornell_box.xml", settings, cache=tmp_path, show_progress=False)
    assert calls == [] and again.cached
    # The same F: B differs only by the solve's float32 rounding (relative 1e-6 bounds a few
    # ulps of 2^-24 per BiCGSTAB step over its handful of steps).
    np.testing.assert_allclose(again.radiosity, first.radiosity, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(again.terms.noise, first.terms.noise, rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_solve_on_two_local_workers_gives_the_in_process_solution(tmp_path, capsys):
    """``diffrad solve --workers 2``: the form factors (F, the replica and the coarse
    meshes' F) traced in row blocks on a local Dask cluster are the in-process ones bit for
    bit, so a dense float64 solve (no float32 Krylov rounding) gives the same B exactly."""
    argv = ["solve", "scenes/cornell_box.xml", "--quality", "draft", "--solver", "direct",
            "--quiet", "--no-cache"]  # fmt: skip
    assert _run(capsys, *argv, "--out", str(tmp_path / "here"))[0] == 0
    assert _run(capsys, *argv, "--out", str(tmp_path / "two"), "--workers", "2")[0] == 0
    here = np.load(tmp_path / "here" / "solution.npz")
    two = np.load(tmp_path / "two" / "solution.npz")
    np.testing.assert_array_equal(two["radiosity"], here["radiosity"])
    for name in ("extra_noise", "extra_coarse"):  # the error estimate's solutions
        np.testing.assert_array_equal(two[name], here[name])
