"""Per-shape parameters: ``ShapeMap`` says which patches take the value of which fitted shape;
``expand`` gathers per-shape values onto patches, so AD scatters patch gradients back onto
the shapes (``patches.shape`` gives each patch's shape)."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from .._core._errors import DiffradError
from .._patches._mesh import Patches
from .._solvers._operator import RadiosityOperator


@dataclass(frozen=True, eq=False)
class ShapeMap:
    """Patches that take a per-shape value: ``patch_param[i]`` is the index (into
    ``shape_ids``) of the parameter patch i takes, or -1 where it keeps its own value."""

    shape_ids: tuple[str, ...]
    patch_param: np.ndarray  # (n,) int64

    @property
    def mask(self) -> np.ndarray:
        return self.patch_param >= 0

    def mean(self, values: np.ndarray, area: np.ndarray) -> np.ndarray:
        """(G, 3) area-weighted mean of per-patch ``values`` over each shape's patches."""
        g = len(self.shape_ids)
        m = self.mask
        idx, w = self.patch_param[m], area[m]
        total = np.bincount(idx, w, minlength=g)
        return (
            np.stack([np.bincount(idx, w * values[m, c], minlength=g) for c in range(3)], axis=1)
            / np.maximum(total, np.finfo(float).tiny)[:, None]
        )


def shape_lookup(patches: Patches, ids) -> np.ndarray:
    """(shapes,) the position of each scene shape in ``ids`` (-1: not listed); an unknown
    or repeated id is an error."""
    ids = tuple(ids)
    known = {sid: k for k, sid in enumerate(patches.shape_ids)}
    for sid in ids:
        if sid not in known:
            raise DiffradError(
                f"unknown shape id {sid!r}; the scene has: {', '.join(patches.shape_ids)}"
            )
    if len(set(ids)) != len(ids):
        raise DiffradError(f"shape ids repeated: {', '.join(ids)}")
    lookup = np.full(len(patches.shape_ids), -1, dtype=np.int64)
    lookup[[known[s] for s in ids]] = np.arange(len(ids))
    return lookup


def shape_map(patches: Patches, ids, *, front_only: bool = False) -> ShapeMap:
    """Map shape ``ids`` (in that order) to their patches; ``front_only`` leaves back sides
    out (an area emitter emits from its front only)."""
    ids = tuple(ids)
    param = shape_lookup(patches, ids)[patches.shape]
    if front_only:
        param = np.where(patches.patch_side > 0, param, -1)
    return ShapeMap(ids, param)


def expand(values, smap: ShapeMap, base, operator: RadiosityOperator):
    """Per-patch Array3: ``values[patch_param[i]]`` where mapped, else ``base[i]``.
    Differentiable in ``values`` (a gather: its adjoint scatter-adds patch gradients onto
    the shapes) and in ``base``."""
    idx = operator.UInt32(np.maximum(smap.patch_param, 0).astype(np.uint32))
    picked = dr.gather(operator.Array3, operator.Array3(values), idx)
    mask = dr.mask_t(operator.Float)(smap.mask)
    return dr.select(mask, picked, operator.Array3(base))
