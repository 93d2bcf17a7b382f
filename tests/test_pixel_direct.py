"""The emitters' direct light drawn at the pixel (``_render._pixel_direct``): unbiased against
Mitsuba's path tracer where per-patch direct light is not, and the patch view where it is off."""

from __future__ import annotations

import dataclasses

import mitsuba as mi
import numpy as np
import pytest
from pt_bias import squared_bias

import diffrad
from diffrad._render._pixel_direct import drawn_lights

# A plate under a point light and a directional light, with a black square above it: the plate
# sees nothing but the lights and the black square, so its radiance is rho H(x) / pi exactly
# and only the direct light can be wrong. Its shadows cross the plate's 0.5-wide patches.
SHADOWED_PLATE = """<scene version="3.0.0">
<integrator type="path"><integer name="max_depth" value="-1"/></integrator>
<shape type="rectangle" id="plate">
  <bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf></shape>
<shape type="rectangle" id="occluder">
  <transform name="to_world"><scale value="0.3"/><translate z="0.4"/></transform>
  <bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf></shape>
<emitter type="point"><point name="position" x="0.2" y="0.1" z="1.2"/>
  <rgb name="intensity" value="3"/></emitter>
<emitter type="directional"><vector name="direction" x="-0.3" y="0.2" z="-1"/>
  <rgb name="irradiance" value="1"/></emitter>
<sensor type="perspective"><float name="fov" value="50"/>
  <transform name="to_world"><lookat origin="0.5, -2.2, 2.5" target="0, 0, 0" up="0, 0, 1"/>
  </transform>
  <film type="hdrfilm"><integer name="width" value="48"/><integer name="height" value="40"/>
    <rfilter type="box"/></film>
  <sampler type="independent"><integer name="sample_count" value="4"/></sampler></sensor>
</scene>"""


def _black(sx, sy, x, y, z):
    return (f'<shape type="rectangle"><transform name="to_world"><scale x="{sx}" y="{sy}"/>'
            f'<translate x="{x}" y="{y}" z="{z}"/></transform>'
            '<bsdf type="twosided"><bsdf type="diffuse"><rgb name="reflectance" value="0"/>'
            "</bsdf></bsdf></shape>")  # fmt: skip


# The plate in a black box of height 1 whose roof has a 0.6 x 0.4 window, under a uniform sky:
# the plate's radiance is rho / pi times the sky it sees through the window, so most sky
# samples by luminance (uniform) end on the box; walls are rotated rectangles.
_WALL = ('<shape type="rectangle"><transform name="to_world"><rotate x="1" angle="90"/>'
         '<translate z="0.5"/><scale z="1"/><rotate z="1" angle="{a}"/>'
         '<translate x="{x}" y="{y}"/></transform><bsdf type="twosided"><bsdf type="diffuse">'
         '<rgb name="reflectance" value="0"/></bsdf></bsdf></shape>')  # fmt: skip
WINDOWED_PLATE = (
    SHADOWED_PLATE.split("<shape")[0]
    + '<shape type="rectangle" id="plate">'
    '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf></shape>'
    + _black(0.35, 1, -0.65, 0, 1) + _black(0.35, 1, 0.65, 0, 1)
    + _black(0.3, 0.4, 0, -0.6, 1) + _black(0.3, 0.4, 0, 0.6, 1)
    + "".join(_WALL.format(a=a, x=x, y=y) for a, x, y in
              ((0, 0, 1), (180, 0, -1), (90, -1, 0), (270, 1, 0)))
    + '<emitter type="constant"><rgb name="radiance" value="1"/></emitter>'
    + SHADOWED_PLATE[SHADOWED_PLATE.index("<sensor"):]
    .replace("0.5, -2.2, 2.5", "0.1, -0.95, 0.95")
    .replace('value="50"', 'value="70"')
)  # fmt: skip


def _setup(path, text, samples):
    path.write_text(text)
    scene = diffrad.load_scene(str(path))
    patches = diffrad.compute_direct_light(
        diffrad.make_patches(scene, max_edge=0.5), samples=samples, show_progress=False
    )
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    B = diffrad.solve(patches, ff, method="direct").radiosity
    mi_scene = mi.load_file(str(path), optimize=False)
    pt = [np.asarray(mi.render(mi_scene, spp=1024, seed=s), dtype=np.float64) for s in (1, 2)]
    return scene, patches, B, pt


@pytest.fixture(scope="module")
def shadowed(tmp_path_factory):
    path = tmp_path_factory.mktemp("pixel_direct") / "scene.xml"
    return _setup(path, SHADOWED_PLATE, samples=1024)


def _renders(scene, patches, B, direct, **view):
    return [np.asarray(diffrad.render(patches, B, scene.mi_scene, seed=s, direct=direct,
                                      show_progress=False, **view), dtype=np.float64)
            for s in (0, 1 << 10)]  # fmt: skip


@pytest.mark.parametrize("final_gather", [0, 2])
def test_direct_light_at_the_pixel_matches_the_path_tracer(shadowed, final_gather):
    """Squared bias per pixel, estimated with both images' noise subtracted (two independent
    renders of each; box filter: pixels independent), within 4 standard errors of zero; the
    per-patch view fails the same test. ``final_gather`` 2 takes diffrad's eye pass (gather
    rays, here onto the black square only), 0 the plain patch view's integrator."""
    scene, patches, B, (a1, a2) = shadowed
    assert drawn_lights(patches, "auto") == [0, 1]  # both delta lights
    view = {"spp": 256, "final_gather": final_gather}
    bias2, se = squared_bias(*_renders(scene, patches, B, "auto", **view), a1, a2)
    assert abs(bias2) <= 4 * se, (bias2, se)
    patch_bias2, patch_se = squared_bias(*_renders(scene, patches, B, "patch", **view), a1, a2)
    assert patch_bias2 > 4 * patch_se, (patch_bias2, patch_se)  # fails the same test


def test_sky_through_a_window_at_the_pixel_matches_the_path_tracer(tmp_path):
    """The sky drawn at the pixel by the patches' sky guide (resampled importance sampling)
    is unbiased: the same test as above, on the plate lit through a window in a black box.
    Measured: squared bias -9e-3 +- 9e-3 relative (patch view 1.5e-2 +- 2e-3), and the
    guide's noise a third of luminance sampling's (image variance 0.049 against 0.153)."""
    scene, patches, B, (a1, a2) = _setup(tmp_path / "scene.xml", WINDOWED_PLATE, samples=1024)
    assert patches.sky_guide is not None
    # auto draws the guided sky from SKY_PIXEL_SPP spp on; pixel always.
    assert drawn_lights(patches, "auto", spp=256) == [] and drawn_lights(patches, "auto") == [0]
    assert drawn_lights(patches, "pixel", spp=256) == [0]
    bias2, se = squared_bias(*_renders(scene, patches, B, "pixel", spp=256), a1, a2)
    assert abs(bias2) <= 4 * se, (bias2, se)
    patch_bias2, patch_se = squared_bias(*_renders(scene, patches, B, "patch", spp=256), a1, a2)
    assert patch_bias2 > 4 * patch_se, (patch_bias2, patch_se)
    # Without the guide the sky is sampled by its luminance: unbiased too, three times noisier.
    plain = _renders(scene, dataclasses.replace(patches, sky_guide=None), B, "pixel", spp=256)
    guided = _renders(scene, patches, B, "pixel", spp=256)
    var = [float(np.mean((i[0] - i[1]) ** 2)) for i in (plain, guided)]
    assert var[1] < 0.5 * var[0], var


def test_pixel_direct_is_the_patch_view_where_light_is_uniform(tmp_path):
    """Under a directional light alone, every point of an unoccluded plate gets the same
    irradiance: f(x) - f(y) is 0 for every sample, so both views agree to float32 rounding."""
    path = tmp_path / "scene.xml"
    text = SHADOWED_PLATE.replace('value="0.3"/><translate z="0.4"/>', 'value="0.3"/>'
                                  '<translate z="-3"/>')  # fmt: skip
    text = text.replace('<emitter type="point">', "<!--").replace(
        '<rgb name="intensity" value="3"/></emitter>', "-->"
    )
    path.write_text(text)
    scene = diffrad.load_scene(str(path))
    patches = diffrad.compute_direct_light(
        diffrad.make_patches(scene, max_edge=0.5), samples=4, show_progress=False
    )
    B = patches.source  # nothing reflects back: B = rho H
    images = [diffrad.render(patches, B, scene.mi_scene, spp=4, direct=d, show_progress=False)
              for d in ("pixel", "patch")]  # fmt: skip
    # rho H = 0.5 cos(theta) (direction (-0.3, 0.2, -1)); float32 sums: ~1e-7 relative.
    np.testing.assert_allclose(images[0], images[1], rtol=1e-5, atol=1e-7)
    assert images[0].max() > 0.1


def test_direct_option_is_checked(shadowed):
    scene, patches, B, _ = shadowed
    with pytest.raises(diffrad.DiffradError, match="--direct 'sharp'"):
        diffrad.render(patches, B, scene.mi_scene, direct="sharp", show_progress=False)


def test_auto_draws_delta_lights_and_a_guided_sky(tmp_path):
    path = tmp_path / "scene.xml"
    path.write_text(SHADOWED_PLATE.replace(
        "</scene>", '<emitter type="constant"><rgb name="radiance" value="0.5"/></emitter></scene>'
    ))  # fmt: skip
    patches = diffrad.compute_direct_light(
        diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.5), samples=16,
        show_progress=False,
    )  # fmt: skip
    sky = [e.is_environment() for e in patches.lights]
    assert sum(sky) == 1 and patches.sky_guide is not None
    assert drawn_lights(patches, "auto") == [0, 1, 2]
    unguided = dataclasses.replace(patches, sky_guide=None)
    assert drawn_lights(unguided, "auto") == [k for k in range(3) if not sky[k]]
    assert drawn_lights(unguided, "pixel") == [0, 1, 2]
    assert drawn_lights(patches, "patch") == []
    # The per-emitter parts are the shadow rays' share of H: here all of it (no glass).
    np.testing.assert_allclose(patches.light_irradiance.sum(axis=0), patches.irradiance)
    # The guide is a share of light per bin: in [0, 1] (float64 sums of a subset of the
    # same positive terms, then float32: rounding only).
    assert patches.sky_guide.min() >= 0 and patches.sky_guide.max() <= 1 + 1e-6
