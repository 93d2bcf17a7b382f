"""The unknowns of a map fit: which patches take which fitted value, and the priors on them.

A ``Block`` is one fitted quantity (emission or reflectance) over some shapes, in groups of
patches that share one RGB value: a whole shape (``per_shape``, today's unknowns) or one
triangle of a mapped shape (a map: every patch is an unknown). Emission groups hold front
sides only (an area emitter emits from its front); reflectance groups hold both sides of a
triangle, because a texture, and so a fitted map, describes the surface, not one side.

The smoothness prior of a map is the discrete Dirichlet energy
    R = 1/2 sum_(i,j adjacent) (l_ij / d_ij) |x_i - x_j|^2
(l_ij the shared edge's length, d_ij the distance between the triangles' centroids: the
two-point flux approximation of 1/2 int |grad x|^2 dA, which in 2-D does not change with the
mesh's resolution or the surface's size). The sparsity prior is the area-weighted L1 norm,
R = sum_i A_i x_i / sum_i A_i, linear because the unknowns are non-negative. The total
variation prior, R = sum_(i,j adjacent) l_ij |x_i - x_j| (smoothed within a small delta), is
the perimeter-weighted jump, the discrete int |grad x| dA: it keeps a map piecewise constant
(panels, windows) where the Dirichlet energy would blur their edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import trimesh.graph

from .._core._errors import DiffradError
from .._patches._mesh import Patches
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
    entry_group: np.ndarray  # (m,) its group
    group_shape: np.ndarray  # (G,) index into shape_ids
    group_tri: np.ndarray  # (G,) triangle of a map group, -1 for a whole shape
    group_area: np.ndarray  # (G,) area of one side

    @property
    def groups(self) -> int:
        return len(self.group_shape)

    @property
    def label(self) -> str:
        return f"{self.quantity}{'-map' if self.per_patch else ''}"

    def scatter(self, base: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(n, 3) ``base`` with the group values x (G, 3) put on their patches."""
        out = base.copy()
        out[self.entry_patch] = x[self.entry_group]
        return out

    def gather(self, patch_values: np.ndarray) -> np.ndarray:
        """(G, C) sum over each group's patches of (n, C) ``patch_values`` (the adjoint of
        ``scatter``; C = 3, or 3 per probe for many vectors at once)."""
        n = patch_values.shape[0]
        ones = np.ones(len(self.entry_patch))
        G = sp.csr_matrix((ones, (self.entry_group, self.entry_patch)), shape=(self.groups, n))
        return np.asarray(G @ patch_values)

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
        else:
            rho = b.scatter(rho, x)
    return E, rho


def make_block(patches: Patches, quantity: str, ids, *, per_patch: bool) -> Block:
    """The block of ``quantity`` over shapes ``ids``, per shape or per triangle (a map)."""
    if quantity not in QUANTITIES:
        raise DiffradError(f"{quantity!r}: choose one of {', '.join(QUANTITIES)}")
    ids = tuple(ids)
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
    front, back = patches.tri_front[tris], patches.tri_back[tris]
    area = patches.area[front]
    if per_patch:
        group_of_tri = np.arange(len(tris))
        group_shape, group_tri, group_area = tri_param[tris], tris, area
    else:
        group_of_tri = tri_param[tris]
        group_shape = np.arange(len(ids))
        group_tri = np.full(len(ids), -1, dtype=np.int64)
        group_area = np.bincount(group_of_tri, area, len(ids))
    entry_patch, entry_group = [front], [group_of_tri]
    if quantity == "reflectance":
        two = back >= 0
        entry_patch.append(back[two])
        entry_group.append(group_of_tri[two])
    block = Block(
        quantity,
        ids,
        per_patch,
        np.concatenate(entry_patch).astype(np.int64),
        np.concatenate(entry_group).astype(np.int64),
        group_shape.astype(np.int64),
        group_tri.astype(np.int64),
        group_area,
    )
    empty = np.bincount(block.group_shape, minlength=len(ids)) == 0
    if np.any(empty):
        raise DiffradError(f"shape(s) {', '.join(np.array(ids)[empty])} have no patches")
    return block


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
    """(i, j, shared edge length, centroid distance) of the adjacent triangle pairs of a
    map (within one shape); empty for a per-shape block."""
    g = block.groups
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    if not block.per_patch or g < 2:
        return empty
    # Adjacency by position, not by vertex index: meshes split their vertices at uv and
    # normal seams (and a fitted.xml PLY gives every triangle its own three).
    v = patches.vertices
    tol = 1e-9 * float(np.ptp(v, axis=0).max() or 1.0)
    _, merged = np.unique(np.round(v / tol), axis=0, return_inverse=True)
    faces = merged.reshape(-1)[patches.faces[block.group_tri]]
    pairs, edges = trimesh.graph.face_adjacency(faces=faces, return_edges=True)
    if len(pairs) == 0:
        return empty
    same = block.group_shape[pairs[:, 0]] == block.group_shape[pairs[:, 1]]
    pairs, edges = pairs[same], edges[same]
    first = np.zeros(merged.max() + 1, dtype=np.int64)
    first[merged.reshape(-1)] = np.arange(len(v))  # a position of each merged vertex
    ends = v[first[edges]]
    length = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    c = v[patches.faces[block.group_tri]].mean(axis=1)
    dist = np.linalg.norm(c[pairs[:, 0]] - c[pairs[:, 1]], axis=1)
    return pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64), length, dist
