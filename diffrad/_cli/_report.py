"""Per-shape summaries of a solution and the ``report.json`` written by ``diffrad solve``."""

from __future__ import annotations

import numpy as np

from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches
from .._solvers._solve import Solution


def _weighted(values: np.ndarray, shape: np.ndarray, weight: np.ndarray, groups: int) -> np.ndarray:
    total = np.bincount(shape, weights=weight, minlength=groups)
    sums = np.stack(
        [np.bincount(shape, weights=weight * values[:, c], minlength=groups) for c in range(3)],
        axis=1,
    )
    return sums / np.maximum(total, np.finfo(float).tiny)[:, None]


def group_summary(patches: Patches, radiosity: np.ndarray | None = None,
                  ff: FormFactors | None = None) -> dict:  # fmt: skip
    """For each shape id: geometric area, area-weighted mean E, rho and B (RGB, W/m^2: B
    times area is the shape's radiant power); where the form factors found parts of patches
    inside solids (``FormFactors.exposed_share``), also ``exposed_area`` (one side, as
    ``area``: ``area`` less the front side's ``buried_area``) and ``radiosity_exposed``, B's
    mean over the exposed areas (what can be seen, weighted as the solvers weigh them)."""
    share = getattr(ff, "exposed_share", None)
    g = len(patches.shape_ids)
    shape = patches.shape
    front = patches.patch_side > 0
    area = np.bincount(shape[front], weights=patches.area[front], minlength=g)
    count = np.bincount(shape, minlength=g)
    emission = _weighted(patches.emission, shape, patches.area, g)
    reflectance = _weighted(patches.reflectance, shape, patches.area, g)
    b = b_exposed = None
    if radiosity is not None:
        b = _weighted(radiosity, shape, patches.area, g)
        if share is not None:
            b_exposed = _weighted(radiosity, shape, ff.exposed_area(patches), g)
            seen = (patches.area * share)[front]
            exposed_area = np.bincount(shape[front], weights=seen, minlength=g)
    out = {}
    for k, sid in enumerate(patches.shape_ids):
        entry = {
            "area": float(area[k]),
            "patches": int(count[k]),
            "emission": emission[k].tolist(),
            "reflectance": reflectance[k].tolist(),
        }
        if b is not None:
            entry["radiosity"] = b[k].tolist()
        if b_exposed is not None:
            entry["exposed_area"] = float(exposed_area[k])
            entry["radiosity_exposed"] = b_exposed[k].tolist()
        out[sid] = entry
    return out


def modelled(patches: Patches, ff: FormFactors | None, solution: Solution) -> dict:
    """What the run modelled, so a user can see no work was done that the scene did not need."""
    g = len(patches.shape_ids)
    lit = np.bincount(patches.shape, weights=solution.radiosity.sum(axis=1), minlength=g) > 0
    two_sided = np.bincount(patches.shape, weights=patches.patch_side < 0, minlength=g) > 0
    return {
        "colour_channels_solved": solution.channels,
        "patch_pairs_with_transport": None if ff is None else int(ff.nnz),
        "patch_pairs_possible": int(patches.n) ** 2,
        "two_sided_shapes": [s for s, t in zip(patches.shape_ids, two_sided, strict=True) if t],
        # Shapes that no light reaches, directly or by reflection: B = 0 on every patch.
        "unlit_shapes": [s for s, x in zip(patches.shape_ids, lit, strict=True) if not x],
        "shapes": shape_models(patches),
        "emitters": [e.class_name() for e in patches.lights],  # besides area lights
        # Closed shapes with no light inside, and the area of patches that lies within them
        # (m^2 per shape, both sides): left out of every patch's mean (``_patches._solids``).
        "solid_shapes": []
        if patches.solid is None
        else [s for s, x in zip(patches.shape_ids, patches.solid, strict=True) if x],
        "buried_area": buried_area(patches, ff),
    }


def buried_area(patches: Patches, ff: FormFactors | None) -> dict:
    """Per shape with any, the patch area its form-factor rays found inside solids."""
    exposure = getattr(ff, "exposed_share", None)
    if exposure is None:
        return {}
    g = len(patches.shape_ids)
    buried = np.bincount(patches.shape, weights=patches.area * (1 - exposure), minlength=g)
    return {s: float(a) for s, a in zip(patches.shape_ids, buried, strict=True) if a > 0}


def shape_models(patches: Patches) -> dict:
    """How each shape was modelled: ``diffuse`` patches, ``split`` (patches of the diffuse
    lobe, the rest traced), ``specular`` (traced only) or ``skipped`` (with the reason)."""
    split = {k for k, _ in patches.glossy}
    models = {sid: "split" if k in split else "diffuse" for k, sid in enumerate(patches.shape_ids)}
    models.update({s.id: "specular" for s in patches.specular})
    models.update({sid: f"skipped: {why}" for sid, why in patches.skipped})
    return models


def skipped(patches: Patches) -> dict:
    """What the scene had that the run left out: zero-area triangles dropped from shapes,
    and whole shapes (zero area) with the reason."""
    return {
        "degenerate_triangles": int(patches.dropped_degenerate),
        "shapes": [{"id": str(sid), "reason": str(why)} for sid, why in patches.skipped],
    }


def merging(patches: Patches, option) -> dict:
    """What --patches did: its value, the target area, how many triangles were merged into
    how many patches, and the patch count without merging."""
    counts = np.diff(patches.patch_start) if patches.merged else np.ones(patches.n, int)
    return {
        "option": option,
        "target_area": patches.target_area,
        "merged_triangles": patches.merged_triangles,
        "merged_patches": int((counts > 1).sum()),
        "patches_unmerged": int(counts.sum()),
    }


def solve_report(
    *,
    scene_path: str,
    variant: str,
    patches: Patches,
    ff: FormFactors | None,
    solution: Solution,
    options: dict,
    timings: dict,
    outputs: dict,
) -> dict:
    if ff is None:  # progressive refinement: form factors traced per shot, never stored
        ff_summary = {"method": "raytrace, on the fly (progressive)", "stored": False}
    else:
        row_sums = ff.row_sums()
        ff_summary = {
            "method": ff.method,
            **ff.options,
            "nonzeros": int(ff.nnz),
            **getattr(ff, "info", {}),  # hierarchical: links per level, rounds
            "row_sum_min": float(row_sums.min()),
            "row_sum_mean": float(row_sums.mean()),
        }
    return {
        "scene": scene_path,
        "variant": variant,
        "patches": int(patches.n),
        "triangles": int(len(patches.faces)),
        "max_edge": patches.max_edge,
        "patch_merging": merging(patches, options.get("patches")),
        "form_factors": ff_summary,
        "specular_objects": [s.id for s in patches.specular],
        "solver": {
            "method": solution.method,
            "iterations": solution.iterations,
            "residual": solution.residual,
            "status": solution.status,
            "tol": options.get("tol"),
            "max_iter": options.get("max_iter"),
            "precision": options.get("precision"),
            "history": list(solution.history),
        },
        "timings_s": timings,
        "modelled": modelled(patches, ff, solution),
        "skipped": skipped(patches),
        "groups": group_summary(patches, solution.radiosity, ff),
        "outputs": outputs,
    }
