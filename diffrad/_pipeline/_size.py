"""A run's size checked before the work: patches, rays and peak memory estimated before
subdividing (``_patches._estimate``)."""

from __future__ import annotations

import sys

from .._core._errors import OptionError
from .._core._memory import available_memory
from .._patches._estimate import estimate_run
from ._policy import budget_rays
from ._presets import quality
from ._settings import Settings

GB = 1 << 30
SHOW_ABOVE = 4 * GB  # the estimate is printed from this size on (smaller runs say nothing)


def check_run_size(settings: Settings, scene, *, show: bool = True) -> dict:
    """The run's estimate at these settings (for the report), refused in one line naming the
    settings to change where its modelled peak memory exceeds the memory available. The rays
    are as the run will choose them: the preset's (at most its larger count), capped by the
    ray budget."""
    preset = quality(settings.quality)

    def rays(n: int) -> int:
        if settings.rays is not None:
            return settings.rays
        return budget_rays(max(preset.rays, preset.plain_rays or 0), n)

    est = estimate_run(scene, max_edge=settings.max_edge, budget=settings.patches, rays=rays)
    estimate = {
        "patches_estimated": est.patches,
        "rays_estimated": est.rays,
        "peak_bytes_estimated": est.peak_bytes,
    }
    available = available_memory()
    text = (
        f"about {est.patches:,} patches ({est.triangles:,} before merging) at {est.rays} rays "
        f"each, an estimated {est.peak_bytes / GB:.1f} GB of peak memory"
    )
    if available is not None and est.peak_bytes > available:
        name = "max_edge" if settings.max_edge is not None else "patches"
        raise OptionError(name, f"{text}, more than the {available / GB:.1f} GB available; use "
                                "a larger patch edge, a patch budget or fewer rays",
                          getattr(settings, name))  # fmt: skip
    if est.peak_bytes > SHOW_ABOVE and show:
        print(f"diffrad: {text}", file=sys.stderr)
    return estimate
