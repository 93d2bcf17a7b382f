"""Squared bias of a rendered image against Mitsuba's path tracer, with both images' noise
subtracted: for tests whose truth is a path-traced image."""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import binary_erosion


def squared_bias(i1, i2, a1, a2) -> tuple[float, float]:
    """(estimate, standard error) of the squared bias per pixel of an image against the path
    tracer, over the pixels that wholly show a surface (eroded: not its edge pixels), relative
    to the mean squared target. i1, i2: two independent renders of the image (the same array
    twice for a deterministic model), a1, a2: two independent path-traced renders. Per pixel,
    (mean of i - mean of a)^2 less both means' variances, (i1 - i2)^2 / 4 and (a1 - a2)^2 / 4,
    is unbiased for the squared bias; pixels are independent under a box filter."""
    mean = 0.5 * (a1 + a2)
    shown = binary_erosion((mean > 0).all(axis=2))
    d = 0.5 * (i1 + i2) - mean
    q = (d**2 - 0.25 * (i1 - i2) ** 2 - 0.25 * (a1 - a2) ** 2)[shown].sum(axis=1)
    q /= float(np.mean(mean[shown] ** 2))
    return float(q.mean()), float(q.std() / math.sqrt(len(q)))
