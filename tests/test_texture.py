"""Texture detail: a textured surface shows its texture inside each patch (issue 12, item 5),
B(x) = E(x) + (rho(x) / rho_patch)(B - E), in every display path."""

from __future__ import annotations

import dataclasses
import math

import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._core._imageio import write_exr
from diffrad._render._camera import camera_weights
from diffrad._render._shading import PatchShading

U32 = 2.0**-24  # float32 unit roundoff
LO, HI = 0.2, 0.8  # the checkerboard's texels
# A camera at height 2.2 with a 60 degree field of view over the plate [-1, 1]^2 (z = 0):
# pixels per unit length on the plate, for RES pixels across.
RES = 128
HEIGHT = 2.2
SCALE = (RES / 2) / (HEIGHT * math.tan(math.radians(30)))


def _gamma(n: int) -> float:
    return n * U32 / (1 - n * U32)


def _checker(path, n: int, lo=(LO,) * 3, hi=(HI,) * 3) -> str:
    """An n x n checkerboard EXR (linear): texel (i, j) is ``lo`` where i + j is even."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    even = ((i + j) % 2 == 0)[..., None]
    write_exr(str(path), np.where(even, np.float32(lo), np.float32(hi)).astype(np.float32))
    return str(path)


def _bitmap(name: str, path: str, filt: str = "nearest") -> str:
    # raw: the EXR's linear values as they are (radiance above 1 without a warning)
    return (
        f'<texture type="bitmap" name="{name}"><string name="filename" value="{path}"/>'
        f'<string name="filter_type" value="{filt}"/><boolean name="raw" value="true"/>'
        "</texture>"
    )


def _scene(tmp_path, reflectance: str, *, radiance='<rgb name="radiance" value="4"/>',
           extra: str = "", res: int = RES, spp: int = 4) -> str:  # fmt: skip
    """A plate [-1, 1]^2 facing +z under a 0.6 x 0.6 area light at height 1, seen from above
    with the film's default (gaussian) filter."""
    body = (
        f'<shape type="rectangle" id="plate"><bsdf type="diffuse">{reflectance}</bsdf></shape>'
        '<shape type="rectangle" id="light"><transform name="to_world"><scale value="0.3"/>'
        '<rotate x="1" angle="180"/><translate z="1"/></transform>'
        f'<emitter type="area">{radiance}</emitter></shape>{extra}'
        '<sensor type="perspective"><float name="fov" value="60"/>'
        f'<transform name="to_world"><lookat origin="0, 0, {HEIGHT}" target="0, 0, 0" '
        'up="0, 1, 0"/></transform><film type="hdrfilm">'
        f'<integer name="width" value="{res}"/><integer name="height" value="{res}"/></film>'
        f'<sampler type="independent"><integer name="sample_count" value="{spp}"/></sampler>'
        "</sensor>"
    )
    path = tmp_path / "scene.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


def _solved(path, max_edge: float):
    scene = diffrad.load_scene(path)
    patches = diffrad.make_patches(scene, max_edge=max_edge)
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    return scene, patches, diffrad.solve(patches, ff, tol=1e-8).radiosity


def _flat(patches):
    """The same patches without texture detail: one value per patch, as before issue 12."""
    return dataclasses.replace(patches, textures=())


# A mirror sphere above the camera (seen by no camera ray, lit by nothing): its presence
# makes ``render`` use diffrad's own eye pass.
MIRROR = (
    '<shape type="sphere"><point name="center" value="0, 0, 3"/><float name="radius" '
    'value="0.2"/><bsdf type="conductor"/></shape>'
)


@pytest.mark.parametrize("view", ["plain", "mitsuba", "diffrad"])
def test_texel_pixels_keep_the_texture_ratio(tmp_path, view):
    """Flat shading, two patches (the plate's triangles): inside one patch B is one number,
    so pixels on a dark and a bright texel differ by exactly the texture's ratio."""
    tex = _checker(tmp_path / "checker.exr", 5)  # texels of 0.4: not aligned with patches
    extra = MIRROR if view == "diffrad" else ""
    scene, patches, B = _solved(_scene(tmp_path, _bitmap("reflectance", tex), extra=extra), 10.0)
    assert [k for k, bsdf, _ in patches.textures if bsdf is not None] == [0]
    eye = "mitsuba" if view == "mitsuba" else "auto"
    img = diffrad.render(patches, B, scene.mi_scene, smooth=False, eye_pass=eye,
                         show_progress=False)[..., 0]  # fmt: skip
    # Texel centres at (0, +-0.8) (texel (2, 0) or (2, 4): even, dark) and (+-0.4, +-0.8)
    # (odd, bright), whichever way the bitmap and the film are flipped. y < -|x| and
    # y > |x| lie in one triangle of the plate for either diagonal. 5 x 5 pixels around each
    # centre reach with the gaussian filter (radius 2) at most 4.5 px from it, inside the
    # texel (+-0.2 = +-10 px) and the triangle (0.28 = 14 px from a diagonal).
    c, dy, dx = RES // 2, round(0.8 * SCALE), round(0.4 * SCALE)
    for row in (c - dy, c + dy):
        dark = img[row - 2 : row + 3, c - 2 : c + 3]
        for col in (c - dx, c + dx):
            bright = img[row - 2 : row + 3, col - 2 : col + 3]
            # Each pixel's samples see one value (same texel, same patch): the film's
            # weighted mean returns it up to float32 rounding of the sum and the ratio.
            np.testing.assert_allclose(dark / bright.mean(), LO / HI, rtol=1e-5)
            np.testing.assert_allclose(bright / bright.mean(), 1.0, rtol=1e-5)
    flat = diffrad.render(_flat(patches), B, scene.mi_scene, smooth=False, eye_pass=eye,
                          show_progress=False)[..., 0]  # fmt: skip
    # ... where the flat patches show one value over both texels.
    region = flat[c - dy - 2 : c - dy + 3, c - dx - 2 : c + 3]
    np.testing.assert_allclose(region, region.mean(), rtol=1e-5)


@pytest.mark.parametrize("smooth", [True, False])
def test_camera_weights_show_the_texture(tmp_path, smooth):
    """P B equals the render of a plate with a coloured texture (its ratio differs between
    channels) under a light with a textured radiance."""
    tex = _checker(tmp_path / "rgb.exr", 5, lo=(0.2, 0.7, 0.5), hi=(0.8, 0.3, 0.5))
    light = _checker(tmp_path / "light.exr", 3, lo=(4.0,) * 3, hi=(12.0,) * 3)
    path = _scene(tmp_path, _bitmap("reflectance", tex), radiance=_bitmap("radiance", light),
                  res=48, spp=16)  # fmt: skip
    scene, patches, B = _solved(path, 0.5)
    kinds = {k: (b is not None, e is not None) for k, b, e in patches.textures}
    assert kinds == {0: (True, False), 1: (False, True)}
    P = camera_weights(patches, scene.mi_scene, smooth=smooth, seed=3)
    assert P.pixel_tint is not None
    render = diffrad.render(patches, B, scene.mi_scene, smooth=smooth, seed=3,
                            show_progress=False)  # fmt: skip
    # As tests/test_fit.py (16 spp, gaussian: gamma_6 + 2 gamma_N + 3u), plus the detail's
    # r B + (e - r) E: two products and a sum of terms at most (1 + |e - r|) / e <= 4 times
    # the result (light texels 4 and 12: e >= 1/3; on the plate E = 0), <= 12 u.
    bound = _gamma(6) + 2 * _gamma(16 * 25) + 3 * U32 + 12 * U32
    err = np.abs(P.image(B) - render)
    assert np.all(err <= bound * np.abs(render) + 1e-30), (err / np.abs(render)).max()
    # ... and the detail is there: the flat patches' image differs by far more.
    flat = diffrad.render(_flat(patches), B, scene.mi_scene, smooth=smooth, seed=3,
                          show_progress=False)  # fmt: skip
    lit = render > 1e-3
    assert np.max(np.abs(flat - render)[lit] / render[lit]) > 0.1


def test_texture_constant_over_each_patch_changes_nothing(tmp_path):
    """A 4 x 4 checkerboard on patches of 0.5 lies texel-aligned: every patch sees one texel
    value, so each ratio is x / x = 1 and what a ray sees is bit for bit the flat patches'."""
    tex = _checker(tmp_path / "checker.exr", 4)
    scene, patches, B = _solved(_scene(tmp_path, _bitmap("reflectance", tex), res=32), 0.5)
    assert patches.textures  # textured across patches: the detail is evaluated
    # Hits at random points of every triangle (away from its edges, which lie on texel
    # borders), both sides.
    rng = np.random.default_rng(1)
    n = 4096
    tri = rng.integers(0, len(patches.faces), n)
    b = rng.uniform(0.05, 0.45, (n, 2))
    front = rng.random(n) < 0.5
    patch = np.where(front, patches.tri_front[tri], patches.tri_back[tri])
    args = (mi.UInt32(tri.astype(np.uint32)), mi.Point2f(*b.T.astype(np.float32)),
            mi.Bool(front), mi.Int32(patch.astype(np.int32)), mi.Bool(patch >= 0))  # fmt: skip
    for smooth in (True, False):
        shown = PatchShading(patches, B, smooth=smooth).radiance(*args)
        flat = PatchShading(_flat(patches), B, smooth=smooth).radiance(*args)
        assert np.array_equal(np.array(shown), np.array(flat))
    # Every view, through the film: Mitsuba's film sums a pixel's N = 4 spp x 25 filter taps
    # by atomic adds in any order, so two renders of equal samples agree to 2 gamma_N.
    for kw in ({}, {"smooth": False}, {"eye_pass": "mitsuba"}, {"final_gather": 4}):
        img = diffrad.render(patches, B, scene.mi_scene, show_progress=False, **kw)
        flat = diffrad.render(_flat(patches), B, scene.mi_scene, show_progress=False, **kw)
        np.testing.assert_allclose(img, flat, rtol=2 * _gamma(100), atol=1e-30, err_msg=str(kw))


def test_constant_texture_is_no_texture(tmp_path):
    """A bitmap of one value is a constant reflectance: no detail, the same patches and the
    same image as an ``rgb`` reflectance of that value."""
    const = tmp_path / "grey.exr"
    write_exr(str(const), np.full((4, 4, 3), 0.5, np.float32))
    images, rhos = [], []
    for refl in (_bitmap("reflectance", str(const), "bilinear"),
                 '<rgb name="reflectance" value="0.5"/>'):  # fmt: skip
        scene, patches, B = _solved(_scene(tmp_path, refl, res=32), 0.5)
        assert patches.textures == ()
        rhos.append(patches.reflectance)
        images.append(diffrad.render(patches, B, scene.mi_scene, show_progress=False))
    # Bilinear weights round a texel's 0.5 by an ulp at most: rho's mean is 0.5 to 1e-7.
    np.testing.assert_allclose(rhos[0], rhos[1], rtol=1e-7)
    # ... so B agrees to ~1e-7 and the film adds its order of summation (as above).
    np.testing.assert_allclose(images[0], images[1], rtol=1e-6 + 2 * _gamma(100), atol=1e-30)


@pytest.fixture(scope="module")
def plate_against_path_tracer(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("plate")
    tex = _checker(tmp_path / "checker.exr", 5)
    light = _checker(tmp_path / "light.exr", 3, lo=(4.0,) * 3, hi=(12.0,) * 3)
    path = _scene(tmp_path, _bitmap("reflectance", tex), radiance=_bitmap("radiance", light),
                  res=64)  # fmt: skip
    scene, patches, B = _solved(path, 0.25)
    refs = [
        diffrad.render_reference(scene.mi_scene, spp=256, seed=s, show_progress=False)
        for s in (101, 202)
    ]
    return scene, patches, B, refs


@pytest.mark.parametrize(
    ("options", "factor"),
    [({}, 0.7), ({"final_gather": 16}, 0.3), ({"eye_pass": "mitsuba"}, 0.7)],
)
def test_texture_detail_moves_towards_the_path_tracer(plate_against_path_tracer, options,
                                                      factor):  # fmt: skip
    """Mitsuba's path tracer (unbounded depth, the film's own filter) on the textured plate
    under a textured light: texture detail lowers the relative MSE of every view."""
    scene, patches, B, (ref1, ref2) = plate_against_path_tracer
    reference = 0.5 * (ref1 + ref2)
    # The reference's own noise (as tests/test_render.py): relMSE(ref1, ref2) / 4.
    noise = diffrad.compare_images(ref1, ref2).relative_mse / 4

    def error(p):
        image = diffrad.render(p, B, scene.mi_scene, show_progress=False, **options)
        return diffrad.compare_images(image, reference).relative_mse - noise

    detailed, flat = error(patches), error(_flat(patches))
    # Measured: 1.93e-2 against 3.53e-2 (plain view and Mitsuba's eye pass: what remains is
    # the smooth-shaded B across patches of 0.25), 2.25e-3 against 1.35e-2 with the final
    # gather, which also takes rho(x) and the light's E(y) per point; the reference's noise
    # is 2.8e-5. The factors leave 25% (plain) and 75% (gather) over the measured ratios
    # (0.55, 0.17): the flat rendering's texel contrast error is what has to go.
    assert noise < 0.01 * flat
    assert detailed < factor * flat, (detailed, flat)


def test_saved_solution_keeps_the_texture_detail(tmp_path):
    """``solution.npz`` stores uv and the patch means; the textured BSDFs and emitters come
    back from the scene file, so ``diffrad render DIR`` shows the same detail."""
    from diffrad._solvers._saved import load_solution, save_solution

    tex = _checker(tmp_path / "checker.exr", 5)
    light = _checker(tmp_path / "light.exr", 3, lo=(4.0,) * 3, hi=(12.0,) * 3)
    path = _scene(tmp_path, _bitmap("reflectance", tex), radiance=_bitmap("radiance", light),
                  res=32)  # fmt: skip
    scene, patches, B = _solved(path, 0.5)
    save_solution(str(tmp_path / "solution.npz"), patches, B, scene_path=path)
    loaded, B2, _ = load_solution(str(tmp_path))
    assert [(k, b is not None, e is not None) for k, b, e in loaded.textures] == [
        (0, True, False),
        (1, False, True),
    ]
    np.testing.assert_array_equal(loaded.uv, patches.uv)
    args = (mi.UInt32(np.arange(len(patches.faces), dtype=np.uint32)),
            dr_point(len(patches.faces)), mi.Bool(True),
            mi.Int32(patches.tri_front.astype(np.int32)), mi.Bool(True))  # fmt: skip
    before = np.array(PatchShading(patches, B).radiance(*args))
    after = np.array(PatchShading(loaded, B2).radiance(*args))
    assert np.array_equal(before, after)
    assert not np.array_equal(before, np.array(PatchShading(_flat(patches), B).radiance(*args)))


def dr_point(n: int):
    """Barycentrics (0.2, 0.3) in each of ``n`` triangles."""
    return mi.Point2f(np.full(n, 0.2, np.float32), np.full(n, 0.3, np.float32))
