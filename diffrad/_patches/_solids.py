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

_CHUNK = 1 << 20  # (point, triangle) pairs per winding-number block: bounds memory


def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P,) generalised winding number of a closed mesh at each point: the solid angle its
    triangles subtend there over 4 pi (van Oosterom and Strackee 1983); 1 inside an outward
    mesh, 0 outside."""
    tri = vertices[faces]  # (T, 3, 3)
    out = np.zeros(len(points))
    step = max(1, _CHUNK // max(len(faces), 1))
    for start in range(0, len(points), step):
        r = tri[None] - points[start : start + step, None, None]  # (p, T, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        dot = lambda x, y: np.einsum("ptk,ptk->pt", x, y)  # noqa: E731
        den = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
        out[start : start + step] = 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * math.pi)
    return out


def _closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Watertight and wound outward, once coincident vertices are merged (a Mitsuba cube has
    four per corner, one per face's normal)."""
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    return bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)


def light_points(lights, emitting: list[np.ndarray]) -> list[np.ndarray]:
    """Where light starts, one (k, 3) array per emitter: each point or spot light's position
    (Mitsuba's ``sample_position``; environments and directional lights are outside
    everything), and ``emitting``, the points just in front of each area light's patches."""
    groups = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in emitting]
    for emitter in lights:
        if int(emitter.flags()) & int(mi.EmitterFlags.Infinite):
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
        solid[k] = not any(np.all(winding_numbers(points, shape.vertices, shape.faces) > 0.5)
                           for points in lights_at)  # fmt: skip
    return solid if solid.any() else None


def emitting_points(vertices, faces, patch_tri, normal, emission, patch_shape) -> list:
    """Per emitting shape, (k, 3) a point just in front of each of its emitting patches: its
    (centre) triangle's centroid, moved along the patch's normal by a millionth of the
    scene's size."""
    lit = np.flatnonzero(np.max(emission, axis=1) > 0)
    extent = float(np.linalg.norm(np.ptp(vertices, axis=0))) or 1.0
    points = vertices[faces[patch_tri[lit]]].mean(axis=1) + 1e-6 * extent * normal[lit]
    return [points[patch_shape[lit] == k] for k in np.unique(patch_shape[lit])]
