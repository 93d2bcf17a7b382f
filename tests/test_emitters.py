"""One place for each light (issue 28): ``_scene._emitters.classify`` tells Mitsuba's emitters
apart, and ``Patches.sources`` holds what lighting determines, apart from the mesh."""

from __future__ import annotations

import collections
import dataclasses
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._cache import cache_inputs, inputs_key
from diffrad._patches._mesh import Patches
from diffrad._patches._sources import Sources
from diffrad._scene._emitters import BITMAP, classify, environments, kind_of
from diffrad._solvers._saved import load_solution, save_solution

ROOT = Path(__file__).resolve().parent.parent
REAL = Path("/work/shared/real-scenes")
SCENE_FILES = sorted((ROOT / "scenes").glob("*.xml")) + sorted(REAL.glob("*/scene.xml"))

# What each plugin is, written out here rather than read from the module: (delta,
# environment, infinite, area, the XML property of its strength).
EXPECTED = {
    "area": (False, False, False, True, "radiance"),
    "point": (True, False, False, False, "intensity"),
    "spot": (True, False, False, False, "intensity"),
    "directional": (True, False, True, False, "irradiance"),
    "envmap": (False, True, True, False, BITMAP),
    "constant": (False, True, True, False, "radiance"),
    "sunsky": (False, True, True, False, None),
    # Surface and DeltaDirection: one direction only, traced like a directional light.
    "directionalarea": (True, False, False, False, None),
}


def _check(light, plugin: str) -> None:
    delta, environment, infinite, area, strength = EXPECTED[plugin]
    assert light.kind.plugin == (plugin if plugin != "directionalarea" else "")
    assert (light.delta, light.environment, light.infinite, light.area) == (
        delta, environment, infinite, area
    )  # fmt: skip
    assert light.traced is (not area)
    assert light.exact_at_pixel is (delta and not area)
    assert light.sky is (environment and not area)
    assert light.kind.strength == strength
    assert light.fittable is (strength is not None)


def _xml_emitter_types(path: Path) -> list[str]:
    """The ``type`` of every ``<emitter>`` of the file (read as text: Mitsuba's parser takes
    comments holding "--", which ElementTree refuses)."""
    text = re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)
    return re.findall(r"<emitter\s[^>]*?type=\"([^\"]+)\"", text)


def test_the_scenes_hold_the_kinds_they_declare():
    """The scenes of the repository and the real scenes hold area lights and an envmap."""
    kinds = collections.Counter(t for p in SCENE_FILES for t in _xml_emitter_types(p))
    assert kinds["area"] >= 10
    if (REAL / "living-room" / "scene.xml").exists():
        assert kinds["envmap"] == 1


@pytest.mark.filterwarnings("ignore")  # (the real scenes' skipped shapes and masks)
@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_emitter_of_the_scenes_is_classified_as_its_plugin(path):
    """Loaded by diffrad's loader, each emitter is classified as the plugin its XML names, and
    the loader's non-area emitters (``Scene.lights``) are exactly those classify traces."""
    scene = diffrad.load_scene(str(path))
    emitters = list(scene.mi_scene.emitters())
    lights = [classify(e) for e in emitters]
    declared = _xml_emitter_types(path)
    assert sorted(light.kind.plugin for light in lights) == sorted(declared)
    for light in lights:
        _check(light, light.kind.plugin)
    traced = [e for e, light in zip(emitters, lights, strict=True) if light.traced]
    assert [e.id() for e in scene.lights] == [e.id() for e in traced]
    assert environments(scene.lights) == [
        k for k, e in enumerate(scene.lights) if e.is_environment()
    ]


def _look_at():
    return mi.ScalarTransform4f().look_at([0, 0, 2], [0, 0, 0], [0, 1, 0])


def _emitter(plugin: str):
    """A Mitsuba emitter of ``plugin``, built with ``mi.load_dict``."""
    if plugin in ("area", "directionalarea"):
        scene = mi.load_dict(
            {"type": "scene", "r": {"type": "rectangle", "emitter": {"type": plugin}}}
        )
        return scene.emitters()[0], scene  # (the scene owns the shape the emitter holds)
    spec = {
        "point": {"position": [0.0, 0.0, 1.0]},
        "spot": {"to_world": _look_at()},
        "directional": {"direction": [0.0, 0.0, -1.0]},
        "envmap": {"bitmap": mi.Bitmap(np.ones((4, 8, 3), dtype=np.float32))},
        "constant": {},
        "sunsky": {},
    }[plugin]
    return mi.load_dict({"type": plugin, **spec}), None


@pytest.mark.parametrize("plugin", sorted(EXPECTED))
def test_an_emitter_built_by_load_dict_is_classified(plugin):
    emitter, _owner = _emitter(plugin)
    _check(classify(emitter), plugin)
    # The XML type names the kind where Mitsuba's class would not (and must agree with it).
    if plugin != "directionalarea":
        assert classify(emitter, plugin) == classify(emitter)


def test_a_plugin_outside_the_table_is_classified_by_its_flags_and_cannot_be_fitted():
    light = classify(_emitter("point")[0], "projector")
    assert light.kind == kind_of("projector") and light.kind.strength is None
    assert light.delta and light.traced and not light.fittable
    assert kind_of("spot").strength == "intensity" and kind_of("envmap").strength == BITMAP


def test_fitted_xml_writes_strengths_as_the_kinds_say(tmp_path):
    from diffrad._cli._fitted_xml import FittedScene

    path = tmp_path / "scene.xml"
    path.write_text(
        '<scene version="3.0.0"><emitter type="spot" id="s">'
        '<rgb name="intensity" value="2"/></emitter><emitter type="sunsky" id="sky"/>'
        '<shape type="rectangle" id="r"/></scene>'
    )
    fitted = FittedScene(str(path))
    fitted.scale_emitter("s", [1.0, 2.0, 3.0])
    fitted.write(str(tmp_path / "fitted.xml"))
    spot = ET.parse(tmp_path / "fitted.xml").getroot().find("emitter[@id='s']")
    assert [c.get("name") for c in spot] == ["intensity"]
    assert [float(v) for v in spot[0].get("value").split(",")] == [2.0, 4.0, 6.0]
    # A sunsky is scaled by its parts, one float each (issue 29): not by an RGB factor.
    assert fitted.emitter_type("sky") == "sunsky"
    with pytest.raises(diffrad.DiffradError, match="scale sky.sun, sky.sky"):
        fitted.scale_emitter("sky", [1.0, 2.0, 3.0])
    with pytest.raises(diffrad.DiffradError, match="sun_scale is one number"):
        fitted.scale_emitter("sky.sun", [1.0, 2.0, 3.0])
    fitted.scale_emitter("sky.sun", [0.5, 0.5, 0.5])
    fitted.write(str(tmp_path / "fitted.xml"))
    sky = ET.parse(tmp_path / "fitted.xml").getroot().find("emitter[@id='sky']")
    assert [(c.tag, c.get("name"), c.get("value")) for c in sky] == [("float", "sun_scale", "0.5")]


# Sources and the mesh -------------------------------------------------------------------

POINT_LIT = (
    '<scene version="3.0.0"><shape type="rectangle" id="floor">'
    '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf></shape>'
    '<shape type="rectangle" id="lamp"><transform name="to_world"><scale value="0.2"/>'
    '<rotate x="1" angle="180"/><translate z="1.5"/></transform>'
    '<emitter type="area"><rgb name="radiance" value="3"/></emitter></shape>'
    '<emitter type="point" id="bulb"><point name="position" x="0.2" y="0" z="0.8"/>'
    '<rgb name="intensity" value="2"/></emitter>'
    '<emitter type="constant" id="sky"><rgb name="radiance" value="0.1"/></emitter></scene>'
)

MESH_FIELDS = [f.name for f in dataclasses.fields(Patches) if f.name != "sources"]


@pytest.fixture(scope="module")
def lit(tmp_path_factory):
    """(patches, the same patches with their direct light traced) of a floor under an area
    light, a point light and a constant sky."""
    path = tmp_path_factory.mktemp("lit") / "scene.xml"
    path.write_text(POINT_LIT)
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.5)
    traced = diffrad.compute_direct_light(patches, samples=16, show_progress=False)
    return patches, traced


def _key(patches) -> str:
    return inputs_key(cache_inputs(patches, "raytrace", {"rays": 16, "seed": 0}))


def _same_mesh(a, b) -> bool:
    return all(getattr(a, name) is getattr(b, name) for name in MESH_FIELDS)


def test_tracing_the_direct_light_changes_the_sources_only(lit):
    patches, traced = lit
    assert patches.sources.irradiance is None and patches.sources.sky_guide is None
    assert [classify(e).kind.plugin for e in patches.sources.lights] == ["point", "constant"]
    assert traced.sources is not patches.sources
    assert traced.sources.irradiance.shape == (patches.n, 3)
    assert traced.sources.light_irradiance.shape == (2, patches.n, 3)
    assert traced.sources.sky_guide is not None  # one environment: its guide
    assert traced.sources.emission is patches.sources.emission
    assert _same_mesh(patches, traced)
    assert _key(traced) == _key(patches)
    np.testing.assert_array_equal(
        traced.source, patches.emission + patches.reflectance * traced.irradiance
    )
    np.testing.assert_array_equal(traced.source, traced.sources.rhs(traced.reflectance))


def test_relit_patches_keep_the_mesh_and_the_form_factor_key(lit):
    _, patches = lit
    brighter = patches.emission * 2.0
    relit = [
        patches.with_sources(emission=brighter),
        dataclasses.replace(patches, sources=patches.sources.replace(emission=brighter)),
        dataclasses.replace(patches, emission=brighter),  # the fields that moved, as keywords
    ]
    for p in relit:
        assert p.emission is brighter and p.sources.emission is brighter
        assert p.lights is patches.lights and p.irradiance is patches.irradiance
        assert p.sky_guide is patches.sky_guide
        assert _same_mesh(patches, p)
        assert _key(p) == _key(patches)
    dark = patches.with_sources(irradiance=None, light_irradiance=None, sky_guide=None)
    np.testing.assert_array_equal(dark.source, patches.emission)


def test_the_form_factor_key_follows_the_geometry(lit):
    """(The key the tests above compare can change: with the mesh.)"""
    _, patches = lit
    moved = dataclasses.replace(patches, vertices=patches.vertices + [0.0, 0.0, 1e-3])
    assert _key(moved) != _key(patches)
    assert not _same_mesh(patches, moved)


def test_patches_are_built_from_sources_or_from_the_fields_that_moved(lit):
    _, patches = lit
    mesh = {name: getattr(patches, name) for name in MESH_FIELDS}
    sources = Sources(emission=patches.emission, lights=patches.lights)
    a = Patches(**mesh, sources=sources)
    b = Patches(**mesh, emission=patches.emission, lights=patches.lights)
    assert a.sources is sources and b.sources.emission is patches.emission
    assert b.lights is patches.lights and b.irradiance is None
    with pytest.raises(TypeError):
        Patches(**mesh)  # no light at all: E is required
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.sources = sources


def test_a_saved_solution_keeps_its_sources(tmp_path, cornell_path):
    """The sources' arrays are stored under their own names; the mesh's beside them."""
    patches = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=0.5)
    patches = patches.with_sources(irradiance=np.full((patches.n, 3), 0.25))
    radiosity = np.ones((patches.n, 3))
    save_solution(str(tmp_path / "solution.npz"), patches, radiosity, scene_path=cornell_path)
    with np.load(tmp_path / "solution.npz") as data:
        assert "emission" in data and "irradiance" in data and "sources" not in data
    loaded, _, _ = load_solution(str(tmp_path))
    np.testing.assert_array_equal(loaded.emission, patches.emission)
    np.testing.assert_array_equal(loaded.irradiance, patches.irradiance)
    assert loaded.light_irradiance is None and loaded.lights == ()
    np.testing.assert_array_equal(loaded.vertices, patches.vertices)
