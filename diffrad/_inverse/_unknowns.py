"""The unknowns of a map fit: which patches take which fitted value, and the priors on them.

A ``Block`` is one fitted quantity (emission or reflectance) over some shapes, in groups of
patches that share one RGB value: a whole shape (``per_shape``, today's unknowns), one
triangle of a mapped shape (a map: every patch is an unknown), or one texel of a W x H grid
laid on a mapped shape's texture coordinates (a grid map: a patch takes the mean of the texels
under it, at the points where diffrad's patches average a texture, ``TEXTURE_SAMPLES`` per
triangle, so that the fit's patches are those of the fitted scene with the W x H bitmap).
Emission groups hold front sides only (an area emitter emits from its front); reflectance
groups hold both sides of a triangle, because a texture, and so a fitted map, describes the
surface, not one side.

The smoothness prior of a map is the discrete Dirichlet energy
    R = 1/2 sum_(i,j adjacent) (l_ij / d_ij) |x_i - x_j|^2
(l_ij the length of the groups' shared boundary, d_ij the distance between their centroids: the
two-point flux approximation of 1/2 int |grad x|^2 dA, which in 2-D does not change with the
mesh's resolution or the surface's size). The sparsity prior is the area-weighted L1 norm,
R = sum_i A_i x_i / sum_i A_i, linear because the unknowns are non-negative. The total
variation prior, R = sum_(i,j adjacent) l_ij |x_i - x_j| (smoothed within a small delta), is
the perimeter-weighted jump, the discrete int |grad x| dA: it keeps a map piecewise constant
(panels, windows) where the Dirichlet energy would blur their edges.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import trimesh.graph

from .._core._errors import DiffradError
from .._patches._mesh import TEXTURE_SAMPLES, Patches, triangle_points
from .._scene._emitters import classify, environments
from ._shapes import shape_lookup

QUANTITIES = ("emission", "reflectance")
PRIORS = ("auto", "smooth", "sparse", "tv", "none")


def prior_kind(block: Block, prior: str) -> str:
    """The prior on ``block``: none on per-shape values; "auto" is sparse on emission maps
    (a surface's light is where its lamps are, most of it is dark) and smooth on
    reflectance maps (materials vary gradually between their edges)."""
    if not block.per_patch or prior == "none":
        return "none"
    if prior == "auto":
        return "sparse" if block.quantity == "emission" else "smooth"
    return prior


@dataclass(frozen=True, eq=False)
class Block:
    """One fitted quantity over ``shape_ids``: group g's value (RGB) goes to the patches
    ``entry_patch[entry_group == g]``."""

    quantity: str  # "emission" or "reflectance"
    shape_ids: tuple[str, ...]
    per_patch: bool  # a map (one group per triangle) or one group per shape
    entry_patch: np.ndarray  # (m,) patch of each entry
    entry_group: np.ndarray  # (m,) its group (a patch of a grid map: one entry per texel)
    group_shape: np.ndarray  # (G,) index into shape_ids
    group_tri: np.ndarray  # (G,) triangle of a per-triangle map group, else -1
    group_area: np.ndarray  # (G,) area of one side
    tri: np.ndarray  # (t,) the block's triangles
    tri_group: np.ndarray  # (t,) the group of each (of a grid map: the texel most under it)
    # Per shape: the (columns, rows) of its texel grid, None where a map is per triangle (or
    # the block is per shape); group_cell: a grid group's cell, row * columns + column, else -1.
    grids: tuple[tuple[int, int] | None, ...] = ()
    group_cell: np.ndarray | None = None
    entry_weight: np.ndarray | None = None  # (m,) the group's share of the patch (None: 1)
    _matrix: dict = field(default_factory=dict, init=False, repr=False)  # ``matrix`` per n

    @property
    def groups(self) -> int:
        return len(self.group_shape)

    @property
    def label(self) -> str:
        return f"{self.quantity}{'-map' if self.per_patch else ''}"

    def matrix(self, n: int) -> sp.csr_matrix:
        """(n, G) M: the block's patches take M x of the group values x (rows of the other
        patches are 0); a 0/1 partition but for grid maps, whose patches mix texels."""
        if n not in self._matrix:
            w = np.ones(len(self.entry_patch)) if self.entry_weight is None else self.entry_weight
            m = (w, (self.entry_patch, self.entry_group))
            self._matrix[n] = sp.csr_matrix(m, shape=(n, self.groups))
        return self._matrix[n]

    def scatter(self, base: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(n, 3) ``base`` with the group values x (G, 3) put on their patches."""
        out = base.copy()
        out[self.entry_patch] = (self.matrix(len(base)) @ x)[self.entry_patch]
        return out

    def gather(self, patch_values: np.ndarray) -> np.ndarray:
        """(G, C) M^T of (n, C) ``patch_values``: the sum over each group's patches,
        weighted by its share (the adjoint of ``scatter``; C = 3, or 3 per probe)."""
        return np.asarray(self.matrix(patch_values.shape[0]).T @ patch_values)

    def mean(self, patch_values: np.ndarray, patches: Patches) -> np.ndarray:
        """(G, 3) area-weighted mean over each group's patches."""
        w = patches.area[:, None]
        total = self.gather(w)
        return self.gather(patch_values * w) / np.maximum(total, np.finfo(float).tiny)


def apply_blocks(patches: Patches, blocks, values) -> tuple[np.ndarray, np.ndarray]:
    """(E, rho) of ``patches`` with each block's group values (G, 3) put on its patches."""
    E, rho = patches.emission, patches.reflectance
    for b, x in zip(blocks, values, strict=True):
        if b.quantity == "emission":
            E = b.scatter(E, x)
        elif b.quantity == "reflectance":
            rho = b.scatter(rho, x)
    return E, rho


def make_block(
    patches: Patches,
    quantity: str,
    ids,
    *,
    per_patch: bool,
    grids: Mapping[str, tuple[int, int] | None] | None = None,
) -> Block:
    """The block of ``quantity`` over shapes ``ids``, per shape or as a map: per triangle,
    or for the shapes in ``grids`` (id: (columns, rows)) per cell of a texel grid in uv."""
    if quantity not in QUANTITIES:
        raise DiffradError(f"{quantity!r}: choose one of {', '.join(QUANTITIES)}")
    ids = tuple(ids)
    grids = {sid: g for sid, g in (grids or {}).items() if g is not None}
    if grids and not per_patch:
        raise DiffradError(f"{quantity}: a texel grid is for maps, not per-shape values")
    stray = sorted(set(grids) - set(ids))
    if stray:
        raise DiffradError(f"texel grid for {', '.join(stray)}, which is not in the {quantity} map")
    if per_patch and patches.merged:
        raise DiffradError(
            f"--fit {quantity}-map: maps have one value per triangle, and "
            f"{patches.merged_triangles} triangles are merged into patches: pass --patches off"
        )
    tri_param = shape_lookup(patches, ids)[patches.tri_shape]
    tris = np.flatnonzero(tri_param >= 0)
    if patches.merged:  # one entry per patch: its first triangle stands for it
        _, once = np.unique(patches.tri_front[tris], return_index=True)
        tris = tris[np.sort(once)]
    shape_of = tri_param[tris]
    front, back = patches.tri_front[tris], patches.tri_back[tris]
    area = patches.area[front]
    if per_patch:
        # Per triangle, the texel under each of its texture points (-1: a per-triangle group).
        cell = np.full((len(tris), TEXTURE_SAMPLES), -1, dtype=np.int64)
        for k, sid in enumerate(ids):  # (a loop over the mapped shapes, a few)
            if sid in grids:
                mine = shape_of == k
                cell[mine] = _cells(patches, tris[mine], grids[sid], f"{quantity}-map:{sid}")
        # One entry per (triangle, texel under it), weighted by its share of the points.
        pairs, count = np.unique(
            np.stack([np.repeat(np.arange(len(tris)), TEXTURE_SAMPLES), cell.ravel()], axis=1),
            axis=0,
            return_counts=True,
        )
        t, c = pairs[:, 0], pairs[:, 1]
        weight = count / TEXTURE_SAMPLES
        # Groups: a triangle, or a texel of a grid; numbered by their first entry.
        key = np.stack([shape_of[t], c, np.where(c < 0, t, -1)], axis=1)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        group_of_pair = rank[inverse.ravel()]
        first = first[order]
        group_shape, group_cell = shape_of[t[first]], c[first]
        group_tri = np.where(group_cell < 0, tris[t[first]], -1)
        # The group most of each triangle lies in (pairs are sorted by triangle).
        most = np.lexsort((-weight, t))
        head = most[np.r_[True, t[most][1:] != t[most][:-1]]]
        group_of_tri = group_of_pair[head]
    else:  # one entry per triangle, in its shape's group
        t = np.arange(len(tris))
        weight = np.ones(len(tris))
        group_of_pair = group_of_tri = shape_of
        group_shape = np.arange(len(ids))
        group_tri = group_cell = np.full(len(ids), -1, dtype=np.int64)
    group_area = np.bincount(group_of_pair, weight * area[t], len(group_shape))
    entry_patch, entry_group, entry_weight = [front[t]], [group_of_pair], [weight]
    if quantity == "reflectance":
        two = back[t] >= 0
        entry_patch.append(back[t][two])
        entry_group.append(group_of_pair[two])
        entry_weight.append(weight[two])
    block = Block(
        quantity,
        ids,
        per_patch,
        np.concatenate(entry_patch).astype(np.int64),
        np.concatenate(entry_group).astype(np.int64),
        group_shape.astype(np.int64),
        group_tri.astype(np.int64),
        group_area,
        tris.astype(np.int64),
        group_of_tri.astype(np.int64),
        tuple(grids.get(sid) for sid in ids),
        group_cell.astype(np.int64),
        # (None where every entry is a whole patch: the partition as before)
        None if np.all(weight == 1.0) else np.concatenate(entry_weight),
    )
    empty = np.bincount(block.group_shape, minlength=len(ids)) == 0
    if np.any(empty):
        raise DiffradError(f"shape(s) {', '.join(np.array(ids)[empty])} have no patches")
    return block


def _cells(patches: Patches, tris: np.ndarray, grid: tuple[int, int], what: str) -> np.ndarray:
    """(t, TEXTURE_SAMPLES) the texel (row * columns + column) of a ``grid`` = (columns,
    rows) bitmap under each texture point of each triangle (``triangle_points``, where
    diffrad's patches average a texture); uv wraps, as a bitmap texture repeats."""
    columns, rows = grid
    if not (columns >= 1 and rows >= 1):
        raise DiffradError(f"{what}@{columns}x{rows}: a texel grid needs at least 1 x 1 cells")
    uv = None if patches.uv is None else patches.uv[patches.faces[tris]]  # (t, 3, 2)
    if uv is None or not np.ptp(uv.reshape(-1, 2), axis=0).all():
        raise DiffradError(
            f"{what}@{columns}x{rows}: the shape has no texture coordinates (uv) that span "
            "both directions, to lay a texel grid on"
        )
    points = np.mod(np.einsum("sk,tkd->tsd", triangle_points(TEXTURE_SAMPLES), uv), 1.0)
    # Mitsuba's bitmap has row 0 at v = 0, and a nearest lookup takes texel floor(u W).
    col = np.minimum((points[..., 0] * columns).astype(np.int64), columns - 1)
    row = np.minimum((points[..., 1] * rows).astype(np.int64), rows - 1)
    return row * columns + col


def smoothness_matrix(patches: Patches, block: Block) -> sp.csr_matrix:
    """(G, G) the Laplacian L of the Dirichlet energy over a map's adjacent triangles (within
    one shape): R(x) = 1/2 sum_c x_c^T L x_c. Zero for a per-shape block."""
    g = block.groups
    i, j, length, dist = adjacency(patches, block)
    if len(i) == 0:
        return sp.csr_matrix((g, g))
    w = length / np.maximum(dist, np.finfo(float).tiny)
    off = sp.coo_matrix((-w, (i, j)), shape=(g, g))
    lap = off + off.T
    return (lap - sp.diags(np.asarray(lap.sum(axis=1)).ravel())).tocsr()


def total_variation(x: np.ndarray, edges, delta: float):
    """(R, dR/dx) of the total variation R = sum_(i,j adjacent) l_ij phi(x_i - x_j) per
    channel, phi(t) = sqrt(t^2 + delta^2) - delta (|t| smoothed within delta, so that
    L-BFGS-B sees a gradient), for x (G, 3) and ``edges`` = (i, j, l) of ``adjacency``."""
    i, j, length = edges
    t = x[i] - x[j]
    root = np.sqrt(t * t + delta * delta)
    value = float(np.sum(length[:, None] * (root - delta)))
    flux = length[:, None] * t / root
    grad = np.zeros_like(x)
    np.add.at(grad, i, flux)
    np.add.at(grad, j, -flux)
    return value, grad


def adjacency(patches: Patches, block: Block):
    """(i, j, shared boundary length, centroid distance) of the adjacent group pairs of a
    map (within one shape; groups adjacent where their triangles share edges); empty for a
    per-shape block."""
    g = block.groups
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    if not block.per_patch or g < 2:
        return empty
    # Adjacency by position, not by vertex index: meshes split their vertices at uv and
    # normal seams (and a fitted.xml PLY gives every triangle its own three).
    v = patches.vertices
    tol = 1e-9 * float(np.ptp(v, axis=0).max() or 1.0)
    _, merged = np.unique(np.round(v / tol), axis=0, return_inverse=True)
    merged = merged.reshape(-1)
    tri_faces = patches.faces[block.tri]
    pairs, edges = trimesh.graph.face_adjacency(faces=merged[tri_faces], return_edges=True)
    if len(pairs) == 0:
        return empty
    gi, gj = block.tri_group[pairs[:, 0]], block.tri_group[pairs[:, 1]]
    keep = (gi != gj) & (block.group_shape[gi] == block.group_shape[gj])
    if not keep.any():
        return empty
    gi, gj, edges = gi[keep], gj[keep], edges[keep]
    first = np.zeros(merged.max() + 1, dtype=np.int64)
    first[merged] = np.arange(len(v))  # a position of each merged vertex
    ends = v[first[edges]]
    length = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    lo, hi = np.minimum(gi, gj), np.maximum(gi, gj)
    key, inverse = np.unique(lo * g + hi, return_inverse=True)
    length = np.bincount(inverse.ravel(), length, len(key))
    i, j = key // g, key % g
    # Group centroids: the area-weighted mean of their triangles' centroids.
    w = patches.area[patches.tri_front[block.tri]]
    c = (
        np.stack(
            [np.bincount(block.tri_group, w * x, g) for x in v[tri_faces].mean(axis=1).T], axis=1
        )
        / np.bincount(block.tri_group, w, g)[:, None]
    )
    dist = np.linalg.norm(c[i] - c[j], axis=1)
    return i.astype(np.int64), j.astype(np.int64), length, dist


def emitter_ids(lights) -> list[str]:
    """The names by which a fit knows the non-area emitters ``lights``: each one's id, or for
    one without an id (Mitsuba's ''), its XML type (``envmap``) where it is the scene's only
    emitter of that type without an id and no emitter has that id ('' otherwise: it cannot
    be named). Scenes as users bring them (the living room's envmap) often name none."""
    own = [e.id() for e in lights]
    kinds = [None if i else classify(e).kind.plugin for e, i in zip(lights, own, strict=True)]
    return [i or (k if k and kinds.count(k) == 1 and k not in own else "")
            for i, k in zip(own, kinds, strict=True)]  # fmt: skip


def emitter_block(patches: Patches, ids, area: Mapping[str, str] | None = None) -> Block:
    """The RGB strengths of emitters by id, one group each: a factor on the emitter's radiance
    as the scene gives it (1 = as given). An area emitter (``area``: its id -> its shape's)
    scales the emission of its shape's front patches, its group's entries; the others
    (``patches.lights``: point, spot, directional, constant, envmap) their direct light
    (``light_parts``)."""
    ids, area = tuple(ids), dict(area or {})
    known = [i for i in emitter_ids(patches.lights) if i] + list(area)
    for eid in ids:
        if eid not in known:
            raise DiffradError(
                f"--fit emitter:{eid}: no such emitter; the scene's emitters with an id: "
                f"{', '.join(known) or 'none'}"
            )
    if len(set(ids)) != len(ids):
        raise DiffradError(f"emitter ids repeated: {', '.join(ids)}")
    k = len(ids)
    shapes = [area.get(eid) for eid in ids]
    lookup = shape_lookup(patches, [s for s in shapes if s is not None])
    of_shape = lookup[patches.shape]
    front = (patches.patch_side > 0) & (of_shape >= 0)
    group = np.array([g for g, s in enumerate(shapes) if s is not None], dtype=np.int64)
    entry, none = np.flatnonzero(front), np.zeros(0, np.int64)
    return Block("emitter", ids, False, entry, group[of_shape[entry]], np.arange(k),
                 np.full(k, -1), np.zeros(k), none, none)  # fmt: skip


def light_parts(patches: Patches, block: Block) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H_l (k, n, 3) the direct irradiance of each of the block's non-area emitters (0 for an
    area one), the rest of H, (k,) bool: the emitter is the scene's one environment, whose
    light is also the sky the cameras see). H_l is the shadow-ray part traced for emitter l;
    the light that reached the patches through specular objects is the environment's, where
    there is one."""
    n, ids = patches.n, emitter_ids(patches.lights)
    index = [ids.index(i) if i in ids else -1 for i in block.shape_ids]
    H = np.zeros((n, 3)) if patches.irradiance is None else patches.irradiance
    shadow = patches.light_irradiance
    parts = np.zeros((len(index), n, 3))
    for k, i in enumerate(index):
        if i >= 0 and shadow is not None:
            parts[k] = shadow[i]
    envs = environments(patches.lights)
    sky = np.array([len(envs) == 1 and i == envs[0] for i in index], dtype=bool)
    if sky.any() and shadow is not None:  # the light through specular objects is the sky's
        parts[sky] += H - shadow.sum(axis=0)
    fitted_env = [i for i in index if i in envs]
    if fitted_env and len(envs) > 1:
        raise DiffradError(
            f"--fit emitter:{ids[fitted_env[0]]}: the scene has "
            f"{len(envs)} environment emitters, whose sky the cameras see summed: fit one "
            "environment's strength where it is the only one"
        )
    return parts, H - parts.sum(axis=0), sky


def scale_lights(patches: Patches, block: Block, x: np.ndarray) -> Patches:
    """``patches`` with the block's emitters scaled by their strengths x (k, 3): an area
    emitter's emission, the others' direct light."""
    parts, rest, _ = light_parts(patches, block)
    ids = emitter_ids(patches.lights)
    index = [ids.index(i) for i in block.shape_ids if i in ids]
    shadow = None if patches.light_irradiance is None else patches.light_irradiance.copy()
    if shadow is not None:
        shadow[index] *= x[[k for k, i in enumerate(block.shape_ids) if i in ids]][:, None, :]
    E = patches.emission.copy()
    E[block.entry_patch] *= x[block.entry_group]
    H = rest + np.einsum("knc,kc->nc", parts, x)
    return replace(patches, emission=E, irradiance=None if patches.irradiance is None else H,
                   light_irradiance=shadow)  # fmt: skip
