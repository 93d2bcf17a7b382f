"""Loading real Mitsuba scenes: reflectance 1, zero-area shapes, names after files, and the
hemispherical albedo that --approximate-bsdf gives every BSDF."""

from __future__ import annotations

import json
import math
import os
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad import DiffradError
from diffrad._cli import main
from diffrad._cli._report import skipped
from diffrad._patches import _mesh as mesh
from diffrad._scene._materials import albedo

LIVING_ROOM = Path("/work/shared/real-scenes/living-room/scene.xml")


def _write(tmp_path, body: str, name: str = "scene.xml") -> str:
    path = tmp_path / name
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


def _obj(path: Path) -> Path:
    """A unit square as two triangles, in a Wavefront OBJ file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    return path


def _collinear_ply(path: Path) -> Path:
    """A mesh whose two triangles have zero area (all vertices on the x axis)."""
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n2 0 0\n3 0 0\n3 0 1 2\n3 1 2 3\n"
    )
    return path


# ---------------------------------------------------------------------------------------------
# Reflectance 1


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ('<rgb name="reflectance" value="1.0"/>', 1.0),
        # 1 + 5e-7 is float32 rounding of 1 (u = 6e-8 per operation): set to exactly 1.
        ('<float name="reflectance" value="1.0000005"/>', 1.0),
        ('<float name="reflectance" value="0.0"/>', 0.0),
    ],
)
def test_reflectance_up_to_one_is_accepted(tmp_path, value, expected):
    path = _write(tmp_path, f'<shape type="rectangle" id="w"><bsdf type="diffuse">{value}</bsdf>'
                  "</shape>")  # fmt: skip
    patches = diffrad.make_patches(diffrad.load_scene(path))
    assert np.all(patches.reflectance == expected)


@pytest.mark.parametrize("value", ["1.000002", "-0.1"])
def test_reflectance_outside_the_unit_interval_is_refused(tmp_path, value):
    body = f'<bsdf type="diffuse"><float name="reflectance" value="{value}"/></bsdf>'
    path = _write(tmp_path, f'<shape type="rectangle" id="w">{body}</shape>')
    with pytest.raises(DiffradError, match=rf"shape 'w': reflectance in \[{value}, {value}\]"):
        diffrad.make_patches(diffrad.load_scene(path))


# ---------------------------------------------------------------------------------------------
# Zero-area shapes


def _zero_area_scene(tmp_path) -> str:
    ply = _collinear_ply(tmp_path / "line.ply")
    return _write(
        tmp_path,
        '<shape type="rectangle" id="floor"/>'
        '<shape type="rectangle" id="lamp"><transform name="to_world"><scale value="0.2"/>'
        '<rotate x="1" angle="180"/><translate z="1"/></transform>'
        '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>'
        f'<shape type="ply" id="line"><string name="filename" value="{ply}"/></shape>'
        '<shape type="rectangle" id="edge-on"><transform name="to_world">'
        '<scale x="0" y="1" z="1"/></transform></shape>'
        '<shape type="disk" id="dot"><transform name="to_world"><scale value="0"/></transform>'
        "</shape>",
    )


def test_zero_area_shapes_are_skipped_and_listed(tmp_path):
    with pytest.warns(UserWarning) as record:
        scene = diffrad.load_scene(_zero_area_scene(tmp_path))
    messages = [str(w.message) for w in record]
    for sid in ("line", "edge-on", "dot"):
        assert any(m.startswith(f"shape {sid!r}: skipped, zero area") for m in messages)
    assert [s.id for s in scene.shapes] == ["floor", "lamp"]
    assert scene.skipped == (
        ("line", "zero area: all 2 triangles are degenerate"),
        ("edge-on", "zero area: all 2 triangles are degenerate"),
        ("dot", "zero area"),
    )
    patches = diffrad.make_patches(scene)
    assert patches.skipped == scene.skipped
    assert patches.shape_ids == ("floor", "lamp")
    report = skipped(patches)
    assert report["degenerate_triangles"] == 0
    assert report["shapes"] == [{"id": s, "reason": r} for s, r in scene.skipped]


def test_many_skipped_shapes_warn_in_few_lines():
    """An artist's scene with hundreds of degenerate shapes (the staircase has 20): a few
    warnings and a count, not one line per shape."""
    from diffrad._scene._load import WARN_EACH, _warn_skipped

    many = [(f"Mesh{k}", "zero area: all 8 triangles are degenerate") for k in range(20)]
    with pytest.warns(UserWarning) as record:
        _warn_skipped(many)
    messages = [str(w.message) for w in record]
    assert len(messages) == WARN_EACH
    assert messages[0] == "shape 'Mesh0': skipped, zero area: all 8 triangles are degenerate"
    assert messages[-1].startswith(f"{20 - WARN_EACH + 1} more shapes skipped (zero area): ")


def test_solve_report_lists_skipped_shapes(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["solve", _zero_area_scene(tmp_path), "--out", str(out), "--max-edge", "0.5",
            "--rays", "64", "--quiet", "--no-render"]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the skip warnings, tested above
        code = main(argv)
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert [s["id"] for s in report["skipped"]["shapes"]] == ["line", "edge-on", "dot"]
    assert report["skipped"]["degenerate_triangles"] == 0
    assert set(report["groups"]) == {"floor", "lamp"}


def test_a_scene_of_zero_area_shapes_only_is_refused(tmp_path):
    ply = _collinear_ply(tmp_path / "line.ply")
    path = _write(
        tmp_path,
        f'<shape type="ply" id="line"><string name="filename" value="{ply}"/></shape>'
        '<shape type="rectangle" id="mirror"><bsdf type="conductor"/></shape>',
    )
    message = r"no diffuse shape .*\(1 of zero area skipped: 'line'\)"
    with pytest.warns(UserWarning, match="'line': skipped"):
        with pytest.raises(DiffradError, match=message):
            diffrad.load_scene(path)


# ---------------------------------------------------------------------------------------------
# Names


def test_unnamed_shapes_are_named_after_their_files(tmp_path):
    mesh = _obj(tmp_path / "models" / "Mesh432.obj")
    dotted = _obj(tmp_path / "models" / "arm.left.obj")
    (tmp_path / "part.xml").write_text(
        '<scene version="3.0.0"><shape type="obj"><string name="filename" '
        'value="models/Mesh432.obj"/></shape></scene>'
    )

    def obj(filename, attrs=""):
        return f'<shape type="obj"{attrs}><string name="filename" value="{filename}"/></shape>'

    path = _write(
        tmp_path,
        obj("models/Mesh432.obj")  # relative to the scene file, as Mitsuba resolves it
        + obj(mesh)  # the same file again: a suffix keeps ids unique
        + obj(mesh, ' id="Mesh432_3"')  # explicit ids stay and are never generated
        + '<include filename="part.xml"/>'  # the included file's shape, after this file's
        + obj(dotted)
        + '<bsdf type="diffuse" id="Mesh432_4"/>'  # ids share one namespace with BSDFs
        + '<shape type="rectangle"/>'
        + '<shape type="rectangle" id="rectangle_5"/>',  # taken: the unnamed one moves
    )
    scene = diffrad.load_scene(path)
    ids = [s.id for s in scene.shapes]
    assert sorted(ids) == sorted([
        "Mesh432", "Mesh432_2", "Mesh432_3", "Mesh432_5", "arm_left", "rectangle_5_2",
        "rectangle_5",
    ])  # fmt: skip
    assert ids[:3] == ["Mesh432", "Mesh432_2", "Mesh432_3"]
    # The Mitsuba scene carries the names after files (reference renders and reports agree);
    # type-and-index names are diffrad's alone, as before.
    assert sorted(s.id() for s in scene.mi_scene.shapes()) == sorted(
        ["", *(sid for sid in ids if sid != "rectangle_5_2")]
    )


@pytest.mark.skipif(not LIVING_ROOM.is_file(), reason="the real scene is not on this machine")
def test_living_room_shapes_are_named_after_their_files():
    root = ET.parse(LIVING_ROOM).getroot()
    stems = [
        os.path.splitext(os.path.basename(s.find("string[@name='filename']").get("value")))[0]
        for s in root.iter("shape")
    ]
    assert len(stems) == len(set(stems)) == 65  # every shape is an unnamed mesh of its own file
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # shapes approximated
        scene = diffrad.load_scene(str(LIVING_ROOM))
    ids = [s.id for s in scene.shapes + scene.specular]
    assert sorted(ids) == sorted(stems)


# ---------------------------------------------------------------------------------------------
# Hemispherical albedo


def _si(width: int, side: float = 1.0):
    """Surface interactions at the origin, normal +z, on the ``side`` of the surface."""
    si = dr.zeros(mi.SurfaceInteraction3f, width)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(si.n)
    si.wi = mi.Vector3f(0, 0, side)
    return si


def _albedo(bsdf: dict, samples: int, *, side: float = 1.0, seed: int = 0, **kwargs):
    value, error = albedo(mi.load_dict(bsdf), _si(1, side), samples=samples, seed=seed, **kwargs)
    return np.array(value)[:, 0], np.array(error)[:, 0]


def _rgb(value) -> dict:
    return {"type": "rgb", "value": value}


# Brushed stainless steel of the living room: eta and k per RGB channel.
_ETA, _K = [1.65746, 0.880369, 0.521229], [9.22387, 6.26952, 4.837]


def test_diffuse_albedo_is_its_reflectance_exactly():
    rho = [0.2, 0.5, 1.0]
    value, error = _albedo({"type": "diffuse", "reflectance": _rgb(rho)}, 1024)
    # Cosine sampling of a Lambertian: weight (rho / pi) cos / (cos / pi) = rho on every
    # sample, up to a few float32 roundings (u = 6e-8 each).
    np.testing.assert_allclose(value, rho, rtol=1e-6)
    assert np.all(error <= 1e-6 * np.array(rho))
    # One-sided: nothing comes back from the back; two-sided: the same from both sides.
    assert np.all(_albedo({"type": "diffuse"}, 64, side=-1.0)[0] == 0.0)
    twosided = {"type": "twosided", "material": {"type": "diffuse", "reflectance": _rgb(rho)}}
    np.testing.assert_allclose(_albedo(twosided, 64, side=-1.0)[0], rho, rtol=1e-6)


def test_smooth_conductor_albedo_is_the_cosine_average_of_fresnel():
    # A smooth mirror reflects F(cos theta_i) of light arriving at theta_i, so its albedo is
    # int_0^1 F(mu) 2 mu dmu. Gauss-Legendre with 64 nodes integrates the smooth F to float32
    # precision; Mitsuba's own fresnel_conductor gives F.
    nodes, weights = np.polynomial.legendre.leggauss(64)
    mu, w = 0.5 * (nodes + 1), 0.5 * weights
    expected = []
    for eta, k in zip(_ETA, _K, strict=True):
        f = mi.fresnel_conductor(mi.Float(mu), mi.Complex2f(eta, k))
        expected.append(float(np.sum(np.array(f) * 2 * mu * w)))
    bsdf = {"type": "conductor", "eta": _rgb(_ETA), "k": _rgb(_K)}
    value, error = _albedo(bsdf, 1 << 16)
    # 4 standard errors (sd(F) / 256, about 3e-5 to 3e-4 here) plus float32 rounding of F.
    assert np.all(np.abs(value - expected) <= 4 * error + 1e-6)
    assert np.all(error > 0)  # F varies with the angle: a real Monte-Carlo test
    # Not F at normal incidence: the average over angles differs by far more than the error.
    f0 = [float(np.array(mi.fresnel_conductor(mi.Float(1.0), mi.Complex2f(e, k)))[0])
          for e, k in zip(_ETA, _K, strict=True)]  # fmt: skip
    assert np.all(np.abs(value - f0) > 20 * error)


def test_rough_conductor_reflects_less_than_smooth():
    smooth = {"type": "conductor", "eta": _rgb(_ETA), "k": _rgb(_K)}
    rough = {"type": "roughconductor", "alpha": 0.4, "eta": _rgb(_ETA), "k": _rgb(_K)}
    s, s_err = _albedo(smooth, 1 << 16, seed=1)
    r, r_err = _albedo(rough, 1 << 16, seed=2)
    # The microfacet model loses light to shadowing and masking (single scattering only):
    # rough <= smooth, here by far more than 4 combined standard errors.
    assert np.all(r + 4 * np.hypot(r_err, s_err) < s)
    assert np.all(r > 0)


_BSDFS = [
    {"type": "diffuse"},
    {"type": "conductor"},
    {"type": "conductor", "material": "Au"},
    {"type": "roughconductor", "alpha": 0.3},
    {"type": "roughconductor", "alpha_u": 0.05, "alpha_v": 0.6, "distribution": "beckmann"},
    {"type": "plastic", "diffuse_reflectance": _rgb(0.95)},
    {"type": "roughplastic", "nonlinear": True, "diffuse_reflectance": _rgb(0.9)},
    {"type": "dielectric"},
    {"type": "roughdielectric", "alpha": 0.6},
    {"type": "thindielectric"},
    {"type": "principled", "metallic": 0.5, "roughness": 0.3},
    {"type": "blendbsdf", "weight": 0.3, "bsdf_0": {"type": "diffuse"},
     "bsdf_1": {"type": "roughconductor"}},
    {"type": "twosided", "material": {"type": "roughplastic"}},
    {"type": "mask", "opacity": 0.5, "material": {"type": "diffuse"}},
]  # fmt: skip


@pytest.mark.parametrize("bsdf", _BSDFS, ids=lambda b: b["type"])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_albedo_is_a_reflectance(bsdf, side):
    value, error = _albedo(bsdf, 1 << 14, side=side)
    # In [0, 1] up to 4 standard errors (energy conservation of the BSDF; sample weights of
    # plastics exceed 1, so single samples may).
    assert np.all(value >= 0) and np.all(value <= 1 + 4 * error)


def test_albedo_splits_by_lobe():
    # Lobes add up: the diffuse and glossy parts of roughplastic sum to all of it (independent
    # estimates: within 4 combined standard errors); a diffuse BSDF has no glossy part at all.
    bsdf = {"type": "roughplastic", "diffuse_reflectance": _rgb(0.6)}
    whole, e0 = _albedo(bsdf, 1 << 16, seed=1)
    diffuse, e1 = _albedo(bsdf, 1 << 16, seed=2, type_mask=mi.BSDFFlags.DiffuseReflection)
    glossy, e2 = _albedo(bsdf, 1 << 16, seed=3, type_mask=mi.BSDFFlags.GlossyReflection)
    assert np.all(np.abs(diffuse + glossy - whole) <= 4 * np.sqrt(e0**2 + e1**2 + e2**2))
    assert np.all(glossy > 0.03) and np.all(diffuse < whole - 0.03)
    plain = {"type": "diffuse"}
    assert np.all(_albedo(plain, 64, type_mask=mi.BSDFFlags.GlossyReflection)[0] == 0)


def test_albedo_random_numbers():
    bsdf = mi.load_dict({"type": "roughplastic"})
    # Common random numbers: interactions i and i + period see the same samples.
    value, _ = albedo(bsdf, _si(8), samples=16, period=4)
    value = np.array(value)
    np.testing.assert_array_equal(value[:, :4], value[:, 4:])
    assert len(np.unique(value[0, :4])) == 4
    # Independent by default; one sample has no error estimate; reproducible per seed.
    value, error = albedo(bsdf, _si(8), samples=1, seed=3)
    assert len(np.unique(np.array(value)[0])) > 1 and np.all(np.isinf(np.array(error)))
    again, _ = albedo(bsdf, _si(8), samples=1, seed=3)
    np.testing.assert_array_equal(np.array(value), np.array(again))
    with pytest.raises(DiffradError, match="samples 0"):
        albedo(bsdf, _si(1), samples=0)


def test_approximated_bsdfs_get_reflectance_in_the_unit_interval(tmp_path, monkeypatch):
    # 16 x 256 samples per patch: the sheen's excess of 0.1 over 1 is then 11 standard errors
    # (sd 0.58), so it is detected; at the default 16 x 32 it is 4.
    monkeypatch.setattr(mesh, "ALBEDO_SAMPLES", 256)
    shapes = "".join(
        f'<shape type="rectangle" id="{name}"><transform name="to_world"><translate x="{3 * k}"/>'
        f"</transform>{bsdf}</shape>"
        for k, (name, bsdf) in enumerate([
            ("gold", '<bsdf type="conductor"><string name="material" value="Au"/></bsdf>'),
            ("mirror", '<bsdf type="conductor"/>'),
            ("glass", '<bsdf type="dielectric"/>'),
            # Mitsuba's principled with sheen and clearcoat is not energy-conserving.
            ("sheen", '<bsdf type="principled"><rgb name="base_color" value="1"/><float '
             'name="roughness" value="0.9"/><float name="sheen" value="1"/><float '
             'name="clearcoat" value="1"/></bsdf>'),
        ])
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # shapes approximated
        scene = diffrad.load_scene(_write(tmp_path, shapes), approximate_bsdf=True)
    with pytest.warns(UserWarning, match=r"'sheen': BSDF Principled reflects up to 1\.1"):
        patches = diffrad.make_patches(scene, max_edge=1.0)
    rho = patches.reflectance
    assert np.all((rho >= 0) & (rho <= 1))
    front = patches.patch_side > 0
    by_shape = {sid: rho[front & (patches.shape == k)] for k, sid in enumerate(patches.shape_ids)}
    # A perfect mirror reflects everything exactly (F = 1 for every angle); the sheen's front
    # is clipped to 1 (its back, principled being flagged two-sided, reflects nothing).
    assert np.all(by_shape["mirror"] == 1.0)
    assert np.all(by_shape["sheen"] == 1.0)
    # Gold: 0.96, 0.81, 0.37, not eval_diffuse_reflectance's eta/k-derived values > 1.
    gold = by_shape["gold"][0]
    reference, error = _albedo({"type": "conductor", "material": "Au"}, 1 << 16, seed=9)
    sd = error * math.sqrt(1 << 16)
    per_patch = sd / math.sqrt(mesh.TEXTURE_SAMPLES * mesh.ALBEDO_SAMPLES)
    assert np.all(np.abs(gold - reference) <= 4 * np.hypot(error, per_patch))
    # Glass: a two-sided shape; the front reflects about 9 %, the back (inside the glass)
    # much more, by total internal reflection.
    glass = patches.shape == patches.shape_ids.index("glass")
    front, back = rho[glass & (patches.patch_side > 0)], rho[glass & (patches.patch_side < 0)]
    assert np.all((front > 0.05) & (front < 0.15)) and np.all(back > 0.5)
