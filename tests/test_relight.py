"""Relighting by linearity against a fresh solve."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import diffrad
from diffrad import DiffradError


def test_light_basis_matches_a_new_solve(tmp_path, cornell_path):
    scene = diffrad.load_scene(cornell_path)
    patches = diffrad.make_patches(scene, max_edge=0.5)
    ff = diffrad.compute_form_factors(patches, rays=128, show_progress=False)
    basis = diffrad.light_basis(patches, ff, precision="float64", tol=1e-10)
    assert basis.ids == ("light",)
    strength = (0.5, 2.0, 3.0)
    b, _ = basis.combine({"light": strength})
    relit = dataclasses.replace(patches, emission=patches.emission * strength)
    direct = diffrad.solve(relit, ff, precision="float64", tol=1e-10).radiosity
    # Each float64 Jacobi solve stops with max-norm error <= tol * max|E| / (1 - rho_max);
    # the combination scales the basis error by max(strength) = 3, so they differ by at most
    # twice that bound with max|E| of the relit scene.
    rho = patches.reflectance.max()
    bound = 2 * 1e-10 * 3 * patches.emission.max() / (1 - rho)
    np.testing.assert_allclose(b, direct, rtol=0, atol=bound)
    with pytest.raises(DiffradError, match="not an emitter"):
        basis.combine({"floor": (1, 1, 1)})
    with pytest.raises(DiffradError, match="RGB"):
        basis.combine({"light": (1, -1, 1)})
