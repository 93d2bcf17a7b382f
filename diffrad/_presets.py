"""Quality presets: points on the measured error/time Pareto front of the Cornell box
(``experiments/tradeoff.py``; figures in the README). Explicit --max-edge / --rays win."""

from __future__ import annotations

from dataclasses import dataclass

from ._errors import DiffradError


@dataclass(frozen=True)
class Quality:
    edge_fraction: float  # max edge = scene diagonal / edge_fraction
    rays: int  # form-factor rays per patch


QUALITY = {
    "draft": Quality(edge_fraction=8.0, rays=256),
    "medium": Quality(edge_fraction=16.0, rays=1024),  # the defaults
    "high": Quality(edge_fraction=32.0, rays=2048),
}


def quality(name: str) -> Quality:
    if name not in QUALITY:
        raise DiffradError(f"--quality {name!r}: choose one of {', '.join(QUALITY)}")
    return QUALITY[name]
