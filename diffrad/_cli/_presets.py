"""Quality presets: points on the measured error/time Pareto front of the Cornell box
(``experiments/tradeoff.py``; figures in the README and docs/benchmarks/tradeoff_*.md).
Explicit --max-edge / --rays / --final-gather / --spp win."""

from __future__ import annotations

from dataclasses import dataclass

from .._core._errors import DiffradError


@dataclass(frozen=True)
class Quality:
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
        text = f"diag/{self.edge_fraction:g}, {self.rays} rays"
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


# From experiments/tradeoff.py (docs/benchmarks/tradeoff_cornell_box.md, tradeoff_occlusion.md):
# whole `diffrad solve` processes, cold form-factor cache, 2 shared cores, relative MSE of the
# image solve writes against 8192 spp. The front is final gathers: the gather's own noise
# (~1/(rays x spp)) sets the error, the solution under it hardly matters (on the Cornell box
# diag/16 with 256 or 1024 form-factor rays under 8 x 8: 7.46e-4 / 7.29e-4, at 64 rays
# 1.25e-3), while the plain patch view stops near 1.5e-3 at diag/16 however many rays.
# Presets, each timed against the path tracer at the spp reaching its error, interleaved,
# medians of 3 (load 3.8-4.1; occlusion in tradeoff_occlusion.md):
#   draft  1.75 s, 1.76e-3 (path tracer 55 spp: 3.23 s, 1.8x)
#   medium 1.91 s, 7.46e-4 (132 spp: 6.33 s, 3.3x); occlusion 7.92e-4
#   high   4.68 s, 2.30e-4 (447 spp: 19.3 s, 4.1x)
# Without the gather (--final-gather 0, rough or glossy objects under Mitsuba's eye pass, fit)
# the patches are seen and plain_rays apply: medium diag/16 x 1024 rays 1.75e-3 as before.
# Split BSDFs' coatings (rough plastic floors) under diffrad's eye pass: no gather (on the
# living room, lit by the sky through windows, a gather only re-samples the indirect light:
# relative MSE 1.47e-2 -> 1.57e-2 on its diffuse shapes with 4 rays at 64 spp), and the eye
# samples the coating needs: its noise falls as 1/spp (4.34e-2 at 100 spp, 3.36e-2 at 256 in
# 20 s of rendering; docs/benchmarks/real_scene.md, "Error decomposition").
# Lit by one sky alone, the coated scene's sky is drawn at the pixel from 512 spp on: its
# noise falls with the eye samples, and the patches then carry only the indirect light, which
# needs few form-factor rays (living room, --spp 1024: 503 / 256 / 128 rays 1.33e-2 /
# 1.34e-2 / 1.36e-2). Against 8192 spp, whole processes, path tracer in the same run:
#   medium (256 spp, sky per patch, 503 rays) 2.41e-2 in 88 s (path tracer 2.31x faster)
#   1024 spp, 256 rays 1.34e-2 in 113 s (1.64x); 2048 spp, 256 rays 1.15e-2 in 159 s (1.93x)
# With the sky at the pixel a 1-ray final gather computes the first indirect bounce there too
# (the patches' blur then enters one bounce later): 1024 spp, 128 rays 9.74e-3 in 76-81 s
# (path tracer 1.02-1.09x faster: at parity); 64 rays with 128 light samples 1.13e-2, 512
# light samples 8.93e-3 in 84 s (1.02x).
QUALITY = {
    "draft": Quality(edge_fraction=8.0, rays=256, final_gather=8, spp=4, plain_rays=512,
                     coating_spp=64),
    "medium": Quality(edge_fraction=16.0, rays=256, final_gather=8, spp=8, plain_rays=1024,
                      coating_spp=256, sky_spp=1024, sky_rays=128, sky_gather=1),
    "high": Quality(edge_fraction=32.0, rays=256, final_gather=16, spp=16, plain_rays=1024,
                    coating_spp=1024, sky_spp=2048, sky_rays=256, sky_gather=1),
}  # fmt: skip
DEFAULT_QUALITY = "medium"


def quality(name: str) -> Quality:
    if name not in QUALITY:
        raise DiffradError(f"--quality {name!r}: choose one of {', '.join(QUALITY)}")
    return QUALITY[name]
