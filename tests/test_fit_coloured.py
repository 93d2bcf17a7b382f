"""The fit's camera weights through a coloured specular chain (issue 29: the living room's
brushed steel, a rough conductor of coloured eta and k, stopped ``diffrad fit`` with "the
camera weights of diffrad fit carries grey weights only")."""

from __future__ import annotations

import numpy as np
import pytest

import diffrad
from diffrad._core._imageio import write_exr
from diffrad._render._camera import camera_weights


def _gold_mirror_scene(tmp_path) -> str:
    """A gold mirror filling the view, which shows a wall behind the camera with a coloured
    checkerboard reflectance; a small grey plate in front of the mirror is seen directly."""
    i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    even = ((i + j) % 2 == 0)[..., None]
    tex = np.where(even, np.float32((0.2, 0.7, 0.5)), np.float32((0.8, 0.3, 0.5)))
    write_exr(str(tmp_path / "checker.exr"), tex.astype(np.float32))
    xml = (
        '<scene version="3.0.0">'
        '<shape type="rectangle" id="mirror"><bsdf type="conductor"><string name="material" '
        'value="Au"/></bsdf></shape>'
        '<shape type="rectangle" id="wall"><bsdf type="diffuse"><texture type="bitmap" '
        'name="reflectance"><string name="filename" value="checker.exr"/><string '
        'name="filter_type" value="nearest"/><boolean name="raw" value="true"/></texture>'
        '</bsdf><transform name="to_world"><scale value="4"/><rotate x="1" angle="180"/>'
        '<translate z="3"/></transform></shape>'
        '<shape type="rectangle" id="plate"><bsdf type="diffuse"/><transform name="to_world">'
        '<scale value="0.15"/><translate z="1"/></transform></shape>'
        '<sensor type="perspective"><float name="fov" value="30"/><transform name="to_world">'
        '<lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>'
        '<sampler type="independent"><integer name="sample_count" value="8"/></sampler>'
        '<film type="hdrfilm"><integer name="width" value="24"/><integer name="height" '
        'value="24"/></film></sensor></scene>'
    )
    path = tmp_path / "gold.xml"
    path.write_text(xml)
    return str(path)


@pytest.mark.parametrize("smooth", [True, False])
def test_camera_weights_through_a_coloured_mirror_reproduce_the_render(tmp_path, smooth):
    scene = diffrad.load_scene(_gold_mirror_scene(tmp_path))
    patches = diffrad.make_patches(scene, max_edge=1.0)
    P = camera_weights(patches, scene.mi_scene, smooth=smooth, seed=5)
    assert P.pixel_tint is not None
    rng = np.random.default_rng(3)
    for b in (np.ones((patches.n, 3)), rng.uniform(0.1, 1.0, size=(patches.n, 3))):
        img = diffrad.render(patches, b, scene.mi_scene, smooth=smooth, seed=5,
                             eye_pass="diffrad", show_progress=False)  # fmt: skip
        # As tests/test_specular.py's glass-and-mirror check: the render's float32 sums of at
        # most 8 x 25 filtered samples per pixel (gamma_200 = 1.2e-5) and a float32 product
        # by the chain's weight, here also by the texture's factor: rtol 1e-4 with margin.
        np.testing.assert_allclose(P.image(b), img, rtol=1e-4, atol=1e-7)
    # ... a real constraint: under grey radiosity the pixels through the mirror take gold's
    # colour (R / B of its Fresnel reflectance about 2.5 at normal incidence, times the
    # checker's R / B of 0.4 or 1.6), which grey weights (the channels' mean) cannot show;
    # the plate seen directly stays grey.
    grey = P.image(np.ones((patches.n, 3)))
    ratio = grey[..., 0] / np.maximum(grey[..., 2], 1e-12)
    assert ratio.max() > 2.0 and ratio.min() < 1.5
    assert np.any(np.abs(ratio - 1) < 1e-5)  # the grey plate, seen directly
