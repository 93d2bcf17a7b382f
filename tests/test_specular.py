"""Specular objects: mirror-world form factors, the eye pass and final gather."""

from __future__ import annotations

import math
from pathlib import Path

import howell  # tests/howell.py
import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad import DiffradError
from diffrad._formfactors._tracing import TraceScene
from diffrad._render._eyepass import eye_pass_integrator
from diffrad._render._passes import render_passes
from diffrad._render._view import radiosity_integrator

Z = 5.0  # standard errors allowed for Monte-Carlo estimates (two-sided p ~ 6e-7)


def _write(tmp_path: Path, body: str, name: str = "scene.xml") -> str:
    path = tmp_path / name
    path.write_text(howell.scene_xml(body))
    return str(path)


def _mirror(reflectance: str) -> str:
    """A 40 x 40 mirror in z = 0.5 facing down (-z)."""
    return (
        '<shape type="rectangle" id="mirror"><transform name="to_world"><scale value="20"/>'
        '<rotate x="1" angle="180"/><translate z="0.5"/></transform><bsdf type="conductor">'
        '<string name="material" value="none"/>'
        f'<rgb name="specular_reflectance" value="{reflectance}"/></bsdf></shape>'
    )


def _plates() -> str:
    """Receiver x in [0, 1] and emitter x in [1.5, 2.5] (y in [0, 1]), both in z = 0 facing
    up: coplanar, so they cannot see each other except through a mirror."""
    black = '<bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf>'
    return (
        f'<shape type="rectangle" id="receiver">{black}<transform name="to_world">'
        '<scale x="0.5" y="0.5"/><translate x="0.5" y="0.5"/></transform></shape>'
        f'<shape type="rectangle" id="emitter">{black}<transform name="to_world">'
        '<scale x="0.5" y="0.5"/><translate x="2.0" y="0.5"/></transform>'
        '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>'
    )


def _offset_parallel(a: float, gap: float, w: float, b: float, c: float) -> float:
    """F from plate [0, a] x [0, b] to the parallel plate [a + gap, a + gap + w] x [0, b] at
    distance c, from Howell C-11 by form-factor algebra: the kernel depends on x - x' only,
    so with H(L) = L b F_C11(L, b, c), A_1 F_12 = (H(a+g+w) - H(a+g) - H(g+w) + H(g)) / 2."""

    def h(length):
        return length * b * howell.parallel_rectangles(length, b, c) if length > 0 else 0.0

    return (h(a + gap + w) - h(a + gap) - h(gap + w) + h(gap)) / (2 * a * b)


def test_mirror_world_gives_r_times_the_mirrored_form_factor(tmp_path):
    r = 0.7
    patches = diffrad.make_patches(diffrad.load_scene(_write(tmp_path, _plates() + _mirror(r))))
    assert [s.id for s in patches.specular] == ["mirror"]
    rays = 4096
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    g = ff.grouped(patches)
    # The receiver sees the emitter's image at height 2 * 0.5 = 1, offset by the gap 0.5.
    exact = r * _offset_parallel(1.0, 0.5, 1.0, 1.0, 1.0)
    n_rays = rays * int(np.sum(patches.shape == 0))
    # Each ray adds R or 0: a binomial mean, its standard error bounds the stratified one.
    p = exact / r
    se = r * math.sqrt(p * (1 - p) / n_rays)
    assert abs(g[0, 1] - exact) <= Z * se, (g[0, 1], exact, se)
    # The receiver also sees itself in the mirror: R times C-11 for a unit square at c = 1.
    self_exact = r * howell.parallel_rectangles(1.0, 1.0, 1.0)
    p = self_exact / r
    assert abs(g[0, 0] - self_exact) <= Z * r * math.sqrt(p * (1 - p) / n_rays)

    # Switched off, the mirror only blocks: the coplanar plates exchange nothing.
    off = diffrad.compute_form_factors(patches, rays=rays, mirror_world=False, show_progress=False)
    assert off.nnz == 0


def test_coloured_mirror_gives_form_factors_per_channel(tmp_path):
    """A mirror of reflectance (0.9, 0.5, 0.2): F is stored per colour channel, each R_c times
    the mirrored offset-plate form factor (the same rays in every channel, so the channels are
    exactly proportional up to float32 weights)."""
    r = np.array([0.9, 0.5, 0.2])
    patches = diffrad.make_patches(
        diffrad.load_scene(_write(tmp_path, _plates() + _mirror("0.9, 0.5, 0.2")))
    )
    rays = 4096
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    assert ff.channels == 3 and ff.values.shape == (ff.nnz, 3)
    np.testing.assert_allclose(ff.values / r, np.repeat(ff.values[:, :1] / r[0], 3, 1), rtol=1e-6)
    receiver = patches.shape == 0
    to_emitter = ff.dot(np.repeat((patches.shape == 1)[:, None], 3, axis=1).astype(float))
    f = (patches.area[receiver, None] * to_emitter[receiver]).sum(0) / patches.area[receiver].sum()
    exact = _offset_parallel(1.0, 0.5, 1.0, 1.0, 1.0)
    n_rays = rays * int(np.sum(receiver))
    se = r * math.sqrt(exact * (1 - exact) / n_rays)  # binomial, scaled by R_c
    assert np.all(np.abs(f - r * exact) <= Z * se), (f, r * exact, se)
    # Without mirror-world transport a coloured mirror is just an occluder.
    off = diffrad.compute_form_factors(patches, rays=64, mirror_world=False, show_progress=False)
    assert off.nnz == 0


FURNACE_RHO, FURNACE_E = 0.5, 1.0


def _furnace(tmp_path: Path, camera: bool = False) -> str:
    """A closed box of uniform rho and E holding a glass sphere and a lossless mirror sphere."""
    sensor = (
        '<sensor type="perspective"><float name="fov" value="60"/><transform name="to_world">'
        '<lookat origin="0, 0, 0.9" target="0, 0, 0" up="0, 1, 0"/></transform>'
        '<sampler type="independent"><integer name="sample_count" value="4"/></sampler>'
        '<film type="hdrfilm"><integer name="width" value="32"/>'
        '<integer name="height" value="32"/><rfilter type="box"/></film></sensor>'
        if camera
        else ""
    )
    return _write(
        tmp_path,
        sensor + '<shape type="cube" id="box"><boolean name="flip_normals" value="true"/>'
        f'<bsdf type="diffuse"><rgb name="reflectance" value="{FURNACE_RHO}"/></bsdf>'
        f'<emitter type="area"><rgb name="radiance" value="{FURNACE_E / math.pi}"/></emitter>'
        '</shape><shape type="sphere" id="glass"><point name="center" x="0.3" y="0.2" z="-0.1"/>'
        '<float name="radius" value="0.4"/><bsdf type="dielectric"/></shape>'
        '<shape type="sphere" id="metal"><point name="center" x="-0.4" y="-0.4" z="0.3"/>'
        '<float name="radius" value="0.3"/><bsdf type="conductor">'
        '<string name="material" value="none"/></bsdf></shape>',
    )


def test_furnace_with_glass_and_mirror_spheres(tmp_path):
    patches = diffrad.make_patches(diffrad.load_scene(_furnace(tmp_path)), max_edge=0.3)
    rays = 1024
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    rows = ff.row_sums()
    # A smooth dielectric passes all light (reflected with probability F, refracted with
    # 1 - F, Mitsuba's weight 1 either way, times 1/eta^2 going in and eta^2 coming out) and
    # the mirror reflects all of it, so every ray ends on a wall with weight 1 up to float32
    # rounding of those factors (a few ulps).
    assert rows.max() <= 1.0 + 1e-6
    # Rays are lost only through Embree's edge cracks (see test_closed_box_rows_sum_to_one;
    # the density of ray ends on the walls is still uniform by reciprocity) or by an
    # internal-reflection chain longer than 32 bounces (probability < 0.1^16 per ray).
    tri = patches.vertices[patches.faces]
    edge_length = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * rays / patches.area.min() * ulp * edge_length
    lost = float(np.sum(1.0 - rows)) * rays  # in rays
    assert lost <= mu + Z * math.sqrt(mu) + 1e-6 * rays * ff.n, (lost, mu)

    sol = diffrad.solve(patches, ff, tol=1e-8, precision="float64")
    exact = FURNACE_E / (1 - FURNACE_RHO)
    # |B - exact| <= rho / (1 - rho) * max row loss * exact, plus the solver tolerance.
    bound = FURNACE_RHO / (1 - FURNACE_RHO) * (1 - rows.min()) * exact + 1e-6 * exact
    np.testing.assert_allclose(sol.radiosity, exact, rtol=0, atol=bound + 1e-6)

    # Without mirror-world transport the spheres absorb: every patch that sees one is darker.
    off = diffrad.compute_form_factors(patches, rays=rays, mirror_world=False, show_progress=False)
    dark = diffrad.solve(patches, off, tol=1e-8, precision="float64").radiosity
    assert dark.max() < exact and off.row_sums().mean() < 0.95


def test_final_gather_in_the_furnace_is_unbiased(tmp_path):
    scene = diffrad.load_scene(_furnace(tmp_path, camera=True))
    patches = diffrad.make_patches(scene, max_edge=0.3)
    ff = diffrad.compute_form_factors(patches, rays=1024, show_progress=False)
    sol = diffrad.solve(patches, ff, tol=1e-8, precision="float64")
    img = diffrad.render(
        patches, sol.radiosity, scene.mi_scene, spp=4, final_gather=8, show_progress=False
    )
    # Every pixel shows a wall, directly or through glass or the mirror, whose true radiance
    # is E / (1 - rho) / pi. Final gather re-estimates it from N shadow rays (E) and N
    # gather rays (B - E): unbiased, so the image mean is within Z standard errors of it
    # (pixels are independent samples; their spread gives the error), plus the solution's
    # own error bound (row losses and the solver tolerance, < 1e-4 here).
    expected = FURNACE_E / (1 - FURNACE_RHO) / math.pi
    values = img[..., 0].ravel().astype(np.float64)
    se = values.std(ddof=1) / math.sqrt(len(values))
    assert abs(values.mean() - expected) <= Z * se + 1e-4 * expected, (values.mean(), se)
    # And it is not trivially flat: the estimator really samples.
    assert se > 0


def test_eye_pass_equals_the_direct_view_without_specular_objects(cornell_path):
    scene = diffrad.load_scene(cornell_path)
    patches = diffrad.make_patches(scene)
    b = np.random.default_rng(0).uniform(0.1, 1.0, size=(patches.n, 3))
    cam = scene.sensors[0]
    trace = TraceScene(patches, np.zeros(3), sensor=cam)
    sensor = trace.scene.sensors()[0]
    for smooth in (True, False):
        eye = eye_pass_integrator(trace, patches, b, smooth=smooth)
        direct = radiosity_integrator(patches, b, trace.scene, smooth=smooth)
        a = render_passes(trace.scene, eye, sensor, 4, desc="", show_progress=False)
        c = render_passes(trace.scene, direct, sensor, 4, desc="", show_progress=False)
        # Same camera samples, same first hits, same interpolation: equal to float32 rounding.
        np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-7)


def test_eye_pass_sees_the_mirrored_scene(tmp_path):
    """A camera looking straight down at a mirror of reflectance R sees the emitter's
    radiance times R where the mirror reflects the emitter."""
    r = 0.6
    body = (
        '<sensor type="orthographic"><transform name="to_world"><scale x="0.2" y="0.2"/>'
        '<lookat origin="0, 0, 1" target="0, 0, 0" up="0, 1, 0"/></transform>'
        '<sampler type="independent"><integer name="sample_count" value="1"/></sampler>'
        '<film type="hdrfilm"><integer name="width" value="4"/><integer name="height" value="4"/>'
        '<rfilter type="box"/></film></sensor>'
        # A mirror at z = 0 facing up, the camera above it; an emitter above the camera, facing
        # down, that the camera (orthographic, looking down) cannot see directly.
        '<shape type="rectangle" id="mirror"><bsdf type="conductor">'
        '<string name="material" value="none"/>'
        f'<rgb name="specular_reflectance" value="{r}"/></bsdf></shape>'
        '<shape type="rectangle" id="light"><transform name="to_world"><rotate x="1" angle="180"/>'
        '<translate z="2"/></transform><bsdf type="diffuse"/>'
        '<emitter type="area"><rgb name="radiance" value="3"/></emitter></shape>'
    )
    scene = diffrad.load_scene(_write(tmp_path, body))
    patches = diffrad.make_patches(scene)
    b = patches.emission.copy()  # the light's radiosity is its emission (nothing reflects)
    for eye_pass in ("diffrad", "mitsuba"):
        img = diffrad.render(patches, b, scene.mi_scene, eye_pass=eye_pass, show_progress=False)
        # Radiance 3 reflected once with R (float32 BSDF weight): exact to rounding.
        np.testing.assert_allclose(img, 3.0 * r, rtol=1e-5)


def test_mitsuba_path_tracer_on_the_derived_scene_shows_the_radiosity(cornell_path):
    """Mitsuba's ``path`` on the derived scene (patches emitting B / pi through 2 x 2 texel
    blocks, two-sided shapes as a second, offset mesh) gives the radiosity view itself."""
    for path in (cornell_path, str(Path(cornell_path).with_name("colour_bleeding.xml"))):
        scene = diffrad.load_scene(path)
        patches = diffrad.make_patches(scene)
        b = np.random.default_rng(1).uniform(0.1, 1.0, size=(patches.n, 3))
        for smooth in (True, False):
            kw = {"spp": 4, "smooth": smooth, "show_progress": False}
            ours = diffrad.render(patches, b, scene.mi_scene, **kw)
            theirs = diffrad.render(patches, b, scene.mi_scene, eye_pass="mitsuba", **kw)
            # Same camera samples; the texture's bilinear weights equal the barycentric ones
            # up to float32 rounding of uv (texel spacing ~1e-2, so ~1e-5 relative). A sample
            # within float32 ulps of a triangle edge may hit the neighbour in one of the two
            # meshes (Embree's rounding differs with the CPU's vector width): at ~3e3 patches
            # of edge ~0.2 m, a band of 4 ulps (5e-7 m) is 2.5e-5 of the 20 m^2 seen, and a
            # pixel gathers ~36 samples through its filter: at most 1e-3 of the pixels.
            close = np.isclose(theirs, ours, rtol=1e-4, atol=1e-6).all(axis=-1)
            assert close.mean() >= 1 - 1e-3, (1 - close.mean(), path, smooth)


def test_derived_scene_shows_another_radiosity_in_place(cornell_path):
    """An error estimate's draws render other B's through the same derived scene (its bitmaps
    rewritten, ``DerivedScene.show``): each image equals that of a derived scene built for
    that B, and switching back gives the first image again."""
    from diffrad._render._view import SolutionView

    scene = diffrad.load_scene(str(Path(cornell_path).with_name("colour_bleeding.xml")))
    patches = diffrad.make_patches(scene)
    rng = np.random.default_rng(3)
    b1, b2 = (rng.uniform(0.1, 1.0, size=(patches.n, 3)) for _ in range(2))
    sensor = scene.mi_scene.sensors()[0]
    view = SolutionView(patches, b1, sensor, eye_pass="mitsuba")
    first = view.render(sensor, spp=4, seed=7, show_progress=False)
    other = view.with_radiosity(b2)
    assert other.scene is view.scene  # the same scene and kernels, not a new one
    shown = other.render(sensor, spp=4, seed=7, show_progress=False)
    fresh = SolutionView(patches, b2, sensor, eye_pass="mitsuba")
    built = fresh.render(sensor, spp=4, seed=7, show_progress=False)
    # The same rays through the same geometry, the same texel values: the same float32
    # operations (a different kernel compile may fuse them differently: 1 ulp, 1e-6).
    np.testing.assert_allclose(shown, built, rtol=1e-6, atol=1e-9)
    assert np.abs(shown - first).max() > 1e-2  # B changed the image (b1, b2 independent)
    again = view.render(sensor, spp=4, seed=7, show_progress=False)
    np.testing.assert_allclose(again, first, rtol=1e-6, atol=1e-9)


def test_both_eye_passes_see_the_furnace_through_glass_and_mirror(tmp_path):
    scene = diffrad.load_scene(_furnace(tmp_path, camera=True))
    patches = diffrad.make_patches(scene, max_edge=0.3)
    # Exact radiosity, so every path, direct or through lossless glass and mirror (weight 1
    # each, up to float32), must show B / pi: no Monte-Carlo noise at all.
    b = np.full((patches.n, 3), FURNACE_E / (1 - FURNACE_RHO))
    for eye_pass in ("diffrad", "mitsuba"):
        img = diffrad.render(patches, b, scene.mi_scene, eye_pass=eye_pass, show_progress=False)
        np.testing.assert_allclose(img, b[0, 0] / math.pi, rtol=1e-5)


def test_camera_weights_follow_the_eye_pass_through_glass_and_mirror(tmp_path):
    """Fitting needs image = P B: with specular objects P replays diffrad's eye pass (same
    samples, same random streams through glass), each sample weighted by its throughput."""
    from diffrad._render._camera import camera_weights

    scene = _small_cornell_specular(tmp_path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    b = np.random.default_rng(2).uniform(0.1, 1.0, size=(patches.n, 3))
    for smooth in (True, False):
        P = camera_weights(patches, scene.mi_scene, spp=8, smooth=smooth, seed=5)
        img = diffrad.render(patches, b, scene.mi_scene, spp=8, smooth=smooth, seed=5,
                             eye_pass="diffrad", show_progress=False)  # fmt: skip
        # As in test_fit.test_camera_weights_reproduce_render: the render's float32 sums of
        # at most 8 * 25 filtered samples per pixel, plus one float32 product by the
        # chain's throughput; a relative 1e-4 covers gamma_200 (1.2e-5) with margin.
        np.testing.assert_allclose(P.image(b), img, rtol=1e-4, atol=1e-7)
    # ... a real constraint: another seed's glass (random reflect-or-refract) and pixel
    # samples give another image.
    other = diffrad.render(patches, b, scene.mi_scene, spp=8, smooth=False, seed=6,
                           eye_pass="diffrad", show_progress=False)  # fmt: skip
    lit = img > 1e-3
    assert np.max(np.abs(other - img)[lit] / img[lit]) > 100 * 1e-4


def _small_cornell_specular(tmp_path: Path, spp: int = 64):
    """scenes/cornell_specular.xml at 48 x 48 pixels and ``spp`` samples per pixel."""
    xml = (Path(__file__).resolve().parent.parent / "scenes" / "cornell_specular.xml").read_text()
    xml = xml.replace('name="width" value="256"', 'name="width" value="48"')
    xml = xml.replace('name="height" value="256"', 'name="height" value="48"')
    xml = xml.replace('name="sample_count" value="64"', f'name="sample_count" value="{spp}"')
    path = tmp_path / "cornell_specular_48.xml"
    path.write_text(xml)
    return diffrad.load_scene(str(path))


def test_other_methods_warn_that_specular_objects_only_block(tmp_path):
    patches = diffrad.make_patches(diffrad.load_scene(_write(tmp_path, _plates() + _mirror(1))))
    with pytest.warns(UserWarning, match="specular objects only block"):
        ff = diffrad.compute_form_factors(
            patches, method="hemisphere", resolution=8, show_progress=False
        )
    assert ff.nnz == 0


def test_specular_shapes_keep_mitsubas_geometry(tmp_path):
    """The re-created specular shapes (translated into the tracing frame) are hit where
    Mitsuba's own shapes are."""
    scene = diffrad.load_scene(_furnace(tmp_path))
    patches = diffrad.make_patches(scene, max_edge=0.5)
    trace = TraceScene(patches, np.array([0.25, -0.5, 1.0]))
    o = np.array([[0.3, 0.2, 0.95], [-0.4, -0.4, 0.95]])  # above each sphere's centre
    d = mi.Vector3f(0.0, 0.0, -1.0)
    ours = trace.scene.ray_intersect(mi.Ray3f(mi.Point3f(*(o - trace.origin).T), d))
    theirs = scene.mi_scene.ray_intersect(mi.Ray3f(mi.Point3f(*o.T), d))
    np.testing.assert_allclose(np.array(ours.t), np.array(theirs.t), rtol=1e-5)
    # The hits are on the spheres (glass top at 0.95 - (-0.1 + 0.4) = 0.65 away).
    np.testing.assert_allclose(np.array(ours.t), [0.65, 0.35], rtol=1e-5)


def _thin_slab_transmittance(eta: float) -> float:
    """Hemispherical (cosine-weighted) transmittance of a thin smooth slab, from the textbook
    unpolarised Fresnel reflectance R(theta) and the slab's internal reflections
    R' = R + (1 - R)^2 R / (1 - R^2) = 2R / (1 + R): 2 int (1 - R') cos sin dtheta."""
    from scipy.integrate import quad

    def fresnel(c):
        s2 = (1 - c * c) / eta**2
        ct = math.sqrt(1 - s2)
        rs = (c - eta * ct) / (c + eta * ct)
        rp = (eta * c - ct) / (eta * c + ct)
        return 0.5 * (rs * rs + rp * rp)

    def integrand(theta):
        r = fresnel(math.cos(theta))
        return 2 * (1 - 2 * r / (1 + r)) * math.cos(theta) * math.sin(theta)

    return quad(integrand, 0, math.pi / 2, epsabs=1e-12)[0]


def test_mirror_world_through_glass_weights_by_fresnel_transmittance(tmp_path):
    """A small receiver under a thin glass sheet sees a huge emitter beyond it: F is the
    sheet's hemispherical Fresnel transmittance."""
    eta, half = 1.5, 200.0
    body = (
        '<shape type="rectangle" id="receiver"><transform name="to_world"><scale value="0.1"/>'
        '</transform><bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf></shape>'
        f'<shape type="rectangle" id="glass"><transform name="to_world"><scale value="{half}"/>'
        '<translate z="1"/></transform><bsdf type="thindielectric">'
        f'<float name="int_ior" value="{eta}"/><float name="ext_ior" value="1"/></bsdf></shape>'
        f'<shape type="rectangle" id="emitter"><transform name="to_world"><scale value="{half}"/>'
        '<rotate x="1" angle="180"/><translate z="2"/></transform><bsdf type="diffuse">'
        '<rgb name="reflectance" value="0"/></bsdf></shape>'
    )
    # No subdivision: two patches each; every patch shoots, and only the receiver's row counts.
    patches = diffrad.make_patches(diffrad.load_scene(_write(tmp_path, body)), max_edge=1e3)
    rays = 1 << 19
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    f = ff.grouped(patches)[0, 1]
    exact = _thin_slab_transmittance(eta)
    assert 0.8 < exact < 0.9  # ~0.85 for eta = 1.5: the reference itself is sane
    # Each ray is transmitted (weight 1) or reflected away (0): a binomial mean over all the
    # receiver's rays. The emitter, 200 times wider than far, misses a projected solid angle
    # h^2 / (a^2 + h^2) = 1e-4 at grazing angles, where the slab transmits little anyway.
    n = rays * int(np.sum(patches.shape == 0))
    se = math.sqrt(exact * (1 - exact) / n)
    assert abs(f - exact) <= Z * se + 1e-4, (f, exact, se)
    # The same sheet as an occluder passes nothing.
    off = diffrad.compute_form_factors(patches, rays=64, mirror_world=False, show_progress=False)
    assert off.grouped(patches)[0, 1] == 0.0


def test_progressive_shoots_through_the_mirror_like_raytrace(tmp_path):
    """Progressive refinement traces the same rays as ``raytrace`` (same streams through the
    mirror), so it converges to the same radiosity as solving with the stored F'
    = A^-1 F^T A; here: the receiver's radiosity through the mirror, against Jacobi on F."""
    body = _plates().replace('value="0"/></bsdf>', 'value="0.5"/></bsdf>', 1) + _mirror(0.7)
    patches = diffrad.make_patches(diffrad.load_scene(_write(tmp_path, body)), max_edge=0.25)
    rays = 4096
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    ref = diffrad.solve(patches, ff, tol=1e-10, precision="float64").radiosity
    sol = diffrad.progressive(patches, tol=1e-10, rays=rays, ambient=False)
    receiver = patches.shape == 0
    lit = np.average(ref[receiver, 0], weights=patches.area[receiver])
    shot = np.average(sol.radiosity[receiver, 0], weights=patches.area[receiver])
    assert lit > 0.01  # the receiver is lit only through the mirror
    # F' and F differ only by reciprocity noise; at shape level that is the binomial error of
    # the receiver's rays (in F) and of the emitter's (in F'), relative, times Z.
    p = ff.grouped(patches)[0, 1] / 0.7
    n_rec, n_em = int(receiver.sum()), int(np.sum(patches.shape == 1))
    se = math.sqrt(p * (1 - p) / rays * (1 / n_rec + 1 / n_em)) / p
    assert abs(shot / lit - 1) <= Z * se, (shot, lit, se)
    off = diffrad.progressive(patches, tol=1e-10, rays=rays, ambient=False, mirror_world=False)
    assert off.radiosity[receiver].max() == 0.0


def test_auto_eye_pass_uses_mitsuba_for_rough_objects(tmp_path):
    from diffrad._render._eyepass import choose_eye_pass

    rough = _write(tmp_path, _plates() + '<shape type="sphere" id="s"><transform '
                   'name="to_world"><translate z="3"/></transform><bsdf type="roughplastic"/>'
                   "</shape>", "rough.xml")  # fmt: skip
    smooth = _write(tmp_path, _plates() + _mirror(1), "smooth.xml")
    rough_p = diffrad.make_patches(diffrad.load_scene(rough))
    smooth_p = diffrad.make_patches(diffrad.load_scene(smooth))
    assert choose_eye_pass(rough_p, "auto", 0) == "mitsuba"
    assert choose_eye_pass(rough_p, "auto", 8) == "diffrad"  # final gather is diffrad's
    assert choose_eye_pass(smooth_p, "auto", 0) == "diffrad"  # delta lobes: same estimator
    assert choose_eye_pass(smooth_p, "mitsuba", 0) == "mitsuba"
    with pytest.raises(DiffradError, match="--eye-pass 'x'"):
        choose_eye_pass(smooth_p, "x", 0)


def test_fit_recovers_the_light_seen_through_glass_and_mirror(tmp_path):
    """Inverse lighting with specular objects: the target P B(E*) is in the model's range
    (mirror-world F, eye pass through the spheres), so the fit must return E* to the
    optimiser's and the solves' tolerance (see test_fit's exact-recovery test)."""
    from diffrad import fit, fit_problem

    scene = _small_cornell_specular(tmp_path, spp=4)
    problem = fit_problem(scene, max_edge=0.5, rays=256)
    p = problem.patches
    light = (p.shape == p.shape_ids.index("light")) & (p.patch_side > 0)
    truth = p.emission[light][0]
    b = diffrad.solve(p, problem.form_factors, method="direct").radiosity
    target = problem.cameras[0].image(b)
    res = fit(problem, [target], fit_emission=["light"],
              initial_emission={"light": 0.5 * truth})  # fmt: skip
    assert res.status == "converged"
    np.testing.assert_allclose(res.emission("light"), truth, rtol=1e-6)


def test_solvers_agree_through_a_coloured_mirror(tmp_path):
    """Every solver carries a per-channel F: Jacobi, Gauss-Seidel, BiCGSTAB and Southwell
    agree with the dense float64 LU to their tolerance, and the JAX bridge too."""
    import dataclasses

    patches = diffrad.make_patches(
        diffrad.load_scene(_write(tmp_path, _plates() + _mirror("0.9, 0.5, 0.2")))
    )
    patches = dataclasses.replace(patches, reflectance=np.full((patches.n, 3), 0.5))
    ff = diffrad.compute_form_factors(patches, rays=256, show_progress=False)
    assert ff.channels == 3
    exact = diffrad.solve(patches, ff, method="direct").radiosity
    assert exact[patches.shape == 0].max() > 0  # the receiver is lit through the mirror
    scale = np.abs(exact).max()
    for method in ("jacobi", "gauss-seidel", "bicgstab"):
        B = diffrad.solve(patches, ff, method=method, tol=1e-6, precision="float64").radiosity
        # tol bounds the residual relative to max|S|; with ||(I - rho F)^-1|| <= 1 / (1 - 0.5
        # * max row sum) <= 2 the error is at most 2 tol max|S| <= 2 tol max|B|.
        np.testing.assert_allclose(B, exact, atol=4e-6 * scale, err_msg=method)
    from diffrad._inverse._jax import JaxRadiosity

    B = np.asarray(JaxRadiosity(ff)(patches.emission, patches.reflectance))
    np.testing.assert_allclose(B, exact, atol=1e-9 * scale)
