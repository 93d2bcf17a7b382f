"""``--skip-glossy`` (issue 29): the fit's camera models show a split (glossy) patch's diffuse
lobe only, not what its coating reflects; on the living room that made a fit of the sky from
the room's pixels 25-38% high. ``glossy_free_masks`` leaves out the pixels that show a split
patch, directly or through specular objects.

Scene: a diffuse plate and a rough-plastic plate side by side under a constant sky (id
"sky"), seen from above beside the sky; coarse patches and few rays (the fit is checked
against its own model, with the glossy pixels made wrong on purpose)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffrad
from diffrad._cli import main
from diffrad._core._imageio import write_exr
from diffrad._inverse._problem import glossy_free_masks, patch_images

SKY = np.array([1.4, 0.9, 0.6])  # the true strength
GLOSS = 3.0  # the factor the "coating" puts on the glossy pixels of the target


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("glossy")
    body = (
        '<shape type="rectangle" id="matte"><transform name="to_world"><scale value="0.45"/>'
        '<translate x="-0.5"/></transform><bsdf type="diffuse">'
        '<rgb name="reflectance" value="0.6, 0.5, 0.4"/></bsdf></shape>'
        '<shape type="rectangle" id="glossy"><transform name="to_world"><scale value="0.45"/>'
        '<translate x="0.5"/></transform><bsdf type="roughplastic">'
        '<rgb name="diffuse_reflectance" value="0.3, 0.5, 0.6"/>'
        '<float name="alpha" value="0.2"/></bsdf></shape>'
        '<emitter type="constant" id="sky"><rgb name="radiance" value="1"/></emitter>'
        '<sensor type="perspective"><float name="fov" value="60"/><transform name="to_world">'
        '<lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>'
        '<film type="hdrfilm"><integer name="width" value="32"/><integer name="height" '
        'value="20"/></film><sampler type="independent"><integer name="sample_count" '
        'value="4"/></sampler></sensor>'
    )
    path = tmp / "scene.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


@pytest.fixture(scope="module")
def problem(scene_path):
    return diffrad.fit_problem(diffrad.load_scene(scene_path), max_edge=0.3, rays=64)


def _target(problem, mask):
    """The model image at the true strength (everything is lit by the sky: the image is
    linear in it, sky seen included), its glossy pixels times GLOSS."""
    _, (image,) = patch_images(problem, problem.patches, solve_tol=1e-13)
    target = SKY * image
    return np.where(mask[..., None] > 0, target, GLOSS * target)


def test_the_mask_leaves_out_the_glossy_plate(problem):
    (mask,) = glossy_free_masks(problem)
    assert mask.shape == (20, 32) and set(np.unique(mask)) <= {0.0, 1.0}
    # The camera at height 2 with 60 degrees across 32 pixels: the plates (x in -0.95..-0.05
    # and 0.05..0.95) lie left and right of the middle column; the glossy one is the image's
    # right half (Mitsuba's camera looks down -z with +y up: +x is to the right).
    assert mask[10, 24] == 0 and mask[10, 8] == 1  # the plates' middles
    assert mask[0, 0] == 1  # the sky, in a corner
    # Every pixel of the left half but the three columns the film's gaussian (radius 2 px)
    # reaches from the glossy plate (0.072 units per pixel; the plates' gap is 0.1 wide).
    left, right = mask[:, :13], mask[:, 16:]
    assert left.all() and 0.3 < 1 - right.mean() < 0.9


def test_skip_glossy_recovers_the_sky_that_glossy_pixels_bias(problem, scene_path, tmp_path):
    (mask,) = glossy_free_masks(problem)
    target = _target(problem, mask)
    path = tmp_path / "target.exr"
    write_exr(str(path), target.astype(np.float32))
    values = {}
    for skip in (False, True):
        out = tmp_path / f"fit_{skip}"
        argv = ["fit", scene_path, "--target", str(path), "--fit", "emitter:sky", "--out",
                str(out), "--max-edge", "0.3", "--rays", "64", "--quiet"]  # fmt: skip
        assert main(argv + (["--skip-glossy"] if skip else [])) == 0
        report = json.loads((out / "fit.json").read_text())
        (entry,) = report["parameters"]
        values[skip] = np.array(entry["value"])
        assert report["skip_glossy"] is skip
        assert report["pixels_fitted"] == [int(mask.sum()) if skip else mask.size]
    # Without the mask the glossy pixels, GLOSS = 3 times too bright, pull the strength up
    # by far more than the fit's precision (they are a third of the lit pixels) ...
    assert np.all(values[False] / SKY - 1 > 0.05), values[False]
    # ... with it the target is the model's at the true strength: the strengths are linear
    # unknowns, so they come back to the float32 target's rounding (2^-24 relative) and the
    # solves' tolerance, 1e-6 with margin.
    np.testing.assert_allclose(values[True], SKY, rtol=1e-6)
