"""Clusters of small triangles: what ``_mesh.merge_patches`` turns into one patch each.

A triangle far below the target patch area (``SMALL_FRACTION`` of it) is a candidate; the
candidates of one shape are merged with their neighbours across shared edges (adjacency by
position: meshes split their vertices at uv and normal seams) while the merged area stays at
most the target and the normals stay within ``MERGE_ANGLE`` of each other. Each cluster
carries a cone (axis, half-angle) that bounds its triangles' normals; two clusters merge only
if the cone bounding both has a half-angle of at most ``MERGE_ANGLE / 2``, so any two normals
of a cluster are at most ``MERGE_ANGLE`` apart. Merging runs in rounds of a matching: each
cluster picks its best feasible neighbour (long shared edge, small combined area, ties by
edge index), and mutual picks merge. The best edge of the whole graph is always mutual, so
every round merges something until no feasible edge is left. A round is a few sorts over the
cluster graph's edges, which shrinks as clusters grow.
"""

from __future__ import annotations

import math

import numpy as np

# Any two triangle normals of a cluster differ by at most this: flat and gently curved
# surfaces merge, creases (a box's edges, a chair's seat and back) do not.
MERGE_ANGLE = math.radians(20.0)
# Triangles below this fraction of the target area are merged; larger ones stay patches of
# their own (a triangle of a quarter of the target already is about a patch).
SMALL_FRACTION = 0.25
_MAX_ROUNDS = 200  # each round merges at least one pair; in practice 20-40 rounds suffice
# Vertices closer than this fraction of the scene extent are one vertex for adjacency.
_WELD = 1e-9


def _adjacency(vertices, faces, tri_shape, tris):
    """(i, j, length): pairs of triangles among ``tris`` (indices into ``tris``) of one shape
    that share an edge, by vertex position."""
    tol = _WELD * float(np.ptp(vertices, axis=0).max() or 1.0)
    _, weld = np.unique(np.round(vertices / tol), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    f = weld[faces[tris]]  # (k, 3)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    owner = np.tile(np.arange(len(tris)), 3)
    shape = tri_shape[tris][owner]
    order = np.lexsort((owner, hi, lo, shape))
    lo, hi, shape, owner = lo[order], hi[order], shape[order], owner[order]
    # An edge shared by several triangles (non-manifold) chains them: consecutive pairs.
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1]) & (shape[1:] == shape[:-1])
    i, j = owner[:-1][same], owner[1:][same]
    keep = i != j
    i, j = i[keep], j[keep]
    # The shared edge's two vertex positions: any vertex of the weld class will do.
    first = np.zeros(weld.max() + 1, dtype=np.int64)
    first[weld] = np.arange(len(weld))
    ends = vertices[first[np.stack([lo[:-1][same][keep], hi[:-1][same][keep]])]]
    return i, j, np.linalg.norm(ends[0] - ends[1], axis=1)


def _merged_cones(axis_u, half_u, axis_v, half_v):
    """The smallest cone holding cones (axis_u, half_u) and (axis_v, half_v) of unit axes."""
    cos = np.clip(np.einsum("kd,kd->k", axis_u, axis_v), -1.0, 1.0)
    gap = np.arccos(cos)
    half = 0.5 * (half_u + half_v + gap)
    # Rotate u's axis toward v's by half - half_u in their plane (slerp).
    t = np.clip(half - half_u, 0.0, gap)
    sin_gap = np.sin(gap)
    safe = sin_gap > 1e-12
    w_u = np.where(safe, np.sin(gap - t) / np.where(safe, sin_gap, 1.0), 1.0)
    w_v = np.where(safe, np.sin(t) / np.where(safe, sin_gap, 1.0), 0.0)
    axis = w_u[:, None] * axis_u + w_v[:, None] * axis_v
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    inside_u = gap + half_v <= half_u  # v's cone lies in u's
    inside_v = gap + half_u <= half_v
    axis = np.where(inside_u[:, None], axis_u, np.where(inside_v[:, None], axis_v, axis))
    half = np.where(inside_u, half_u, np.where(inside_v, half_v, half))
    return axis, half


def cluster_triangles(
    vertices: np.ndarray,
    faces: np.ndarray,
    tri_shape: np.ndarray,
    normal: np.ndarray,
    area: np.ndarray,
    target: float,
    *,
    angle: float = MERGE_ANGLE,
) -> np.ndarray:
    """(T,) cluster index of every triangle, 0.. in the order of each cluster's first
    triangle: connected sets of one shape with normals (``normal``, unit, (T, 3)) at most
    ``angle`` apart and areas summing to at most ``target``; triangles of at least
    ``SMALL_FRACTION * target`` are clusters of their own."""
    t = len(faces)
    tris = np.flatnonzero(area < SMALL_FRACTION * target)
    root = np.arange(len(tris))  # cluster of each candidate: a candidate index
    if len(tris) > 1:
        u, v, length = _adjacency(vertices, faces, tri_shape, tris)
        size = area[tris].astype(np.float64)
        axis = normal[tris].astype(np.float64)
        half = np.zeros(len(tris))
        limit = 0.5 * angle
        for _ in range(_MAX_ROUNDS):
            if len(u) == 0:
                break
            new_axis, new_half = _merged_cones(axis[u], half[u], axis[v], half[v])
            total = size[u] + size[v]
            ok = (total <= target) & (new_half <= limit)
            if not ok.any():
                break
            edge = np.flatnonzero(ok)
            score = length[edge] / total[edge]
            # Each cluster's best feasible edge: by score, ties by edge index.
            src = np.concatenate([u[edge], v[edge]])
            dst = np.concatenate([v[edge], u[edge]])
            eid = np.concatenate([edge, edge])
            order = np.lexsort((eid, -np.concatenate([score, score]), src))
            src, dst, eid = src[order], dst[order], eid[order]
            head = np.ones(len(src), dtype=bool)
            head[1:] = src[1:] != src[:-1]
            best = np.full(len(tris), -1)
            best_edge = np.full(len(tris), -1)
            best[src[head]], best_edge[src[head]] = dst[head], eid[head]
            a = np.flatnonzero(best >= 0)
            b = best[a]
            pair = (best[b] == a) & (a < b)
            a, b = a[pair], b[pair]
            e = best_edge[a]
            size[a] = total[e]
            axis[a], half[a] = new_axis[e], new_half[e]
            parent = np.arange(len(tris))
            parent[b] = a
            root = parent[root]
            # The cluster graph: edges between the merged clusters, duplicates summed.
            u, v = parent[u], parent[v]
            keep = u != v
            lo, hi = np.minimum(u[keep], v[keep]), np.maximum(u[keep], v[keep])
            key, inverse = np.unique(lo * len(tris) + hi, return_inverse=True)
            length = np.bincount(inverse, length[keep], len(key))
            u, v = key // len(tris), key % len(tris)
    labels = np.arange(t)
    labels[tris] = tris[root]  # a cluster is named by one of its triangles
    _, first, dense = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[dense.reshape(-1)]
