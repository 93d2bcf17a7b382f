"""Solids: closed shapes with no light inside, whose inside no light or eye can reach.

A box standing on a floor covers part of the floor patches under it. Those parts get no
light, and no eye ray or light path reaches them, but a patch's B is the mean over all of its
area: a floor patch that straddles the box's footprint is darker than any point of it that
can be seen (on the Cornell box its large box, lit from the floor beside it, was 2.4% dark).

A shape is a *solid* when it is closed (watertight, consistently wound), wound outward
(positive volume), and holds no emitter (no point or spot light, no point just in front of
an area light). A ray that first meets the back of a solid's triangle starts inside that
solid: its ray segment reaches the surface from within, without crossing it. So a point
whose ray does so is *buried*, and the stages that sample points on patches (form factors,
direct light) leave it out: each patch's B is then the mean over its exposed area. The same
holds for the inside faces of a two-sided solid, which see only the inside.

A room built as a closed, outward-wound box with the camera and its light inside holds an
emitter and is no solid; a closed scene lit only by an environment has no inside to light.
"""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import trimesh
import trimesh.graph

from .._scene._emitters import classify
from ._points import hammersley

SHARE_POINTS = 256  # fixed points per patch of ``exposed_share``
_CHUNK = 1 << 20  # (point, triangle) pairs per winding-number block: bounds memory


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P,) generalised winding number of a closed mesh at each point: the solid angle its
    triangles subtend there over 4 pi (van Oosterom and Strackee 1983); 1 inside an outward
    mesh, 0 outside."""
    # Coordinates as separate (T,) rows: products of (p, T) blocks, no (p, T, 3) temporaries.
    tri = [[vertices[faces[:, k], d] for d in range(3)] for k in range(3)]
    out = np.zeros(len(points))
    step = max(1, _CHUNK // max(len(faces), 1))
    for start in range(0, len(points), step):
        q = points[start : start + step]
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = (
            [corner[d][None, :] - q[:, d, None] for d in range(3)] for corner in tri
        )
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = la * lb * lc + (ax * bx + ay * by + az * bz) * lc
        den += (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la
        out[start : start + step] = np.arctan2(det, den).sum(axis=1) / (2.0 * math.pi)
    return out


def _closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Watertight and wound outward, once coincident vertices are merged (a Mitsuba cube has
    four per corner, one per face's normal): every connected part of positive volume, so a
    mesh of two boxes, one inside out, is none (a hollow shell, its inner wall wound inward,
    is none either: its inside is not all buried)."""
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if not (mesh.is_watertight and mesh.is_winding_consistent):
        return False
    part = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))
    tri = mesh.vertices[mesh.faces]
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    return bool(np.all(np.bincount(part, weights=signed) > 0))


def _holds(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether every one of ``points`` lies inside the closed mesh: a bounding-box test and
    one point's winding number first, most emitters being far outside most shapes."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    if not np.all((points >= lo) & (points <= hi)):
        return False
    if winding_numbers(points[:1], vertices, faces)[0] <= 0.5:
        return False
    return bool(np.all(winding_numbers(points[1:], vertices, faces) > 0.5))


def light_points(lights, emitting: list[np.ndarray]) -> list[np.ndarray]:
    """Where light starts, one (k, 3) array per emitter: each point or spot light's position
    (Mitsuba's ``sample_position``; environments and directional lights are outside
    everything), and ``emitting``, the points just in front of each area light's patches."""
    groups = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in emitting]
    for emitter in lights:
        if classify(emitter).infinite:
            continue
        ps, _ = emitter.sample_position(0.0, mi.Point2f(0.5, 0.5))
        groups.append(np.array(ps.p, dtype=np.float64).reshape(3, -1).T[:1])
    return [g for g in groups if len(g)]


def solid_shapes(shapes, lights_at: list[np.ndarray]) -> np.ndarray | None:
    """(S,) which of ``shapes`` are solids (module docstring), ``lights_at`` where light
    starts, per emitter (``light_points``); None where none is. A shape holds light when an
    emitter lies wholly inside it (a room built as a closed box round its lamp); a box that
    covers part of an emitting floor holds only the covered part, which lights nothing
    outside, and stays a solid."""
    solid = np.zeros(len(shapes), dtype=bool)
    for k, shape in enumerate(shapes):
        if len(shape.faces) < 4 or not _closed_outward(shape.vertices, shape.faces):
            continue
        solid[k] = not any(_holds(points, shape.vertices, shape.faces) for points in lights_at)
    return solid if solid.any() else None


def emitting_points(vertices, faces, patch_tri, normal, emission, patch_shape) -> list:
    """Per emitting shape, (k, 3) a point just in front of each of its emitting patches: its
    (centre) triangle's centroid, moved along the patch's normal by a millionth of the
    scene's size."""
    lit = np.flatnonzero(np.max(emission, axis=1) > 0)
    extent = float(np.linalg.norm(np.ptp(vertices, axis=0))) or 1.0
    points = vertices[faces[patch_tri[lit]]].mean(axis=1) + 1e-6 * extent * normal[lit]
    return [points[patch_shape[lit] == k] for k in np.unique(patch_shape[lit])]


def _fixed_numbers(points: int) -> np.ndarray:
    """(points, 3) fixed uniform numbers for ``Patches.sample_points``: a golden-ratio
    sequence picks the triangle, a Hammersley set places the point."""
    pick = np.mod(np.arange(points) * 0.6180339887498949 + 0.5 / points, 1.0)
    return np.concatenate([pick[:, None], hammersley(points)], axis=1)


def exposed_share(patches, points: int = SHARE_POINTS, floor: float = 0.5) -> np.ndarray:
    """(n,) the share of each patch's area outside every solid, without rays: 1 for a
    patch none of whose triangles overlaps a solid's bounding box, else the share of
    ``points`` fixed points (the same on every run; at least ``floor`` points' share) whose
    winding number is below 1/2 for each solid. Each point is lifted off its patch, as a
    ray's origin is, so that a floor under a box standing on it (the box's bottom in the
    floor's plane) lies inside the box. For closed-form form factors, which carry no ray
    noise."""
    share = np.ones(patches.n)
    if patches.solid is None:
        return share
    solids = np.flatnonzero(patches.solid)
    corners = patches.vertices[patches.faces]  # (T, 3, 3)
    lo_t, hi_t = corners.min(axis=1), corners.max(axis=1)
    extent = float(np.linalg.norm(np.ptp(patches.vertices, axis=0))) or 1.0
    lift = 1e-6 * extent
    boxes = []
    for shape in solids:
        v = patches.vertices[np.unique(patches.faces[patches.tri_shape == shape])]
        boxes.append((v.min(axis=0) - lift, v.max(axis=0) + lift))
    near = np.zeros(len(patches.faces), dtype=bool)
    for lo, hi in boxes:  # triangles whose bounding box overlaps the solid's
        near |= np.all((lo_t <= hi) & (hi_t >= lo), axis=1)
    patch, tri = patches.members()
    ids = np.unique(patch[near[tri]])
    if len(ids) == 0:
        return share
    which = np.repeat(ids, points)
    p = patches.sample_points(which, np.tile(_fixed_numbers(points), (len(ids), 1)))
    p += lift * patches.normal[which]
    inside = np.zeros(len(p), dtype=bool)
    for shape, (lo, hi) in zip(solids, boxes, strict=True):
        test = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1) & ~inside)
        faces = patches.faces[patches.tri_shape == shape]
        inside[test] = winding_numbers(p[test], patches.vertices, faces) > 0.5
    out = 1.0 - inside.reshape(len(ids), points).mean(axis=1)
    share[ids] = np.maximum(out, floor / points)
    return share
