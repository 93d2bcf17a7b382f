"""The ``auto`` choices of a run, in the order the run makes them: the patch edge from the
scene, the view (final gather and samples) from the patches' materials, then the rays a
budget allows. Each takes the user's value where one was given."""

from __future__ import annotations

import warnings

from .._core._errors import OptionWarning
from .._formfactors._direct import DEFAULT_LIGHT_SAMPLES
from .._render._error import cheap_plain_view
from .._render._eyepass import choose_eye_pass, lit_by_sky_only
from ._presets import quality
from ._settings import Settings

# Rays traced per stage at the defaults, whatever the patch count: F holds at most one entry
# per ray (12-28 bytes each with its indices, per colour channel), so this bounds memory at
# about 1 GB and keeps an artist's scene of half a million patches to seconds per stage.
RAY_BUDGET = 1 << 25
LIGHT_BUDGET = 1 << 24  # shadow rays per emitter
MIN_RAYS = 32  # the fewest form-factor rays or light samples per patch a budget leaves


def budget_rays(rays: int, patches: int) -> int:
    """``rays`` per patch, capped so that ``patches`` patches trace at most ``RAY_BUDGET``
    rays in all (never below ``MIN_RAYS``)."""
    return min(rays, max(MIN_RAYS, RAY_BUDGET // max(patches, 1)))


def max_edge_for(settings: Settings, scene) -> float | None:
    """The longest patch edge: the given one, or the preset's fraction of the scene diagonal
    (none where a patch count alone sets the size)."""
    if settings.max_edge is not None or isinstance(settings.patches, int):
        return settings.max_edge
    return scene.extent / quality(settings.quality).edge_fraction


def sky_at_pixel(patches, direct: str | None) -> bool:
    """Whether the image will draw the scene's one sky at the pixel (``_pixel_direct``): lit by
    it alone, and the direct light not left to the patches."""
    one = len(patches.sources.environments) == 1 and lit_by_sky_only(patches)
    return one and direct != "patch"


def view_for(settings: Settings, patches) -> tuple[int, int | None, int | None]:
    """(final gather, spp, form-factor rays or None) where the final gather is not given: the
    preset's gather where diffrad's eye pass renders, none where Mitsuba's does (eye pass
    mitsuba, or auto with rough or glossy objects where next-event estimation pays); where
    diffrad's pass samples split BSDFs' coatings, no gather and the preset's coating spp, or,
    lit by one sky drawn at the pixel, its sky spp, sky rays and sky gather."""
    spp = settings.spp
    if settings.final_gather is not None:
        return settings.final_gather, spp, None
    q = quality(settings.quality)
    eye = settings.eye_pass
    if eye == "mitsuba" or choose_eye_pass(patches, eye, 0) != "diffrad":
        return 0, spp, None
    if patches.glossy:  # coatings are sampled per eye sample: spp, not a gather
        if spp is not None:
            return 0, spp, None
        if q.sky_spp is not None and sky_at_pixel(patches, settings.direct):
            return q.sky_gather, q.sky_spp, q.sky_rays
        return 0, q.coating_spp, None
    if q.final_gather:
        return q.final_gather, q.spp if spp is None else spp, None
    return 0, spp, None


def rays_for(settings: Settings, patches, *, preset_rays: int | None = None) -> int:
    """Form-factor rays per patch: the given ones, else ``preset_rays`` or the preset's for
    the final gather in use, capped by the ray budget (with a warning: fewer rays are more
    noise)."""
    if settings.rays is not None:
        return settings.rays
    wanted = preset_rays or quality(settings.quality).rays_for(settings.final_gather or 0)
    n = max(patches.n, 1)
    rays = budget_rays(wanted, n)
    if rays < wanted:
        warnings.warn(OptionWarning("rays", f"{rays} per patch, not the quality preset's "
                                    f"{wanted}: the ray budget of {RAY_BUDGET:,} rays over "
                                    f"{n:,} patches (give rays to choose)")  # fmt: skip
                      , stacklevel=2)  # fmt: skip
    return rays


def light_samples_for(settings: Settings, patches) -> int:
    """Shadow-ray points per patch for non-area emitters: the given ones, else the default
    capped by the light budget."""
    if settings.light_samples is not None:
        return settings.light_samples
    return min(DEFAULT_LIGHT_SAMPLES, max(MIN_RAYS, LIGHT_BUDGET // max(patches.n, 1)))


def for_scene(settings: Settings, scene) -> Settings:
    """The settings with the patch edge chosen."""
    return settings.replace(max_edge=max_edge_for(settings, scene))


def for_patches(settings: Settings, patches) -> Settings:
    """The settings with the view, rays, light samples and direct light chosen: what every
    later stage runs with."""
    gather, spp, sky_rays = view_for(settings, patches)
    chosen = settings.replace(final_gather=gather, spp=spp, direct=settings.direct or "auto")
    return chosen.replace(rays=rays_for(chosen, patches, preset_rays=sky_rays),
                          light_samples=light_samples_for(chosen, patches))  # fmt: skip


def candidate_views(asked: Settings, patches, view: dict) -> list[dict]:
    """The views (``render``'s keywords) whose images the run compares by their error
    estimates, the first rendered in full, where the user left the final gather to the
    preset: with the preset's gather, the plain patch view where it is cheap (no specular
    objects or coatings to trace): where light arrives indirectly the gather's noise can
    exceed the patches' error; under Mitsuba's eye pass (rough objects, coatings) with the
    eye pass left to auto, a one-ray gather by diffrad's pass at the same samples, which
    trades the patches' discretisation error for gather noise and BSDF-sampled highlights
    (better or worse by scene: docs/benchmarks/error_estimate.md)."""
    if asked.final_gather is not None or not asked.error_estimate:
        return [view]
    if view["final_gather"]:
        plain = {**view, "final_gather": 0, "spp": asked.spp}
        return [view, plain] if cheap_plain_view(patches) else [view]
    if asked.eye_pass == "auto" and choose_eye_pass(patches, "auto", 0) == "mitsuba":
        # The gather first: Mitsuba's view, the dearer render, is estimated from its draws
        # alone and rendered only if it wins (``_Run.image``).
        return [{**view, "eye_pass": "diffrad", "final_gather": 1}, view]
    return [view]
