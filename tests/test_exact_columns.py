"""Closed-form columns of F for the patches of an emission map (``_formfactors._exact``).

The merged F takes the analytic method's entries wherever a row or column is in the set S and
the rays' entries elsewhere. Both are computed by code tested on its own (``test_ff_analytic``
against Howell's closed forms, ``test_formfactors`` for the rays), so these tests check the
merge: nothing dropped or counted twice, S's columns free of the rays' noise, and the refusals.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import diffrad
from diffrad._formfactors._exact import MAX_PAIRS, exact_columns, within_budget
from diffrad._inverse._shapes import shape_map
from diffrad._patches._solids import exposed_share

MAX_EDGE = 0.5


@pytest.fixture(scope="module")
def patches(cornell_path):
    return diffrad.make_patches(diffrad.load_scene(cornell_path), max_edge=MAX_EDGE)


@pytest.fixture(scope="module")
def light(patches):
    return shape_map(patches, ["light"], front_only=True).mask


def _rays(patches, seed):
    return diffrad.compute_form_factors(patches, rays=64, seed=seed, show_progress=False)


def test_merge_takes_the_closed_form_on_s_and_the_rays_elsewhere(patches, light):
    rays = _rays(patches, 0)
    merged = exact_columns(rays, patches, light)
    full = diffrad.compute_form_factors(patches, method="analytic", show_progress=False)
    M, R, A = merged.to_dense(), rays.to_dense(), full.to_dense()
    on_s = light[:, None] | light[None, :]
    assert light.sum() > 1 and merged.options["exact_columns"] == light.sum()
    # The same entries from the same code (per pair: same quadrature, same hashed shadow
    # rays), so equal up to float64 summation order; the rows of patches that stand partly
    # inside the boxes (solids) over their exposed share, as the rays' rows are.
    share = exposed_share(patches)
    assert np.sum(share < 1) > 0
    A = A / share[:, None]
    np.testing.assert_allclose(M[on_s], A[on_s], rtol=1e-12, atol=1e-15)
    # The rows of S are closed-form throughout: their exposed share is the ray-free one.
    kept = np.where(light, share, rays.exposed_share)
    np.testing.assert_array_equal(merged.exposed_share, kept)
    assert np.array_equal(M[~on_s], R[~on_s])  # the rays' entries, bit for bit


def test_columns_of_s_carry_no_ray_noise(patches, light):
    """Two ray seeds: the columns toward S agree exactly once merged, where the rays' own
    columns toward S differ (64 rays per patch put a few on each light patch)."""
    a, b = _rays(patches, 1), _rays(patches, 2)
    Ma = exact_columns(a, patches, light).to_dense()[:, light]
    Mb = exact_columns(b, patches, light).to_dense()[:, light]
    assert np.array_equal(Ma, Mb)
    assert not np.array_equal(a.to_dense()[:, light], b.to_dense()[:, light])


def test_refusals(patches, light):
    rays = _rays(patches, 0)
    with pytest.raises(diffrad.DiffradError, match="shape"):
        exact_columns(rays, patches, light[:-1])
    with pytest.raises(diffrad.DiffradError, match="specular"):
        exact_columns(rays, replace(patches, specular=("mirror",)), light)
    assert exact_columns(rays, patches, np.zeros(patches.n, bool)) is rays


def test_budget():
    """|S| x n pair tests at most MAX_PAIRS (2^24): 2^12 of 2^12 patches, or one of 2^24."""
    assert MAX_PAIRS == 1 << 24
    assert within_budget(np.ones(1 << 12, bool))
    assert not within_budget(np.ones((1 << 12) + 1, bool))
    one = np.zeros(MAX_PAIRS + 1, bool)
    one[0] = True
    assert not within_budget(one) and within_budget(one[:-1])
