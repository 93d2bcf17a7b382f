"""Scene loading and patch construction: shapes, ids, materials, refusals."""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad import DiffradError


def _write(tmp_path, body: str, name: str = "scene.xml") -> str:
    path = tmp_path / name
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


def test_cornell_ids_and_materials(cornell_path):
    scene = diffrad.load_scene(cornell_path)
    ids = [s.id for s in scene.shapes]
    # optimize=False keeps all nine shapes apart even though seven share the white BSDF.
    assert ids == [
        "light", "floor", "ceiling", "back", "green-wall", "red-wall", "small-box", "large-box",
    ]  # fmt: skip
    patches = diffrad.make_patches(scene)
    assert 1000 <= patches.n <= 10000  # "a few thousand" at the default max edge
    white = np.array([0.885809, 0.698859, 0.666422])
    floor = patches.shape == ids.index("floor")
    # Constant textures are averaged over 16 points: exact up to float32 conversion.
    np.testing.assert_allclose(
        patches.reflectance[floor], np.broadcast_to(white, (floor.sum(), 3)), rtol=1e-6
    )
    light = patches.shape == ids.index("light")
    np.testing.assert_allclose(
        patches.emission[light][0], math.pi * np.array([18.387, 13.9873, 6.75357]), rtol=1e-6
    )
    assert np.all(patches.emission[~light] == 0)
    # Patch areas add up to the shapes' areas (float64 sums of float32 vertices: 1e-6).
    area = np.bincount(patches.shape, weights=patches.area)
    assert area[ids.index("floor")] == pytest.approx(4.0, rel=1e-6)
    assert area[ids.index("small-box")] == pytest.approx(6 * 0.6**2, rel=1e-5)
    edges = patches.vertices[patches.faces] - np.roll(patches.vertices[patches.faces], 1, axis=1)
    assert np.linalg.norm(edges, axis=2).max() <= patches.max_edge * (1 + 1e-9)


def test_max_edge_controls_patch_count(cornell_path):
    scene = diffrad.load_scene(cornell_path)
    coarse = diffrad.make_patches(scene, max_edge=0.5)
    fine = diffrad.make_patches(scene, max_edge=0.25)
    # Halving the edge quadruples the patches of the walls (each split 1 -> 4).
    assert 3.0 <= fine.n / coarse.n <= 4.0


def test_tessellated_shapes_and_generated_ids(tmp_path):
    path = _write(
        tmp_path,
        '<shape type="sphere"><float name="radius" value="0.5"/>'
        '<point name="center" x="1" y="2" z="3"/></shape>'
        '<shape type="disk" id="d"><transform name="to_world"><scale value="2"/>'
        "</transform></shape>"
        '<shape type="cylinder"><float name="radius" value="0.3"/></shape>',
    )
    scene = diffrad.load_scene(path, max_edge=0.05)
    assert [s.id for s in scene.shapes] == ["sphere_0", "d", "cylinder_2"]
    patches = diffrad.make_patches(scene, max_edge=0.05)
    area = np.bincount(patches.shape, weights=patches.area)
    # Inscribed tessellations underestimate curved areas by O((h/r)^2): a few percent at most.
    assert area[0] == pytest.approx(4 * math.pi * 0.25, rel=0.03)
    assert area[1] == pytest.approx(math.pi * 4, rel=0.01)
    assert area[2] == pytest.approx(2 * math.pi * 0.3 * 1.0, rel=0.01)
    # Normals face outward (Mitsuba's convention for spheres and cylinders) and +z for the disk.
    sphere = patches.shape == 0
    outward = patches.centroid[sphere] - np.array([1, 2, 3])
    assert np.all(np.einsum("ij,ij->i", outward, patches.normal[sphere]) > 0)
    assert np.all(patches.normal[patches.shape == 1][:, 2] > 0.999)


def test_twosided_has_a_patch_per_side(tmp_path):
    path = _write(
        tmp_path,
        '<shape type="rectangle" id="a"><bsdf type="twosided"><bsdf type="diffuse"/></bsdf></shape>'
        '<shape type="rectangle" id="b"><bsdf type="diffuse"/></shape>',
    )
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=0.5)
    a, b = patches.shape == 0, patches.shape == 1
    assert a.sum() == 2 * b.sum()
    assert np.all(patches.tri_back[patches.tri_shape == 1] == -1)
    assert np.allclose(patches.normal[a & (patches.patch_side < 0)], [0, 0, -1])


def test_textured_reflectance_is_averaged_per_patch(tmp_path):
    # Mitsuba's checkerboard has 2 x 2 checks over the rectangle's uv square. One midpoint
    # subdivision (max edge 1.5 on the 2 x 2 rectangle) puts every patch inside one check, so
    # each patch's average is exactly one colour and the shape's area mean is exactly 0.4.
    path = _write(
        tmp_path,
        '<shape type="rectangle" id="r"><bsdf type="diffuse"><texture type="checkerboard" '
        'name="reflectance"><rgb name="color0" value="0.2"/><rgb name="color1" value="0.6"/>'
        "</texture></bsdf></shape>",
    )
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=1.5)
    assert patches.n == 8
    rho = patches.reflectance[:, 0]
    is_dark = np.isclose(rho, 0.2, rtol=1e-6)  # float32 texture values
    assert np.all(is_dark | np.isclose(rho, 0.6, rtol=1e-6))
    assert np.average(rho, weights=patches.area) == pytest.approx(0.4, rel=1e-6)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (
            '<shape type="rectangle" id="m"><bsdf type="conductor"/><emitter type="area"/></shape>',
            "'m': an emitter with a non-diffuse BSDF",
        ),
        ('<shape type="rectangle" id="m"><bsdf type="conductor"/></shape>', "no diffuse shape"),
        (
            # (Mitsuba itself refuses an RGB reflectance above 1, not a float one.)
            '<shape type="rectangle" id="w"><bsdf type="diffuse"><float name="reflectance" '
            'value="1.2"/></bsdf></shape>',
            r"'w': reflectance in \[1.2, 1.2\] is outside \[0, 1\]",
        ),  # fmt: skip
    ],
)
def test_unsupported_content_is_refused(tmp_path, body, message):
    with pytest.raises(DiffradError, match=message):
        diffrad.make_patches(diffrad.load_scene(_write(tmp_path, body)))


def test_non_diffuse_shapes_become_specular_objects(tmp_path):
    path = _write(
        tmp_path,
        '<shape type="rectangle" id="floor"/>'
        '<shape type="sphere" id="glass"><bsdf type="dielectric"/></shape>'
        '<shape type="cube" id="metal"><bsdf type="roughconductor"/></shape>',
    )
    scene = diffrad.load_scene(path)
    assert [s.id for s in scene.shapes] == ["floor"]
    assert [s.id for s in scene.specular] == ["glass", "metal"]
    glass, metal = scene.specular
    # The sphere is re-created exactly from its transform; the cube keeps its shading normals.
    assert glass.to_world is not None and metal.to_world is None
    assert metal.normals.shape == metal.vertices.shape
    patches = diffrad.make_patches(scene)
    assert patches.shape_ids == ("floor",)
    assert patches.specular == scene.specular


def test_approximate_bsdf_uses_the_hemispherical_albedo(tmp_path):
    from diffrad._patches._mesh import ALBEDO_SAMPLES, TEXTURE_SAMPLES
    from diffrad._scene._materials import albedo

    path = _write(
        tmp_path,
        '<shape type="rectangle" id="p"><bsdf type="roughplastic"><rgb name="diffuse_reflectance"'
        ' value="0.3"/></bsdf></shape>',
    )
    with pytest.warns(UserWarning, match="approximated"):
        scene = diffrad.load_scene(path, approximate_bsdf=True)
    patches = diffrad.make_patches(scene)
    rho = patches.reflectance
    # Common random numbers: a uniform BSDF gets one value on every patch (float64 sums of the
    # same float32 weights).
    np.testing.assert_allclose(rho, np.broadcast_to(rho[0], rho.shape), rtol=1e-12)
    # It is the albedo of all lobes (0.349), not the diffuse reflectance parameter (0.3): an
    # independent estimate with 2^16 samples agrees within 4 combined standard errors, the
    # patches' one being sd / sqrt(16 * 32) (about 0.0034 here, sd = 0.076).
    si = dr.zeros(mi.SurfaceInteraction3f, 1)
    si.sh_frame = mi.Frame3f(mi.Normal3f(0, 0, 1))
    si.wi = mi.Vector3f(0, 0, 1)
    value, error = albedo(scene.shapes[0].bsdf, si, samples=1 << 16, seed=7)
    reference, sem = float(np.array(value)[0, 0]), float(np.array(error)[0, 0])
    sd = sem * math.sqrt(1 << 16)
    tol = 4 * math.hypot(sem, sd / math.sqrt(TEXTURE_SAMPLES * ALBEDO_SAMPLES))
    assert abs(rho[0, 0] - reference) <= tol
    assert abs(reference - 0.3) > 3 * tol


def test_bad_files(tmp_path):
    with pytest.raises(DiffradError, match="no such scene file"):
        diffrad.load_scene(str(tmp_path / "missing.xml"))
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='rectangle'>")
    with pytest.raises(DiffradError, match="cannot load scene"):
        diffrad.load_scene(str(bad))
    with pytest.raises(DiffradError, match="^max_edge"):
        diffrad.make_patches(
            diffrad.load_scene(_write(tmp_path, '<shape type="rectangle"/>')), max_edge=-1.0
        )


def test_degenerate_triangles_are_dropped_and_counted(tmp_path):
    mesh = tmp_path / "m.ply"
    # Two triangles, one of zero area (collinear points).
    mesh.write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n2 0 0\n3 0 0\n3 0 1 2\n3 1 3 4\n"
    )
    path = _write(
        tmp_path, f'<shape type="ply" id="m"><string name="filename" value="{mesh}"/></shape>'
    )
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=10.0)
    assert patches.dropped_degenerate == 1
    assert patches.n == 1


def test_no_variant_is_selected_on_import():
    import subprocess
    import sys

    code = "import diffrad, mitsuba as mi; print(mi.variant())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "None"
    assert mi.variant() is not None  # the fixture, not the import, chose this process's variant


def test_tessellated_emitters_keep_their_power_and_shape(tmp_path):
    path = _write(
        tmp_path,
        '<shape type="sphere" id="lamp"><float name="radius" value="0.3"/><bsdf type="diffuse"/>'
        '<emitter type="area"><rgb name="radiance" value="2.0"/></emitter></shape>'
        '<shape type="cylinder" id="pole"><float name="radius" value="0.15"/>'
        '<point name="p0" x="2" y="0" z="0"/><point name="p1" x="2" y="0" z="1.6"/>'
        '<bsdf type="diffuse"/></shape>',
    )
    patches = diffrad.make_patches(diffrad.load_scene(path))
    lamp = patches.shape == 0
    # The inscribed polyhedron is smaller than the sphere Mitsuba renders; its emission is
    # scaled so that the emitted power pi L * 4 pi r^2 is kept (float32 vertices: 1e-6).
    power = (patches.emission[lamp, 0] * patches.area[lamp]).sum()
    assert power == pytest.approx(math.pi * 2.0 * 4 * math.pi * 0.3**2, rel=1e-6)
    # Cylinder rings are spaced like their segments: no slivers (aspect <= 2 by construction,
    # sqrt(5) for the diagonal split of a 2:1 cell).
    pole = patches.patch_tri[patches.shape == 1]
    tri = patches.vertices[patches.faces[pole]]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    assert (edges.max(axis=1) / edges.min(axis=1)).max() <= math.sqrt(5) + 1e-6


@pytest.mark.parametrize("name", ["cornell_box", "occlusion", "colour_bleeding", "curved_emitters"])
def test_shipped_scenes_load_with_ids(name):
    from conftest import SCENES

    scene = diffrad.load_scene(str(SCENES / f"{name}.xml"))
    assert all(not s.id.startswith(s.kind.lower() + "_") for s in scene.shapes)  # all named
    patches = diffrad.make_patches(scene)
    assert 1000 <= patches.n <= 10000  # a few thousand patches at the default max edge
    assert patches.emission.max() > 0 and patches.reflectance.max() < 1
    assert len(scene.sensors) == 1
