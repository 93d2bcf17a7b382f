"""Form factors by the single-plane method (Sillion & Puech 1989): method ``single_plane``.

One plane at unit height above each patch's centroid, parallel to the patch, covers
[-extent, extent]^2 with ``resolution`` x ``resolution`` cells; a cell with centre (x, y)
carries the delta form factor dF = dA / (pi (1 + x^2 + y^2)^2), the hemicube top face's. As
in ``hemicube``, one ray per cell centre (through Mitsuba) fills the item buffer and F_ij sums
the delta form factors of the cells that see patch j first; the plane is turned about each
patch's normal by that patch's own angle (``tangent_frames``).

Cut-off. Directions that do not pass through the plane are never sampled: those less than
atan(1 / extent) above the horizon towards the plane's sides, atan(1 / (sqrt(2) extent))
towards its corners (5.7 and 4.0 degrees at e = 10). The plane covers the form factor of a
differential area to a parallel square [-e, e]^2 at unit distance centred over it: four
corner rectangles of Howell's B-3, each e x e,

    covered(e) = (4 / pi) * (e / sqrt(1 + e^2)) * atan(e / sqrt(1 + e^2))
               = 1 - (1/2 + 1/pi) / e^2 + O(e^-4),

so 1 - covered(e) is missed (``missed_fraction``): 0.446 at e = 1, 0.032 at e = 5, 0.0082 at
the default e = 10, 0.0021 at e = 20. (1 - e^2 / (1 + e^2) = 1 / (1 + e^2) is what a *disk*
of radius e would miss; the square's corners see a little more.) The missed part is not
spread evenly: only patches seen near the horizon lose form factor, and a patch seen wholly
at grazing angles (beside i, nearly in its plane) can get F = 0.

The delta form factors sum to covered(e) only up to the O(h^2) cell quadrature error;
``single_plane`` rescales them to sum to covered(e) exactly, so a row sums to at most
covered(e), exactly covered(e) where every cell sees a front (a closed scene), never to 1.

Errors besides the cut-off are the hemicube's: aliasing O(h) with the cell size
h = 2 extent / resolution, centroid point sampling O((s / d)^2), and O(h^2) cell
quadrature. The extent trades cut-off against resolution: at the default e = 10 and
resolution 128 a cell is 0.16 wide, 6 cells across a 1 x 1 plate at distance 1, and a patch
narrower than a cell is often missed altogether. Measured on Howell's C-11 (two 1 x 1 plates
1 apart, 128 patches each; nothing there lies beyond the plane), the error against the exact
F from the same centroids is -1.3 %, -0.56 %, -0.05 % of F at resolution 64, 128, 256.
"""

from __future__ import annotations

import math

import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from ._hemicube import check_resolution, trace_directions

DEFAULT_RESOLUTION = 128
DEFAULT_EXTENT = 10.0


def covered_fraction(extent: float) -> float:
    """Form factor from a differential area to the square [-extent, extent]^2 at unit height."""
    t = extent / math.sqrt(1.0 + extent * extent)
    return 4.0 / math.pi * t * math.atan(t)


def missed_fraction(extent: float) -> float:
    """The share of the hemisphere (in projected solid angle) the plane does not sample."""
    return 1.0 - covered_fraction(extent)


def _check_extent(extent) -> float:
    ok = isinstance(extent, (int, float)) and not isinstance(extent, bool)
    if not (ok and math.isfinite(extent) and extent > 0):
        raise DiffradError(f"single-plane extent {extent!r}: must be a positive number")
    return float(extent)


def plane_cells(resolution: int, extent: float) -> tuple[np.ndarray, np.ndarray]:
    """(directions (K, 3) unit, local frame; delta form factors (K,)) of the plane's cells."""
    res = check_resolution("single-plane", resolution)
    e = _check_extent(extent)
    h = 2.0 * e / res
    u = -e + (np.arange(res) + 0.5) * h
    x, y = (g.ravel() for g in np.meshgrid(u, u, indexing="ij"))
    d = np.stack([x, y, np.ones_like(x)], axis=1)
    w = h * h / (math.pi * (1.0 + x * x + y * y) ** 2)
    return d / np.linalg.norm(d, axis=1)[:, None], w


def single_plane(
    patches: Patches,
    *,
    resolution: int = DEFAULT_RESOLUTION,
    extent: float = DEFAULT_EXTENT,
    show_progress=True,
):
    """(rows, cols, values) of F from a ``resolution``^2 plane over [-extent, extent]^2 at
    unit height above each patch's centroid."""
    directions, weights = plane_cells(resolution, extent)
    return trace_directions(
        patches,
        directions,
        weights * (covered_fraction(extent) / weights.sum()),  # see the module docstring
        desc="form factors (single plane)",
        show_progress=show_progress,
    )
