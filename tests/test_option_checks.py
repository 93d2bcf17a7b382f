"""Every numeric option checked (issue 31, item 5): a nonsensical value ends in exit code 2
and one line on stderr naming the flag, before any work; where the library checks too, it
raises DiffradError naming the parameter.

Reported: ``--tol 2`` ran one sweep and reported "converged" with B 47-100% low; ``render
--lookat`` with origin = target or up parallel to the view wrote an all-black image with
exit 0; ``render --fov 180`` and ``--resolution 100000 100000`` were internal errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_cli import FAST, _one_line_error, _run

import diffrad
from diffrad import DiffradError
from diffrad._cli import _render
from diffrad._cli._common import MAX_SPP, UINT32
from diffrad._cli._main import build_parser
from diffrad._core._imageio import read_exr
from diffrad._solvers._adaptive import refinement_marks

SOLVE = ["solve", "SCENE.xml", "--out", "OUT"]
RENDER = ["render", "DIR", "--out", "x.exr"]
REFERENCE = ["reference", "SCENE.xml", "--out", "x.exr"]
FIT = ["fit", "SCENE.xml", "--target", "t.exr", "--fit", "emission:light", "--out", "OUT"]
LOOK = ["--lookat", "0,0,3.9", "0,0,0", "0,1,0"]

# (command line, the flag its error must name): rejected by the option's type, so the files
# named need not exist. Rows marked "new" were accepted before (a wrong answer, a silent
# wrap-around or an internal error); the others are the audit's options already checked.
REJECTED = [
    # new: a relative tolerance is in (0, 1); at 1 the start B = S already meets it.
    ([*SOLVE, "--tol", "2"], "--tol"),
    ([*SOLVE, "--tol", "1"], "--tol"),
    ([*SOLVE, "--tol", "0"], "--tol"),
    ([*SOLVE, "--tol", "-1e-6"], "--tol"),
    ([*SOLVE, "--tol", "nan"], "--tol"),
    ([*SOLVE, "--tol", "inf"], "--tol"),
    ([*SOLVE, "--form-factors", "hierarchical", "--link-tol", "1"], "--link-tol"),
    ([*SOLVE, "--form-factors", "hierarchical", "--link-tol", "nan"], "--link-tol"),
    ([*FIT, "--rtol", "1"], "--rtol"),
    # new: a jump |a - b| of non-negative values is at most twice their mean.
    ([*SOLVE, "--refine", "1", "--refine-gradient", "2"], "--refine-gradient"),
    ([*SOLVE, "--refine", "1", "--refine-gradient", "nan"], "--refine-gradient"),
    ([*SOLVE, "--refine", "1", "--refine-gradient", "0"], "--refine-gradient"),
    # new: seeds and loop counters are unsigned 32-bit in Dr.Jit and Mitsuba.
    ([*SOLVE, "--seed", str(UINT32)], "--seed"),
    ([*RENDER, "--seed", str(UINT32)], "--seed"),
    ([*REFERENCE, "--spp", "1", "--seed", str(UINT32)], "--seed"),
    ([*SOLVE, "--max-bounces", str(UINT32)], "--max-bounces"),
    ([*RENDER, "--max-bounces", str(UINT32)], "--max-bounces"),
    ([*SOLVE, "--final-gather", str(UINT32)], "--final-gather"),
    ([*RENDER, "--final-gather", str(UINT32)], "--final-gather"),
    ([*FIT, "--final-gather", str(UINT32)], "--final-gather"),
    ([*REFERENCE, "--spp", "1", "--max-depth", str(1 << 31)], "--max-depth"),  # Mitsuba int32
    # new: at most 2^16 render passes of 64 samples.
    ([*SOLVE, "--spp", str(MAX_SPP + 1)], "--spp"),
    ([*RENDER, "--spp", str(MAX_SPP + 1)], "--spp"),
    ([*REFERENCE, "--spp", str(MAX_SPP + 1)], "--spp"),
    ([*FIT, "--spp", str(MAX_SPP + 1)], "--spp"),
    # new: a field of view in (0, 180) degrees as Mitsuba's float32 holds it.
    ([*RENDER, *LOOK, "--fov", "180"], "--fov"),
    ([*RENDER, *LOOK, "--fov", "179.99999999"], "--fov"),  # float32: 180
    ([*RENDER, *LOOK, "--fov", "0"], "--fov"),
    ([*RENDER, *LOOK, "--fov", "1e-40"], "--fov"),  # float32: tan(fov / 2) = 0
    ([*RENDER, *LOOK, "--fov", "-30"], "--fov"),
    ([*RENDER, *LOOK, "--fov", "nan"], "--fov"),
    ([*RENDER, *LOOK, "--fov", "inf"], "--fov"),
    # Already checked before: the rest of the audit.
    ([*SOLVE, "--max-edge", "0"], "--max-edge"),
    ([*SOLVE, "--max-edge", "inf"], "--max-edge"),
    ([*SOLVE, "--patches", "0"], "--patches"),
    ([*SOLVE, "--patches", "nan"], "--patches"),
    ([*SOLVE, "--rays", "-3"], "--rays"),
    ([*SOLVE, "--form-factors", "hemicube", "--resolution", "0"], "--resolution"),
    ([*SOLVE, "--form-factors", "disk", "--samples", "0"], "--samples"),
    ([*SOLVE, "--form-factors", "analytic", "--shadow-rays", "0"], "--shadow-rays"),
    ([*SOLVE, "--light-samples", "0"], "--light-samples"),
    ([*SOLVE, "--frames", "0"], "--frames"),
    ([*SOLVE, "--max-iter", "0"], "--max-iter"),
    ([*SOLVE, "--sensor", "-1"], "--sensor"),
    ([*SOLVE, "--refine", "-1"], "--refine"),
    ([*SOLVE, "--area-light-samples", "0"], "--area-light-samples"),
    ([*SOLVE, "--seed", "-1"], "--seed"),
    ([*RENDER, *LOOK, "--resolution", "0", "64"], "--resolution"),
    ([*REFERENCE, "--spp", "0"], "--spp"),
    ([*REFERENCE, "--spp", "1", "--max-depth", "0"], "--max-depth"),
    ([*FIT, "--prior-weight", "nan"], "--prior-weight"),
    ([*FIT, "--prior-weight", "-1"], "--prior-weight"),
    ([*FIT, "--atol", "inf"], "--atol"),
    ([*FIT, "--max-steps", "0"], "--max-steps"),
]


@pytest.mark.parametrize(
    ("argv", "flag"), REJECTED, ids=[" ".join([a[0], *a[-2:]]) for a, _ in REJECTED]
)
def test_nonsensical_option_exits_2_naming_it(capsys, argv, flag):
    code, _, err = _run(capsys, *argv)
    _one_line_error(code, err)
    assert f"argument {flag}:" in err, err


# The edges of each rule are accepted (parsed only: nothing runs).
ACCEPTED = [
    ([*SOLVE, "--tol", "0.999"], "tol", 0.999),
    ([*SOLVE, "--tol", "1e-300"], "tol", 1e-300),
    ([*SOLVE, "--refine-gradient", "1.999"], "refine_gradient", 1.999),
    ([*SOLVE, "--seed", str(UINT32 - 1)], "seed", UINT32 - 1),
    ([*SOLVE, "--max-bounces", "0"], "max_bounces", 0),
    ([*SOLVE, "--spp", str(MAX_SPP)], "spp", MAX_SPP),
    ([*RENDER, *LOOK, "--fov", "179.9"], "fov", 179.9),
    ([*RENDER, *LOOK, "--fov", "1e-6"], "fov", 1e-6),
    ([*REFERENCE, "--spp", "1", "--max-depth", str((1 << 31) - 1)], "max_depth", (1 << 31) - 1),
    ([*FIT, "--rtol", "0.5"], "rtol", 0.5),
]


@pytest.mark.parametrize(("argv", "name", "value"), ACCEPTED)
def test_the_edges_of_each_rule_are_accepted(argv, name, value):
    assert getattr(build_parser().parse_args(argv), name) == value


# -- render: the camera, checked against a solve's saved solution ------------------------


@pytest.fixture(scope="module")
def solution_dir(tmp_path_factory, cornell_path):
    from diffrad._cli import main

    out = tmp_path_factory.mktemp("solved") / "run"
    assert main(["solve", cornell_path, "--out", str(out), *FAST, "--no-render"]) == 0
    return str(out)


@pytest.mark.parametrize(
    ("lookat", "why"),
    [
        (("0,0,1", "0,0,1", "0,1,0"), "distinct"),  # origin = target: no view direction
        (("0,0,3", "0,0,0", "0,0,1"), "parallel"),  # up along the view direction
        (("0,0,3", "0,0,0", "0,0,-2"), "parallel"),  # ... or against it
        (("0,0,3", "0,0,0", "1e-4,0,1"), "parallel"),  # sine 1e-4 < 1e-3: roll is rounding
        (("0,0,3", "0,0,0", "0,0,0"), "nonzero"),  # no up at all
        (("0,0,1e39", "0,0,0", "0,1,0"), "float32"),  # beyond float32: inf in the transform
    ],
)
def test_lookat_that_defines_no_view_is_refused(tmp_path, capsys, solution_dir, lookat, why):
    out = tmp_path / "view.exr"
    code, _, err = _run(capsys, "render", solution_dir, "--out", str(out), "--lookat", *lookat,
                        "--spp", "1", "--quiet")  # fmt: skip
    _one_line_error(code, err)
    assert "--lookat" in err and why in err, err
    assert not out.exists()


def test_lookat_up_just_off_parallel_renders(tmp_path, capsys, solution_dir):
    """A sine of 2e-3 (up 0.002 off the view axis) is a view: it renders, not black."""
    out = tmp_path / "view.exr"
    code, _, err = _run(capsys, "render", solution_dir, "--out", str(out), "--lookat",
                        "0,0,3.9", "0,0,0", "0.002,0,1", "--resolution", "16", "16", "--spp",
                        "1", "--final-gather", "0", "--quiet")  # fmt: skip
    assert code == 0, err
    image = read_exr(str(out))
    assert np.all(np.isfinite(image)) and image.max() > 0


@pytest.mark.parametrize(
    ("resolution", "spp", "why"),
    [
        # One pass of min(spp, 64) samples per pixel is one Dr.Jit array: < 2^32 entries.
        (("100000", "100000"), "1", "2^32"),
        (("8192", "8192"), "64", "2^32"),  # exactly 2^32
        (("8192", "8192"), "1000", "2^32"),  # passes of 64
        # Within the array limit, beyond the memory (1 GiB here, FILM_BYTES per pixel).
        (("4096", "4096"), "1", "memory"),
    ],
)
def test_film_that_cannot_be_rendered_is_refused(tmp_path, capsys, monkeypatch, solution_dir,
                                                 resolution, spp, why):  # fmt: skip
    monkeypatch.setattr(_render, "available_memory", lambda: 1 << 30)
    assert 4096 * 4096 * _render.FILM_BYTES > 1 << 30
    out = tmp_path / "view.exr"
    code, _, err = _run(capsys, "render", solution_dir, "--out", str(out), *LOOK,
                        "--resolution", *resolution, "--spp", spp, "--quiet")  # fmt: skip
    _one_line_error(code, err)
    assert "--resolution" in err and why in err, err
    assert not out.exists()


def test_resolution_without_lookat_is_refused(tmp_path, capsys, solution_dir):
    """--resolution sizes the --lookat film only: without it, it was silently ignored."""
    code, _, err = _run(capsys, "render", solution_dir, "--out", str(tmp_path / "v.exr"),
                        "--resolution", "64", "64", "--quiet")  # fmt: skip
    _one_line_error(code, err)
    assert "--resolution" in err and "--lookat" in err


# -- the library's own checks ------------------------------------------------------------


@pytest.fixture(scope="module")
def small(tmp_path_factory, cornell_path):
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=1.0)
    return patches, diffrad.compute_form_factors(patches, rays=16, show_progress=False)


@pytest.mark.parametrize("tol", [2, 1, 1.0, 0, -1e-6, math.nan, math.inf, "1e-6", True])
@pytest.mark.parametrize("solver", ["solve", "southwell", "progressive"])
def test_library_tol_is_in_the_open_unit_interval(small, solver, tol):
    patches, ff = small
    with pytest.raises(DiffradError, match=r"^tol\b.*\(0, 1\)"):
        if solver == "solve":
            diffrad.solve(patches, ff, tol=tol)
        elif solver == "southwell":
            diffrad.southwell(patches, ff, tol=tol)
        else:
            diffrad.progressive(patches, tol=tol, rays=16)


def test_library_accepts_numpy_tolerances(small):
    patches, ff = small
    sol = diffrad.solve(patches, ff, tol=np.float32(1e-4))
    assert sol.status == "converged"


@pytest.mark.parametrize("gradient", [2, 2.5, 0, -0.1, math.nan])
def test_library_refine_gradient_is_below_2(small, gradient):
    patches, ff = small
    radiosity = diffrad.solve(patches, ff).radiosity
    with pytest.raises(DiffradError, match=r"^gradient .*\(0, 2\)"):
        refinement_marks(patches, radiosity, min_area=0.0, gradient=gradient,
                         shadow=np.zeros(patches.n, dtype=bool))  # fmt: skip
