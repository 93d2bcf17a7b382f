"""Split BSDFs' coatings (a rough plastic's gloss) carry light both ways, checked against
Mitsuba's path tracer on the same file (issue 12): the sky they reflect onto the patches
(direct light) and what diffrad's eye pass shows in them."""

from __future__ import annotations

import math

import numpy as np
import pytest

import diffrad
from diffrad._formfactors._direct import direct_irradiance

SKY = '<emitter type="constant"><rgb name="radiance" value="1"/></emitter>'
# A 4 x 4 rough plastic floor whose diffuse lobe is black: only its coating reflects.
FLOOR = (
    '<shape type="rectangle" id="floor"><transform name="to_world"><scale value="2"/>'
    '</transform><bsdf type="roughplastic"><float name="alpha" value="0.2"/>'
    '<rgb name="diffuse_reflectance" value="0"/></bsdf></shape>'
)
METER = (
    '<sensor type="irradiancemeter"><film type="hdrfilm"><integer name="width" value="1"/>'
    '<integer name="height" value="1"/><rfilter type="box"/></film><sampler type="independent">'
    '<integer name="sample_count" value="65536"/></sampler></sensor>'
)


def _scene(tmp_path, name: str, body: str) -> str:
    path = tmp_path / name
    path.write_text(f'<scene version="3.0.0"><integrator type="path"/>{body}</scene>')
    return str(path)


def _mean_se(values) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v)))


def _solved_means(scene, **render_options):
    """(ours, truth): the image means and their standard errors of diffrad's render (16 light
    samples and rays, 64 spp) and of the path tracer, four independent renders each."""
    patches = diffrad.compute_direct_light(
        diffrad.make_patches(scene, max_edge=0.5), samples=16, show_progress=False
    )
    ff = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    B = diffrad.solve(patches, ff).radiosity
    ours = _mean_se(
        [float(diffrad.render(patches, B, scene.mi_scene, spp=64, seed=k, show_progress=False,
                              **render_options).mean()) for k in range(4)]
    )  # fmt: skip
    truth = _mean_se(
        [float(diffrad.render_reference(scene.mi_scene, spp=64, seed=100 + k,
                                        show_progress=False).mean()) for k in range(4)]
    )  # fmt: skip
    return ours, truth


def test_sky_reflected_by_a_coating_reaches_the_patches(tmp_path):
    """A black plate 0.5 over the floor, facing it: its irradiance is the sky seen past the
    floor's edges (shadow rays) plus the sky the floor's coating reflects up, which no shadow
    ray finds (before the fix: 0.157, about half of it). Truth: Mitsuba's irradiance meter on
    the plate (path tracer, unbounded depth; the plate is black, so nothing comes back)."""
    receiver = (
        '<shape type="rectangle" id="receiver"><transform name="to_world"><scale value="0.25"/>'
        '<rotate x="1" angle="180"/><translate z="0.5"/></transform>'
        '<bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf>{meter}</shape>'
    )
    ours_path = _scene(tmp_path, "ours.xml", SKY + FLOOR + receiver.format(meter=""))
    patches = diffrad.make_patches(diffrad.load_scene(ours_path), max_edge=0.25)
    assert patches.glossy  # the floor is split: patches of its (black) diffuse lobe
    on = patches.shape == list(patches.shape_ids).index("receiver")
    area = patches.area[on]
    runs = 12
    ours = _mean_se(
        [float((direct_irradiance(patches, samples=256, seed=k, show_progress=False)[on]
                .mean(axis=1) * area).sum() / area.sum()) for k in range(runs)]
    )  # fmt: skip
    import mitsuba as mi

    meter = mi.load_file(_scene(tmp_path, "meter.xml", SKY + FLOOR + receiver.format(meter=METER)))
    truth = _mean_se([float(np.array(mi.render(meter, seed=k)).mean()) for k in range(runs)])
    assert truth[0] > 0.3  # the coating's part is about half of it
    # Five standard errors of the difference, each from the spread of independent runs.
    assert abs(ours[0] - truth[0]) <= 5 * math.hypot(ours[1], truth[1]), (ours, truth)


@pytest.mark.parametrize(
    ("eye_pass", "direct", "gather"),
    [("diffrad", "patch", 0), ("mitsuba", "patch", 0), ("diffrad", "pixel", 1)],
)
def test_eye_pass_shows_the_coating_as_the_path_tracer_does(tmp_path, eye_pass, direct, gather):
    """The floor seen obliquely under the sky, with an emitting wall it reflects: every pixel
    is its coating's reflection (its diffuse lobe is black), which both eye passes trace on
    the patches (the wall's B = E exactly) and the sky; the image mean must agree with
    Mitsuba's path tracer of the same file within five standard errors of the two estimates
    (each from four independent renders). With the sky drawn at the pixel (and a gather),
    coatings still reflect each patch's full B."""
    wall = (
        '<shape type="rectangle" id="wall"><transform name="to_world"><scale x="2" y="0.6"/>'
        '<rotate x="1" angle="90"/><translate y="1.5" z="0.6"/></transform>'
        '<bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf>'
        '<emitter type="area"><rgb name="radiance" value="3"/></emitter></shape>'
    )
    sensor = (
        '<sensor type="perspective"><float name="fov" value="30"/><transform name="to_world">'
        '<lookat origin="0, -2.2, 0.9" target="0, 0.3, 0" up="0, 0, 1"/></transform>'
        '<film type="hdrfilm"><integer name="width" value="32"/><integer name="height" '
        'value="24"/><rfilter type="box"/></film><sampler type="independent"><integer '
        'name="sample_count" value="64"/></sampler></sensor>'
    )
    path = _scene(tmp_path, "seen.xml", SKY + FLOOR + wall + sensor)
    scene = diffrad.load_scene(path)
    ours, truth = _solved_means(scene, eye_pass=eye_pass, direct=direct, final_gather=gather)
    assert truth[0] > 0.05
    assert abs(ours[0] - truth[0]) <= 5 * math.hypot(ours[1], truth[1]), (ours, truth)


def test_grazing_light_enters_a_plastic_lobe_by_its_angular_shape(tmp_path):
    """A rough plastic plate under a directional light 80 degrees off its normal: its diffuse
    lobe lets in 1 - F of grazing light, so the patch's direct light weighs g(mu) of the
    light's direction (``_formfactors._lobes``); taken as even it shows the plate 41% bright.
    The image mean (patches shown, with g of the view) must agree with the path tracer's
    within five standard errors of the two (four renders each) plus three standard errors of
    the g table (TABLE_SAMPLES: at most 0.5 / 64 of a(mu))."""
    from diffrad._formfactors._lobes import TABLE_SAMPLES

    plate = (
        '<shape type="rectangle" id="plate"><bsdf type="roughplastic"><float name="alpha" '
        'value="0.1"/><rgb name="diffuse_reflectance" value="0.5"/></bsdf></shape>'
        '<emitter type="directional"><vector name="direction" x="-0.985" y="0" z="-0.174"/>'
        '<rgb name="irradiance" value="5"/></emitter>'
    )
    sensor = (
        '<sensor type="perspective"><float name="fov" value="30"/><transform name="to_world">'
        '<lookat origin="0, -1, 4" target="0, 0, 0" up="0, 0, 1"/></transform>'
        '<film type="hdrfilm"><integer name="width" value="32"/><integer name="height" '
        'value="32"/><rfilter type="box"/></film><sampler type="independent"><integer '
        'name="sample_count" value="64"/></sampler></sensor>'
    )
    scene = diffrad.load_scene(_scene(tmp_path, "grazing.xml", plate + sensor))
    ours, truth = _solved_means(scene, direct="patch")
    table_se = 0.5 / math.sqrt(TABLE_SAMPLES) * truth[0]
    bound = 5 * math.hypot(ours[1], truth[1]) + 3 * table_se
    assert abs(ours[0] - truth[0]) <= bound, (ours, truth)


def test_a_plastic_lobe_sends_its_light_by_its_angular_shape(tmp_path):
    """A black plate standing on a smooth plastic floor lit from straight above: it sees the
    floor's diffuse lobe at every angle, whose radiance is B g(mu_o) / pi (the lobe's light
    leaves through the coating with weight 1 - F, like it enters). Its irradiance from the
    floor's patches (form-factor rays that weigh g where they reach the floor) must agree
    with Mitsuba's irradiance meter on the plate (path tracer) within five standard errors
    of the two (independent runs) plus three of the g table. The coating reflects the light
    straight up, along the plate: none of it reaches the plate. (Measured: 0.2978 against
    the meter's 0.2985 +- 0.0006; with the floor's lobe taken as even, 0.3197: 7% bright.)"""
    from diffrad._formfactors._lobes import TABLE_SAMPLES

    floor = (
        '<shape type="rectangle" id="floor"><transform name="to_world"><scale value="2"/>'
        '</transform><bsdf type="plastic"><rgb name="diffuse_reflectance" value="0.8"/>'
        "</bsdf></shape>"
        '<emitter type="directional"><vector name="direction" x="0" y="0" z="-1"/>'
        '<rgb name="irradiance" value="1"/></emitter>'
    )
    plate = (
        '<shape type="rectangle" id="plate"><transform name="to_world">'
        '<scale x="0.25" y="0.5"/><rotate y="1" angle="-90"/><translate z="0.3"/></transform>'
        '<bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf>{meter}</shape>'
    )
    ours_path = _scene(tmp_path, "ours.xml", floor + plate.format(meter=""))
    patches = diffrad.make_patches(diffrad.load_scene(ours_path), max_edge=0.25)
    assert patches.glossy
    on = patches.shape == list(patches.shape_ids).index("plate")
    assert np.all(patches.normal[on] @ [-1.0, 0.0, 0.0] > 0.999)  # it faces -x
    area = patches.area[on]
    runs = 8
    values = []
    for k in range(runs):
        lit = diffrad.compute_direct_light(patches, samples=64, seed=k, show_progress=False)
        ff = diffrad.compute_form_factors(lit, rays=4096, seed=k, show_progress=False)
        B = diffrad.solve(lit, ff).radiosity
        H = ff.dot(B)[on].mean(axis=1)  # the floor's light on the plate (no direct light)
        values.append(float((H * area).sum() / area.sum()))
    ours = _mean_se(values)
    import mitsuba as mi

    meter = mi.load_file(_scene(tmp_path, "meter.xml", floor + plate.format(meter=METER)))
    truth = _mean_se([float(np.array(mi.render(meter, seed=k)).mean()) for k in range(runs)])
    assert truth[0] > 0.1
    table_se = 0.5 / math.sqrt(TABLE_SAMPLES) * truth[0]
    bound = 5 * math.hypot(ours[1], truth[1]) + 3 * table_se
    assert abs(ours[0] - truth[0]) <= bound, (ours, truth)


def test_the_lobe_shape_of_a_nan_cosine_reads_no_memory(cornell_path):
    """A NaN cosine (the direction of an inactive sample) gathered g(mu) at index 0x80000000
    on AVX2 CPUs, 8 GiB off the table: a segfault on the living room's direct light. It is
    no lobe now (1), and finite cosines keep their values."""
    from pathlib import Path

    import mitsuba as mi

    from diffrad._formfactors._lobes import LobeShapes

    scene = diffrad.load_scene(str(Path(cornell_path).with_name("cornell_roughplastic.xml")))
    patches = diffrad.make_patches(scene, max_edge=0.5)
    lobes = LobeShapes(patches)
    split = int(np.nonzero(np.asarray(lobes.patch_slot) >= 0)[0][0])
    patch = mi.UInt32([split] * 4)
    g = np.asarray(lobes.of_patch(patch, mi.Float([float("nan"), 0.5, 0.5, 1.0])))
    assert g[0] == 1.0 and np.all(np.isfinite(g))
    alone = np.asarray(lobes.of_patch(mi.UInt32([split, split]), mi.Float([0.5, 1.0])))
    np.testing.assert_array_equal(g[2:], alone)  # the same table reads, the same values


def test_split_shapes_that_share_a_bsdf_share_its_lobe_table(tmp_path):
    """LobeShapes makes one table per distinct BSDF (a real scene's split shapes share a
    few); every shape must still read its own BSDF's table: three plates, two sharing one
    rough plastic by reference and one of another roughness, each against its own table."""
    from diffrad._formfactors._lobes import TABLE, LobeShapes, diffuse_shape

    plate = ('<shape type="rectangle" id="{id}"><transform name="to_world">'
             '<translate x="{x}"/></transform>{bsdf}</shape>')  # fmt: skip
    body = (
        '<bsdf type="roughplastic" id="shared"><float name="alpha" value="0.05"/></bsdf>'
        + plate.format(id="a", x=0, bsdf='<ref id="shared"/>')
        + plate.format(id="b", x=3, bsdf='<bsdf type="roughplastic">'
                       '<float name="alpha" value="0.6"/></bsdf>')
        + plate.format(id="c", x=6, bsdf='<ref id="shared"/>')
        + SKY
    )  # fmt: skip
    scene = diffrad.load_scene(_scene(tmp_path, "plates.xml", body))
    patches = diffrad.make_patches(scene, max_edge=1.0)
    assert len(patches.glossy) == 3 and len({id(b) for _, b in patches.glossy}) == 2
    lobes = LobeShapes(patches)
    table = np.asarray(lobes.table).reshape(-1, TABLE)
    slot = np.asarray(lobes.patch_slot)
    for k, b in patches.glossy:
        own = table[slot[np.flatnonzero(patches.shape == k)[0]]]
        # The same kernel on the same BSDF and seed: the same table to float32 rounding.
        np.testing.assert_allclose(own, diffuse_shape(b), rtol=1e-6)
    assert not np.allclose(table[0], table[1], rtol=1e-2)  # the two roughnesses differ
