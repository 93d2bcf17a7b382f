"""Derivatives of the radiosity solve: the Dr.Jit custom operation (forward and reverse), the
unrolled-AD reference, per-shape parameters, and the JAX bridge.

Notation (max norms over patches and channels unless a 1 is written): A = I - diag(rho) F,
rho_max = max rho < 1, and every row of F sums to at most 1, so ||diag(rho) F||_inf <= rho_max
and ||A^-1||_inf <= 1 / (1 - rho_max); for the transpose, ||A^-T||_1 = ||A^-1||_inf.

Error bounds used below, all a posteriori (residuals are recomputed in float64 numpy):

* solve:   x approximating A x = b has ||x - x*||_inf <= ||b - A x||_inf / (1 - rho_max);
* adjoint: y approximating A^T y = g has ||y - y*||_1 <= ||g - A^T y||_1 / (1 - rho_max);
* central difference (f(e) - f(-e)) / 2e of L(t) = w^T B(rho + t d): the truncation error is
  e^2/6 max|L'''|, and L''' = 6 w^T (X dF)^3 X E with X = A(t)^-1, so
  |error| <= e^2 ||w||_1 ||d||^3 ||E|| / (1 - rho_max - e ||d||)^4. Rounding: each L carries
  the error ||w||_1 ||B - B*||, so the quotient carries 2 * that / (2 e). L is linear in E:
  there the truncation error is exactly zero.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._inverse._model import radiosity
from diffrad._inverse._shapes import expand, shape_map
from diffrad._solvers._operator import RadiosityOperator

U64 = 2.0**-53
TOL64 = 1e-13  # Jacobi tolerance of the float64 solves in these tests


@pytest.fixture(scope="module")
def box(cornell_path):
    """The Cornell box, coarse: 840 patches, 64 rays each (accuracy of F is irrelevant)."""
    scene = diffrad.load_scene(cornell_path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=64, show_progress=False)
    return scene, patches, ff


def _dense(ff):
    return ff.to_dense()


def _residual_inf(F, rho, E, B):
    """||E - (I - diag(rho) F) B||_inf per channel, float64."""
    return np.abs(E - B + rho * (F @ B)).max()


def _residual_T_1(F, rho, g, y):
    """||g - (I - diag(rho) F)^T y||_1 (all channels), float64."""
    return np.abs(g - y + F.T @ (rho * y)).sum()


def _np(x) -> np.ndarray:
    return np.asarray(x.numpy(), dtype=np.float64).T


def _A3(op, a):
    return op.Array3(*np.asarray(a, dtype=np.float64).T)


def _loss(op, w, E, rho, tol=TOL64):
    """L = sum w * B(E, rho) in float64 (detached), and the solution."""
    B, stats = op.solve(_A3(op, E), _A3(op, rho), tol=tol)
    assert stats.converged
    B = _np(B)
    return float(np.sum(w * B)), B


def _rounding(op, F, w, E, rho, B):
    """Bound on |L - L*| for L = sum w B: ||w||_1 ||B - B*||_inf, plus float64 summation."""
    rho_max = rho.max()
    err_b = _residual_inf(F, rho, E, B) / (1 - rho_max) + 4 * F.shape[0] * U64 * np.abs(B).max()
    return np.abs(w).sum() * err_b + w.size * U64 * np.abs(w * B).sum()


@pytest.fixture(scope="module")
def setup(box):
    _, patches, ff = box
    op = RadiosityOperator(ff, precision="float64")
    rng = np.random.default_rng(7)
    w = rng.random((patches.n, 3))
    return op, _dense(ff), w, rng


def _backward(op, w, E, rho, **kw):
    E_, rho_ = _A3(op, E), _A3(op, rho)
    dr.enable_grad(E_, rho_)
    B = radiosity(E_, rho_, op, **kw)
    wd = _A3(op, w)
    dr.backward(dr.sum(wd.x * B.x + wd.y * B.y + wd.z * B.z))
    return _np(dr.grad(E_)), _np(dr.grad(rho_))


def test_reverse_mode_matches_central_differences(box, setup):
    _, patches, _ = box
    op, F, w, rng = setup
    E, rho = patches.emission, patches.reflectance
    gE, grho = _backward(op, w, E, rho, tol=TOL64)
    rho_max = rho.max()

    # Emission: L is linear in E, so the central difference has no truncation error.
    dE = rng.uniform(-1, 1, E.shape) * E.max()
    eps = 1e-3
    Lp, Bp = _loss(op, w, E + eps * dE, rho)
    Lm, Bm = _loss(op, w, E - eps * dE, rho)
    fd = (Lp - Lm) / (2 * eps)
    ad = float(np.sum(gE * dE))
    round_fd = (
        _rounding(op, F, w, E + eps * dE, rho, Bp) + _rounding(op, F, w, E - eps * dE, rho, Bm)
    ) / (2 * eps)
    # The gradient itself: lam = gE solves A^T lam = w; |<lam - lam*, dE>| <= ||.||_1 ||dE||.
    adj_err = _residual_T_1(F, rho, w, gE) / (1 - rho_max) * np.abs(dE).max()
    assert abs(fd - ad) <= round_fd + adj_err, (fd, ad, round_fd, adj_err)

    # Reflectance: direction d in [0, 0.1] (one sign: no cancellation in <grad, d>);
    # eps = 1e-4 balances truncation (eps^2) against rounding (1 / eps) at tolerance 1e-13.
    d = 0.1 * rng.uniform(0, 1, rho.shape)
    eps = 1e-4
    Lp, Bp = _loss(op, w, E, rho + eps * d)
    Lm, Bm = _loss(op, w, E, rho - eps * d)
    fd = (Lp - Lm) / (2 * eps)
    ad = float(np.sum(grho * d))
    dn = np.abs(d).max()
    trunc = eps**2 * np.abs(w).sum() * dn**3 * np.abs(E).max() / (1 - rho_max - eps * dn) ** 4
    round_fd = (
        _rounding(op, F, w, E, rho + eps * d, Bp) + _rounding(op, F, w, E, rho - eps * d, Bm)
    ) / (2 * eps)
    # grho = lam * (F B): errors of lam (1-norm) times ||d * F B|| plus B's error times lam.
    B = _loss(op, w, E, rho)[1]
    FB = F @ B
    err_B = _residual_inf(F, rho, E, B) / (1 - rho_max)
    adj_err = (
        _residual_T_1(F, rho, w, gE) / (1 - rho_max) * np.abs(d * FB).max()
        + np.abs(gE * d).sum() * err_B
    )
    bound = trunc + round_fd + adj_err
    assert abs(fd - ad) <= bound, (fd, ad, trunc, round_fd, adj_err)
    # The bound is meaningful: far below the derivative itself.
    assert bound < 1e-4 * abs(ad), (bound, ad, trunc, round_fd, adj_err)


def test_forward_and_reverse_mode_agree(box, setup):
    """Dot-product test <v, J u> = <J^T v, u> for J = dB / d(E, rho)."""
    _, patches, _ = box
    op, F, v, rng = setup
    E, rho = patches.emission, patches.reflectance
    uE = rng.uniform(-1, 1, E.shape) * E.max()
    urho = 0.1 * rng.uniform(-1, 1, rho.shape)

    E_, rho_ = _A3(op, E), _A3(op, rho)
    dr.enable_grad(E_, rho_)
    B = radiosity(E_, rho_, op, tol=TOL64)
    dr.set_grad(E_, _A3(op, uE))
    dr.set_grad(rho_, _A3(op, urho))
    dr.forward_to(B)
    Ju = _np(dr.grad(B))
    gE, grho = _backward(op, v, E, rho, tol=TOL64)

    lhs = float(np.sum(v * Ju))
    rhs = float(np.sum(gE * uE) + np.sum(grho * urho))
    Bn = _np(dr.detach(B))
    rho_max = rho.max()
    # Ju solves A x = uE + urho * F B; gE solves A^T y = v (errors: a posteriori bounds);
    # both use B, whose error err_B enters through urho * F B and gE * urho * F B.
    err_B = _residual_inf(F, rho, E, Bn) / (1 - rho_max)
    err_Ju = _residual_inf(F, rho, uE + urho * (F @ Bn), Ju) / (1 - rho_max)
    err_gE = _residual_T_1(F, rho, v, gE) / (1 - rho_max)
    scale = np.abs(v).sum() * (err_Ju + np.abs(urho).max() * err_B / (1 - rho_max))
    scale += err_gE * np.abs(uE + urho * (F @ Bn)).max() + np.abs(gE * urho).sum() * err_B
    rounding = 2 * v.size * U64 * (np.abs(v * Ju).sum() + np.abs(gE * uE).sum())
    assert abs(lhs - rhs) <= scale + rounding, (lhs, rhs, scale, rounding)


def test_unrolled_ad_converges_to_the_implicit_gradient(box, setup):
    """K Jacobi steps recorded by Dr.Jit's AD differentiate the truncated Neumann series
    sum_{k<=K} M^k E (M = diag(rho) F): its E-gradient misses sum_{k>K} (M^T)^k w, of 1-norm
    <= rho_max^(K+1) ||w||_1 / (1 - rho_max)."""
    _, patches, _ = box
    op, F, w, _ = setup
    E, rho = patches.emission, patches.reflectance
    rho_max = rho.max()
    K = 300  # rho_max^301 / (1 - rho_max) ~ 1e-15 for rho_max = 0.886
    gE_u, grho_u = _backward(op, w, E, rho, method="unrolled", iterations=K)
    gE, grho = _backward(op, w, E, rho, tol=TOL64)
    tail = rho_max ** (K + 1) * np.abs(w).sum() / (1 - rho_max)
    adj_err = _residual_T_1(F, rho, w, gE) / (1 - rho_max)
    rounding = 4 * K * F.shape[0] * U64 * np.abs(gE).sum()  # K steps of <= n-term sums
    assert np.abs(gE_u - gE).sum() <= tail + adj_err + rounding
    # rho: grho = lam * (F B) for both (the unrolled one with the truncated B and lam).
    B = _loss(op, w, E, rho)[1]
    FB_max = np.abs(F @ B).max()
    assert np.abs(grho_u - grho).sum() <= (tail + adj_err + rounding) * FB_max * (1 + K) + (
        np.abs(gE).sum() * rho_max ** (K + 1) * np.abs(E).max() / (1 - rho_max)
    )
    with pytest.raises(diffrad.DiffradError):
        radiosity(_A3(op, E), _A3(op, rho), op, method="unrolled")


def test_float32_gradient_matches_float64(box, setup):
    """The custom operation in float32 (mi.Array3f): the adjoint solve to tol 1e-6. Its error
    is bounded by its float64 residual: ||lam32 - lam*||_1 <= ||w - A^T lam32||_1 / (1-rho_max);
    the residual includes float32 rounding of F, rho and the iterate."""
    _, patches, ff = box
    _, F, w, rng = setup
    E, rho = patches.emission, patches.reflectance
    op32 = RadiosityOperator(ff, precision="float32")
    op64 = RadiosityOperator(ff, precision="float64")
    gE32, _ = _backward(op32, w, E, rho, tol=1e-6)
    gE64, _ = _backward(op64, w, E, rho, tol=TOL64)
    rho_max = rho.max()
    bound = (_residual_T_1(F, rho, w, gE32) + _residual_T_1(F, rho, w, gE64)) / (1 - rho_max)
    assert np.abs(gE32 - gE64).sum() <= bound
    assert bound <= 1e-4 * np.abs(gE64).sum()  # float32 accuracy, not noise


def test_per_shape_gradient_scatters_onto_shapes(box, setup):
    """d L / d E_G for a per-shape emission is the sum of the patch gradients over the shape's
    front patches (gather's adjoint); likewise for reflectance over all its patches."""
    _, patches, _ = box
    op, F, w, _ = setup
    ids = ["light", "red-wall"]
    e_map = shape_map(patches, ids, front_only=True)
    r_map = shape_map(patches, ids)
    e_vals = _A3(op, e_map.mean(patches.emission, patches.area))
    r_vals = _A3(op, r_map.mean(patches.reflectance, patches.area))
    dr.enable_grad(e_vals, r_vals)
    E = expand(e_vals, e_map, _A3(op, patches.emission), op)
    rho = expand(r_vals, r_map, _A3(op, patches.reflectance), op)
    B = radiosity(E, rho, op, tol=TOL64)
    wd = _A3(op, w)
    dr.backward(dr.sum(wd.x * B.x + wd.y * B.y + wd.z * B.z))
    ge, gr = _np(dr.grad(e_vals)), _np(dr.grad(r_vals))

    gE, grho = _backward(op, w, patches.emission, patches.reflectance, tol=TOL64)
    for k in range(len(ids)):
        np.testing.assert_allclose(ge[k], gE[e_map.patch_param == k].sum(axis=0), rtol=1e-12)
        np.testing.assert_allclose(gr[k], grho[r_map.patch_param == k].sum(axis=0), rtol=1e-12)
    # The light is one-sided: no back patches. The per-shape derivative w.r.t. the red wall's
    # reflectance along (1, 1, 1) against a central difference of the per-shape value.
    base = r_map.mean(patches.reflectance, patches.area)
    eps, d = 1e-5, np.zeros_like(base)
    d[1] = 1.0
    rho_p = np.where(
        r_map.mask[:, None], (base + eps * d)[np.maximum(r_map.patch_param, 0)], patches.reflectance
    )
    rho_m = np.where(
        r_map.mask[:, None], (base - eps * d)[np.maximum(r_map.patch_param, 0)], patches.reflectance
    )
    Lp, Bp = _loss(op, w, patches.emission, rho_p)
    Lm, Bm = _loss(op, w, patches.emission, rho_m)
    fd = (Lp - Lm) / (2 * eps)
    rho_max = patches.reflectance.max()
    dn = 1.0
    trunc = (
        eps**2 * np.abs(w).sum() * dn**3 * patches.emission.max() / (1 - rho_max - eps * dn) ** 4
    )
    round_fd = (
        _rounding(op, F, w, patches.emission, rho_p, Bp)
        + _rounding(op, F, w, patches.emission, rho_m, Bm)
    ) / (2 * eps)
    assert abs(fd - gr[1].sum()) <= trunc + round_fd + 1e-9 * abs(fd)  # + adjoint error


# ---------------------------------------------------------------------------------------------
# The JAX bridge


@pytest.fixture(scope="module")
def bridge(box):
    from diffrad._inverse._jax import JaxRadiosity

    _, patches, ff = box
    return JaxRadiosity(ff, tol=TOL64)


def test_jax_primal_matches_direct_solve(box, bridge):
    import jax.numpy as jnp

    _, patches, ff = box
    B = np.asarray(bridge(jnp.asarray(patches.emission), jnp.asarray(patches.reflectance)))
    ref = diffrad.solve(patches, ff, method="direct").radiosity
    F = ff.to_dense()
    rho_max = patches.reflectance.max()
    # Both are solutions to within their residuals; LU's residual is ~ n u max B.
    bound = (
        _residual_inf(F, patches.reflectance, patches.emission, B)
        + _residual_inf(F, patches.reflectance, patches.emission, ref)
    ) / (1 - rho_max)
    assert np.abs(B - ref).max() <= bound + 8 * patches.n * U64 * ref.max()


def test_jax_forward_and_reverse_modes(box, bridge, setup):
    """jvp (forward), vjp (reverse, through transpose_solve) and jacfwd (vmap: the Jacobian's
    columns solved as one batch, packed by channel) agree, and jit works."""
    import jax
    import jax.numpy as jnp

    _, patches, _ = box
    _, F, v, rng = setup
    E, rho = jnp.asarray(patches.emission), jnp.asarray(patches.reflectance)
    uE = jnp.asarray(rng.uniform(-1, 1, E.shape))
    urho = jnp.asarray(0.1 * rng.uniform(-1, 1, rho.shape))
    B, Ju = jax.jvp(bridge, (E, rho), (uE, urho))
    _, vjp = jax.vjp(bridge, E, rho)
    gE, grho = vjp(jnp.asarray(v))
    lhs = float(jnp.sum(v * Ju))
    rhs = float(jnp.sum(gE * uE) + jnp.sum(grho * urho))
    rho_max = patches.reflectance.max()
    Bn, Jun, gEn = np.asarray(B), np.asarray(Ju), np.asarray(gE)
    err_B = _residual_inf(F, patches.reflectance, patches.emission, Bn) / (1 - rho_max)
    err_Ju = _residual_inf(F, patches.reflectance, np.asarray(uE + urho * (F @ Bn)), Jun)
    err_gE = _residual_T_1(F, patches.reflectance, v, gEn)
    bound = (
        np.abs(v).sum() * (err_Ju / (1 - rho_max) + 0.1 * err_B / (1 - rho_max))
        + err_gE / (1 - rho_max) * np.abs(np.asarray(uE + urho * (F @ Bn))).max()
        + np.abs(gEn * np.asarray(urho)).sum() * err_B
        + 2 * v.size * U64 * (np.abs(v * Jun).sum() + np.abs(gEn * np.asarray(uE)).sum())
    )
    assert abs(lhs - rhs) <= bound

    # jacfwd over per-shape scale factors: 6 columns (light E, red-wall rho, per channel),
    # packed into 2 solves; each column equals its own jvp.
    light = jnp.asarray(patches.shape == patches.shape_ids.index("light"))[:, None]
    red = jnp.asarray(patches.shape == patches.shape_ids.index("red-wall"))[:, None]

    def model(s):
        return bridge(jnp.where(light, E * s[:3], E), jnp.where(red, rho * s[3:], rho))

    s0 = jnp.ones(6)
    n_solves = len(bridge.solves)
    J = jax.jit(jax.jacfwd(model))(s0)
    batches = [st.batch for st in bridge.solves[n_solves:]]
    assert 2 in batches and max(batches) == 2  # 6 tangents in 2 packed vectors
    for k in (0, 4):
        e = jnp.zeros(6).at[k].set(1.0)
        _, col = jax.jvp(model, (s0,), (e,))
        np.testing.assert_allclose(
            np.asarray(J[..., k]), np.asarray(col), rtol=0, atol=1e-9 * float(jnp.abs(col).max())
        )  # solve tol level
    g = jax.grad(lambda s: jnp.sum(jnp.asarray(v) * model(s)))(s0)
    np.testing.assert_allclose(np.asarray(g), np.einsum("ijk,ij->k", np.asarray(J), v), rtol=1e-9)


def test_jax_bridge_returns_nan_for_non_finite_inputs(box, bridge):
    """A trial point of an optimiser that overflowed gives NaN (never an exception inside a
    JAX callback), so line searches and trust regions back off."""
    import jax.numpy as jnp

    _, patches, _ = box
    E = jnp.asarray(patches.emission).at[0, 0].set(jnp.inf)
    B = np.asarray(bridge(E, jnp.asarray(patches.reflectance)))
    assert np.all(np.isnan(B))


def test_drjit_types_are_the_variants(box):
    _, _, ff = box
    assert RadiosityOperator(ff, precision="float64").Array3 is mi.Array3f64
    assert RadiosityOperator(ff, precision="float32").Array3 is mi.Array3f
    with pytest.raises(diffrad.DiffradError):
        RadiosityOperator(ff, precision="float16")
