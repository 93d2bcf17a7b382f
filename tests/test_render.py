"""The Cornell box rendered from its radiosity solution against Mitsuba's path tracer."""

from __future__ import annotations

import numpy as np
import pytest

import diffrad

# The accuracy target of the forward pipeline at default settings (issue 2): relative MSE
# <= 2.5e-3 (eps 1e-2) against a converged path-traced reference.
TARGET_REL_MSE = 2.5e-3
REF_SPP = 256


@pytest.fixture(scope="module")
def cornell(cornell_path):
    scene = diffrad.load_scene(cornell_path)
    patches = diffrad.make_patches(scene)
    ff = diffrad.compute_form_factors(patches, show_progress=False)
    solution = diffrad.solve(patches, ff)
    refs = [
        diffrad.render_reference(scene.mi_scene, spp=REF_SPP, seed=s, show_progress=False)
        for s in (101, 202)
    ]
    return scene, patches, solution, refs


def test_cornell_box_matches_path_tracer(cornell):
    scene, patches, solution, (ref1, ref2) = cornell
    image = diffrad.render(patches, solution.radiosity, scene.mi_scene, show_progress=False)
    reference = 0.5 * (ref1 + ref2)
    measured = diffrad.compare_images(image, reference).relative_mse
    # The reference's own Monte-Carlo noise adds its variance to the measured error. Two
    # independent references estimate it: relMSE(ref1, ref2) ~ 2 var, and their mean has
    # variance var / 2, so the radiosity model's own error is measured - relMSE(ref1, ref2) / 4.
    noise = diffrad.compare_images(ref1, ref2).relative_mse / 4
    model_error = measured - noise
    assert model_error <= TARGET_REL_MSE, (measured, noise)
    # Sanity of the estimate: the noise term must not swamp the comparison.
    assert noise < measured


def test_flat_and_smooth_agree_in_the_mean(cornell):
    scene, patches, solution, _ = cornell
    smooth = diffrad.render(patches, solution.radiosity, scene.mi_scene, show_progress=False)
    flat = diffrad.render(
        patches, solution.radiosity, scene.mi_scene, smooth=False, show_progress=False
    )
    # Gouraud vertex values are area-weighted means of the same patch values, so both images
    # hold the same energy up to the interpolation's redistribution at shape borders (< 2%).
    assert smooth.mean() == pytest.approx(flat.mean(), rel=0.02)
    assert not np.array_equal(smooth, flat)


def test_light_source_pixels_show_its_radiance(cornell):
    scene, patches, solution, (ref1, _) = cornell
    flat = diffrad.render(
        patches, solution.radiosity, scene.mi_scene, smooth=False, show_progress=False
    )
    # Pixels fully inside the light see B/pi of the light patches: L_e + rho * E_in/pi.
    light = np.array(patches.shape_ids).tolist().index("light")
    b_light = solution.radiosity[patches.shape == light] / np.pi
    brightest = flat.reshape(-1, 3)[np.argmax(flat.sum(axis=-1))]
    assert np.all(brightest <= b_light.max(axis=0) * (1 + 1e-5))  # float32 image
    assert np.all(brightest >= b_light.min(axis=0) * (1 - 1e-5))


def test_render_leaves_the_sensor_sample_count_alone(cornell):
    scene, patches, solution, _ = cornell
    sensor = scene.sensors[0]
    before = sensor.sampler().sample_count()
    diffrad.render(patches, solution.radiosity, scene.mi_scene, spp=100, show_progress=False)
    assert sensor.sampler().sample_count() == before  # mi.render(spp=...) had changed it
