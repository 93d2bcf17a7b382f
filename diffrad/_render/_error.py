"""Error estimates that come with a solution and its images (issue 27).

Three terms, each estimated from independent draws of the stage it measures, each in the
units of ``compare``'s relative squared error (a - b)^2 / (b^2 + eps) per pixel:

* ``eye``: the eye pass's own noise (its samples, final-gather rays and lights drawn at the
  pixel). Two renders of B at ``spp_low`` samples with independent seeds differ by noise of
  variance 2 v_low per pixel; the image at ``spp`` has v_low spp_low / spp.
* ``solution``: the noise that form-factor rays and light samples leave in B. A replica b
  traced with as many rays and light samples but other seeds has noise of B's variance,
  independent of it, so d = (B - b) / sqrt(2) is one draw of B's noise at its own variance
  (``SolutionTerms.noise``). (A replica at fewer rays would need a convergence law to scale
  by: the rays are quasi-random, and 4x the rays cut B's variance 5.7x on the Cornell box and
  6.2x on the occlusion room, not 4x.) Its image term is
  (P d)^2 per pixel, P the linear map from B to the image; with the renders I_k of B and
  of B - d under the same seed k, (I_1(B) - I_1(B - d)) (I_2(B) - I_2(B - d)) is an
  unbiased estimate of it whatever the eye noise (independent seeds, same expectation).
  Per shape, the area mean of d is the standard error of the shape's B (one draw: a
  chi-square of one degree of freedom, so each sigma is itself uncertain by a factor of a
  few; image sums average many pixels).
* ``discretisation``: the patch mesh's bias. The solution on patches of twice the edge,
  carried onto these patches (each takes the coarse patch of its shape nearest to its
  centroid), differs from B by the bias at h (first order: piecewise-constant radiosity's
  error halves with the edge) plus both solutions' noise, whose expected square
  (1 + COARSE_NOISE) times the solution term is subtracted.

What no term sees: the difference between the radiosity model and full light transport
(non-diffuse lobes treated as patches, coatings and glossy paths the eye pass approximates):
it is measured against the path tracer in docs/benchmarks/error_estimate.md.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .._core._compare import REL_EPSILON
from .._formfactors._compute import compute_form_factors
from .._formfactors._direct import compute_direct_light
from .._patches._mesh import Patches, make_patches
from .._solvers._solve import solve
from ._passes import sensor_of
from ._view import render

COARSE_NOISE = 1.0  # the coarse solution's noise relative to B's (same rays per patch)
SPP_FRACTION = 32  # the estimate's renders take 1/SPP_FRACTION of the image's samples each
SEED_OFFSET = 0x5EED  # the replica's and the estimate renders' seeds: apart from the run's


@dataclass(frozen=True)
class SolutionTerms:
    """Per patch, what the image estimate needs of the solution: ``noise`` (n, 3), one draw of
    B's noise at its own standard deviation (None where nothing was random); ``coarse``
    (n, 3), B on the mesh of twice the edge carried onto these patches (None: not probed);
    ``notes``, what was not estimated and why."""

    noise: np.ndarray | None
    coarse: np.ndarray | None
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class ErrorEstimate:
    """The estimated relative MSE of an image (``compare``'s definition), its per-pixel
    map, each term's share, and per shape the standard error of the area-mean B (RGB)."""

    image_rel_mse: float
    error_image: np.ndarray
    terms: dict
    per_shape: dict
    notes: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {
            "image_rel_mse": self.image_rel_mse,
            "per_shape": self.per_shape,
            "terms": self.terms,
            "notes": list(self.notes),
        }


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
    show_progress: bool = False,
) -> SolutionTerms:
    """The replica and the coarse solution of ``patches`` (traced with ``ff``'s method and
    options): see the module's docstring."""
    notes = []
    options = dict(getattr(ff, "options", {}) or {})
    quiet = {"show_progress": False}
    solve_options = {**solve_options, **quiet}
    direct_options = dict(direct_options or {})

    def lit(p: Patches, samples, light_seed) -> Patches:
        if not p.lights or samples is None:
            return p
        return compute_direct_light(p, samples=samples, seed=light_seed, show_progress=False,
                                    **direct_options)  # fmt: skip

    noise = None
    if ff is not None and "rays" in options and "seed" in options:
        replica_patches = lit(patches, light_samples, seed + SEED_OFFSET)
        replica_options = {**options, "seed": options["seed"] + SEED_OFFSET}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the main run warned already
            replica_ff = compute_form_factors(replica_patches, method=ff.method, **quiet,
                                              **replica_options)  # fmt: skip
            replica = solve(replica_patches, replica_ff, **solve_options).radiosity
        noise = (radiosity - replica) / math.sqrt(2.0)
    else:
        notes.append("solution: the form factors have no rays to draw again (not estimated)")

    coarse = None
    coarse_budget = budget
    if patches.merged and patches.target_area:
        coarse_budget = max(1, patches.n // 4)  # merged to a budget: a quarter of the patches
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        coarse_patches = make_patches(scene, max_edge=2.0 * max_edge, budget=coarse_budget)
    if coarse_patches.n < patches.n:
        coarse_patches = lit(coarse_patches, light_samples, seed)
        method = getattr(ff, "method", "raytrace") if ff is not None else "raytrace"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            coarse_ff = compute_form_factors(coarse_patches, method=method, **quiet, **options)
            b_coarse = solve(coarse_patches, coarse_ff, **solve_options).radiosity
        coarse = b_coarse[_nearest(coarse_patches, patches)]
    else:
        notes.append("discretisation: no coarser mesh than the solved one (not estimated)")
    return SolutionTerms(noise=noise, coarse=coarse, notes=tuple(notes))


def _nearest(coarse: Patches, fine: Patches) -> np.ndarray:
    """For each fine patch, the coarse patch of the same shape and side nearest its
    centroid."""
    out = np.zeros(fine.n, dtype=np.int64)
    c_key = coarse.shape * 2 + (coarse.patch_side > 0)
    f_key = fine.shape * 2 + (fine.patch_side > 0)
    c_centroid, f_centroid = coarse.centroid, fine.centroid
    for key in np.unique(f_key):  # one k-d tree per shape side (shapes, not patches)
        c_idx = np.nonzero(c_key == key)[0]
        f_idx = np.nonzero(f_key == key)[0]
        if len(c_idx) == 0:
            out[f_idx] = -1
            continue
        _, nearest = cKDTree(c_centroid[c_idx]).query(f_centroid[f_idx])
        out[f_idx] = c_idx[nearest]
    if np.any(out < 0):  # a shape the coarse mesh lost: no bias probe there
        out[out < 0] = 0
    return out


def shape_sigma(patches: Patches, noise: np.ndarray | None) -> dict:
    """Per shape id the standard error of its whole-area mean B (RGB): the area mean of one
    noise draw (its magnitude)."""
    g = len(patches.shape_ids)
    if noise is None:
        return {sid: [0.0, 0.0, 0.0] for sid in patches.shape_ids}
    area = np.bincount(patches.shape, weights=patches.area, minlength=g)
    sums = np.stack([np.bincount(patches.shape, weights=patches.area * noise[:, c],
                                 minlength=g) for c in range(3)], axis=1)  # fmt: skip
    sigma = np.abs(sums) / np.maximum(area, np.finfo(float).tiny)[:, None]
    return {sid: sigma[k].tolist() for k, sid in enumerate(patches.shape_ids)}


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
) -> ErrorEstimate:
    """The error estimate of the image ``render(patches, radiosity, mi_scene, **view)`` at
    ``spp`` samples per pixel (see the module's docstring); ``image``, that image where it was
    rendered (its pixels stand for the reference's in the relative error's weights)."""
    low = max(1, spp // SPP_FRACTION)
    options = {**view, "spp": low, "show_progress": False}

    def draw(b, k):
        return render(patches, b, mi_scene, **{**options, "seed": seed + SEED_OFFSET + k})

    i1, i2 = (draw(radiosity, k).astype(np.float64) for k in (1, 2))
    base = 0.5 * (i1 + i2) if image is None else np.asarray(image, dtype=np.float64)
    weight = 1.0 / (base**2 + REL_EPSILON)  # ~ the reference's 1 / (b^2 + eps)
    eye = 0.5 * (i1 - i2) ** 2 * (low / spp)
    per_pixel = {"eye": eye}
    if terms.noise is not None:
        d1 = i1 - draw(radiosity - terms.noise, 1)
        d2 = i2 - draw(radiosity - terms.noise, 2)
        per_pixel["solution"] = d1 * d2
    if terms.coarse is not None:
        e1 = i1 - draw(terms.coarse, 1)
        e2 = i2 - draw(terms.coarse, 2)
        noise = (1.0 + COARSE_NOISE) * per_pixel.get("solution", 0.0)
        per_pixel["discretisation"] = e1 * e2 - noise
    notes = list(terms.notes)
    sampler = sensor_of(mi_scene, view.get("sensor", 0)).sampler().class_name()
    if sampler != "IndependentSampler":  # stratified samplers converge faster than 1/spp
        notes.append(f"eye: the sensor's {sampler} is taken as independent (an overestimate)")
    shares = {k: float(np.mean(v * weight)) for k, v in per_pixel.items()}
    # Each term's mean is unbiased; a negative one is noise around a small value: zero.
    shares = {k: max(v, 0.0) for k, v in shares.items()}
    total = sum(per_pixel.values()) * weight
    error = np.clip(total, 0.0, None).mean(axis=-1)  # per pixel, mean over channels
    return ErrorEstimate(
        image_rel_mse=float(sum(shares.values())),
        error_image=error.astype(np.float32),
        terms=shares,
        per_shape=shape_sigma(patches, terms.noise),
        notes=tuple(notes),
    )
