"""Map fits (issue 15): per-patch unknowns, exposures, priors, adjoint gradients, fitted.xml
with bitmap maps, and the command line."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import howell
import numpy as np
import pytest

import diffrad
from diffrad._cli import main
from diffrad._cli._fitted_maps import write_maps
from diffrad._cli._fitted_xml import FittedScene
from diffrad._core._imageio import write_exr
from diffrad._inverse import _model as mapfit
from diffrad._inverse._fit import FitProblem, fit_problem
from diffrad._inverse._mapfit import fit_maps, map_images
from diffrad._inverse._model import ForwardModel as _Model
from diffrad._inverse._unknowns import adjacency, make_block, prior_kind, smoothness_matrix
from diffrad._solvers._operator import RadiosityOperator

MAX_EDGE = 0.5


@pytest.fixture(scope="module")
def small(tmp_path_factory, cornell_path):
    path = tmp_path_factory.mktemp("maps") / "cornell_32.xml"
    path.write_text(howell.small_cornell_xml(cornell_path, spp=4))
    return str(path)


@pytest.fixture(scope="module")
def problem(small) -> FitProblem:
    return fit_problem(diffrad.load_scene(small), max_edge=MAX_EDGE, rays=128)


def _images(problem, patches, exposure=(1.0,)):
    op = RadiosityOperator(problem.form_factors)
    B, _ = op.solve(op.vector(patches.source), op.vector(patches.reflectance), tol=1e-13,
                    method="bicgstab")  # fmt: skip
    radiosity = op.to_numpy(B)
    return [s * c.image(radiosity) for c, s in zip(problem.cameras, exposure, strict=True)]


def _light_map(patches):
    """The light's emission times a ramp along x (0.5 to 1.5): a map to recover."""
    block = make_block(patches, "emission", ["light"], per_patch=True)
    x = patches.centroid[block.entry_patch, 0]
    ramp = 0.5 + (x - x.min()) / np.ptp(x)
    E = patches.emission.copy()
    E[block.entry_patch] *= ramp[:, None]
    return replace(patches, emission=E), block


# ---------------------------------------------------------------------------------------------
# Unknowns and priors


def test_blocks_take_front_sides_for_emission_and_both_for_reflectance(problem):
    p = problem.patches
    e = make_block(p, "emission", ["light"], per_patch=True)
    r = make_block(p, "reflectance", ["floor", "back"], per_patch=True)
    s = make_block(p, "reflectance", ["floor", "back"], per_patch=False)
    assert np.all(p.patch_side[e.entry_patch] > 0)
    assert e.groups == np.count_nonzero(p.tri_shape == p.shape_ids.index("light"))
    # one group per triangle; every patch of the shapes (all sides) in exactly one entry
    mask = np.isin(p.shape, [p.shape_ids.index("floor"), p.shape_ids.index("back")])
    assert sorted(r.entry_patch) == sorted(np.flatnonzero(mask))
    assert r.groups == len(np.unique(p.patch_tri[mask]))
    assert s.groups == 2 and set(s.entry_group) == {0, 1}
    # scatter then gather (its adjoint) of ones counts the patches of each group
    ones = np.ones((s.groups, 3))
    counts = s.gather(s.scatter(np.zeros((p.n, 3)), ones))
    np.testing.assert_array_equal(counts[:, 0], np.bincount(s.entry_group))
    assert prior_kind(e, "auto") == "sparse" and prior_kind(r, "auto") == "smooth"
    assert prior_kind(s, "smooth") == "none"  # per-shape values get no prior


def test_smoothness_matrix_is_a_graph_laplacian(problem):
    p = problem.patches
    block = make_block(p, "reflectance", ["floor", "back"], per_patch=True)
    L = smoothness_matrix(p, block)
    assert abs(L - L.T).max() == 0
    # constants are in its null space (per shape), up to float64 rounding of the row sums
    scale = abs(L).sum(axis=1).max()
    assert np.abs(L @ np.ones(block.groups)).max() <= 1e-12 * scale
    assert np.all(L.diagonal() > 0)
    # no coupling across shapes: floor and back meet along an edge, yet are separate maps
    g = block.group_shape
    Lc = L.tocoo()
    assert np.all(g[Lc.row] == g[Lc.col])
    # PSD: x^T L x = sum_edges w (x_i - x_j)^2 >= 0
    x = np.random.default_rng(0).normal(size=block.groups)
    assert x @ (L @ x) > 0


# ---------------------------------------------------------------------------------------------
# Texel-grid maps (ID@WxH): one unknown per cell of a grid on the shape's uv


def _back_by_cell(patches, values):
    """``patches`` with the back wall's reflectance set per 2 x 2 uv cell of its triangles'
    centroids (``values``: (4, 3), row-major, row = v), and each back patch's cell."""
    back = np.flatnonzero(patches.shape == patches.shape_ids.index("back"))
    uv = patches.uv[patches.faces[patches.patch_tri[back]]].mean(axis=1)
    cell = (uv[:, 1] >= 0.5) * 2 + (uv[:, 0] >= 0.5)
    rho = patches.reflectance.copy()
    rho[back] = values[cell]
    return replace(patches, reflectance=rho), back, cell


def test_grid_block_groups_the_triangles_of_each_uv_cell(problem):
    p = problem.patches
    block = make_block(p, "reflectance", ["back"], per_patch=True, grids={"back": (2, 2)})
    assert block.groups == 4 and block.grids == ((2, 2),)
    _, back, cell = _back_by_cell(p, np.zeros((4, 3)))
    # every patch of the wall (both sides) in the group of the cell its uv centroid is in
    cells = block.group_cell[block.entry_group]
    got = dict(zip(block.entry_patch.tolist(), cells.tolist(), strict=True))
    assert sorted(got) == sorted(back.tolist())
    assert [got[k] for k in back] == cell.tolist()
    # the wall is 2 x 2 m and its 4 x 4 quads align with the cells: 1 m^2 each
    np.testing.assert_allclose(block.group_area, 1.0, rtol=1e-12)
    # a 1 x 1 grid is the per-shape value
    one = make_block(p, "reflectance", ["back"], per_patch=True, grids={"back": (1, 1)})
    shape = make_block(p, "reflectance", ["back"], per_patch=False)
    np.testing.assert_array_equal(one.entry_patch, shape.entry_patch)
    np.testing.assert_array_equal(one.entry_group, shape.entry_group)
    # cells meet along 1 m edges, 1 m between centroids (the wall's quads tile each cell)
    i, j, length, dist = adjacency(p, block)
    np.testing.assert_allclose(length, 1.0, rtol=1e-12)
    np.testing.assert_allclose(dist, 1.0, rtol=1e-12)
    pairs = {frozenset(c) for c in zip(block.group_cell[i], block.group_cell[j], strict=True)}
    assert pairs == {frozenset(c) for c in ((0, 1), (0, 2), (1, 3), (2, 3))}


def test_grid_map_errors(problem):
    p = problem.patches
    with pytest.raises(diffrad.DiffradError, match="texture coordinates"):
        make_block(replace(p, uv=None), "emission", ["light"], per_patch=True,
                   grids={"light": (2, 2)})  # fmt: skip
    with pytest.raises(diffrad.DiffradError, match="not in the emission map"):
        make_block(p, "emission", ["light"], per_patch=True, grids={"floor": (2, 2)})
    with pytest.raises(diffrad.DiffradError, match="per-shape"):
        make_block(p, "emission", ["light"], per_patch=False, grids={"light": (2, 2)})


def test_grid_map_recovered_and_written_as_the_shapes_own_texture(problem, small, tmp_path):
    cells = np.array([[0.2, 0.3, 0.4], [0.7, 0.6, 0.5], [0.5, 0.5, 0.5], [0.1, 0.8, 0.3]])
    truth, back, cell = _back_by_cell(problem.patches, cells)
    targets = _images(problem, truth)
    result = fit_maps(problem, targets, reflectance_maps={"back": (2, 2)}, prior="none")
    assert result.converged and result.blocks[0].groups == 4
    # 12 unknowns seen directly by ~1000 pixels of a target the model renders exactly: what
    # is left is the stopping rule's (f falls < 1e-4 of itself over 10 iterations)
    got = result.values[0][np.argsort(result.blocks[0].group_cell)]
    np.testing.assert_allclose(got, cells, atol=1e-3)
    # fitted.xml keeps the rectangle and gives it the 2 x 2 texture (row 0 at v = 0)
    xml = FittedScene(small)
    write_maps(str(tmp_path), problem.patches, result, xml)
    xml.write(str(tmp_path / "fitted.xml"))
    text = (tmp_path / "fitted.xml").read_text()
    assert re.search(r'<shape type="rectangle" id="back">', text)
    assert not (tmp_path / "maps" / "back.ply").exists()
    from diffrad._core._imageio import read_exr

    texture = read_exr(str(tmp_path / "maps" / "back.reflectance.exr"))
    np.testing.assert_allclose(texture, got.reshape(2, 2, 3), rtol=1e-6)  # (a float32 EXR)
    # diffrad reads it back: each patch's texture mean is its cell's texel (nearest filter,
    # every triangle inside one cell), to float32
    again = diffrad.make_patches(diffrad.load_scene(str(tmp_path / "fitted.xml")),
                                 max_edge=MAX_EDGE)  # fmt: skip
    np.testing.assert_allclose(again.reflectance[back], got[cell], rtol=1e-6)


def test_unaligned_grid_mixes_texels_as_the_fitted_texture_does(problem, small, tmp_path):
    """A 3 x 3 grid on a wall of 4 x 4 quads: patches straddle texels and take the mean of
    the texels under their texture points, which is what diffrad computes when it loads the
    fitted scene with that bitmap: the fit's patches are the fitted scene's."""
    p = problem.patches
    block = make_block(p, "reflectance", ["back"], per_patch=True, grids={"back": (3, 3)})
    assert block.groups == 9 and block.entry_weight is not None
    rows = np.unique(block.entry_patch)
    M = block.matrix(p.n)
    np.testing.assert_allclose(np.asarray(M[rows].sum(axis=1)).ravel(), 1.0, rtol=1e-12)
    assert np.count_nonzero(np.diff(M[rows].indptr) > 1) > 0  # some patches mix texels
    targets = _images(problem, p)
    result = fit_maps(problem, targets, reflectance_maps={"back": (3, 3)}, prior="none",
                      max_iter=2, uncertainty=False)  # fmt: skip
    x = np.random.default_rng(5).uniform(0.1, 0.9, (9, 3))
    result = replace(result, values=(x,), uncertainty=(np.zeros((9, 3)),))
    xml = FittedScene(small)
    write_maps(str(tmp_path), p, result, xml)
    xml.write(str(tmp_path / "fitted.xml"))
    again = diffrad.make_patches(diffrad.load_scene(str(tmp_path / "fitted.xml")),
                                 max_edge=MAX_EDGE)  # fmt: skip
    want = result.apply(p).reflectance[rows]
    # float32 texels and uv: the same texels under the same points, means to float32
    np.testing.assert_allclose(again.reflectance[rows], want, rtol=1e-6)
    # (and not trivially: the wall's patches differ from each other)
    assert np.ptp(want[:, 0]) > 0.1


# ---------------------------------------------------------------------------------------------
# The adjoint gradient against finite differences


@pytest.fixture(scope="module")
def gathered(small) -> FitProblem:
    """The same problem with the gathered camera model (4 rays per camera sample)."""
    return fit_problem(diffrad.load_scene(small), max_edge=MAX_EDGE, rays=128, final_gather=4,
                       emitters=["light"])  # fmt: skip


@pytest.mark.parametrize(
    ("view", "exposure", "prior"),
    [("plain", "fixed", "sparse"), ("plain", "free", "sparse"), ("gathered", "fixed", "tv"),
     ("gathered", "free", "sparse"), ("plain", "fixed", "tv")],
)  # fmt: skip
def test_gradient_matches_finite_differences(request, view, exposure, prior):
    problem = request.getfixturevalue("problem" if view == "plain" else "gathered")
    assert bool(problem.gathers) == (view == "gathered")
    p = problem.patches
    truth, _ = _light_map(p)
    targets = _images(problem, truth)
    blocks = (
        make_block(p, "emission", ["light"], per_patch=True),
        make_block(p, "reflectance", ["red-wall"], per_patch=True),
        make_block(p, "reflectance", ["small-box"], per_patch=False),
    )
    masks = [np.ones(c.shape) for c in problem.cameras]
    free = np.full(1, exposure == "free")
    kinds = (prior, "smooth", "none")
    model = _Model(problem, blocks, kinds, targets, masks, free, float(p.emission.max()), 1e-13,
                   np.random.default_rng(0))  # fmt: skip
    rng = np.random.default_rng(1)
    values = [b.mean(p.emission if b.quantity == "emission" else p.reflectance, p) * 0.8
              for b in blocks]  # fmt: skip
    z = model.join(values, np.array([1.3]))
    weight = 1e-3
    f, g = model.objective(z, weight, "train")
    for _ in range(3):
        v = rng.normal(size=z.shape)
        h = 1e-5
        fp = model.objective(z + h * v, weight, "train")[0]
        fm = model.objective(z - h * v, weight, "train")[0]
        fd = (fp - fm) / (2 * h)
        # central differences: error O(h^2 f''') ~ 1e-10 relative here, plus the solves'
        # 1e-13 residual amplified by 1/h: ~1e-8 of |f| / h; 1e-6 leaves a margin of 100
        assert abs(fd - g @ v) <= 1e-6 * max(abs(fd), abs(g @ v))


@pytest.mark.parametrize(("view", "exposure"), [("plain", "free"), ("gathered", "free"),
                                              ("gathered", "fixed")])  # fmt: skip
def test_explicit_jacobian_objective_equals_the_solved_one(request, monkeypatch, view,
                                                           exposure):  # fmt: skip
    """Emission unknowns make the images affine in them: the objective through the explicit
    Jacobian (built once) is the one through a solve per evaluation, value and gradient."""
    problem = request.getfixturevalue("problem" if view == "plain" else "gathered")
    E = problem.patches.emission.copy()
    E[problem.patches.shape == problem.patches.shape_ids.index("back")] = 0.5  # a fixed light
    problem = replace(problem, patches=replace(problem.patches, emission=E))
    p = problem.patches
    truth, _ = _light_map(p)
    targets = _images(problem, truth)
    blocks = (make_block(p, "emission", ["light"], per_patch=True),)
    masks = [np.ones(c.shape) for c in problem.cameras]
    free = np.full(1, exposure == "free")

    def model():
        return _Model(problem, blocks, ("sparse",), targets, masks, free, float(E.max()),
                      1e-13, np.random.default_rng(0))  # fmt: skip

    explicit = model()
    monkeypatch.setattr(mapfit, "EXPLICIT_MAX", 0)
    solved = model()
    assert explicit.explicit is not None and solved.explicit is None
    rng = np.random.default_rng(2)
    for subset in ("train", "all"):
        z = rng.uniform(0.2, 1.0, len(explicit.join([np.ones((blocks[0].groups, 3))],
                                                    np.ones(1))))  # fmt: skip
        f1, g1 = explicit.objective(z, 1e-3, subset)
        f2, g2 = solved.objective(z, 1e-3, subset)
        # both exact up to the solves' 1e-13 residual (and the sums' rounding)
        np.testing.assert_allclose(f1, f2, rtol=1e-9)
        np.testing.assert_allclose(g1, g2, rtol=1e-7, atol=1e-9 * np.abs(g2).max())
    # the curvature: exact from the explicit J, from 32 probes by solves (each entry +-25%
    # at 1 sigma: 1.0 is 4 sigma)
    c1, c2 = explicit.curvature(z), solved.curvature(z)
    np.testing.assert_allclose(c1, c2, rtol=1.0)
    assert explicit.solves == 1  # the Jacobian's one batched solve


# ---------------------------------------------------------------------------------------------
# Recovery


def test_emission_map_recovered_from_a_radiosity_target(problem):
    truth, block = _light_map(problem.patches)
    targets = _images(problem, truth)
    result = fit_maps(problem, targets, emission_maps=["light"], prior="none")
    assert result.converged, result.status
    # A target the model renders exactly: the image error goes to the solver's noise.
    assert result.relative_error < 1e-8
    want = block.mean(truth.emission, truth)
    # The light is seen directly, so every patch is pinned by its own pixels; what is left is
    # the stopping rule's (f falls < 1e-4 of itself over 10 iterations, with f ~ error^2).
    np.testing.assert_allclose(result.values[0], want, rtol=1e-3, atol=1e-3 * want.max())
    totals = result.shape_totals(problem.patches)
    power = (block.group_area[:, None] * want).sum(0)
    np.testing.assert_allclose(totals[0]["power"], power, rtol=1e-4)
    # the conditional sigma is finite and small for the seen patches
    assert np.all(np.isfinite(result.uncertainty[0]))


def test_exposure_and_reflectance_recovered(problem):
    p = problem.patches
    rho = p.reflectance.copy()
    back = p.shape == p.shape_ids.index("back")
    rho[back] = [0.3, 0.45, 0.6]
    truth = replace(p, reflectance=rho)
    targets = _images(problem, truth, exposure=(0.5,))
    result = fit_maps(problem, targets, reflectance=["back"], exposure="free")
    assert result.exposure_fitted[0]  # the light is fixed: the scale is identifiable
    # zero-residual target, 4 unknowns and ~1000 pixels: recovered up to the stopping rule
    assert abs(result.exposure[0] - 0.5) < 1e-4
    np.testing.assert_allclose(result.values[0][0], [0.3, 0.45, 0.6], atol=1e-4)


def test_exposure_held_when_every_light_is_fitted(problem):
    targets = _images(problem, problem.patches)
    result = fit_maps(problem, targets, emission=["light"], exposure="free", max_iter=5,
                      uncertainty=False)  # fmt: skip
    assert not result.exposure_fitted[0] and result.exposure[0] == 1.0
    assert any("common scale" in n for n in result.notes)


def test_prior_weight_chosen_by_holdout(problem):
    truth, _ = _light_map(problem.patches)
    targets = _images(problem, truth)
    noisy = [t * (1 + 0.05 * np.random.default_rng(3).normal(size=t.shape)) for t in targets]
    result = fit_maps(problem, noisy, emission_maps=["light"], uncertainty=False)
    assert result.prior_chosen and result.prior == "sparse"
    best = min(result.prior_path, key=lambda p: p["holdout_error"])
    one_se = [p["weight"] for p in result.prior_path
              if p["holdout_error"] <= best["holdout_error"] + best["holdout_se"]]  # fmt: skip
    assert result.prior_weight == max(one_se)  # the one-standard-error rule
    weights = [s["weight"] for s in result.prior_path]
    assert all(a > b for a, b in zip(weights, weights[1:], strict=False))


# ---------------------------------------------------------------------------------------------
# fitted.xml: maps as bitmap textures that Mitsuba and diffrad read back


def test_fitted_xml_carries_the_maps(problem, small, tmp_path):
    truth, block = _light_map(problem.patches)
    targets = _images(problem, truth)
    result = fit_maps(problem, targets, emission_maps=["light"],
                      reflectance_maps=["red-wall"], prior="none", max_iter=30)  # fmt: skip
    xml = FittedScene(small)
    write_maps(str(tmp_path), problem.patches, result, xml)
    xml.write(str(tmp_path / "fitted.xml"))
    assert (tmp_path / "maps" / "light.emission.png").is_file()
    back = diffrad.make_patches(diffrad.load_scene(str(tmp_path / "fitted.xml")),
                                max_edge=MAX_EDGE)  # fmt: skip
    fitted = result.apply(problem.patches)
    for k, (b, quantity) in enumerate(((result.blocks[0], "emission"),
                                       (result.blocks[1], "reflectance"))):  # fmt: skip
        sid = b.shape_ids[0]
        got = back.shape == back.shape_ids.index(sid)
        if quantity == "emission":
            got &= back.patch_side > 0
        # the PLY holds the map's own triangles in order: patch i of the shape reads texel i
        values = (back.emission if quantity == "emission" else back.reflectance)[got]
        want = result.values[k]
        # EXR float32 (relative 2^-24) and the XML's radiance E / pi round trip
        np.testing.assert_allclose(values, want, rtol=1e-6, atol=1e-6 * want.max())
    # the PLY gives each triangle its own vertices: adjacency by position finds the same
    # Laplacian as on the original mesh (equal up to float32 vertex rounding in the PLY)
    b_back = make_block(back, "reflectance", ["red-wall"], per_patch=True)
    L0 = smoothness_matrix(problem.patches, result.blocks[1]).toarray()
    L1 = smoothness_matrix(back, b_back).toarray()
    np.testing.assert_allclose(L1, L0, rtol=0, atol=1e-5 * np.abs(L0).max())
    # map_images renders the fitted values as a solve of the applied patches does: its
    # BiCGSTAB stops at a residual of 1e-8 of max|S|, which the inverse (<= 1 / (1 - 0.8)
    # in the box) spreads to at most 5e-8 of the brightest pixel anywhere; 1e-7 of it here
    _, images = map_images(problem, result)
    want = _images(problem, fitted)[0]
    np.testing.assert_allclose(images[0], want, rtol=0, atol=1e-7 * want.max())


# ---------------------------------------------------------------------------------------------
# The command line


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, cornell_path, problem):
    d = tmp_path_factory.mktemp("maps_cli")
    scene = d / "cornell_32.xml"
    scene.write_text(howell.small_cornell_xml(cornell_path, spp=4))
    truth, _ = _light_map(problem.patches)
    write_exr(str(d / "target.exr"), _images(problem, truth)[0].astype(np.float32))
    return scene, d / "target.exr"


def _cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_map_fit_writes_maps_and_totals(capsys, tiny, tmp_path):
    scene, target = tiny
    out = tmp_path / "fit"
    code, stdout, err = _cli(capsys, "fit", scene, "--target", target, "--fit",
                             "emission-map:light", "--prior", "none", "--max-edge", MAX_EDGE,
                             "--rays", 128, "--out", out, "--quiet")  # fmt: skip
    assert code == 0, err
    report = json.loads((out / "fit.json").read_text())
    assert report["shapes"][0]["shape"] == "light" and len(report["shapes"][0]["power"]) == 3
    assert report["unknowns"] == report["shapes"][0]["unknowns"]
    # the map's columns of F in closed form (--emitter-columns exact, the default): one
    # per unknown RGB triple
    assert report["form_factors"]["exact_columns"] * 3 == report["unknowns"]
    for name in (
        "light.ply",
        "light.emission.exr",
        "light.emission.png",
        "light.emission.sigma.png",
    ):
        assert (out / "maps" / name).is_file()
    xml = (out / "fitted.xml").read_text()
    assert re.search(r'<shape type="ply" id="light">', xml)
    assert "maps/light.emission.exr" in xml
    # and Mitsuba loads and renders it
    import mitsuba as mi

    img = np.asarray(mi.render(mi.load_file(str(out / "fitted.xml")), spp=4))
    assert np.all(np.isfinite(img)) and img.mean() > 0


def test_cli_grid_map_fit(capsys, tiny, tmp_path):
    """reflectance-map:back@2x2: 4 cells x RGB unknowns, the wall kept as a rectangle with
    a 2 x 2 texture that Mitsuba renders."""
    scene, target = tiny
    out = tmp_path / "fit"
    code, _, err = _cli(capsys, "fit", scene, "--target", target, "--fit",
                        "reflectance-map:back@2x2", "--max-edge", MAX_EDGE, "--rays", 128,
                        "--max-steps", 20, "--out", out, "--quiet")  # fmt: skip
    assert code == 0, err
    report = json.loads((out / "fit.json").read_text())
    assert report["unknowns"] == 12 and report["shapes"][0]["unknowns"] == 12
    xml = (out / "fitted.xml").read_text()
    assert re.search(r'<shape type="rectangle" id="back">', xml)
    assert "maps/back.reflectance.exr" in xml and not (out / "maps" / "back.ply").exists()
    from diffrad._core._imageio import read_exr

    assert read_exr(str(out / "maps" / "back.reflectance.exr")).shape == (2, 2, 3)
    import mitsuba as mi

    img = np.asarray(mi.render(mi.load_file(str(out / "fitted.xml")), spp=4))
    assert np.all(np.isfinite(img)) and img.mean() > 0


def test_cli_fit_with_the_gathered_camera_model(capsys, tiny, tmp_path, problem):
    """--final-gather N fits through the gathered view (on the map engine, per-shape values
    included) and writes that view's images."""
    scene, target = tiny
    out = tmp_path / "fit"
    code, _, err = _cli(capsys, "fit", scene, "--target", target, "--fit", "emission:light",
                        "--final-gather", 2, "--max-edge", MAX_EDGE, "--rays", 128, "--out",
                        out, "--quiet")  # fmt: skip
    assert code == 0, err
    report = json.loads((out / "fit.json").read_text())
    assert report["camera"][0]["final_gather"] == 2
    assert report["status"] == "converged"
    # The target is the plain view of a light map (a ramp): one value for the light cannot
    # match it, and the two camera models differ, so the fit is near the map's mean, not
    # on it; a light fitted 20% off would be a broken model, not model error.
    truth, block = _light_map(problem.patches)
    want = block.mean(truth.emission, truth)[0]
    got = np.array(next(p for p in report["parameters"] if p["shape"] == "light")["value"])
    assert np.all(np.abs(got / want - 1) < 0.2), (got, want)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--fit", "emission-map:nosuch"], "nosuch"),
        (["--fit", "emission-map:light", "--prior-weight", "-1"], "--prior-weight"),
        (["--fit", "emission-map:light", "--fit", "emission:light"], "value and a map"),
        (["--fit", "colour-map:light"], "emission-map"),
        (["--fit", "emission:light", "--final-gather", "2", "--flat"], "--final-gather"),
        (["--fit", "emission:light@2x2"], "maps only"),
        (["--fit", "emission-map:light@2"], "ID@WxH"),
        (["--fit", "emission-map:light@0x2"], "ID@WxH"),
        (["--fit", "emission-map:light@2x2", "--fit", "emission-map:light"], "different grids"),
    ],
)
def test_cli_map_fit_errors(capsys, tiny, tmp_path, extra, needle):
    scene, target = tiny
    code, _, err = _cli(capsys, "fit", scene, "--target", target, *extra, "--max-edge",
                        MAX_EDGE, "--rays", 64, "--out", tmp_path / "x", "--quiet")  # fmt: skip
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], err


@pytest.mark.parametrize("method", ["bicgstab", "jacobi"])
def test_warm_start_leaves_no_stale_channel(problem, method):
    """A warm start x0 must not survive in a channel whose right-hand side is 0 (its
    solution is 0; the stopping rule, relative to max|rhs| = 0, cannot see it)."""
    p = problem.patches
    op = RadiosityOperator(problem.form_factors)
    rho = op.vector(p.reflectance)
    old, _ = op.solve(op.vector(p.emission), rho, tol=1e-10, method=method)
    E = p.emission.copy()
    E[:, 1:] = 0.0
    warm, _ = op.solve(op.vector(E), rho, tol=1e-10, method=method, x0=old)
    cold, _ = op.solve(op.vector(E), rho, tol=1e-10, method=method)
    warm, cold = op.to_numpy(warm), op.to_numpy(cold)
    assert np.all(warm[:, 1:] == 0.0)
    # both solve the red channel to a residual of 1e-10 of max|E|, times <= 1 / (1 - 0.8)
    np.testing.assert_allclose(warm, cold, rtol=0, atol=1e-9 * cold.max())


def test_cli_lbfgs_engine_for_per_shape_values(capsys, tiny, tmp_path):
    """--solver l-bfgs-b fits per-shape values with the map engine: from a radiosity target
    with the light 1.5x brighter, the light comes back to the stopping rule's precision."""
    scene, _ = tiny
    prob = fit_problem(diffrad.load_scene(str(scene)), max_edge=MAX_EDGE, rays=128)
    p = prob.patches
    light = p.shape == p.shape_ids.index("light")
    brighter = replace(p, emission=np.where(light[:, None], 1.5 * p.emission, p.emission))
    target = tmp_path / "brighter.exr"
    write_exr(str(target), _images(prob, brighter)[0].astype(np.float32))
    out = tmp_path / "fit"
    code, _, err = _cli(capsys, "fit", scene, "--target", target, "--fit", "emission:light",
                        "--solver", "l-bfgs-b", "--quiet",
                        "--max-edge", MAX_EDGE, "--rays", 128, "--out", out)  # fmt: skip
    assert code == 0, err
    report = json.loads((out / "fit.json").read_text())
    got = report["parameters"][0]["value"]
    want = brighter.emission[light & (p.patch_side > 0)].max(axis=0)
    # the float32 EXR target (2^-24 relative) and the plateau rule bound the agreement
    np.testing.assert_allclose(got, want, rtol=1e-4)
    # from the scene's light, 1 / 1.5 of that (a quadratic in three independent channels:
    # L-BFGS-B, preconditioned by the exact diagonal, may take it in one step)
    start = p.emission[light & (p.patch_side > 0)].max(axis=0)
    assert report["iterations"] >= 1 and np.all(np.abs(np.asarray(got) / start - 1.5) < 1e-3)


def test_cli_map_fit_refuses_to_overwrite_before_fitting(capsys, tiny, tmp_path):
    scene, target = tiny
    out = tmp_path / "fit"
    (out / "maps").mkdir(parents=True)
    (out / "maps" / "light.emission.exr").write_text("the user's")
    code, _, err = _cli(capsys, "fit", scene, "--target", target, "--fit", "emission-map:light",
                        "--max-edge", MAX_EDGE, "--rays", 64, "--out", out, "--quiet")  # fmt: skip
    assert code == 2 and "light.emission.exr" in err, err
    assert (out / "maps" / "light.emission.exr").read_text() == "the user's"
    assert not (out / "fit.json").exists()  # refused before any work


def test_cli_map_fit_refuses_a_shape_with_another_texture(capsys, tiny, tmp_path):
    scene, target = tiny
    xml = open(scene).read()
    xml = xml.replace(
        '<rgb name="reflectance" value="0.570068, 0.0430135, 0.0443706"/>',
        '<texture type="checkerboard" name="reflectance"/>',
    )
    assert "checkerboard" in xml
    textured = tmp_path / "textured.xml"
    textured.write_text(xml)
    code, _, err = _cli(capsys, "fit", textured, "--target", target, "--fit",
                        "emission-map:red-wall", "--max-edge", MAX_EDGE, "--rays", 64, "--out",
                        tmp_path / "x", "--quiet")  # fmt: skip
    assert code == 2 and "red-wall" in err and "checkerboard" in err, err


def test_conditional_sigma_matches_a_brute_force_jacobian(problem, monkeypatch):
    """Per-shape emission is linear in E: J's columns are the images of unit emission, so
    s / sqrt((J^T J)_ii) is computable exactly and the probe estimate must agree with it
    (the conditional sigma: the marginal one is turned off here)."""
    monkeypatch.setattr(mapfit, "EXPLICIT_MAX", 0)
    p = problem.patches
    targets = _images(problem, p)
    rng = np.random.default_rng(5)
    noisy = [t + 0.01 * t.mean() * rng.normal(size=t.shape) for t in targets]
    result = fit_maps(problem, noisy, emission=["light"])
    light = (p.shape == p.shape_ids.index("light")) & (p.patch_side > 0)
    columns = []
    for c in range(3):
        unit = np.zeros((p.n, 3))
        unit[light, c] = 1.0
        columns.append(_images(problem, replace(p, emission=unit))[0].ravel())
    J = np.stack(columns, axis=1)  # the images are linear in E (fixed reflectance, no H)
    r = _images(problem, result.apply(p))[0].ravel() - noisy[0].ravel()
    s2 = float(r @ r) / (r.size - 3)
    want = np.sqrt(s2 / (J * J).sum(axis=0))
    # 32 probes estimate (J^T J)_ii with relative error sqrt(2 / 32) = 25% (1 sigma), so
    # sigma to ~12.5%; 3 sigma of that is 38%
    assert result.uncertainty_kind == "conditional"
    np.testing.assert_allclose(result.uncertainty[0][0], want, rtol=0.38)


def test_marginal_sigma_matches_a_brute_force_jacobian(problem, monkeypatch):
    """An emission map of few groups gets marginal sigmas s sqrt((J^T J)^-1_ii), from its
    explicit Jacobian; brute force: J's columns are the images of each triangle's unit
    emission per channel (the images are linear in E). With the exposure free its column,
    the image itself, couples them all."""
    # A fixed second emitter (the back wall, dimly) sets the scale, so the exposure is free.
    E = problem.patches.emission.copy()
    E[(problem.patches.shape == problem.patches.shape_ids.index("back"))] = 0.5
    problem = replace(problem, patches=replace(problem.patches, emission=E))
    p = problem.patches
    truth, block = _light_map(p)
    targets = _images(problem, truth, exposure=(0.7,))
    rng = np.random.default_rng(6)
    noisy = [t + 0.01 * t.mean() * rng.normal(size=t.shape) for t in targets]
    result = fit_maps(problem, noisy, emission_maps=["light"], prior="none", exposure="free")
    assert result.uncertainty_kind == "marginal" and result.exposure_fitted[0]
    fitted = result.apply(p)
    s = result.exposure[0]
    columns = []
    for g in range(block.groups):
        for c in range(3):
            unit = np.zeros((p.n, 3))
            unit[block.entry_patch[block.entry_group == g], c] = 1.0
            columns.append(s * _images(problem, replace(p, emission=unit))[0].ravel())
    # (the images of unit emission: linear in E, the back wall's part being fixed, so
    # without it)
    columns.append(_images(problem, fitted)[0].ravel())  # d image / d exposure
    J = np.stack(columns, axis=1)
    r = s * _images(problem, fitted)[0].ravel() - noisy[0].ravel()
    s2 = float(r @ r) / (r.size - J.shape[1])
    want = np.sqrt(s2 * np.diag(np.linalg.inv(J.T @ J)))[:-1].reshape(-1, 3)
    # the solves stop at 1e-8 of the residual, the stopping rule leaves the fit 1e-4 of f
    # off its optimum (s^2 moves by that): 1e-3 bounds both
    np.testing.assert_allclose(result.uncertainty[0], want, rtol=1e-3)
    # and it is never below the conditional sigma, which holds the others fixed
    monkeypatch.setattr(mapfit, "EXPLICIT_MAX", 0)
    conditional = fit_maps(problem, noisy, emission_maps=["light"], prior="none",
                           exposure="free", max_iter=1)  # fmt: skip
    cond_want = np.sqrt(s2 / np.diag(J.T @ J))[:-1].reshape(-1, 3)
    assert np.all(want >= cond_want * (1 - 1e-12))
    assert conditional.uncertainty_kind == "conditional"


@pytest.mark.parametrize("budget", [True, False])
def test_cli_map_fit_keeps_the_rays_where_asked_or_beyond_the_budget(
    capsys, tiny, tmp_path, monkeypatch, budget
):
    """--emitter-columns rays keeps the ray-traced F; so does a map beyond the pair budget,
    with a warning that says so."""
    scene, target = tiny
    extra = []
    if budget:
        monkeypatch.setattr("diffrad._formfactors._exact.MAX_PAIRS", 1)
    else:
        extra = ["--emitter-columns", "rays"]
    out = tmp_path / "fit"
    code, _, err = _cli(capsys, "fit", scene, "--target", target, "--fit",
                        "emission-map:light", "--prior", "none", "--max-edge", MAX_EDGE,
                        "--rays", 128, "--max-steps", 3, "--out", out, "--quiet",
                        *extra)  # fmt: skip
    assert code == 0, err
    assert ("--emitter-columns exact skipped" in err) == budget  # the CLI prints warnings
    assert json.loads((out / "fit.json").read_text())["form_factors"]["exact_columns"] == 0
