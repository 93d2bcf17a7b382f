"""Quality presets: points on the measured error/time Pareto front of the Cornell box
(``experiments/tradeoff.py``; figures in the README). Explicit --max-edge / --rays win."""

from __future__ import annotations

from dataclasses import dataclass

from .._core._errors import DiffradError


@dataclass(frozen=True)
class Quality:
    edge_fraction: float  # max edge = scene diagonal / edge_fraction
    rays: int  # form-factor rays per patch


# From experiments/tradeoff.py on the Cornell box (relative MSE against 8192 spp; whole
# process on 2 shared cores): diag/16 with 128 rays 6.2e-3 in 2.6 s; diag/16 with 1024 rays
# 1.75e-3 in ~2.1 s (bench_forward); diag/32 with 512 rays 8.9e-4 in 3.8 s and with 2048 rays
# 4.3e-4 in 13 s. "high" takes 1024 rays at diag/32, between the two, for margin below 1e-3.
QUALITY = {
    "draft": Quality(edge_fraction=16.0, rays=128),
    "medium": Quality(edge_fraction=16.0, rays=1024),  # the defaults
    "high": Quality(edge_fraction=32.0, rays=1024),
}


def quality(name: str) -> Quality:
    if name not in QUALITY:
        raise DiffradError(f"--quality {name!r}: choose one of {', '.join(QUALITY)}")
    return QUALITY[name]
