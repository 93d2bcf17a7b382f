"""Rendering through Mitsuba in passes: the scene's own sensor, film and filter, at most
``PASS_SPP`` samples per pixel per ``mi.render`` call."""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress

PASS_SPP = 64  # samples per pixel per render pass: bounds memory, drives the progress bar


def pass_counts(spp: int) -> list[int]:
    """Samples per pixel of each pass: ``spp`` in passes of at most ``PASS_SPP``."""
    return [PASS_SPP] * (spp // PASS_SPP) + ([spp % PASS_SPP] if spp % PASS_SPP else [])


def pass_seed(seed: int, k: int) -> int:
    """Mitsuba's seed of render pass k of a render seeded ``seed``: seeds of different
    renders' passes never coincide (seed + k would give seeds 0 and 1 three passes in common
    at 256 spp) for seeds below 2^16 and up to 2^16 passes."""
    return ((int(seed) << 16) + k) & 0xFFFFFFFF


def sensor_of(scene, index: int):
    """Sensor ``index`` of a Mitsuba scene; a sensor object is returned as it is."""
    if isinstance(scene, mi.Sensor):
        return scene
    sensors = scene.sensors()
    if not sensors:
        raise DiffradError("the scene has no sensor to render from (use --no-render)")
    if not (0 <= index < len(sensors)):
        raise DiffradError(f"--sensor {index}: the scene has {len(sensors)} sensor(s)")
    return sensors[index]


def render_passes(
    scene, integrator, sensor, spp: int, *, seed: int = 0, desc: str, show_progress=True,
    skip: int = 0,
):  # fmt: skip
    """Render ``spp`` samples per pixel in passes of at most ``PASS_SPP``; mean of the passes.
    ``skip``: leave out the first ``skip`` passes (those of a render already made at their
    samples): the mean of the rest, which with that render's image, weighted by the samples,
    makes this one's."""
    if not (isinstance(spp, int) and spp > 0):
        raise DiffradError(f"--spp {spp}: must be a positive integer")
    passes = pass_counts(spp)[skip:]
    if not passes:
        raise DiffradError(f"--spp {spp}: no passes left after the first {skip}")
    acc = None
    bar = progress(passes, desc=desc, unit="pass", disable=not show_progress or len(passes) < 2)
    # mi.render(spp=...) sets the sensor's sample count: restore it for the next caller.
    sampler = (
        sensor.sampler() if isinstance(sensor, mi.Sensor) else scene.sensors()[sensor].sampler()
    )
    original = sampler.sample_count()
    try:
        for k, count in enumerate(bar, start=skip):
            img = mi.render(scene, sensor=sensor, integrator=integrator, spp=count,
                            seed=pass_seed(seed, k))  # fmt: skip
            img = np.array(img, dtype=np.float64) * count
            acc = img if acc is None else acc + img
    finally:
        sampler.set_sample_count(original)
    return (acc / sum(passes))[..., :3].astype(np.float32)
