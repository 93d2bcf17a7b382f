"""Solids (``_patches._solids``): which shapes bury what lies inside them, and the exposed-area
means that follow. Truth: winding numbers of a cube, and two exact answers of scenes with a
crate standing on a floor, whose footprint the floor's patches straddle: the furnace (every
exposed point of a closed room of uniform rho and E has B = E / (1 - rho)) and a directional
light straight down (every exposed floor point gets its irradiance: the crate's shadow is
its footprint)."""

from __future__ import annotations

import dataclasses

import howell  # tests/howell.py
import numpy as np
import trimesh

import diffrad
from diffrad._patches._solids import exposed_share, winding_numbers
from diffrad._solvers._southwell import southwell

U64 = 2.0**-53
# A 0.5 x 0.5 x 0.5 crate whose bottom lies exactly in the plane z = ``base`` (0.25 and its
# multiples are exact in float32: the floor and the crate's bottom are coplanar, bit for
# bit), off the patch grid in x and y so that floor patches straddle its footprint.
CRATE = (
    '<shape type="cube" id="crate"><transform name="to_world"><scale value="0.25"/>'
    '<translate x="0.13" y="0.21" z="{z}"/></transform>'
    '<bsdf type="diffuse"><rgb name="reflectance" value="{rho}"/></bsdf>{emitter}</shape>'
)
FOOTPRINT = ((0.13 - 0.25, 0.13 + 0.25), (0.21 - 0.25, 0.21 + 0.25))


def _write(tmp_path, name: str, body: str) -> str:
    path = tmp_path / name
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


def _exposed_share(patches, on: np.ndarray, points: int = 4096) -> np.ndarray:
    """(k,) the share of the area of patches ``on`` outside the crate's footprint, from
    ``points`` uniform points each (their standard error is at most 0.5 / sqrt(points))."""
    ids = np.repeat(np.flatnonzero(on), points)
    u = np.random.default_rng(0).random((len(ids), 3))
    p = patches.sample_points(ids, u)
    (x0, x1), (y0, y1) = FOOTPRINT
    inside = (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
    return 1.0 - inside.reshape(-1, points).mean(axis=1)


def test_winding_numbers_of_a_cube():
    cube = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    points = np.array([[0, 0, 0], [0.9, -0.9, 0.5], [1.1, 0, 0], [0, 0, -3], [5, 5, 5]])
    w = winding_numbers(points, cube.vertices, cube.faces)
    # The solid angles sum to 4 pi inside, 0 outside; float64 rounding of 12 terms.
    np.testing.assert_allclose(w, [1, 1, 0, 0, 0], atol=1e-12)
    flipped = winding_numbers(points, cube.vertices, cube.faces[:, ::-1])
    np.testing.assert_allclose(flipped, [-1, -1, 0, 0, 0], atol=1e-12)


def test_which_shapes_are_solids(tmp_path, cornell_path):
    cornell = diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=1.0)
    solids = {cornell.shape_ids[k] for k in np.flatnonzero(cornell.solid)}
    assert solids == {"small-box", "large-box"}  # its five walls and the light are open
    white = '<bsdf type="twosided"><bsdf type="diffuse"/></bsdf>'
    path = _write(
        tmp_path,
        "solids.xml",
        # A room built as a closed two-sided box round its lamp holds light: no solid.
        f'<shape type="cube" id="room"><transform name="to_world"><scale value="2"/>'
        f"</transform>{white}</shape>"
        '<shape type="rectangle" id="lamp"><transform name="to_world"><scale value="0.2"/>'
        '<rotate x="1" angle="180"/><translate z="1.5"/></transform>'
        '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>'
        # A crate in it, standing on nothing in particular: a solid.
        '<shape type="cube" id="crate"><transform name="to_world"><scale value="0.3"/>'
        '<translate z="-1"/></transform><bsdf type="diffuse"/></shape>'
        # Wound inward (its inside faces out): no solid.
        '<shape type="cube" id="inward"><boolean name="flip_normals" value="true"/>'
        '<transform name="to_world"><translate x="10"/></transform><bsdf type="diffuse"/>'
        "</shape>"
        # A box round a point light: no solid.
        '<shape type="cube" id="lantern"><transform name="to_world"><translate x="20"/>'
        '</transform><bsdf type="diffuse"/></shape>'
        '<emitter type="point"><point name="position" x="20" y="0.2" z="0"/>'
        '<rgb name="intensity" value="1"/></emitter>'
        # A glowing ball: its light starts just outside it, its inside stays dark: a solid.
        '<shape type="sphere" id="ball"><point name="center" x="40" y="0" z="0"/>'
        '<bsdf type="diffuse"/><emitter type="area"><rgb name="radiance" value="1"/>'
        "</emitter></shape>"
        # A sheet is open.
        '<shape type="rectangle" id="sheet"><transform name="to_world"><translate x="30"/>'
        '</transform><bsdf type="diffuse"/></shape>',
    )
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=1.0)
    assert {patches.shape_ids[k] for k in np.flatnonzero(patches.solid)} == {"crate", "ball"}


def test_furnace_with_a_crate_on_the_floor_is_exact(tmp_path):
    """The closed box [-1, 1]^3 of uniform rho and E with a crate of the same rho and E on its
    floor: every exposed point has B = E / (1 - rho). Floor patches that straddle the crate's
    footprint are means over their exposed area; taking the buried part in (its rays hit the
    crate's inside and are lost) they were darker, by up to rho times the share buried."""
    rho = 0.5
    glow = '<emitter type="area"><rgb name="radiance" value="1"/></emitter>'
    crate = CRATE.format(z="-0.75", rho=rho, emitter=glow)
    xml = howell.box_xml(rho, emitting=tuple(howell.BOX_FACES), radiance=1.0)
    path = tmp_path / "furnace.xml"
    path.write_text(xml.replace("</scene>", crate + "</scene>"))
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.5)
    assert [patches.shape_ids[k] for k in np.flatnonzero(patches.solid)] == ["crate"]
    ff = diffrad.compute_form_factors(patches, rays=512, seed=0, show_progress=False)
    floor = patches.shape == patches.shape_ids.index("bottom")
    share = ff.exposed_share[floor]
    straddle = (share > 0) & (share < 1)
    assert straddle.sum() >= 4  # the test is about these
    # Each kept ray is one Bernoulli trial of "its origin lies outside the footprint"; the
    # exposure must agree with the footprint's geometry within 5 standard errors of both.
    truth = _exposed_share(patches, floor)
    se = np.sqrt(share * (1 - share) / ff.rays + 0.25 / 4096)
    assert np.all(np.abs(share - truth) <= 5 * se + 1e-12)
    # The crate's bottom lies in the floor's plane: its rays leave the room (B = E there,
    # unseen); every other patch with exposed area sees only exposed points.
    crate = patches.shape == patches.shape_ids.index("crate")
    bottom = crate & (patches.normal[:, 2] < -0.5)
    shown = (ff.exposed_share > 0) & ~bottom
    sums = ff.row_sums()
    m = int(np.diff(ff.indptr).max())
    assert np.all(sums <= 1.0 + m * 2.0**-52)  # (count / kept) rounded, and its row sum
    delta = np.maximum(1.0 - sums, 0.0)
    # Rays lost to float32 cracks (test_clusters' Poisson bound, 5 sigma).
    tri = patches.vertices[patches.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).sum() / 2
    ulp = float(np.spacing(np.float32(np.abs(patches.vertices).max())))
    mu = 2 * ff.rays / patches.area.min() * ulp * edges
    assert (delta * ff.exposed_share * ff.rays)[shown].sum() <= mu + 5 * np.sqrt(mu)
    sol = diffrad.solve(patches, ff, method="bicgstab", tol=1e-10, precision="float64")
    E, r0 = patches.emission[0, 0], patches.reflectance[0, 0]
    c = E / (1 - r0)
    B = sol.radiosity[shown]
    # As test_clusters: the lost light, plus the solve's error (its residual over 1 - rho).
    dmax = delta[shown].max()
    leak = r0 * c * (delta[shown] + r0 * dmax / (1 - r0))
    res = (patches.emission + patches.reflectance * ff.dot(sol.radiosity) - sol.radiosity)[shown]
    bound = leak[:, None] + (np.abs(res).max() + 1e-12 * c) / (1 - r0)
    assert np.all(np.abs(B - c) <= bound)
    assert np.abs(B - c).max() <= 1e-3 * c  # sharp enough to mean something
    # CG solves the system symmetrised with the exposed areas, and Southwell shoots from
    # them: both differ from the stored system by its Monte-Carlo non-reciprocity alone
    # (test_krylov), noise of mean 0. Their mean difference on the straddling patches must
    # be within 5 standard errors of that mean (with the whole areas CG put them 20-34%
    # dark: measured, session 25).
    part = np.flatnonzero(floor)[straddle]
    for other in (diffrad.solve(patches, ff, method="cg", tol=1e-10, precision="float64"),
                  southwell(patches, ff, tol=1e-10)):  # fmt: skip
        d = (other.radiosity - sol.radiosity)[part, 0]
        assert abs(d.mean()) <= 5 * d.std(ddof=1) / np.sqrt(len(d)), d
    # Without solids the straddling floor patches lose their buried rays: darker by more than
    # the bound.
    blind = dataclasses.replace(patches, solid=None)
    ff0 = diffrad.compute_form_factors(blind, rays=512, seed=0, show_progress=False)
    B0 = diffrad.solve(blind, ff0, method="bicgstab", tol=1e-10, precision="float64").radiosity
    assert np.all(B0[np.flatnonzero(floor)[straddle]] < c - 0.05 * c * (1 - share[straddle, None]))


def test_direct_light_of_a_floor_under_a_crate(tmp_path):
    """A directional light straight down on a floor with a crate on it: the crate's shadow
    is its footprint, so every exposed floor point gets the light's irradiance (2 W/m^2),
    and a floor patch's mean over its exposed area is exactly that, where a mean over its
    whole area gives 2 times its exposed share."""
    path = _write(
        tmp_path,
        "sun.xml",
        '<shape type="rectangle" id="floor"><bsdf type="diffuse"/></shape>'
        + CRATE.format(z="0.25", rho=0.5, emitter="")
        + '<emitter type="directional"><vector name="direction" x="0" y="0" z="-1"/>'
        '<rgb name="irradiance" value="2"/></emitter>',
    )
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=0.25)
    floor = patches.shape == patches.shape_ids.index("floor")
    share = _exposed_share(patches, floor)
    lit = diffrad.compute_direct_light(patches, samples=64, show_progress=False)
    H = lit.irradiance[floor]
    # Patches with at least a tenth exposed: of 64 stratified samples at least one lands
    # there (a miss has probability below 0.9^64 = 1e-3 even unstratified). The shadow ray of
    # a sample within float32 reach of the crate's side may graze it: a bias of at most
    # 1e-4 of a patch, far below the 1e-3 asserted.
    some = share >= 0.1
    assert np.sum(some & (share < 0.9)) >= 4  # straddling patches are among them
    np.testing.assert_allclose(H[some], 2.0, rtol=1e-3)
    # The share without rays (``exposed_share``: fixed points, winding numbers) against the
    # footprint's geometry: 5 standard errors of both point sets (binomial at most).
    fixed = exposed_share(patches)[floor]
    assert np.all(np.abs(fixed - share) <= 5 * np.sqrt(0.25 / 256 + 0.25 / 4096))
    assert np.sum((fixed > 0) & (fixed < 1)) >= 4
    # Wholly under the crate (every corner inside the footprint): no kept sample, H = 0
    # (not 0 / 0).
    corners = patches.vertices[patches.faces[patches.patch_tri[floor]]]
    (x0, x1), (y0, y1) = FOOTPRINT
    under = np.all((corners[..., 0] > x0) & (corners[..., 0] < x1)
                   & (corners[..., 1] > y0) & (corners[..., 1] < y1), axis=1)  # fmt: skip
    assert not patches.merged and under.sum() >= 2
    assert np.all(H[under] == 0)
    # A floor of two triangles, none of whose corners lies near the crate: the footprint
    # (0.25 m^2) straddles its diagonal, so both are partly buried (the same 5 standard
    # errors against the footprint's geometry).
    big = _write(tmp_path, "big.xml", '<shape type="rectangle" id="floor"><bsdf type="diffuse"/>'
                 "</shape>" + CRATE.format(z="0.25", rho=0.5, emitter=""))  # fmt: skip
    coarse = diffrad.make_patches(diffrad.load_scene(big), max_edge=4.0)
    on = coarse.shape == coarse.shape_ids.index("floor")
    assert on.sum() == 2
    truth = _exposed_share(coarse, on)
    got = exposed_share(coarse)[on]
    assert np.all(np.abs(got - truth) <= 5 * np.sqrt(0.25 / 256 + 0.25 / 4096))
    assert np.all(got < 1)
    blind = diffrad.compute_direct_light(dataclasses.replace(patches, solid=None), samples=64,
                                         show_progress=False).irradiance[floor]  # fmt: skip
    part = some & (share < 0.9)
    assert np.all(blind[part] < 2.0 * (share[part, None] + 0.1))  # whole-area means: darker


def test_a_patch_with_no_kept_ray_keeps_the_solvers_finite(tmp_path):
    """At 16 rays some floor patch with a sliver outside the crate keeps none of its rays
    (exposed share 0) while other patches' rays reach the sliver: the solvers that divide
    by exposed areas (Southwell's reciprocal columns, CG, progressive) count half a ray's
    share there, and stay finite and converge."""
    glow = '<emitter type="area"><rgb name="radiance" value="1"/></emitter>'
    xml = howell.box_xml(0.5, emitting=("top",), radiance=1.0)
    path = tmp_path / "few.xml"
    path.write_text(xml.replace("</scene>", CRATE.format(z="-0.75", rho=0.5, emitter=glow)
                                + "</scene>"))  # fmt: skip
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.25)
    ff = diffrad.compute_form_factors(patches, rays=16, seed=0, show_progress=False)
    nothing = ff.exposed_share == 0
    reached = np.zeros(patches.n, dtype=bool)
    reached[ff.indices] = True
    assert np.any(nothing & reached)  # the case
    for sol in (southwell(patches, ff, tol=1e-8),
                diffrad.solve(patches, ff, method="cg", precision="float64"),
                diffrad.progressive(patches, tol=1e-6, rays=16, seed=0)):  # fmt: skip
        assert sol.converged and np.all(np.isfinite(sol.radiosity))


def test_mirror_world_rays_tell_the_buried_ones_as_first_hits_do(tmp_path):
    """With a glass ball in the room, form-factor rays go through the mirror world
    (``_specular.transport``), whose first segments must find the same buried rays as the
    plain first hits of the same rays (``TraceScene.buried_of`` against ``first_hit``): the
    exposed shares agree exactly, and some floor patches are partly buried."""
    glass = ('<shape type="sphere"><point name="center" x="-0.5" y="-0.4" z="0"/>'
             '<float name="radius" value="0.3"/><bsdf type="dielectric"/></shape>')  # fmt: skip
    xml = howell.box_xml(0.5, emitting=("top",), radiance=1.0)
    path = tmp_path / "glass.xml"
    path.write_text(xml.replace("</scene>", CRATE.format(z="-0.75", rho=0.5, emitter="")
                                + glass + "</scene>"))  # fmt: skip
    patches = diffrad.make_patches(diffrad.load_scene(str(path)), max_edge=0.5)
    assert patches.specular
    traced = [diffrad.compute_form_factors(patches, rays=256, seed=0, mirror_world=m,
                                           show_progress=False) for m in (True, False)]  # fmt: skip
    np.testing.assert_array_equal(traced[0].exposed_share, traced[1].exposed_share)
    share = traced[0].exposed_share
    assert np.sum((share > 0) & (share < 1)) >= 4


def test_sampled_area_light_of_a_floor_under_a_crate(tmp_path):
    """``--area-lights sampled``: a lamp over a floor with a crate on it. The light and
    cosine samples of a buried point drop out, so a straddling floor patch's H is the mean
    over its exposed area, as the form factors' sum_j F_ij E_j is (their rows being means
    over kept rays). The two estimators must agree on every straddling patch within 5
    standard errors: the sampled H's from the spread of 4 seeds, the rays' binomial."""
    from diffrad._formfactors._arealight import area_light_irradiance

    lamp = ('<shape type="rectangle" id="lamp"><transform name="to_world"><scale value="0.5"/>'
            '<rotate x="1" angle="180"/><translate z="1.5"/></transform>'
            '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>')  # fmt: skip
    path = _write(
        tmp_path,
        "lamp.xml",
        '<shape type="rectangle" id="floor"><bsdf type="diffuse"/></shape>'
        + CRATE.format(z="0.25", rho=0.5, emitter="")
        + lamp,
    )
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=0.25)
    floor = patches.shape == patches.shape_ids.index("floor")
    rays = 8192
    ff = diffrad.compute_form_factors(patches, rays=rays, seed=0, show_progress=False)
    share = ff.exposed_share
    part = floor & (share > 0.2) & (share < 1)
    assert part.sum() >= 4
    E = patches.emission[:, 0].max()
    h_rays = ff.dot(patches.emission)[part, 0]
    p = h_rays / E  # the share of kept rays that reach the lamp
    se_rays = E * np.sqrt(p * (1 - p) / (share[part] * rays))
    runs = np.stack([area_light_irradiance(patches, samples=256, seed=k)[0][part, 0]
                     for k in range(4)])  # fmt: skip
    h = runs.mean(axis=0)
    se = runs.std(axis=0, ddof=1) / 2
    assert np.all(np.abs(h - h_rays) <= 5 * np.hypot(se, se_rays)), (h, h_rays)
    blind = area_light_irradiance(dataclasses.replace(patches, solid=None), samples=256)[0]
    # Whole-area means, summed over those patches: darker (by about sum h (1 - share)),
    # beyond 5 standard errors of the sum.
    gap = np.sum(h - blind[part, 0])
    assert gap > 5 * np.sqrt(np.sum(se**2 + se_rays**2))
