"""Adaptive refinement (``solve --refine``): splitting keeps the surface and the values, the
split mesh has no cracks (closed-box row sums stay 1, the furnace stays exact), shadow
boundaries are found where geometry puts the penumbra, and the command line reports it.
Sampled area lights (``solve --area-lights sampled``): the shadow-ray irradiance is Howell's
form factor times E, the split solve B = E + R agrees with the plain one, and its partly
blocked patches lie in the penumbra."""

from __future__ import annotations

import dataclasses
import json
import math

import howell
import numpy as np
import pytest

import diffrad
from diffrad._cli import main
from diffrad._formfactors._arealight import area_light_irradiance
from diffrad._patches._refine import split_patches, split_with_parents
from diffrad._solvers._adaptive import gradient_marks, shadow_marks
from diffrad._solvers._saved import load_solution


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    path = tmp_path_factory.mktemp("box") / "box.xml"
    path.write_text(howell.box_xml(0.6, emitting=("top",), radiance=1.0))
    return diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.8)


def test_split_keeps_area_values_and_ids(box):
    rng = np.random.default_rng(0)
    chosen = rng.choice(box.n, size=box.n // 3, replace=False)
    split = split_patches(box, chosen)
    assert split.n == box.n + 3 * len(chosen)
    # Every other patch keeps its id and values; children carry their parent's.
    keep = np.setdiff1d(np.arange(box.n), chosen)
    assert np.array_equal(split.area[keep], box.area[keep])
    assert np.array_equal(split.reflectance[: box.n], box.reflectance)
    assert np.array_equal(split.emission[: box.n], box.emission)
    # Area per shape is conserved up to float64 rounding of quarters (exact) and sums.
    for k in range(len(box.shape_ids)):
        a = split.area[split.shape == k].sum()
        b = box.area[box.shape == k].sum()
        assert abs(a - b) <= 1e-12 * b
    # The triangles' own areas agree with the patches' (midpoint children are quarters).
    tri = split.vertices[split.faces[split.patch_tri]]
    own = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert np.allclose(own, split.area, rtol=1e-12)


def test_split_mesh_has_no_cracks_and_the_furnace_stays_exact(box):
    """T-junctions must not leak rays: in the closed box every form-factor ray hits a patch,
    so every row of F sums to 1 exactly (counts / rays); and with uniform rho and E the
    furnace B = E / (1 - rho) holds to the solver's tolerance."""
    chosen = np.flatnonzero(box.shape == box.shape_ids.index("bottom"))[::2]
    split = split_patches(split_patches(box, chosen), np.arange(0, box.n, 5))
    ff = diffrad.compute_form_factors(split, rays=256, show_progress=False)
    assert np.array_equal(ff.row_sums(), np.ones(split.n))
    furnace = dataclasses.replace(
        split, reflectance=np.full((split.n, 3), 0.6), emission=np.full((split.n, 3), math.pi)
    )
    sol = diffrad.solve(furnace, ff, tol=1e-10, precision="float64")
    # Residual 1e-10 of max E, amplified by at most 1 / (1 - rho) = 2.5.
    assert np.abs(sol.radiosity - math.pi / 0.4).max() <= 2.5 * 1e-10 * math.pi * 1.01


def _shadow_scene(tmp_path):
    """Floor [-2, 2]^2 at z = 0 facing up, an occluder [-0.25, 0.25]^2 at z = 1, a light
    [-0.25, 0.25]^2 at z = 2 facing down. Umbra: max(|x|, |y|) <= 0.25; fully lit:
    max(|x|, |y|) >= 0.75 (similar triangles: the occluder is halfway)."""
    diffuse = '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>'
    body = (
        f'<shape type="rectangle" id="floor">{diffuse}<transform name="to_world">'
        '<scale value="2"/></transform></shape>'
        f'<shape type="rectangle" id="occluder"><bsdf type="twosided">{diffuse}</bsdf>'
        '<transform name="to_world"><scale value="0.25"/><translate z="1"/></transform></shape>'
        f'<shape type="rectangle" id="light">{diffuse}<emitter type="area">'
        '<rgb name="radiance" value="10"/></emitter><transform name="to_world">'
        '<scale value="0.25"/><rotate x="1" angle="180"/><translate z="2"/></transform></shape>'
    )
    path = tmp_path / "shadow.xml"
    path.write_text(howell.scene_xml(body))
    return diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.1)


def test_shadow_marks_lie_in_the_penumbra(tmp_path):
    patches = _shadow_scene(tmp_path)
    marks = shadow_marks(patches)
    floor = patches.shape == patches.shape_ids.index("floor")
    tri = patches.vertices[patches.faces[patches.patch_tri]]  # (n, 3, 3)
    r = np.abs(tri[:, :, :2]).max(axis=2)  # max(|x|, |y|) of each corner
    lo, hi = r.min(axis=1), r.max(axis=1)
    # A triangle is convex and max(|x|,|y|) convex: inside it r lies in [0, hi]; its
    # minimum over the triangle is >= 0 and at most lo. Marked => some point is partly lit,
    # so the triangle reaches into 0.25 < r < 0.75: hi > 0.25 and its minimum < 0.75.
    assert marks[floor].any()
    assert np.all(hi[floor & marks] > 0.25)
    assert np.all(lo[floor & marks] < 0.75)
    # Triangles wholly inside the penumbra's middle (0.35 < r < 0.65, visible fraction away
    # from 0 and 1 by >= 0.1 / 0.5 per axis) are marked: 16 rays all agreeing there is
    # unlikely (< 0.8^16 + 0.2^16 ~ 3% each), so at least 80% of them.
    deep = floor & (lo > 0.35) & (hi < 0.65)
    assert deep.sum() >= 10
    assert marks[deep].mean() >= 0.8
    # The occluder and the light are not floor: the light emits (never marked as receiver).
    assert not marks[patches.shape == patches.shape_ids.index("light")].any()


def test_gradient_marks_pair_across_a_jump(box):
    """B jumps from 1 to 3 across x = 0 on the bottom face (midpoint subdivision puts no
    triangle across that line): exactly the bottom patches with an edge on x = 0 are
    marked; jumps between shapes (bottom against the walls) are not jumps of one surface."""
    bottom = box.shape == box.shape_ids.index("bottom")
    B = np.ones((box.n, 3))
    B[bottom & (box.centroid[:, 0] > 0)] = 3.0
    marks = gradient_marks(box, B, 0.25)
    corners = box.vertices[box.faces[box.patch_tri]]
    on_line = (np.abs(corners[:, :, 0]) < 1e-9).sum(axis=1) == 2  # an edge on x = 0
    assert np.array_equal(marks, bottom & on_line)
    assert marks.sum() >= 2


def test_cli_refine_reports_rounds_and_counts(tmp_path, cornell_path, capsys):
    code = main([
        "solve", cornell_path, "--out", str(tmp_path / "o"), "--max-edge", "0.5", "--rays",
        "64", "--quiet", "--no-render", "--refine", "2",
    ])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    ref = report["refinement"]
    assert [r["round"] for r in ref["rounds"]] == [1, 2][: len(ref["rounds"])]
    counts = ref["patches_per_shape"]
    assert sum(counts.values()) == report["patches"] > 840
    assert report["patches"] == 840 + 3 * sum(r["split"] for r in ref["rounds"])


def test_seen_patches_face_the_sensor(cornell_path):
    """Without specular objects a camera ray reaches only patch sides that face it: every
    seen patch faces the sensor's position, and the walls it looks at are seen."""
    import mitsuba as mi

    from diffrad._render._camera import seen_patches

    scene = diffrad.load_scene(cornell_path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    seen = seen_patches(patches, scene.mi_scene)
    sensor = scene.mi_scene.sensors()[0]
    eye = np.array(sensor.world_transform() @ mi.ScalarPoint3f(0, 0, 0), dtype=np.float64).ravel()
    facing = np.einsum("ij,ij->i", patches.normal, eye - patches.centroid) > 0
    assert seen.any() and np.all(facing[seen])
    back = patches.shape == patches.shape_ids.index("back")
    assert seen[back].mean() > 0.5  # the back wall faces the camera, mostly unoccluded


def test_split_parents_contain_their_children(box):
    chosen = np.arange(0, box.n, 3)
    split, parent = split_with_parents(box, chosen)
    assert np.array_equal(parent[: box.n], np.arange(box.n))
    assert np.array_equal(np.unique(parent[box.n :]), np.unique(chosen))
    assert np.all(np.bincount(parent[box.n :], minlength=box.n)[chosen] == 3)
    # Each child's centroid lies inside its parent's triangle, on the same side.
    tri = box.vertices[box.faces[box.patch_tri[parent]]]  # (n', 3, 3) the parents' corners
    e1, e2, q = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], split.centroid - tri[:, 0]
    # Barycentrics by least squares in the triangle's plane.
    g = np.stack([e1, e2], axis=2)  # (n', 3, 2)
    rhs = np.einsum("nki,nk->ni", g, q)[..., None]
    b = np.linalg.solve(np.einsum("nki,nkj->nij", g, g), rhs)[..., 0]
    assert np.all(b >= -1e-9) and np.all(b.sum(axis=1) <= 1 + 1e-9)
    assert np.allclose(np.einsum("nki,ni->nk", g, b), q, atol=1e-12)
    assert np.array_equal(split.normal, box.normal[parent])
    # The children of a parent (it included) tile it: areas add up to the parent's.
    assert np.allclose(np.bincount(parent, split.area, box.n), box.area, rtol=1e-12)


def _plates_xml(a: float, c: float, radiance: float) -> str:
    """Plate 1: a x a in z = 0 facing +z; plate 2, the light: a x a in z = c facing -z."""
    s = f'<scale x="{a / 2}" y="{a / 2}"/>'
    diffuse = '<bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>'
    return howell.scene_xml(
        f'<shape type="rectangle" id="1">{diffuse}<transform name="to_world">{s}</transform>'
        f'</shape><shape type="rectangle" id="2">{diffuse}<emitter type="area"><rgb '
        f'name="radiance" value="{radiance}"/></emitter><transform name="to_world">{s}'
        f'<rotate x="1" angle="180"/><translate z="{c}"/></transform></shape>'
    )


def test_sampled_irradiance_is_howells_form_factor_times_e(tmp_path):
    """Opposed a x a plates: the area-weighted mean H over plate 1 is F_12 E (Howell C-11),
    per patch H = sum_j F_ij E_j with F by the analytic method; the light itself gets none."""
    a, c, radiance = 1.0, 0.5, 2.0
    path = tmp_path / "plates.xml"
    path.write_text(_plates_xml(a, c, radiance))
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.26)
    H, partial = area_light_irradiance(patches, samples=4096, seed=3)
    one = patches.shape == patches.shape_ids.index("1")
    E = math.pi * radiance
    mean = (patches.area[one] @ H[one, 0]) / patches.area[one].sum()
    assert mean / E == pytest.approx(howell.parallel_rectangles(a, a, c), rel=3e-3)
    assert np.all(H[~one] == 0) and not partial.any()  # nothing blocks: no penumbra
    ff = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    exact = ff.dot(patches.emission)[:, 0]
    assert np.allclose(H[one, 0], exact[one], rtol=0.03)
    assert np.allclose(H[:, 1], H[:, 0]) and np.allclose(H[:, 2], H[:, 0])  # grey light


def test_sampled_area_lights_solve_agrees_with_the_rays(tmp_path, capsys):
    """The closed box lit from its top: B = E + R with R solved from the sampled H agrees
    with B from form-factor rays alone, per face to 1% (both unbiased; 4096 rays, 256
    samples), emitters included (their E added back once)."""
    path = tmp_path / "box.xml"
    path.write_text(howell.box_xml(0.6, emitting=("top",), radiance=1.0))
    B = {}
    for how in ("rays", "sampled"):
        code = main([
            "solve", str(path), "--out", str(tmp_path / how), "--max-edge", "0.8", "--rays",
            "4096", "--quiet", "--no-render", "--no-cache", "--area-lights", how,
            "--area-light-samples", "256",
        ])  # fmt: skip
        assert code == 0, capsys.readouterr().err
        patches, B[how], _ = load_solution(str(tmp_path / how))
        report = json.loads((tmp_path / how / "report.json").read_text())
        assert report["area_lights"]["method"] == how
    for k in range(len(patches.shape_ids)):
        face = patches.shape == k
        w = patches.area[face]
        r, s = (w @ B[h][face, 0] / w.sum() for h in ("rays", "sampled"))
        assert s == pytest.approx(r, rel=0.01), patches.shape_ids[k]
    top = patches.shape == patches.shape_ids.index("top")
    assert np.all(B["sampled"][top, 0] > math.pi)  # E = pi, plus what the top reflects


def test_sampled_partial_marks_lie_in_the_penumbra(tmp_path):
    patches = _shadow_scene(tmp_path)
    _, partial = area_light_irradiance(patches, samples=64)
    floor = patches.shape == patches.shape_ids.index("floor")
    r = np.abs(patches.vertices[patches.faces[patches.patch_tri]][:, :, :2]).max(axis=2)
    lo, hi = r.min(axis=1), r.max(axis=1)
    assert partial[floor].any()
    assert np.all(hi[floor & partial] > 0.25) and np.all(lo[floor & partial] < 0.75)
    deep = floor & (lo > 0.35) & (hi < 0.65)
    assert partial[deep].mean() >= 0.95  # 64 rays, not 16: nearly all of them
    assert not partial[patches.shape == patches.shape_ids.index("light")].any()


def test_cli_sampled_refine_reports_rounds_and_samples(tmp_path, cornell_path, capsys):
    code = main([
        "solve", cornell_path, "--out", str(tmp_path / "o"), "--max-edge", "0.5", "--rays",
        "64", "--quiet", "--no-render", "--refine", "2",
        "--area-lights", "sampled", "--area-light-samples", "16",
    ])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    ref = report["refinement"]
    assert report["area_lights"] == {"method": "sampled", "samples": 16}
    assert report["patches"] == 840 + 3 * sum(r["split"] for r in ref["rounds"]) > 840
    assert report["timings_s"]["area_lights"] > 0


def test_seen_patches_through_a_coloured_mirror(tmp_path):
    """A gold mirror (a coloured specular chain) shows the wall behind the camera: the wall
    counts as seen, and the chain's colour is no error here (only the fit's camera weights
    need grey chains)."""
    from diffrad._render._camera import seen_patches

    xml = (
        '<scene version="3.0.0">'
        '<shape type="rectangle" id="mirror"><bsdf type="conductor"><string name="material" '
        'value="Au"/></bsdf></shape>'
        '<shape type="rectangle" id="wall"><bsdf type="diffuse"/><transform name="to_world">'
        '<scale value="4"/><rotate x="1" angle="180"/><translate z="3"/></transform></shape>'
        '<sensor type="perspective"><float name="fov" value="30"/><transform name="to_world">'
        '<lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>'
        '<film type="hdrfilm"><integer name="width" value="16"/><integer name="height" '
        'value="16"/></film></sensor></scene>'
    )
    path = tmp_path / "gold.xml"
    path.write_text(xml)
    scene = diffrad.load_scene(str(path))
    patches = diffrad.make_patches(scene, max_edge=1.0)
    seen = seen_patches(patches, scene.mi_scene)
    wall = patches.shape == patches.shape_ids.index("wall")
    assert seen[wall].any() and not seen[~wall].any()
