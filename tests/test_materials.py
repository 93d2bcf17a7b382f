"""BSDFs split into a diffuse lobe for the patches and the rest for the eye pass and the
mirror world (issue 12): classification, and energy conservation in a furnace."""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import pytest

import diffrad
from diffrad._formfactors._specular import COATING_BOUNCES
from diffrad._scene._materials import classify_bsdf


@pytest.mark.parametrize(
    ("bsdf", "split", "specular"),
    [
        ({"type": "diffuse"}, False, False),
        ({"type": "plastic"}, True, False),
        ({"type": "roughplastic"}, True, False),
        ({"type": "twosided", "bsdf": {"type": "roughplastic"}}, True, False),
        (
            {
                "type": "blendbsdf",
                "weight": 0.3,
                "a": {"type": "diffuse"},
                "b": {"type": "conductor"},
            },
            True,
            False,
        ),  # fmt: skip
        ({"type": "conductor"}, False, True),
        ({"type": "dielectric"}, False, True),
        # Lobe masks that these BSDFs do not honour: their parts do not add up to the whole.
        ({"type": "principled"}, False, True),
        ({"type": "mask", "opacity": 0.3, "nested": {"type": "diffuse"}}, False, True),
    ],
)
def test_which_bsdfs_are_split(bsdf, split, specular):
    with pytest.warns() if bsdf["type"] in ("principled", "mask") else _nothing():
        m = classify_bsdf("x", mi.load_dict(bsdf), approximate=False)
    assert (m.split, m.specular) == (split, specular)


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _furnace(tmp_path, bsdf: str) -> str:
    path = tmp_path / "furnace.xml"
    path.write_text(
        '<scene version="3.0.0"><shape type="cube" id="box">'
        f'<boolean name="flip_normals" value="true"/>{bsdf}'
        '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape></scene>'
    )
    return str(path)


def test_furnace_of_a_split_bsdf_conserves_energy(tmp_path):
    """A closed box of blend(diffuse rho, mirror) with weight w and emission E: the patches
    take the diffuse lobe, a_d = (1 - w) rho (its sampled albedo, used as it is), and the
    mirror world carries the mirror, a_c = w (each coating ray reflects with weight 1 or 0).
    Light arrives cosine-distributed everywhere in a furnace and a mirror keeps that
    distribution, so every patch gathers B / (1 - a_c) and B = E (1 - a_c) / (1 - a_c - a_d):
    what a patch shows, B / (1 - a_c), is E / (1 - a). Without the mirror world's coating
    rays B would be E / (1 - a_d), far lower."""
    rho, w = 0.8, 0.1  # a mirror weight like a coating's albedo
    bsdf = (
        f'<bsdf type="blendbsdf"><float name="weight" value="{w}"/>'
        f'<bsdf type="diffuse"><rgb name="reflectance" value="{rho}"/></bsdf>'
        '<bsdf type="conductor"><string name="material" value="none"/></bsdf></bsdf>'
    )
    scene = diffrad.load_scene(_furnace(tmp_path, bsdf))
    assert scene.shapes[0].split
    patches = diffrad.make_patches(scene, max_edge=0.5)
    # The diffuse lobe's albedo is sampled (blendbsdf picks a lobe with probability w):
    # 16 x 64 samples per patch, each rho or 0, standard error rho sqrt(w (1 - w) / 1024).
    a_d, a_c = float(patches.reflectance.mean()), w
    se = rho * math.sqrt(w * (1 - w) / 1024)
    assert a_d == pytest.approx((1 - w) * rho, abs=4 * se)
    rays = 2048
    ff = diffrad.compute_form_factors(patches, rays=rays, show_progress=False)
    B = diffrad.solve(patches, ff, tol=1e-8, precision="float64").radiosity
    E = math.pi
    # Each ray gathers its first hit and up to K = COATING_BOUNCES reflections off the
    # mirror, each taken with probability a_c: S = sum_k<=K a_c^k of the light in a patch's
    # view is gathered, and B = E / (1 - a_d S), which tends to E (1 - a_c) / (1 - a) as K
    # grows. The number of reflections X per ray is a capped geometric variable: S's
    # Monte-Carlo error over all rays is sd(X) / sqrt(rays), amplified in B by
    # a_d / (1 - a_d S) (the furnace's gain). Embree's edge cracks (~1e-6) are far below.
    k = COATING_BOUNCES
    S = sum(a_c**j for j in range(k + 1))
    p_ge = np.array([a_c**j for j in range(1, k + 1)])  # P(X >= j)
    var_x = float(np.sum((2 * np.arange(1, k + 1) - 1) * p_ge) - np.sum(p_ge) ** 2)
    sigma = a_d * math.sqrt(var_x / (rays * patches.n)) / (1 - a_d * S)
    expected = E / (1 - a_d * S)
    assert B.mean() == pytest.approx(expected, rel=4 * sigma)
    assert 4 * sigma < 0.01  # sharp enough to tell the cut-off chains from the full ones
    full = E * (1 - a_c) / (1 - a_c - a_d)
    assert abs(full / expected - 1) < 0.02  # what a patch shows, B / (1 - a_c) -> E / (1 - a)
    assert abs(B.mean() - E / (1 - a_d)) > 0.1 * expected


def test_diffuse_lobe_angular_shape():
    """A Lambertian lobe is flat (g = 1: every sample weighs rho exactly); a plastic's diffuse
    lobe leaves through its coating with weight 1 - F(theta_o), so it is darker at grazing
    angles (F -> 1) and brighter than its mean head-on (F(0) = 4% for eta = 1.5)."""
    from diffrad._render._gloss import diffuse_shape

    g = diffuse_shape(mi.load_dict({"type": "diffuse", "reflectance": 0.6}))
    np.testing.assert_allclose(g, 1.0, rtol=1e-6)
    g = diffuse_shape(mi.load_dict({"type": "roughplastic", "alpha": 0.1}))
    assert g[0] < 0.5 < 1.0 < g[-1]
    assert np.all(np.diff(g[:-4]) > 0)  # rising with cos(theta_o) away from normal incidence
