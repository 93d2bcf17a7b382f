"""Quality presets: points on the measured error/time front of whole ``diffrad solve`` runs
(``experiments/tradeoff.py``; the figures are in docs/benchmarks/tradeoff_*.md and
real_scene.md). A setting given explicitly wins over its preset's value."""

from __future__ import annotations

from dataclasses import dataclass

from ._checks import choice


@dataclass(frozen=True)
class Quality:
    # The estimated image relative MSE (compare's definition) the preset promises: where the
    # preset's settings miss it on a scene, the run is planned again from them (``_run``).
    target: float
    edge_fraction: float  # max edge = scene diagonal / edge_fraction
    rays: int  # form-factor rays per patch under the preset's final gather (it hides noise)
    final_gather: int = 0  # gather rays at each eye ray's first diffuse hit (0: the patches)
    spp: int | None = None  # samples per pixel of the gather (None: the film's)
    plain_rays: int | None = None  # rays where the patches are seen: no gather, fit (None: rays)
    coating_spp: int = 256  # eye samples per pixel where split BSDFs' coatings are sampled
    # Coatings in a scene lit by one sky alone, drawn at the pixel (``_pixel_direct``): eye
    # samples, form-factor rays and final-gather rays (None: coating_spp and the plain rays,
    # the sky per patch, no gather).
    sky_spp: int | None = None
    sky_rays: int | None = None
    sky_gather: int = 0

    def rays_for(self, final_gather: int) -> int:
        """Form-factor rays per patch for an image with (or without) a final gather."""
        return self.rays if final_gather or self.plain_rays is None else self.plain_rays

    def describe(self) -> str:
        text = f"target {self.target:g}; diag/{self.edge_fraction:g}, {self.rays} rays"
        if self.final_gather:
            text += f", final gather {self.final_gather} at {self.spp or 'the film'} spp"
            if self.plain_rays is not None:
                text += f" ({self.plain_rays} rays without)"
        text += f", coatings at {self.coating_spp} spp"
        if self.sky_spp is not None:
            text += f" ({self.sky_spp} spp, {self.sky_rays} rays"
            text += f", final gather {self.sky_gather}" if self.sky_gather else ""
            text += " lit by a sky alone)"
        return text


# The rules behind the numbers (the measurements are in the benchmarks named above):
# * With a final gather the gather's own noise (about 1 / (gather rays x spp)) sets the
#   image's error and few form-factor rays suffice under it; the plain patch view (no gather:
#   rough or glossy objects under Mitsuba's eye pass, fits) needs more rays (plain_rays).
# * Split BSDFs' coatings are sampled per eye sample, so they take eye samples, not a gather
#   (a gather there only re-samples indirect light): their noise falls as 1 / spp.
# * Coatings lit by one sky alone: the sky is drawn at the pixel from 512 spp on, the patches
#   then carry only indirect light (few rays), and a 1-ray gather computes its first bounce.
# * The targets: round values that the presets' settings meet; a scene they miss gets more
#   of the stage whose term dominates. medium's 1e-2 is met by its settings on every scene of
#   scenes/ and both real scenes (3e-4 to 6e-3); at 3e-3 four of them took more samples for
#   less than their cost (the estimate does not see the model's own error, which more
#   samples leave: the living room 6.4e-3 -> 4.3e-3 measured for twice the render), so the
#   plan pays only where a scene is far from what the preset gives elsewhere
#   (docs/benchmarks/target_error.md).
QUALITY = {
    "draft": Quality(target=3e-2, edge_fraction=8.0, rays=256, final_gather=8, spp=4,
                     plain_rays=512, coating_spp=64),
    "medium": Quality(target=1e-2, edge_fraction=16.0, rays=256, final_gather=8, spp=8,
                      plain_rays=1024, coating_spp=256, sky_spp=1024, sky_rays=128, sky_gather=1),
    "high": Quality(target=1e-3, edge_fraction=32.0, rays=256, final_gather=16, spp=16,
                    plain_rays=1024, coating_spp=1024, sky_spp=2048, sky_rays=256, sky_gather=1),
}  # fmt: skip
DEFAULT_QUALITY = "medium"


def quality(name: str) -> Quality:
    return QUALITY[choice("quality", name, tuple(QUALITY))]
