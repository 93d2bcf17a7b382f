"""The gathered camera model of fits (``diffrad._render._gather_camera``): its flat view is
the camera weights, its direct table is Lambert's closed form (Howell B-3, and Monte Carlo
where the emitter crosses the horizon), and its image of an open scene agrees with
Mitsuba's path tracer to within the path tracer's own noise."""

from __future__ import annotations

import math

import howell
import mitsuba as mi
import numpy as np
import pytest
from pt_bias import squared_bias

import diffrad
from diffrad._formfactors._compute import compute_form_factors
from diffrad._formfactors._tracing import TraceScene
from diffrad._patches._mesh import make_patches
from diffrad._render._camera import camera_weights
from diffrad._render._gather_camera import _direct_table, gather_camera


def _load(tmp_path, body: str, name: str = "scene.xml"):
    path = tmp_path / name
    path.write_text(howell.scene_xml(body))
    return diffrad.load_scene(str(path))


def test_flat_view_of_the_groups_is_the_camera_weights(tmp_path, cornell_path):
    path = tmp_path / "cornell.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, size=24, spp=8))
    scene = diffrad.load_scene(str(path))
    patches = make_patches(scene, max_edge=0.5)
    gc = gather_camera(patches, scene.mi_scene, rays=2)
    cw = camera_weights(patches, scene.mi_scene, smooth=False)
    B = np.random.default_rng(0).random((patches.n, 3))
    a, b = cw.image(B), gc.flat.image(B)
    # The same float64 entries summed in another order: rounding only (~1e-16 relative).
    assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(a))
    # Each group's samples show one patch; every group with pixel weight has samples.
    assert np.all(gc.group_samples > 0)


@pytest.fixture(scope="module")
def plates(tmp_path_factory):
    """Howell's parallel plates, 1 x 0.6 at distance 0.5: plate 1 (z = 0, facing +z) looks
    at plate 2 (z = 0.5, facing -z), the emitter of the direct table."""
    a, b, c = 1.0, 0.6, 0.5
    scene = _load(tmp_path_factory.mktemp("plates"), howell.parallel_rectangles_xml(a, b, c))
    patches = make_patches(scene, max_edge=0.2)
    emit = (patches.shape == patches.shape_ids.index("2")) & (patches.patch_side > 0)
    return (a, b, c), patches, emit, TraceScene(patches, np.zeros(3))


def test_direct_table_is_howell_element_to_rectangle(plates):
    (a, b, c), patches, emit, trace = plates
    x0, y0 = np.array([-a / 2, 0.1, 0.45]), np.array([-b / 2, -0.2, 0.0])
    point = np.stack([x0, y0, np.zeros(3)], axis=1)
    normal = np.tile([0.0, 0.0, 1.0], (3, 1))
    D, _ = _direct_table(trace, patches, point, normal, emit, shadow_rays=2, seed=0)
    F = D.sum(axis=1)
    # Superposition of B-3 over the four rectangles that meet below the point.
    truth = [
        sum(
            howell.element_to_rectangle(w, h, c)
            for w in (a / 2 - x, a / 2 + x)
            for h in (b / 2 - y, b / 2 + y)
            if w > 0 and h > 0
        )
        for x, y in zip(x0, y0, strict=True)
    ]
    # Closed form against closed form, no occluder (every shadow ray free): float64 Lambert
    # on float32 scene vertices, ~1e-7 relative.
    np.testing.assert_allclose(F, truth, rtol=1e-6)
    # From behind the emitter (z > c) its back is seen: nothing.
    D, _ = _direct_table(trace, patches, np.array([[0.0, 0.0, 0.8]]), np.array([[0, 0, -1.0]]),
                         emit, shadow_rays=1, seed=0)  # fmt: skip
    assert D.sum() == 0.0


def test_direct_table_clips_the_emitter_to_the_horizon(plates):
    """A point whose tilted tangent plane cuts the emitter: Lambert on the clipped part
    against the fraction of cosine-distributed directions that hit the emitter."""
    (a, b, c), patches, emit, trace = plates
    tilt = math.radians(70.0)
    n = np.array([0.0, math.sin(tilt), math.cos(tilt)])
    x = np.array([0.1, 0.05, 0.0])
    D, _ = _direct_table(trace, patches, x[None], n[None], emit, shadow_rays=1, seed=0)
    rng = np.random.default_rng(3)
    N = 4_000_000
    u1, u2 = rng.random(N), rng.random(N)
    r, phi = np.sqrt(u1), 2 * math.pi * u2
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - u1)], axis=1)
    t1 = np.cross(n, [1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    d = local[:, :1] * t1 + local[:, 1:2] * t2 + local[:, 2:] * n
    up = d[:, 2] > 0
    s = np.where(up, (c - x[2]) / np.where(up, d[:, 2], 1.0), 0.0)
    hx, hy = x[0] + s * d[:, 0], x[1] + s * d[:, 1]
    hit = up & (np.abs(hx) <= a / 2) & (np.abs(hy) <= b / 2)
    F_mc = hit.mean()
    se = math.sqrt(F_mc * (1 - F_mc) / N)
    # The truth's own Monte-Carlo error: 5 standard errors (~3e-4 absolute).
    assert abs(D.sum() - F_mc) <= 5 * se
    assert 0.05 < F_mc < 0.5  # the case does cross the horizon: neither none nor all


LAMP = (
    '<shape type="rectangle" id="floor"><bsdf type="diffuse"><rgb name="reflectance" '
    'value="0.5"/></bsdf><transform name="to_world"><scale x="1.5" y="1.5"/></transform>'
    "</shape>"
    '<shape type="rectangle" id="lamp"><bsdf type="diffuse"><rgb name="reflectance" '
    'value="0"/></bsdf><emitter type="area"><rgb name="radiance" value="3"/></emitter>'
    '<transform name="to_world"><scale x="0.5" y="0.5"/><rotate x="1" angle="180"/>'
    '<translate x="0.4" z="1"/></transform></shape>'
    '<integrator type="path"><integer name="max_depth" value="-1"/></integrator>'
    '<sensor type="perspective"><float name="fov" value="30"/><transform name="to_world">'
    '<lookat origin="0, -1.0, 0.9" target="0, 0.2, 0" up="0, 0, 1"/></transform>'
    '<sampler type="independent"><integer name="sample_count" value="16"/></sampler>'
    '<film type="hdrfilm"><integer name="width" value="80"/><integer name="height" '
    'value="80"/><rfilter type="box"/></film></sensor>'
)


def test_gathered_image_of_a_lamp_over_a_floor_matches_the_path_tracer(tmp_path):
    """An open scene: the floor sees only the lamp (reflectance 0), so its radiance is the
    lamp's light in closed form and the model has no Monte-Carlo error; the box filter
    keeps pixels independent. Bias is tested against the path tracer's noise, estimated
    from two independent renders; the plain patch view fails the same test.

    The model evaluates the light once per group, at its samples' mean point: exact for a
    light that is linear across a pixel's footprint, second order in the footprint
    otherwise. Measured on this scene: squared bias 4e-5 (relative) at 40 x 40 pixels seen
    at 20 degrees, 1.6e-5 at 50 degrees, 6e-6 at 80 x 80 pixels (footprints halved: about
    the fourth of second order, within its noise). At 80 x 80 and 50 degrees it is below
    the test's resolution (4 standard errors, ~1.2e-5); pixels that show the floor's edge
    (part floor, part background) are left out.
    """
    scene = _load(tmp_path, LAMP)
    patches = make_patches(scene, max_edge=0.4)
    gc = gather_camera(patches, scene.mi_scene, rays=2)
    cw = camera_weights(patches, scene.mi_scene, smooth=True)
    ff = compute_form_factors(patches, rays=4096, seed=0)
    B = diffrad.solve(patches, ff, method="direct").radiosity
    model = gc.image(patches.emission, patches.reflectance, B, patches.irradiance)
    plain = cw.image(B)
    mi_scene = mi.load_file(str(tmp_path / "scene.xml"), optimize=False)
    a1, a2 = (np.asarray(mi.render(mi_scene, spp=1024, seed=s), dtype=np.float64)
              for s in (1, 2))  # fmt: skip
    bias2, se = squared_bias(model, model, a1, a2)  # the model has no noise of its own
    # Unbiased within 4 standard errors of the estimate (pixels independent: box filter).
    assert bias2 <= 4 * se, (bias2, se)
    plain_bias2, plain_se = squared_bias(plain, plain, a1, a2)
    assert plain_bias2 > 10 * plain_se  # the test can fail: the patch view's bias shows


def test_camera_weights_of_a_view_of_the_sky_alone(tmp_path):
    """A view in which no sample reaches a patch (the camera looks away from the one plate,
    into a constant sky) has an empty P, and its image is the sky: it raised IndexError
    while reducing zero entries."""
    xml = (
        '<scene version="3.0.0"><integrator type="path"/>'
        '<emitter type="constant"><rgb name="radiance" value="0.7"/></emitter>'
        '<shape type="rectangle" id="floor"><bsdf type="diffuse"/></shape>'
        '<sensor type="perspective"><transform name="to_world">'
        '<lookat origin="0,0,1" target="0,0,5" up="0,1,0"/></transform>'
        '<film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="6"/>'
        '</film><sampler type="independent"><integer name="sample_count" value="4"/></sampler>'
        "</sensor></scene>"
    )
    path = tmp_path / "sky.xml"
    path.write_text(xml)
    scene = diffrad.load_scene(str(path))
    patches = make_patches(scene, max_edge=1.0)
    weights = camera_weights(patches, scene.mi_scene, spp=4)
    assert weights.pixel_indptr[-1] == 0  # no entry: no sample met the plate
    image = weights.image(np.ones((patches.n, 3)))
    # Every sample sees the sky's 0.7 exactly (a constant emitter): float32 rounding only.
    np.testing.assert_allclose(image, 0.7, rtol=1e-6)
