"""Sphere, disk and cylinder as triangles: inscribed tessellations in Mitsuba's local frames,
fine enough for the patch size, with Mitsuba's own uv parameterisation."""

from __future__ import annotations

import math

import numpy as np
import trimesh

# Mitsuba class names of the analytic shapes tessellated here.
TESSELLATED = ("Sphere", "Disk", "Cylinder")


def matrix(transform) -> np.ndarray:
    return np.array(transform.matrix, dtype=np.float64).reshape(4, 4)


def apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def _orient_outward(vertices: np.ndarray, faces: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Flip faces whose normal points towards ``centre`` (tessellations of convex shapes)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - centre) < 0
    faces = faces.copy()
    faces[inward] = faces[inward][:, ::-1]
    return faces


def _segments(length: float, max_edge: float, minimum: int) -> int:
    return max(minimum, math.ceil(length / max_edge))


def tessellate(kind: str, m: np.ndarray, max_edge: float):
    """Unit shapes in Mitsuba's local frames, tessellated finely enough for ``max_edge``.

    Returns local vertices, faces (front = outward / +z) and Mitsuba's uv parameterisation.
    """
    scale = float(np.max(np.linalg.norm(m[:3, :3], axis=0)))
    if kind == "Sphere":
        # Icosphere edge ~ 1.1 / 2^k for the unit sphere. At least k = 3 (edges of 8 degrees,
        # as the 32 segments of a disk or cylinder give 11): the eye sees the facets, and at
        # k = 2 (16 degrees) their normals put 2-4% errors into a ball's pixels (measured
        # against the path tracer on scenes/pane_wall.xml's ball).
        k = max(3, math.ceil(math.log2(max(1.1 * scale / max_edge, 1.0))))
        ico = trimesh.creation.icosphere(subdivisions=min(k, 7), radius=1.0)
        v = np.asarray(ico.vertices, dtype=np.float64)
        f = _orient_outward(v, np.asarray(ico.faces, dtype=np.int64), np.zeros(3))
        phi = np.mod(np.arctan2(v[:, 1], v[:, 0]), 2 * np.pi)
        uv = np.stack([phi / (2 * np.pi), np.arccos(np.clip(v[:, 2], -1, 1)) / np.pi], axis=1)
        return v, f, uv
    radius = float(max(np.linalg.norm(m[:3, 0]), np.linalg.norm(m[:3, 1])))
    n_phi = _segments(2 * np.pi * radius, max_edge, 32)
    phi = np.linspace(0.0, 2 * np.pi, n_phi, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    i = np.arange(n_phi)
    j = (i + 1) % n_phi
    # Rings are spaced like the segments along them, so no triangle becomes a sliver.
    step = min(max_edge, 2 * (2 * np.pi * radius / n_phi))  # aspect ratio <= 2
    if kind == "Disk":
        n_r = max(1, math.ceil(radius / step))
        r = np.arange(1, n_r + 1) / n_r
        v = np.concatenate([np.zeros((1, 3)), (r[:, None, None] * ring).reshape(-1, 3)])
        uv = np.concatenate([[[0.0, 0.0]], np.stack(np.broadcast_arrays(
            np.repeat(r, n_phi), np.tile(phi / (2 * np.pi), n_r)), axis=1)])  # fmt: skip
        fan = np.stack([np.zeros_like(i), 1 + i, 1 + j], axis=1)
        k = np.arange(n_r - 1)[:, None] * n_phi + 1  # first vertex of each inner ring
        a, b = (k + i).ravel(), (k + j).ravel()
        quads = [np.stack([a, a + n_phi, b + n_phi], 1), np.stack([a, b + n_phi, b], 1)]
        return v, np.concatenate([fan, *quads]), uv
    # Open cylinder of radius 1 from z=0 to z=1, normals outward.
    height = float(np.linalg.norm(m[:3, 2]))
    n_z = max(1, math.ceil(height / step))
    z = np.arange(n_z + 1) / n_z
    v = np.concatenate([ring + [0.0, 0.0, zk] for zk in z])
    k = np.arange(n_z)[:, None] * n_phi
    a, b = (k + i).ravel(), (k + j).ravel()
    f = np.concatenate([np.stack([a, b, b + n_phi], 1), np.stack([a, b + n_phi, a + n_phi], 1)])
    uv = np.stack([np.tile(phi / (2 * np.pi), n_z + 1), np.repeat(z, n_phi)], axis=1)
    return v, f, uv
