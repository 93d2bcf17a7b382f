"""Adaptive sampling of an eye pass (issue 28): per-pixel sample counts from a pilot's variance.

A uniform pilot of ``pilot_spp(spp)`` samples per pixel estimates each pixel's per-sample
variance v_i (the film-weighted second moment of its samples, per channel); the rest of the
budget goes where it lowers ``compare``'s relative MSE most: minimising
sum_i w_i v_i / n_i under sum_i n_i = N, with w_i = 1 / (b_i^2 + eps), gives
n_i proportional to sqrt(w_i v_i). Guards against the pilot's own noise: the score w_i v_i is
averaged over a ``SMOOTH`` x ``SMOOTH`` neighbourhood (one unlucky pilot pixel neither
starves nor floods), and every pixel gets at least ``floor_spp(spp)`` samples.

The pilot's samples make no part of the image: a pixel's count depends on the pilot, so a
mean over pilot and later samples would weight a pilot that drew a firefly less (the count
grows with the variance it saw), a bias towards dark. Kept apart, the image's samples are
independent of their counts. The budget counts the pilot too: pilot + image samples =
spp x pixels exactly.

The image is the film's estimate: each sample splats into its neighbours with the film's own
reconstruction filter and each pixel is its accumulated values over its accumulated weights,
as Mitsuba's film develops. A sample of pixel q is weighted 1 / n_q as well, so that where
counts differ between neighbours the filter still averages the footprint uniformly (what a
uniform render's pixel converges to), not towards the densely sampled neighbour.

Samples are drawn in our own wavefront (``render_counts``): pixel ids repeated by their counts,
``sensor.sample_ray_differential`` and the integrator's ``sample``, as Mitsuba's JIT render
does per pass, with an independent sampler (a stratified one needs the same count in every
pixel). At equal counts the wavefront is Mitsuba's own, sample for sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np
from scipy.ndimage import uniform_filter

from .._core._compare import REL_EPSILON
from .._core._errors import DiffradError
from .._core._progress import progress
from ._passes import PASS_SPP, pass_seed

PILOT_FRACTION = 16  # the pilot takes spp / PILOT_FRACTION samples per pixel
MIN_PILOT_SPP = 2  # a variance needs two samples
FLOOR_FRACTION = 8  # no pixel of the image gets fewer than spp / FLOOR_FRACTION samples
MIN_ADAPTIVE_SPP = 16  # below: the uniform render (a pilot too small to allocate by)
SMOOTH = 5  # the score's averaging window, pixels


@dataclass(frozen=True)
class AdaptiveRender:
    """``image`` (H, W, 3) float32; ``samples`` (H, W) int64, the samples each pixel of the
    image holds (the eye noise of pixel i is v_i / samples_i); ``pilot_spp``, the pilot's
    samples per pixel (spent on the allocation, not in the image; 0 when the render was
    uniform); ``spp``, the budget per pixel: pilot_spp + samples.mean() == spp."""

    image: np.ndarray
    samples: np.ndarray
    pilot_spp: int
    spp: int


def pilot_spp(spp: int) -> int:
    return max(MIN_PILOT_SPP, spp // PILOT_FRACTION)


def floor_spp(spp: int) -> int:
    return max(1, spp // FLOOR_FRACTION)


def allocate(score: np.ndarray, total: int, floor: int) -> np.ndarray:
    """Integer counts n_i >= ``floor`` summing to ``total`` that minimise sum score_i / n_i:
    n_i = max(floor, lambda sqrt(score_i)) (water-filling; lambda by bisection), then the
    fractional parts handed out largest first."""
    score = np.asarray(score, dtype=np.float64).ravel()
    size = score.size
    if floor * size > total:
        raise DiffradError(f"adaptive sampling: a floor of {floor} x {size} pixels exceeds "
                           f"the {total} samples")  # fmt: skip
    root = np.sqrt(np.clip(np.nan_to_num(score, nan=0.0, posinf=0.0), 0.0, None))
    if not np.any(root > 0):  # nothing to tell pixels apart: uniform
        root = np.ones(size)

    def spent(lam: float) -> float:
        return float(np.maximum(floor, lam * root).sum())

    lo, hi = 0.0, total / root.sum()  # spent(hi) >= total: sum(hi * root) = total
    while spent(hi) < total:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spent(mid) < total else (lo, mid)
    n = np.maximum(floor, hi * root)
    counts = np.floor(n).astype(np.int64)
    counts = np.maximum(counts, floor)
    left = total - int(counts.sum())
    if left > 0:  # the largest fractional parts take one more each
        counts[np.argsort(counts - n, kind="stable")[:left]] += 1
    elif left < 0:  # (bisection overshoot) the smallest fractional parts above the floor give one
        above = np.flatnonzero(counts > floor)
        order = above[np.argsort((n - counts)[above], kind="stable")]
        counts[order[:-left]] -= 1
    return counts


def relative_score(moments: np.ndarray, samples: int) -> np.ndarray:
    """(H, W) sum over channels of v_c / (m_c^2 + eps) from a pilot's (H, W, 6) film means of
    the values and their squares (``samples`` per pixel), averaged over a ``SMOOTH`` window."""
    mean, square = moments[..., :3], moments[..., 3:6]
    variance = np.clip(square - mean**2, 0.0, None) * (samples / max(samples - 1, 1))
    score = (variance / (mean**2 + REL_EPSILON)).sum(axis=-1)
    return uniform_filter(score, size=SMOOTH, mode="nearest")


def _film(sensor):
    film = sensor.film()
    if film.sample_border():
        raise DiffradError("adaptive sampling: a film with sample_border is not supported")
    w, h = (int(x) for x in film.crop_size())
    return film, w, h


def render_counts(scene, integrator, sensor, counts: np.ndarray, *, seed: int, bar=None,
                  first_pass: int = 0) -> tuple[np.ndarray, int]:  # fmt: skip
    """The film's image of ``counts[i]`` samples in pixel i (row-major, the film's crop), each
    sample weighted 1 / counts (module docstring): (H, W, 6) float64, the film means of the
    values and of their squares (the pilot's moments; the image's too, so that both run one
    kernel). Passes of about PASS_SPP x pixels samples (at most one more per pixel), pass k
    seeded ``pass_seed(seed, first_pass + k)``. Returns (image, passes used)."""
    film, w, h = _film(sensor)
    counts = np.asarray(counts, dtype=np.int64).ravel()
    if counts.size != w * h or counts.min() < 1:
        raise DiffradError("adaptive sampling: one count >= 1 per pixel of the film's crop")
    inv = mi.Float((1.0 / counts).astype(np.float32))
    sampler = mi.load_dict({"type": "independent"})
    # Each pass takes its share of every pixel's samples (equal counts in 64-spp passes:
    # Mitsuba's passes), in pixel-major order (a pixel's samples neighbours in the wavefront,
    # as Mitsuba's; coalesced splats).
    passes = -(-int(counts.sum()) // (PASS_SPP * w * h))
    acc = None
    for k in range(passes):
        share = (k + 1) * counts // passes - k * counts // passes
        # This pass's samples in pixels up to i (pixel ids are found on the device: a
        # per-sample id array would take 4 bytes a sample of memory).
        upto = np.cumsum(share).astype(np.uint32)
        part = _pass(scene, integrator, sensor, film, sampler, upto, inv,
                     pass_seed(seed, first_pass + k), w)  # fmt: skip
        acc = part if acc is None else acc + part
        if bar is not None:
            bar.update()
    weight = acc[..., -1:]
    image = acc[..., :-1] / np.where(weight > 0, weight, 1.0)
    return image, passes


def _pass(scene, integrator, sensor, film, sampler, upto, inv, seed, w):
    """One wavefront of ``upto[-1]`` samples, ``upto[i]`` of them in pixels up to i: (H, W, 7)
    float64 film sums of the values, squares and weights."""
    width = int(upto[-1])
    sampler.seed(dr.opaque(mi.UInt32, seed), width)  # opaque: one kernel for every pass
    upto = mi.UInt32(upto)
    j = dr.arange(mi.UInt32, width)
    # Sample j's pixel: the first i with upto[i] > j (the bounds are the film's: one kernel).
    idx = dr.binary_search(0, len(upto) - 1, lambda i: dr.gather(mi.UInt32, upto, i) <= j)
    offset = mi.ScalarVector2f(film.crop_offset())
    y = idx // w
    pos = mi.Vector2f(mi.Float(idx - y * w), mi.Float(y)) + offset
    sample_pos = pos + sampler.next_2d()
    scale = dr.rcp(mi.ScalarVector2f(film.crop_size()))
    adjusted = dr.fma(sample_pos, scale, -offset * scale)
    aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Point2f(0.5)
    time = mi.Float(sensor.shutter_open())
    if sensor.shutter_open_time() > 0:
        time += sampler.next_1d() * sensor.shutter_open_time()
    wavelength = sampler.next_1d() if mi.is_spectral else mi.Float(0.0)
    ray, ray_weight = sensor.sample_ray_differential(time, wavelength, adjusted, aperture)
    weight = dr.gather(mi.Float, inv, idx)
    if ray.has_differentials:  # as Mitsuba scales them by 1 / sqrt(spp)
        ray.scale_differential(dr.sqrt(weight))
    L, _, _ = integrator.sample(scene, sampler, ray, None, mi.Bool(True))
    L = mi.Color3f(ray_weight * L)
    values = [L.x * weight, L.y * weight, L.z * weight]
    values += [L.x * L.x * weight, L.y * L.y * weight, L.z * L.z * weight]
    block = mi.ImageBlock(film.crop_size(), film.crop_offset(), len(values) + 1,
                          rfilter=film.rfilter(), border=False, normalize=False)  # fmt: skip
    block.put(sample_pos, values + [weight])
    return np.array(block.tensor(), dtype=np.float64)


def render_adaptive(scene, integrator, sensor, spp: int, *, seed: int = 0, desc: str = "render",
                    show_progress: bool = True) -> AdaptiveRender:  # fmt: skip
    """``spp`` x pixels samples of ``integrator`` from ``sensor``, spread over the pixels by a
    pilot's variance (module docstring); below MIN_ADAPTIVE_SPP, uniform."""
    if not (isinstance(spp, int) and spp > 0):
        raise DiffradError(f"--spp {spp}: must be a positive integer")
    _, w, h = _film(sensor)
    pixels = w * h
    if spp < MIN_ADAPTIVE_SPP:
        counts = np.full(pixels, spp, dtype=np.int64)
        total_passes = -(-spp // PASS_SPP)
        pilot = 0
    else:
        pilot = pilot_spp(spp)
        rest = (spp - pilot) * pixels
        total_passes = -(-pilot // PASS_SPP) + -(-rest // (PASS_SPP * pixels))
    bar = progress(None, desc=desc, unit="pass", total=total_passes,
                   disable=not show_progress or total_passes < 2)  # fmt: skip
    first = 0
    if pilot:
        pilot_image, first = render_counts(scene, integrator, sensor,
                                           np.full(pixels, pilot, dtype=np.int64), seed=seed,
                                           bar=bar)  # fmt: skip
        score = relative_score(pilot_image, pilot)
        counts = allocate(score, rest, floor_spp(spp))
    image, _ = render_counts(scene, integrator, sensor, counts, seed=seed, bar=bar,
                             first_pass=first)  # fmt: skip
    bar.close()
    return AdaptiveRender(image=image[..., :3].astype(np.float32),
                          samples=counts.reshape(h, w), pilot_spp=pilot, spp=spp)  # fmt: skip
