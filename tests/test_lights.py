"""Point, spot, directional and environment emitters: their direct light reaches the patches by
shadow rays, checked against closed forms (issue 12)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import diffrad
from diffrad._formfactors._direct import direct_irradiance


def _scene(tmp_path, body: str, *, name="scene.xml") -> str:
    path = tmp_path / name
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


PLATE = (
    '<shape type="rectangle" id="plate">{transform}'
    '<bsdf type="diffuse"><rgb name="reflectance" value="{rho}"/></bsdf></shape>'
)


def _sensor(fov, origin: str, width: int, height: int, rfilter: str = "") -> str:
    """A perspective camera looking at the origin, 4 spp."""
    return (
        f'<sensor type="perspective"><float name="fov" value="{fov}"/>'
        f'<transform name="to_world"><lookat origin="{origin}" target="0, 0, 0" up="0, 1, 0"/>'
        f'</transform><film type="hdrfilm"><integer name="width" value="{width}"/>'
        f'<integer name="height" value="{height}"/>{rfilter}</film>'
        '<sampler type="independent"><integer name="sample_count" value="4"/></sampler>'
        "</sensor>"
    )


def _solved(path, *, max_edge, samples):
    """(scene, patches with their direct light, B) of a small scene."""
    scene = diffrad.load_scene(path)
    patches = diffrad.compute_direct_light(
        diffrad.make_patches(scene, max_edge=max_edge), samples=samples, show_progress=False
    )
    ff = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    return scene, patches, diffrad.solve(patches, ff).radiosity


def _patches(path, max_edge=0.25):
    return diffrad.make_patches(diffrad.load_scene(path), max_edge=max_edge)


def test_point_light_over_a_plate_gives_intensity_times_solid_angle(tmp_path):
    """Mean irradiance of a plate under an isotropic point light is I * Omega / A, Omega the
    plate's solid angle seen from the light (the rectangle [-1, 1]^2 at distance h)."""
    h, intensity = 0.7, 10.0
    path = _scene(
        tmp_path,
        PLATE.format(transform="", rho=0.5)
        + f'<emitter type="point"><point name="position" x="0.3" y="0" z="{h}"/>'
        f'<rgb name="intensity" value="{intensity}"/></emitter>',
    )
    patches = _patches(path)
    samples = 64
    H = direct_irradiance(patches, samples=samples, show_progress=False)
    area = patches.area.sum()
    mean = float((H[:, 0] * patches.area).sum() / area)

    def corner(x, y):  # solid angle of [0, x] x [0, y] at height h over the origin (signed)
        return math.atan(x * y / (h * math.sqrt(x * x + y * y + h * h)))

    xs, ys = (-1.3, 0.7), (-1.0, 1.0)  # the plate relative to the light's foot point
    omega = sum(corner(x, y) * np.sign(x) * np.sign(y) for x in xs for y in ys)
    expected = intensity * omega / area
    # Each sample is I h / d^3 at a point of the plate (uniform in area, stratified, which can
    # only lower the variance): sigma / sqrt(N) of that integrand bounds the error; 5 sigma.
    g = np.linspace(-1, 1, 801)
    x, y = np.meshgrid(g - 0.3, g)
    f = intensity * h / (x * x + y * y + h * h) ** 1.5
    sigma = f.std() / math.sqrt(patches.n * samples)
    assert mean == pytest.approx(expected, abs=5 * sigma)
    assert sigma < 1e-2 * expected  # the check is sharp enough to mean something


def test_directional_light_on_a_tilted_plate_gives_irradiance_times_cosine(tmp_path):
    """B = rho E cos(theta): a delta light and a flat plate, so exact up to float32."""
    theta, irradiance, rho = 0.6, 3.0, 0.4
    path = _scene(
        tmp_path,
        PLATE.format(
            transform=f'<transform name="to_world"><rotate x="1" angle="{math.degrees(theta)}"/>'
            "</transform>",
            rho=rho,
        )
        + '<emitter type="directional"><vector name="direction" x="0" y="0" z="-1"/>'
        f'<rgb name="irradiance" value="{irradiance}"/></emitter>',
    )
    patches = diffrad.compute_direct_light(_patches(path), samples=4, show_progress=False)
    ff = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    B = diffrad.solve(patches, ff).radiosity
    # float32 cosines and radiance products: a few ulps of 1.2e-7.
    np.testing.assert_allclose(B, rho * irradiance * math.cos(theta), rtol=1e-5)


@pytest.mark.parametrize("kind", ["constant", "envmap"])
def test_plate_under_a_uniform_sky_gives_rho_pi_L(tmp_path, kind):
    """An upward plate under a sky of radiance L: H = pi L, B = rho pi L. ``envmap`` (a
    constant bitmap, sampled by its luminance) and ``constant`` must agree with the closed
    form; the estimator's own spread bounds the error (5 standard errors of the patch mean)."""
    L, rho = 1.5, 0.6
    if kind == "constant":
        sky = f'<emitter type="constant"><rgb name="radiance" value="{L}"/></emitter>'
    else:
        img = np.full((16, 32, 3), L, dtype=np.float32)
        exr = tmp_path / "sky.exr"
        from diffrad._core._imageio import write_exr

        write_exr(str(exr), img)
        sky = f'<emitter type="envmap"><string name="filename" value="{exr}"/></emitter>'
    path = _scene(tmp_path, PLATE.format(transform="", rho=rho) + sky)
    patches = _patches(path, max_edge=0.5)
    samples = 256
    H = direct_irradiance(patches, samples=samples, show_progress=False)
    # Worst case for the sampling: the sphere sampled uniformly, each sample 4 pi L cos on the
    # upper half (0 below): sd = 4 pi L sqrt(1/6 - 1/16) per sample.
    sigma = 4 * math.pi * L * math.sqrt(1 / 6 - 1 / 16) / math.sqrt(samples)
    np.testing.assert_allclose(H, math.pi * L, atol=5 * sigma)
    assert np.mean(H) == pytest.approx(math.pi * L, abs=5 * sigma / math.sqrt(patches.n))
    ff = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    solved = diffrad.solve(dataclass_replace(patches, irradiance=H), ff).radiosity
    np.testing.assert_allclose(solved, rho * H, rtol=1e-5)  # a lone plate: B = rho H


def dataclass_replace(patches, **kw):
    import dataclasses

    return dataclasses.replace(patches, **kw)


def test_an_occluder_casts_an_exact_shadow(tmp_path):
    """Patches below an opaque square that covers the point light's whole view of them get
    no light at all (every shadow ray is blocked); patches outside it get light."""
    path = _scene(
        tmp_path,
        PLATE.format(transform="", rho=0.5)
        + '<shape type="rectangle" id="blocker"><transform name="to_world">'
        '<scale value="0.3"/><translate z="0.5"/></transform>'
        '<bsdf type="diffuse"/></shape>'
        '<emitter type="point"><point name="position" x="0" y="0" z="1"/>'
        '<rgb name="intensity" value="1"/></emitter>',
    )
    patches = _patches(path, max_edge=0.1)
    H = direct_irradiance(patches, samples=16, show_progress=False)
    plate = np.array([patches.shape_ids[s] == "plate" for s in patches.shape])
    corners = patches.vertices[patches.faces[patches.patch_tri]]  # (n, 3, 3)
    # The blocker (half-width 0.3 at height 0.5) shadows |x|, |y| < 0.6 on the plate.
    umbra = plate & np.all(np.abs(corners[..., :2]).max(axis=1) < 0.59, axis=1)
    lit = plate & np.all(np.abs(corners[..., :2]).min(axis=1) > 0.61, axis=1)
    assert umbra.sum() > 10 and lit.sum() > 10
    assert np.all(H[umbra] == 0.0)
    assert np.all(H[lit] > 0.0)


def test_solve_refuses_untraced_direct_light(tmp_path):
    path = _scene(
        tmp_path,
        PLATE.format(transform="", rho=0.5)
        + '<emitter type="point"><point name="position" x="0" y="0" z="1"/></emitter>',
    )
    patches = _patches(path)
    ff = diffrad.compute_form_factors(patches, rays=16, show_progress=False)
    with pytest.raises(diffrad.DiffradError, match="compute_direct_light"):
        diffrad.solve(patches, ff)


def test_the_sky_is_seen_where_eye_rays_leave_the_scene(tmp_path):
    """A camera looking past a small plate into a constant sky: every pixel that misses the
    plate shows L exactly, as in Mitsuba's path tracer."""
    L = 0.8
    path = _scene(
        tmp_path,
        PLATE.format(
            transform='<transform name="to_world"><scale value="0.2"/></transform>', rho=0.5
        )
        + f'<emitter type="constant"><rgb name="radiance" value="{L}"/></emitter>'
        + _sensor(40, "0, 0, 3", 24, 16, '<rfilter type="box"/>'),
    )
    scene, patches, B = _solved(path, max_edge=0.1, samples=64)
    # The patch view (the sky's light on the plate per patch, not drawn at each pixel).
    img = diffrad.render(patches, B, scene.mi_scene, direct="patch", show_progress=False)
    border = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]])
    np.testing.assert_allclose(border, L, rtol=1e-6)  # float32 film accumulation
    # The plate itself: B / pi = rho H / pi, about rho L at the centre.
    centre = img[img.shape[0] // 2, img.shape[1] // 2]
    assert centre == pytest.approx(np.full(3, 0.5 * L), rel=0.05)


def test_camera_weights_carry_the_sky_as_a_background(tmp_path):
    """With an environment the model image of ``fit`` is P B + background, and it still
    reproduces ``diffrad.render`` (the same samples; float32 film against float64 sums)."""
    from diffrad._render._camera import camera_weights

    img = np.linspace(0.2, 2.0, 16 * 32 * 3, dtype=np.float32).reshape(16, 32, 3)
    from diffrad._core._imageio import write_exr

    write_exr(str(tmp_path / "sky.exr"), img)
    path = _scene(
        tmp_path,
        PLATE.format(
            transform='<transform name="to_world"><scale value="0.3"/></transform>', rho=0.5
        )
        + f'<emitter type="envmap"><string name="filename" value="{tmp_path / "sky.exr"}"/>'
        "</emitter>" + _sensor(60, "0.5, 0.3, 2", 20, 14),
    )
    scene, patches, B = _solved(path, max_edge=0.2, samples=16)
    # The camera weights model the patch view (the direct light per patch, as solved).
    rendered = diffrad.render(patches, B, scene.mi_scene, direct="patch", show_progress=False)
    cam = camera_weights(patches, scene.mi_scene)
    assert cam.background is not None and cam.background.max() > 0.2
    np.testing.assert_allclose(cam.image(B), rendered, rtol=2e-6, atol=1e-6)


ORTHO = (
    '<sensor type="orthographic"><transform name="to_world">'
    '<lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>'
    '<film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>'
    '<rfilter type="box"/></film><sampler type="independent">'
    '<integer name="sample_count" value="{spp}"/></sampler></sensor>'
)


@pytest.mark.parametrize(
    "light",
    [
        '<emitter type="spot"><transform name="to_world"><lookat origin="0.4, 0.2, 1.2" '
        'target="0, 0, 0" up="0, 1, 0"/></transform><rgb name="intensity" value="20"/>'
        '<float name="cutoff_angle" value="40"/><float name="beam_width" value="25"/></emitter>',
        '<emitter type="sunsky"><float name="sun_scale" value="0.2"/></emitter>',
    ],
    ids=["spot", "sunsky"],
)
def test_other_emitters_agree_with_the_path_tracer(tmp_path, light):
    """A lone plate seen straight down by an orthographic camera that it fills: every pixel
    shows rho H(x) / pi, so the image mean is rho / pi times the plate's mean irradiance, the
    quantity diffrad traces; Mitsuba's path tracer on the same file must agree within five
    standard errors of the two estimates (the path tracer's from four independent quarter
    renders, diffrad's from four seeds)."""
    rho, spp = 0.5, 64
    path = _scene(tmp_path, PLATE.format(transform="", rho=rho) + light + ORTHO.format(spp=spp))
    scene = diffrad.load_scene(path)
    patches = diffrad.make_patches(scene, max_edge=0.25)
    means = [
        float((direct_irradiance(patches, samples=64, seed=k, show_progress=False).mean(axis=1)
               * patches.area).sum() / patches.area.sum())
        for k in range(4)
    ]  # fmt: skip
    ours = rho / math.pi * float(np.mean(means))
    se_ours = rho / math.pi * float(np.std(means, ddof=1)) / 2.0
    quarters = [
        float(diffrad.render_reference(scene.mi_scene, spp=spp, seed=k, show_progress=False)
              .mean())
        for k in range(4)
    ]  # fmt: skip
    ref = float(np.mean(quarters))
    se_ref = float(np.std(quarters, ddof=1)) / 2.0
    assert ref > 0
    assert abs(ours - ref) <= 5 * math.hypot(se_ours, se_ref) + 1e-6 * ref, (ours, ref)


def test_fit_recovers_a_reflectance_lit_by_the_sky(tmp_path):
    """``diffrad fit`` models the sky too: source E + rho H (H traced once) and camera pixels
    that see the sky. A target in the model's range (P B(rho*) + background) must give rho*
    back to the optimiser's tolerance; a model without the sky could not fit it at all."""
    path = _scene(
        tmp_path,
        PLATE.format(
            transform='<transform name="to_world"><scale value="0.3"/></transform>', rho=0.5
        )
        + '<emitter type="constant"><rgb name="radiance" value="1.2"/></emitter>'
        + _sensor(60, "0.5, 0.3, 2", 20, 14),
    )
    scene = diffrad.load_scene(path)
    problem = diffrad.fit_problem(scene, max_edge=0.2, rays=16)
    assert problem.patches.irradiance is not None
    exact = diffrad.solve(problem.patches, problem.form_factors, tol=1e-12, precision="float64")
    target = problem.cameras[0].image(exact.radiosity)
    assert problem.cameras[0].background.max() > 1.0  # pixels that see the sky
    start = {"plate": (0.2, 0.2, 0.2)}
    res = diffrad.fit(problem, [target], fit_reflectance=["plate"], initial_reflectance=start)
    assert res.status == "converged"
    np.testing.assert_allclose(res.reflectance("plate"), 0.5, rtol=1e-6)


def test_light_basis_counts_the_direct_light_once(tmp_path):
    """Relighting by linearity with an area light and a sky: one unit solution per area
    light (without the sky) and one for the sky; their sum at unit strengths is the solve."""
    path = _scene(
        tmp_path,
        PLATE.format(transform="", rho=0.5)
        + '<shape type="rectangle" id="lamp"><transform name="to_world"><scale value="0.2"/>'
        '<rotate x="1" angle="180"/><translate z="1"/></transform><bsdf type="diffuse"/>'
        '<emitter type="area"><rgb name="radiance" value="3"/></emitter></shape>'
        '<emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>',
    )
    patches = diffrad.compute_direct_light(_patches(path), samples=16, show_progress=False)
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    basis = diffrad.light_basis(patches, ff, tol=1e-10, precision="float64")
    assert basis.ids == ("lamp", "direct light")
    B, _ = basis.combine({})
    full = diffrad.solve(patches, ff, tol=1e-10, precision="float64").radiosity
    np.testing.assert_allclose(B, full, rtol=1e-8, atol=1e-12)  # linearity, float64 solves
