"""Where each patch sees the sky: the visible share of its sky light per direction bin, for
sampling the sky at the pixel (``_render._pixel_direct``).

Importance sampling of an environment map by its luminance does not know which directions a
point can see: in a room lit through windows most of its samples end on a wall. The
direct-light stage traces, per patch, ``samples`` such samples with shadow rays; binned by
direction (``BINS`` cylindrical equal-area bins), they give each patch the share of its sky
light that was not blocked,

    v_i[b] = sum_k lum(L_k cos_k / pdf_k) V_k [w_k in b] / sum_k lum(L_k cos_k / pdf_k) [w_k in b],

(the patch's overall share where a bin got no sample), which ``_pixel_direct`` uses as the
visibility in the target of resampled importance sampling.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

NU, NV = 16, 8  # bins in azimuth and in z: each 4 pi / 128 = 0.098 sr (about 18 degrees)
BINS = NU * NV


def bin_of(d):
    """Bin index (UInt32) of unit directions ``d`` (Vector3f)."""
    u = dr.atan2(d.y, d.x) * (0.5 / math.pi)
    u = u - dr.floor(u)
    v = dr.clip(0.5 * (1.0 - d.z), 0.0, 0.99999994)
    iu = dr.minimum(mi.UInt32(u * NU), NU - 1)
    return iu + NU * mi.UInt32(v * NV)


def visibility(value, unblocked, d, count: int, samples: int) -> np.ndarray:
    """(count, BINS) float32 v_i[b] (module docstring) of ``count`` patches' ``samples``
    samples each: ``value`` L cos / pdf after the shadow ray (Color3f, 0 where blocked),
    ``unblocked`` before it, ``d`` their directions."""
    b = np.array(bin_of(d), dtype=np.int64)
    slot = (np.arange(count * samples) // samples) * BINS + b
    lum = [np.array(mi.luminance(v), dtype=np.float64) for v in (value, unblocked)]
    seen, total = (np.bincount(slot, weights=w, minlength=count * BINS).reshape(count, BINS)
                   for w in lum)  # fmt: skip
    share = seen.sum(axis=1) / np.maximum(total.sum(axis=1), 1e-300)
    out = np.where(total > 0, seen / np.maximum(total, 1e-300), share[:, None])
    return out.astype(np.float32)
