"""Reflectance 1: the radiosity system is refused only where it has no finite solution (a
closed reflectance-1 enclosure holding light), decided exactly on the discrete F."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import diffrad
from diffrad import DiffradError, FormFactors, Patches
from diffrad._solvers._convergence import check_convergent


def _patches(rho, source, shape=None) -> Patches:
    """Patches with the given (n, 3) reflectance and emission; geometry is not looked at."""
    rho, source = np.array(rho, dtype=float), np.array(source, dtype=float)  # copies
    n = len(rho)
    shape = np.zeros(n, dtype=np.int64) if shape is None else np.asarray(shape)
    index = np.arange(n)
    return Patches(
        shape_ids=tuple(f"s{k}" for k in range(shape.max() + 1)), vertices=np.zeros((3, 3)),
        faces=np.zeros((n, 3), dtype=np.int64), tri_shape=shape, tri_front=index,
        tri_back=np.full(n, -1), patch_tri=index, patch_side=np.ones(n, dtype=np.int8),
        area=np.ones(n), normal=np.tile([0.0, 0.0, 1.0], (n, 1)), reflectance=rho,
        emission=source, max_edge=1.0, dropped_degenerate=0,
    )  # fmt: skip


def _ff(dense: np.ndarray) -> FormFactors:
    rows, cols = np.nonzero(dense)
    return FormFactors.from_entries(
        len(dense), rows, cols, dense[rows, cols], method="test", options={}
    )


def _random_system(rng: np.random.Generator, n: int = 12):
    """F with dyadic entries (row sums exactly 1 or exactly below it), in groups of patches
    that mostly see each other, and rho either 1 or 1/2 per patch and channel."""
    group = rng.integers(0, 4, n)
    dense = np.zeros((n, n))
    for i in range(n):
        mates = np.flatnonzero((group == group[i]) & (np.arange(n) != i))
        others = np.flatnonzero(group != group[i])
        quarters = 4 if rng.random() < 0.8 else 3  # row sum 1, or 3/4 (a leak)
        for _ in range(quarters):
            pool = others if (len(mates) == 0 or rng.random() < 0.05) else mates
            if len(pool):
                dense[i, rng.choice(pool)] += 0.25
    rho = np.where(rng.random((n, 3)) < 0.85, 1.0, 0.5)
    return dense, rho


@pytest.mark.parametrize("seed", range(40))
def test_refusal_is_exactly_a_spectral_radius_of_one(seed):
    # With light on every patch, the system has a finite solution iff the spectral radius of
    # diag(rho) F is below 1 (Neumann series). Its entries are dyadic, so a radius of 1 is 1 up
    # to eigenvalue rounding (1e-12 here), and one below 1 is below by far more.
    dense, rho = _random_system(np.random.default_rng(seed))
    radius = max(np.abs(np.linalg.eigvals(rho[:, c, None] * dense)).max() for c in range(3))
    assert abs(radius - 1) < 1e-9 or radius < 1 - 1e-6
    patches = _patches(rho, np.ones_like(rho))
    if radius > 1 - 1e-9:
        with pytest.raises(DiffradError, match="no finite solution"):
            check_convergent(patches, _ff(dense))
    else:
        assert check_convergent(patches, _ff(dense)) is patches


@pytest.mark.parametrize("seed", range(40))
def test_dark_enclosures_get_the_solution_of_the_series(seed):
    # Light only where no closed reflectance-1 enclosure is: the series converges to a finite
    # B (0 in the enclosures), and the returned system solves to that same B directly.
    rng = np.random.default_rng(seed)
    dense, rho = _random_system(rng)
    n = len(dense)
    dark_source = np.zeros((n, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        probe = check_convergent(_patches(rho, dark_source), _ff(dense))
    dark = probe.reflectance != rho  # the enclosures, per channel
    source = np.where(dark, 0.0, rng.random((n, 3)))
    patches = _patches(rho, source)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        fixed = check_convergent(patches, _ff(dense))
    assert (fixed is patches) == (not dark.any()) == (not record)
    assert np.all(fixed.reflectance[dark] == 0) and np.all(fixed.reflectance[~dark] == rho[~dark])
    for c in range(3):
        m = rho[:, c, None] * dense
        # What is returned converges: its spectral radius is below 1, so the series of the
        # original system, which differs only where it is 0, reaches float64 precision after
        # K terms with radius^K = 1e-18.
        radius = np.abs(np.linalg.eigvals(fixed.reflectance[:, c, None] * dense)).max()
        assert radius < 1 - 1e-6
        b, term = source[:, c].copy(), source[:, c].copy()
        for _ in range(int(np.ceil(np.log(1e-18) / np.log(max(radius, 1e-3))))):
            term = m @ term
            b += term
        solved = np.linalg.solve(np.eye(n) - fixed.reflectance[:, c, None] * dense, source[:, c])
        np.testing.assert_allclose(solved, b, rtol=1e-9, atol=1e-12)
        assert np.all(b[dark[:, c]] == 0)


def test_messages_name_the_shapes():
    # Two patches of shape s1 see only each other with rho = 1; s0 leaks.
    dense = np.array([[0.0, 0.5, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    rho = np.array([[0.5] * 3, [1.0] * 3, [1.0] * 3])
    lit = _patches(rho, [[1.0] * 3, [0.0] * 3, [1.0] * 3], shape=[0, 1, 1])
    with pytest.raises(DiffradError) as info:
        check_convergent(lit, _ff(dense))
    message = str(info.value)
    assert message.startswith("shape 's1': 2 patches of reflectance 1 enclose light")
    assert "\n" not in message and "no finite solution" in message
    dark = _patches(rho, [[1.0] * 3, [0.0] * 3, [0.0] * 3], shape=[0, 1, 1])
    with pytest.warns(UserWarning, match="shape 's1': 2 patches of reflectance 1 see only"):
        fixed = check_convergent(dark, _ff(dense))
    np.testing.assert_array_equal(fixed.reflectance, [[0.5] * 3, [0.0] * 3, [0.0] * 3])
    # One colour channel below 1 lets that channel's light out: only R and G are closed.
    rho[1:, 2] = 0.999
    with pytest.warns(UserWarning, match="see only each other"):
        fixed = check_convergent(_patches(rho, dark.emission, shape=[0, 1, 1]), _ff(dense))
    np.testing.assert_array_equal(fixed.reflectance[1:], [[0.0, 0.0, 0.999]] * 2)
    # A row sum short of 1 by more than float32 rounding (1e-6) is a leak: accepted as it is.
    leaky = dense.copy()
    leaky[1, 2] = 1 - 1e-5
    assert check_convergent(lit, _ff(leaky)) is lit
    # A coloured F (through a tinted mirror) leaking in blue only: R and G are closed.
    rows, cols = np.nonzero(dense)
    rgb = np.stack([dense[rows, cols], dense[rows, cols], leaky[rows, cols]], axis=1)
    coloured = FormFactors.from_entries(3, rows, cols, rgb, method="test", options={})
    with pytest.warns(UserWarning, match="see only each other"):
        fixed = check_convergent(dark, coloured)
    np.testing.assert_array_equal(fixed.reflectance[1:], [[0.0, 0.0, 1.0]] * 2)
    with pytest.raises(DiffradError, match="no finite solution"):
        check_convergent(lit, coloured)


def _xml(tmp_path, body: str) -> str:
    path = tmp_path / "scene.xml"
    path.write_text(f'<scene version="3.0.0">{body}</scene>')
    return str(path)


_WHITE = '<bsdf type="diffuse"><rgb name="reflectance" value="1.0"/></bsdf>'
_LAMP = (
    '<shape type="rectangle" id="lamp"><transform name="to_world"><scale value="0.2"/>'
    '<rotate x="1" angle="180"/><translate z="1"/></transform>'
    '<emitter type="area"><rgb name="radiance" value="5"/></emitter></shape>'
)


def _solve_ready(path: str, max_edge: float):
    patches = diffrad.make_patches(diffrad.load_scene(path), max_edge=max_edge)
    return patches, diffrad.compute_form_factors(patches, rays=128, show_progress=False)


@pytest.mark.parametrize("flip", [False, True])
def test_inside_of_a_closed_white_mesh_is_dark(tmp_path, flip):
    # A two-sided cube of reflectance 1 (a sofa cushion) under a lamp: the inner faces see
    # only each other (a watertight mesh: every ray hits), no light gets in, B = 0 there.
    # Wound outward it is a solid: its inner faces' rays are buried and drop out (empty rows
    # of F, nothing to fix). Wound inward (flip_normals) it is none, and the inner faces, a
    # closed group of reflectance 1, are found and given rho = 0.
    flag = '<boolean name="flip_normals" value="true"/>' if flip else ""
    path = _xml(
        tmp_path,
        f'<shape type="cube" id="cushion">{flag}<transform name="to_world"><scale value="0.3"/>'
        f'</transform><bsdf type="twosided">{_WHITE}</bsdf></shape>'
        '<shape type="rectangle" id="floor"><transform name="to_world"><translate z="-0.5"/>'
        "</transform><bsdf type='diffuse'/></shape>" + _LAMP,
    )
    patches, ff = _solve_ready(path, 0.2)
    inner = (patches.shape == 0) & ((patches.patch_side > 0) if flip else (patches.patch_side < 0))
    assert (patches.solid is None) == flip
    if flip:
        with pytest.warns(UserWarning, match=f"shape 'cushion': {inner.sum()} patches"):
            fixed = check_convergent(patches, ff)
        assert np.array_equal(fixed.reflectance == 0,
                              np.broadcast_to(inner[:, None], (patches.n, 3))
                              | (patches.reflectance == 0))  # fmt: skip
    else:
        assert np.all(ff.row_sums()[inner] == 0) and np.all(ff.row_sums()[~inner] > 0)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # nothing to fix: no warning
            fixed = check_convergent(patches, ff)
        assert fixed is patches
    for method in ("direct", "jacobi"):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "max reflectance")  # slow Jacobi: expected
            solution = diffrad.solve(fixed, ff, method=method, max_iter=5000)
        assert solution.converged
        assert np.all(solution.radiosity[inner] == 0)
        assert np.all(solution.radiosity[(patches.shape == 0) & ~inner].mean() > 0)


def test_open_white_box_is_solved_and_closed_lit_one_refused(tmp_path):
    # Reflectance 1 everywhere but the lamp (which absorbs half of what it gets): every patch
    # sends some light onto the lamp, so the system has a finite solution.
    open_box = _xml(
        tmp_path,
        '<shape type="cube" id="room"><boolean name="flip_normals" value="true"/>'
        f"{_WHITE}</shape>"
        '<shape type="sphere" id="bulb"><float name="radius" value="0.2"/>'
        '<bsdf type="diffuse"/><emitter type="area"><rgb name="radiance" value="1"/>'
        "</emitter></shape>",
    )
    patches, ff = _solve_ready(open_box, 0.5)
    assert patches.reflectance.max() == 1.0
    assert check_convergent(patches, ff) is patches
    solution = diffrad.solve(patches, ff, method="direct")
    assert solution.residual < 1e-9 and np.all(np.isfinite(solution.radiosity))
    # The same room glowing itself, with no absorber: light is trapped forever.
    closed = _xml(
        tmp_path,
        '<shape type="cube" id="room"><boolean name="flip_normals" value="true"/>'
        f'{_WHITE}<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>',
    )
    patches, ff = _solve_ready(closed, 0.5)
    with pytest.raises(DiffradError, match="shape 'room': .* no finite solution"):
        check_convergent(patches, ff)
