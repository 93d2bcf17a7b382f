"""Scale-free solves (issue 31, item 4): radiosity is linear in the source S = E + rho H, so
scaling the light by any factor scales B by it. Before ``solve`` normalised S, the default
float32 BiCGSTAB on the Cornell box diverged at a light x 1e19 (inner products of B overflow
float32), stopped unconverged at x 1e-15 and gave every reflected B = 0 at x 1e-30 (they
underflow); ``cg`` failed alike.

The scaled scenes are copies of ``scenes/cornell_box.xml`` with the light's radiance
multiplied, loaded by Mitsuba as a user's would be. One form-factor matrix serves all of them
(the geometry is the same), so every difference is the solve's."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from test_cli import FAST, _run

import diffrad
from diffrad._core._imageio import read_exr
from diffrad._solvers._solution import normalised, source_exponent

CORNELL = Path(__file__).resolve().parent.parent / "scenes" / "cornell_box.xml"
RADIANCE = (18.387, 13.9873, 6.75357)  # the Cornell box light's, as in the file
FACTORS = (1e-30, 1e-15, 1e19, 1e30)
POWER = 2.0**100  # 1.27e30, a factor whose scaling is exact in E (float32) and in the solve
METHODS = ("auto", "jacobi", "gauss-seidel", "direct", "bicgstab", "cg", "southwell",
           "progressive")  # fmt: skip
# Coarse settings (244 patches; 3360 at the defaults): these tests check scaling, not accuracy.
MAX_EDGE, RAYS = 1.0, 64
# 1e-5 relative is the requirement. After the fix the power-of-two part of a factor
# is exact (``test_normalised_source_is_exact``), and what separates B(f E) / f from B(E) is
# rounding: Mitsuba stores the scaled radiance in float32 (<= 2^-23 relative in E, which the
# nonnegative (I - rho F)^-1 passes to B no larger), and the float32 solves' own rounding,
# whose order the scatter-add of F B does not even fix from one run to the next. Measured:
# at most 2.5e-7 over every shape, channel, factor and method.
RTOL = 1e-5


def _scene(tmp_path, factor: float) -> str:
    """A copy of the Cornell box with the light's radiance times ``factor``."""
    text = CORNELL.read_text()
    old = ", ".join(str(v) for v in RADIANCE)
    assert old == "18.387, 13.9873, 6.75357" and old in text
    path = tmp_path / f"cornell_{factor:g}.xml"
    path.write_text(text.replace(old, ", ".join(repr(v * factor) for v in RADIANCE)))
    return str(path)


def _shape_means(patches, radiosity) -> np.ndarray:
    """(shapes, 3) area-weighted mean B per shape, as report.json's ``radiosity``."""
    area = patches.area
    total = np.bincount(patches.shape, area, len(patches.shape_ids))
    sums = [np.bincount(patches.shape, area * radiosity[:, c], len(patches.shape_ids))
            for c in range(3)]  # fmt: skip
    return np.stack(sums, axis=1) / total[:, None]


@pytest.fixture(scope="module")
def cornell(tmp_path_factory):
    """Patches of the Cornell box at factor 1 and at each of FACTORS, and one F."""
    folder = tmp_path_factory.mktemp("scaled")
    patches = {
        f: diffrad.make_patches(diffrad.load_scene(_scene(folder, f)), max_edge=MAX_EDGE)
        for f in (1.0, *FACTORS, POWER)
    }
    ff = diffrad.compute_form_factors(patches[1.0], rays=RAYS, show_progress=False)
    return patches, ff


@pytest.mark.parametrize("method", METHODS)
def test_radiosity_scales_with_the_light(cornell, method):
    patches, ff = cornell
    base = diffrad.solve(patches[1.0], ff, method=method)
    assert base.status == "converged"
    means = _shape_means(patches[1.0], base.radiosity)
    assert np.all(means > 0)  # every shape of the box is lit in every channel
    for factor in FACTORS:
        sol = diffrad.solve(patches[factor], ff, method=method)
        assert sol.status == "converged", (factor, sol.status)
        assert sol.method == base.method  # auto: the rule is scale-free too
        # The residual is relative to max|S|: the same number at every scale.
        assert sol.residual <= max(base.residual, 1e-6) * 10, (factor, sol.residual)
        ratio = _shape_means(patches[factor], sol.radiosity) / (factor * means)
        np.testing.assert_allclose(ratio, 1.0, rtol=0, atol=RTOL, err_msg=f"x {factor:g}")


@pytest.mark.filterwarnings("ignore:--form-factors hierarchical")
def test_hierarchical_operator_scales_with_the_light(cornell):
    """The hierarchical links (K = Push L Pull in place of F) solve alike. The links are
    refined for the unscaled light and used at every scale: B is linear in S for any one
    operator."""
    patches, _ = cornell
    links = diffrad.compute_form_factors(patches[1.0], method="hierarchical", rays=RAYS,
                                         passes=1, tol=0.03, show_progress=False)  # fmt: skip
    for method in ("auto", "jacobi", "bicgstab"):
        base = _shape_means(patches[1.0], diffrad.solve(patches[1.0], links, method=method)
                            .radiosity)  # fmt: skip
        for factor in (1e-30, 1e30):
            sol = diffrad.solve(patches[factor], links, method=method)
            assert sol.status == "converged", (method, factor, sol.status)
            ratio = _shape_means(patches[factor], sol.radiosity) / (factor * base)
            np.testing.assert_allclose(ratio, 1.0, rtol=0, atol=RTOL, err_msg=method)


@pytest.mark.parametrize("method", ["auto", "jacobi", "cg", "progressive"])
def test_frames_show_scaled_radiosity(cornell, method):
    """The frames callback sees B at the scene's own scale, iteration by iteration."""
    patches, ff = cornell

    def frames(p):
        seen = []
        if method == "progressive":  # callback(Frame): B + rho * ambient shown
            diffrad.solve(p, ff, method=method, frames=64,
                          callback=lambda fr: seen.append((fr.shots, fr.displayed)))  # fmt: skip
        else:
            diffrad.solve(p, ff, method=method, frames=1,
                          callback=lambda k, b: seen.append((k, b.copy())))  # fmt: skip
        return seen

    base, scaled = frames(patches[1.0]), frames(patches[POWER])
    assert len(base) >= 2
    assert [k for k, _ in scaled] == [k for k, _ in base]
    for (_, b), (_, s) in zip(base, scaled, strict=True):
        if method == "progressive":
            # Host float64, deterministic: the normalised systems are the same bits (E x 2^100
            # is exact, ``test_normalised_source_is_exact``), and so is every frame.
            assert np.array_equal(s, np.ldexp(b, 100))
        else:
            # The same normalised system, solved again: only the order of the float32
            # scatter-add differs (RTOL's reasons), relative to the frame's largest B.
            assert np.abs(s / POWER - b).max() <= RTOL * np.abs(b).max()


@pytest.mark.parametrize("exponent", [-100, 100])
def test_normalised_source_is_exact(cornell, exponent):
    """S / 2^e, max|S / 2^e| in [0.5, 1), is exact: multiplied back it is S bit for bit, and a
    light scaled by a power of two gives the very same normalised system."""
    patches, _ = cornell
    base = patches[1.0]
    scaled = normalised(base, 0)
    assert scaled is base  # e = 0: nothing to do
    big = dataclasses.replace(base, emission=np.ldexp(base.emission, exponent))
    e, e_big = source_exponent(base), source_exponent(big)
    assert e_big == e + exponent
    a, b = normalised(base, e).source, normalised(big, e_big).source
    assert 0.5 <= np.abs(a).max() < 1
    assert np.array_equal(a, b)
    assert np.array_equal(np.ldexp(b, e_big), big.source)


@pytest.mark.parametrize("method", METHODS)
def test_no_emission_is_still_no_emission(tmp_path, method):
    path = _scene(tmp_path, 0.0)
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=1.0)
    ff = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    sol = diffrad.solve(patches, ff, method=method)
    assert sol.status == "no_emission"
    assert np.all(sol.radiosity == 0)


def test_cli_defaults_scale_with_the_light(tmp_path, capsys):
    """``diffrad solve`` at its default solver and precision: per-shape B of report.json
    scales with the light, and so does the image (at the extremes, where float32 is tested)."""
    reports, images = {}, {}
    for factor in (1.0, *FACTORS):
        out = tmp_path / f"x{factor:g}"
        render = factor in (1.0, 1e-30, 1e30)
        code, _, err = _run(capsys, "solve", _scene(tmp_path, factor), "--out", str(out), *FAST,
                            *(["--spp", "4"] if render else ["--no-render"]))  # fmt: skip
        assert code == 0, (factor, err)
        reports[factor] = json.loads((out / "report.json").read_text())
        if render:
            images[factor] = read_exr(str(out / "radiosity.exr"))
    base = reports[1.0]["groups"]
    for factor in FACTORS:
        report = reports[factor]
        assert report["solver"]["status"] == "converged"
        assert report["solver"]["method"] == reports[1.0]["solver"]["method"]
        for shape, group in base.items():
            ratio = np.array(report["groups"][shape]["radiosity"]) / (
                factor * np.array(group["radiosity"])
            )
            np.testing.assert_allclose(
                ratio, 1.0, rtol=0, atol=RTOL, err_msg=f"{shape} x {factor:g}"
            )
    for factor in (1e-30, 1e30):
        image = images[factor]
        assert np.all(np.isfinite(image))
        # The render is linear in B and in the emitters' radiance, in float32: rounding, and
        # at 1e-30 pixels below float32's smallest normal (1.2e-38: 1e-8 of the brightest
        # pixel there) flush to 0, both far below RTOL of the brightest pixel.
        peak = images[1.0].max()
        assert np.abs(image / factor - images[1.0]).max() <= RTOL * peak
