"""Error estimates that come with a solution and its images (issue 27).

Three terms, each from independent draws of the stage it measures, each in the units of
``compare``'s relative squared error (a - b)^2 / (b^2 + eps) per pixel, with the image's own
pixels standing for the reference's b:

* ``eye``: the eye pass's own noise (its samples, final-gather rays, lights drawn at the
  pixel). Two renders of B at ``spp_low`` samples with independent seeds differ by noise of
  variance 2 v_low per pixel; the image at ``spp`` has v_low spp_low / spp (the sensor's
  samples are independent).
* ``solution``: the noise that form-factor rays and light samples leave in what the image
  shows of B. A replica b traced with 1/REPLICA_FRACTION of the rays and light samples (f
  times fewer) and other seeds has noise of f^RAY_EXPONENT times B's variance, independent
  of it (the rays are quasi-random: 4x the rays cut B's variance 5.7x on the Cornell box and
  6.2x on the occlusion room, 4^1.25 = 5.7), so d = (B - b) / sqrt(1 + f^RAY_EXPONENT) is one
  draw of B's noise at its own variance (``SolutionTerms.noise``). At f = 2 an exponent
  anywhere in [1, 1.5] gives that variance within 12%, for half the replica's tracing. Its
  image term is (P d)^2 per pixel, P the linear map from B to the image; with the renders
  I_k of B and of B - d under the same seed k, (I_1(B) - I_1(B - d)) (I_2(B) - I_2(B - d))
  is an unbiased estimate of it (independent seeds, same expectation). Where lights are
  drawn at the pixel, the image shows B less their rho H, so d is taken of that
  (``light_noise``).
* ``discretisation``: the patch mesh's bias. Two solutions on patches of twice the edge, C and
  C' (other seeds again, 1/COARSE_FRACTION of the rays and light samples), carried onto these
  patches (each takes the coarse patch of its shape nearest its centroid): B - C and B - C'
  have the same mean, the difference of the two meshes' biases, and noise that shares B's,
  so (I_1(B) - I_1(C)) (I_2(B) - I_2(C')) has the square of that difference plus the solution
  term as its expectation: less the solution term's estimate, an unbiased estimate of the
  square (which so carries the solution term's own uncertainty, the exponent's 12%, where
  that term is the larger). C's and C''s own noise, independent of B's and of each other's,
  leaves that expectation as it is: their fewer rays only spread the estimate. Taken as the
  bias at h itself: first order, piecewise-constant radiosity's error halves with the edge
  (where the image converges faster, an overestimate).

Per shape, sqrt(pi / 2) |area mean of d| is the standard error of the shape's B (one draw: its
expectation is sigma for Gaussian noise, each value itself uncertain by a factor of a few).

What no term sees: the difference between the radiosity model and full light transport
(non-diffuse lobes split into patches, glossy paths the eye pass approximates): measured
against the path tracer in docs/benchmarks/error_estimate.md.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .._core._compare import REL_EPSILON
from .._core._progress import progress
from .._formfactors._compute import compute_form_factors
from .._formfactors._direct import compute_direct_light
from .._patches._mesh import Patches, make_patches
from .._solvers._solve import solve
from ._passes import sensor_of
from ._pixel_direct import drawn_lights
from ._target import RAY_EXPONENT
from ._view import SolutionView, view_of

SPP_FRACTION = 64  # the estimate's renders take 1/SPP_FRACTION of the image's samples each
SEED_OFFSET = 0x5EED  # the replicas' and the estimate renders' seeds: apart from the run's
REPLICA_FRACTION = 2  # the replica's rays and light samples: the run's / this
COARSE_FRACTION = 2  # the coarse solutions' rays and light samples: the run's / this


@dataclass(frozen=True)
class SolutionTerms:
    """Per patch, what the image estimate needs of a solution B (module docstring), all
    (n, 3) or per light (L, n, 3), None where not estimated: ``noise`` d, one draw of B's
    noise at its variance ((B - b) scaled as the module docstring says); ``light_noise`` the
    same of rho H_k, light k's part of it; ``coarse`` and
    ``coarse2``, C and C' on these patches; ``coarse_light`` and ``coarse2_light``, their
    rho H_k less this mesh's; ``notes``, what was not estimated and why."""

    noise: np.ndarray | None = None
    light_noise: np.ndarray | None = None
    coarse: np.ndarray | None = None
    coarse2: np.ndarray | None = None
    coarse_light: np.ndarray | None = None
    coarse2_light: np.ndarray | None = None
    notes: tuple[str, ...] = ()

    def arrays(self) -> dict:
        """The arrays, by name, to save beside a solution (``from_arrays`` reads them)."""
        return {k: getattr(self, k) for k in _ARRAYS if getattr(self, k) is not None}

    @classmethod
    def from_arrays(cls, arrays: dict) -> SolutionTerms:
        known = {k: arrays[k] for k in _ARRAYS if k in arrays}
        notes = () if "noise" in known else ("solution, discretisation: the solve saved none",)
        return cls(**known, notes=notes)


_ARRAYS = ("noise", "light_noise", "coarse", "coarse2", "coarse_light", "coarse2_light")


@dataclass(frozen=True)
class ErrorEstimate:
    """The estimated relative MSE of an image (``compare``'s definition), its per-pixel map,
    each term's share, and per shape the standard error of the area-mean B (RGB)."""

    image_rel_mse: float
    error_image: np.ndarray
    terms: dict
    per_shape: dict
    notes: tuple[str, ...] = ()
    # Per pixel (RGB, unweighted): the image, the weights, each term and the solution draws'
    # factors, for ``against_gather`` (not part of the report).
    pixels: dict | None = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict:
        return {
            "image_rel_mse": self.image_rel_mse,
            "per_shape": self.per_shape,
            "terms": self.terms,
            "notes": list(self.notes),
        }


def _lit(patches: Patches, samples, seed, direct_options, lighting=None) -> Patches:
    if not patches.lights or samples is None:
        return patches
    lighting = lighting or compute_direct_light
    return lighting(patches, samples=samples, seed=seed, show_progress=False, **direct_options)


def _reflected_light(patches: Patches) -> np.ndarray | None:
    """(L, n, 3) rho H_k of each non-area emitter's shadow-ray light (None: none)."""
    h = patches.light_irradiance
    if h is None or len(h) == 0:
        return None
    return patches.reflectance[None] * np.asarray(h, dtype=np.float64)


def solution_terms(
    scene,
    patches: Patches,
    ff,
    radiosity: np.ndarray,
    *,
    max_edge: float,
    budget,
    light_samples: int | None,
    seed: int,
    solve_options: dict,
    direct_options: dict | None = None,
    form_factors=None,
    lighting=None,
    show_progress: bool = False,
) -> SolutionTerms:
    """The replica and the two coarse solutions of ``patches`` (traced with ``ff``'s method
    and options, lit with ``light_samples``): see the module's docstring. ``form_factors(p,
    method, options)`` computes (or reads from a cache) the form factors of ``p``; by
    default ``compute_form_factors``; ``lighting(p, samples=, seed=, show_progress=, ...)`` lights
    ``p`` (by default ``compute_direct_light``). ``show_progress``: a bar over the solves."""
    notes = []
    options = dict(getattr(ff, "options", {}) or {})
    quiet = {"show_progress": False}
    solve_options = {**solve_options, **quiet}
    direct_options = dict(direct_options or {})
    method = getattr(ff, "method", "raytrace")
    seeded = ff is not None and "rays" in options and "seed" in options
    light = _reflected_light(patches)

    def fewer(count: int | None, fraction: int) -> int | None:
        return None if count is None else max(1, count // fraction)

    # The replica and two coarse solves: each as dear as the run's own light, rays and solve.
    bar = progress(None, desc="error estimate", unit="solve", total=3, disable=not show_progress)

    def solved(p: Patches, k: int, fraction: int = 1):
        """p lit and solved with the k-th other seeds and 1/``fraction`` of the rays and
        light samples: (B, rho H per light)."""
        p = _lit(p, fewer(light_samples, fraction), seed + k * SEED_OFFSET, direct_options,
                 lighting)  # fmt: skip
        traced = options
        if seeded:
            traced = {**options, "seed": options["seed"] + k * SEED_OFFSET,
                      "rays": fewer(options["rays"], fraction)}  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the main run warned already
            if form_factors is None:
                f = compute_form_factors(p, method=method, **quiet, **traced)
            else:
                f = form_factors(p, method, traced)
            b = solve(p, f, **solve_options).radiosity
            bar.update()
            return b, _reflected_light(p), p

    terms = {}
    if seeded:
        # Fewer rays and light samples alike (one scale for both, so that the drawn lights'
        # part of d is exactly light_noise's), and only where each count halves and the rays
        # are all of the method's sampling (hierarchical F draws its far links by samples).
        counts = [options["rays"]] + ([light_samples] if light_samples else [])
        fraction = REPLICA_FRACTION
        if method != "raytrace" or min(counts) < REPLICA_FRACTION:
            fraction = 1
        replica, replica_light, _ = solved(patches, 1, fraction)
        f = options["rays"] / fewer(options["rays"], fraction)
        scale = math.sqrt(1.0 + f**RAY_EXPONENT)
        terms["noise"] = (radiosity - replica) / scale
        if light is not None:
            terms["light_noise"] = (light - replica_light) / scale
    else:
        notes.append("solution, discretisation: the form factors have no rays to draw again")
    coarse_budget = budget
    if patches.merged and patches.target_area:
        coarse_budget = max(1, patches.n // 4)  # merged to a budget: a quarter of the patches
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        coarse_patches = make_patches(scene, max_edge=2.0 * max_edge, budget=coarse_budget)
    if seeded and coarse_patches.n < patches.n:
        nearest = _nearest(coarse_patches, patches)
        # C's and C''s own noise is independent of B's and of each other's, so it leaves
        # the product's expectation as it is (module docstring) and only adds to its spread:
        # fewer rays, where every count divides.
        coarse_fraction = COARSE_FRACTION
        if method != "raytrace" or min(counts) < COARSE_FRACTION:
            coarse_fraction = 1
        for name, k in (("coarse", 2), ("coarse2", 3)):
            b, b_light, _ = solved(coarse_patches, k, coarse_fraction)
            # A shape the coarse mesh lost has no probe: there C is B less its noise draw, so
            # that the product there is the solution term's and the difference is 0.
            found = nearest >= 0
            lost = radiosity - terms["noise"]
            terms[name] = np.where(found[:, None], b[np.maximum(nearest, 0)], lost)
            if light is not None:
                lost_light = light - terms["light_noise"]
                carried = np.where(found[None, :, None], b_light[:, np.maximum(nearest, 0)],
                                   lost_light)  # fmt: skip
                terms[f"{name}_light"] = carried - light
    elif seeded:
        notes.append("discretisation: no coarser mesh than the solved one")
    bar.close()
    return SolutionTerms(**terms, notes=tuple(notes))


def _nearest(coarse: Patches, fine: Patches) -> np.ndarray:
    """For each fine patch, the coarse patch of the same shape and side nearest its centroid
    (-1 where the coarse mesh has none)."""
    out = np.full(fine.n, -1, dtype=np.int64)
    c_key = coarse.shape * 2 + (coarse.patch_side > 0)
    f_key = fine.shape * 2 + (fine.patch_side > 0)
    c_centroid, f_centroid = coarse.centroid, fine.centroid
    for key in np.unique(f_key):  # one k-d tree per shape side (shapes, not patches)
        c_idx = np.nonzero(c_key == key)[0]
        if len(c_idx):
            f_idx = np.nonzero(f_key == key)[0]
            out[f_idx] = c_idx[cKDTree(c_centroid[c_idx]).query(f_centroid[f_idx])[1]]
    return out


def shape_sigma(patches: Patches, noise: np.ndarray | None) -> dict:
    """Per shape id the standard error of its whole-area mean B (RGB), from one noise draw
    (module docstring); zeros where nothing was random."""
    g = len(patches.shape_ids)
    if noise is None:
        return {sid: [0.0, 0.0, 0.0] for sid in patches.shape_ids}
    area = np.bincount(patches.shape, weights=patches.area, minlength=g)
    sums = np.stack([np.bincount(patches.shape, weights=patches.area * noise[:, c],
                                 minlength=g) for c in range(3)], axis=1)  # fmt: skip
    sigma = math.sqrt(math.pi / 2) * np.abs(sums) / np.maximum(area, np.finfo(float).tiny)[:, None]
    return {sid: sigma[k].tolist() for k, sid in enumerate(patches.shape_ids)}


def _drawn_part(per_light: np.ndarray | None, drawn: list[int]):
    return 0.0 if per_light is None or not drawn else per_light[drawn].sum(axis=0)


def image_error(
    patches: Patches,
    radiosity: np.ndarray,
    terms: SolutionTerms,
    mi_scene,
    *,
    view: dict,
    spp: int,
    image: np.ndarray | None = None,
    seed: int = 0,
    solution_view: SolutionView | None = None,
    samples: np.ndarray | None = None,
) -> ErrorEstimate:
    """The error estimate of the image ``render(patches, radiosity, mi_scene, **view)`` at
    ``spp`` samples per pixel (module docstring); ``image``, that image where it was rendered
    (its pixels stand for the reference's in the relative error's weights), and
    ``solution_view``, the ``SolutionView`` that rendered it (its scene and kernels serve the
    estimate's renders too). ``samples``: the image's (H, W) samples per pixel where they
    differ (an adaptive render's ``samples`` map): the eye variance is per pixel then (the
    estimate's own renders stay uniform; a wide filter mixes neighbours' counts, which this
    takes as the pixel's own)."""
    low = max(1, spp // SPP_FRACTION)
    # The image's choice of lights drawn at the pixel, whatever the estimate's spp.
    drawn = drawn_lights(patches, view.get("direct", "auto"), spp)
    cam = sensor_of(mi_scene, view.get("sensor", 0))
    solved = solution_view or view_of(patches, radiosity, mi_scene, view)
    if solved.eye_pass == "mitsuba":
        drawn = []  # Mitsuba's pass shows every patch's full B: no light drawn at the pixel

    def draw(b, k):  # (the scene it traces built once for all the draws)
        of_b = solved if b is radiosity else solved.with_radiosity(b)
        return of_b.render(cam, spp=low, seed=seed + SEED_OFFSET + k, show_progress=False,
                           drawn=drawn, adaptive=False)  # fmt: skip

    i1, i2 = (draw(radiosity, k).astype(np.float64) for k in (1, 2))
    base = 0.5 * (i1 + i2) if image is None else np.asarray(image, dtype=np.float64)
    weight = 1.0 / (base**2 + REL_EPSILON)  # ~ the reference's 1 / (b^2 + eps)
    count = spp if samples is None else np.asarray(samples, dtype=np.float64)[..., None]
    per_pixel = {"eye": 0.5 * (i1 - i2) ** 2 * (low / count)}
    draws = None
    if terms.noise is not None:
        shown = terms.noise - _drawn_part(terms.light_noise, drawn)
        draws = (i1 - draw(radiosity - shown, 1), i2 - draw(radiosity - shown, 2))
        per_pixel["solution"] = draws[0] * draws[1]
        if terms.coarse is not None and terms.coarse2 is not None:
            c1 = terms.coarse - _drawn_part(terms.coarse_light, drawn)
            c2 = terms.coarse2 - _drawn_part(terms.coarse2_light, drawn)
            per_pixel["discretisation"] = (i1 - draw(c1, 1)) * (i2 - draw(c2, 2)) - per_pixel[
                "solution"
            ]
    notes = list(terms.notes)
    sampler = cam.sampler().class_name()
    if sampler != "IndependentSampler":  # stratified samplers converge faster than 1/spp
        notes.append(f"eye: the sensor's {sampler} is taken as independent (an overestimate)")
    pixels = {"image": base, "weight": weight, "terms": per_pixel, "draws": draws}
    return _estimate(pixels, shape_sigma(patches, terms.noise), tuple(notes))


def _estimate(pixels: dict, per_shape: dict, notes: tuple) -> ErrorEstimate:
    per_pixel, weight = pixels["terms"], pixels["weight"]
    # Each term's mean is unbiased; a negative one is noise around a small value: zero.
    shares = {k: max(float(np.mean(v * weight)), 0.0) for k, v in per_pixel.items()}
    error = np.clip(sum(per_pixel.values()) * weight, 0.0, None).mean(axis=-1)
    return ErrorEstimate(
        image_rel_mse=float(sum(shares.values())),
        error_image=error.astype(np.float32),
        terms=shares,
        per_shape=per_shape,
        notes=notes,
        pixels=pixels,
    )


def for_image(estimate: ErrorEstimate, image: np.ndarray) -> ErrorEstimate:
    """``estimate`` (made with another image's pixels as the relative error's weights) with
    ``image``'s, the image it estimates: the same draws, no render."""
    base = np.asarray(image, dtype=np.float64)
    pixels = {**estimate.pixels, "image": base, "weight": 1.0 / (base**2 + REL_EPSILON)}
    return _estimate(pixels, estimate.per_shape, estimate.notes)


def at_spp(estimate: ErrorEstimate, spp: int, more: int, image: np.ndarray) -> ErrorEstimate:
    """``estimate`` of an image at ``spp`` samples for ``image``, the same view at ``more``:
    the eye term falls as 1/spp (independent samples), the terms of B and of the patch mesh
    are the image's whatever its samples, so the same draws serve (no render)."""
    pixels = dict(estimate.pixels)
    pixels["terms"] = {**pixels["terms"], "eye": pixels["terms"]["eye"] * (spp / more)}
    notes = (*estimate.notes, f"eye: the draws made for {spp} spp, scaled to {more}")
    return for_image(_estimate(pixels, estimate.per_shape, notes), image)


def against_gather(plain: ErrorEstimate, gathered: ErrorEstimate) -> ErrorEstimate:
    """``plain``'s estimate (the patch view of a solution) with its discretisation term
    measured against ``gathered``, the final gather of the same solution by the same eye
    pass, in place of the coarse meshes' first-order product. The gather's own bias is second
    order in the patch size (it averages the patches' errors over its hemisphere), so the
    plain image I less the gathered G has the plain view's bias as its mean, and
    (I - G)^2 less both images' eye variances and the square of their solution noises'
    difference (from the draws' factors: (a_1 - g_1)(a_2 - g_2), unbiased as the solution
    term is) is an unbiased estimate of that bias squared, per pixel, where the two images'
    eye noises are independent (other seeds: at one seed and spp they share their pixel
    samples). Both images are at their full samples, so the eye variances subtracted are
    those of the images themselves (at the estimate renders' samples the gather's would swamp
    the bias). Reported as the term ``discretisation_by_gather``."""
    p, g = plain.pixels, gathered.pixels
    bias = (p["image"] - g["image"]) ** 2 - p["terms"]["eye"] - g["terms"]["eye"]
    if p["draws"] is not None and g["draws"] is not None:
        bias = bias - (p["draws"][0] - g["draws"][0]) * (p["draws"][1] - g["draws"][1])
    per_pixel = {k: v for k, v in p["terms"].items() if k != "discretisation"}
    per_pixel["discretisation_by_gather"] = bias
    notes = (*plain.notes, "discretisation: measured against the final gather of the solution")
    return _estimate({**p, "terms": per_pixel}, plain.per_shape, notes)


def cheap_plain_view(patches: Patches) -> bool:
    """Whether the plain patch view is a cheap alternative to an eye pass's image: no
    specular objects or coatings to trace (then the view is B / pi at the first hit)."""
    return not (patches.specular or patches.glossy)
