"""Adaptive refinement of the patch mesh: chosen patches split into four (midpoint subdivision).

``split_patches(patches, chosen)`` returns patches in which every chosen one-triangle patch is
four: its triangle's three edge midpoints become vertices (shared by the chosen triangles that
share the edge), child 0 keeps the parent's patch and triangle ids and children 1-3 are
appended, so every other patch keeps its id and its values. A two-sided triangle is split
with both its patches. Children are exact quarters of the parent (midpoint subdivision keeps
the surface), so they take its rho, E and texture means unchanged and a quarter of its area;
direct light from non-area emitters is cleared, to be traced again on the finer mesh.
Neighbours that are not split keep their triangles: the mesh gets T-junctions, which
tracing does not mind (the surface is the same) and which the shading averages over.
Merged patches (several triangles) are left whole.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._mesh import Patches


def split_patches(patches: Patches, chosen: np.ndarray) -> Patches:
    """``patches`` with the patches ``chosen`` (indices or a boolean mask) split in four."""
    return split_with_parents(patches, chosen)[0]


def split_with_parents(patches: Patches, chosen: np.ndarray) -> tuple[Patches, np.ndarray]:
    """(``split_patches(patches, chosen)``, parent (n',): the patch of ``patches`` each new
    patch lies in; i for the first n, which keep their ids)."""
    chosen = np.asarray(chosen)
    mask = np.zeros(patches.n, dtype=bool)
    mask[chosen] = True
    if patches.merged:
        counts = np.diff(patches.patch_start)
        mask &= counts == 1  # a merged patch stays whole
    tri = np.unique(patches.patch_tri[mask])
    if len(tri) == 0:
        return patches, np.arange(patches.n)
    v, f = patches.vertices, patches.faces
    t = len(f)
    k = len(tri)
    # Midpoints of the split triangles' edges, one vertex per distinct edge.
    corners = f[tri]  # (k, 3)
    edges = np.stack([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]], axis=1)
    key = np.sort(edges, axis=2).reshape(-1, 2)
    unique, inverse = np.unique(key, axis=0, return_inverse=True)
    mid = v.shape[0] + inverse.reshape(k, 3)  # vertex ids of m01, m12, m20
    vertices = np.concatenate([v, 0.5 * (v[unique[:, 0]] + v[unique[:, 1]])])
    uv = patches.uv
    if uv is not None:
        uv = np.concatenate([uv, 0.5 * (uv[unique[:, 0]] + uv[unique[:, 1]])])
    vn = patches.vertex_normals
    if vn is not None:  # unnormalised midpoints, as ``_mesh._subdivide`` keeps them
        vn = np.concatenate([vn, 0.5 * (vn[unique[:, 0]] + vn[unique[:, 1]])])
    a, b, c = corners.T
    m01, m12, m20 = mid.T
    # Same winding as the parent: corner triangles and the middle one.
    children = np.stack(
        [
            np.stack([a, m01, m20], 1),
            np.stack([m01, b, m12], 1),
            np.stack([m20, m12, c], 1),
            np.stack([m01, m12, m20], 1),
        ],
        axis=1,
    )  # (k, 4, 3)
    faces = f.copy()
    faces[tri] = children[:, 0]
    faces = np.concatenate([faces, children[:, 1:].reshape(-1, 3)])
    new_tri = t + np.arange(3 * k).reshape(k, 3)  # triangles of children 1-3
    tri_shape = np.concatenate([patches.tri_shape, np.repeat(patches.tri_shape[tri], 3)])

    # Patches: each side of a split triangle gets three new ones, appended.
    n = patches.n
    sides = [(patches.tri_front[tri], np.ones(k, dtype=bool))]
    back = patches.tri_back[tri]
    sides.append((back, back >= 0))
    tri_front = np.concatenate([patches.tri_front, np.full(3 * k, -1)])
    tri_back = np.concatenate([patches.tri_back, np.full(3 * k, -1)])
    parents, new_tris = [], []
    next_id = n
    for side, (parent, present) in enumerate(sides):
        p = parent[present]
        ids = next_id + np.arange(3 * len(p)).reshape(-1, 3)
        next_id += 3 * len(p)
        target = tri_front if side == 0 else tri_back
        target[new_tri[present].ravel()] = ids.ravel()
        parents.append(np.repeat(p, 3))
        new_tris.append(new_tri[present].ravel())
    parent = np.concatenate(parents)
    child_tri = np.concatenate(new_tris)

    def grow(x):
        return None if x is None else np.concatenate([x, x[parent]])

    split = np.zeros(n, dtype=bool)
    split[np.concatenate([p[present] for p, present in sides])] = True
    area = np.where(split, 0.25 * patches.area, patches.area)
    area = np.concatenate([area, area[parent]])
    patch_tris = patch_start = None
    if patches.merged:
        patch_tris = np.concatenate([patches.patch_tris, child_tri])
        patch_start = np.concatenate(
            [patches.patch_start, patches.patch_start[-1] + 1 + np.arange(len(child_tri))]
        )
    out = dataclasses.replace(
        patches,
        vertices=vertices,
        faces=faces.astype(np.int64),
        tri_shape=tri_shape,
        tri_front=tri_front.astype(np.int64),
        tri_back=tri_back.astype(np.int64),
        patch_tri=np.concatenate([patches.patch_tri, child_tri]).astype(np.int64),
        patch_side=grow(patches.patch_side),
        area=area,
        normal=grow(patches.normal),
        reflectance=grow(patches.reflectance),
        # The traced light was of the unsplit patches: it is left to be traced again.
        sources=patches.sources.replace(
            emission=grow(patches.emission), irradiance=None, light_irradiance=None, sky_guide=None
        ),
        uv=uv,
        vertex_normals=vn,
        texture_mean=grow(patches.texture_mean),
        radiance_mean=grow(patches.radiance_mean),
        patch_tris=patch_tris,
        patch_start=patch_start,
    )
    return out, np.concatenate([np.arange(n), parent])
