"""Stage 1: a Mitsuba 3 XML file becomes world-space triangle shapes with their materials.

The scene is loaded with ``optimize=False``: otherwise Mitsuba merges shapes that share a BSDF
and the shape ids, which every report and fit refers to, are lost.

Shapes with a diffuse BSDF become patches. Shapes with any other BSDF (conductor, dielectric,
plastic, their rough variants, ...) are *specular objects*: they get no patches and no
radiosity; form factors treat them as occluders or, with mirror-world transport, continue
through them, and the eye pass path-traces them with their own BSDF.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from ._materials import classify_bsdf
from ._tessellate import TESSELLATED, apply, matrix, tessellate

_INSTANCING = ("Instance", "ShapeGroup")
DEFAULT_EDGE_FRACTION = 16.0


@dataclass(frozen=True, eq=False)
class Shape:
    """One scene shape as world-space triangles; faces wind so that (v1-v0)x(v2-v0) is the front."""

    id: str
    kind: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (T, 3) int64
    uv: np.ndarray | None  # (V, 2) texture coordinates, if the shape has them
    twosided: bool
    bsdf: object  # mi.BSDF, evaluated per patch for (textured) reflectance
    emitter: object | None  # mi.Emitter (area) or None
    approximated: bool = False  # a non-diffuse BSDF replaced by its diffuse albedo
    # True area / tessellated area: an inscribed tessellation of a sphere, disk or cylinder
    # is smaller than the surface Mitsuba renders, so its emission is scaled to keep power.
    emission_scale: float = 1.0
    specular: bool = False  # a non-diffuse BSDF kept as it is: a specular object, no patches
    # Specular objects are re-created exactly for tracing: analytic shapes from their
    # transform, meshes with their shading normals (front winding, so never flipped).
    to_world: np.ndarray | None = None  # (4, 4) of a sphere, disk or cylinder
    flip_normals: bool = False  # of that analytic shape
    normals: np.ndarray | None = None  # (V, 3) vertex normals of a mesh, if it has them


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene: its diffuse shapes, its specular objects and the Mitsuba scene (for
    sensors and reference renders)."""

    path: str
    shapes: tuple[Shape, ...]
    mi_scene: object
    specular: tuple[Shape, ...] = ()
    lights: tuple = ()  # emitters other than area lights (mi.Emitter)

    @property
    def sensors(self) -> list:
        return list(self.mi_scene.sensors())

    @property
    def extent(self) -> float:
        """Diagonal of the scene's bounding box."""
        bb = self.mi_scene.bbox()
        return float(np.linalg.norm(np.array(bb.max) - np.array(bb.min)))

    @property
    def default_max_edge(self) -> float:
        """Default patch size: 1/16 of the scene diagonal (a few thousand Cornell-box patches)."""
        return self.extent / DEFAULT_EDGE_FRACTION


def _mesh_arrays(shape) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    v = np.array(shape.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
    f = np.array(shape.faces_buffer(), dtype=np.int64).reshape(-1, 3)
    uv = None
    if shape.has_vertex_texcoords():
        uv = np.array(shape.vertex_texcoords_buffer(), dtype=np.float64).reshape(-1, 2)
    return v, f, uv


def load_mitsuba(path: str):
    """``mi.load_file(path, optimize=False)`` with a one-line error for a bad file."""
    if not os.path.isfile(path):
        raise DiffradError(f"{path}: no such scene file")
    try:
        return mi.load_file(path, optimize=False)
    except Exception as exc:  # Mitsuba raises RuntimeError with a multi-line message
        text = " ".join(ln.strip() for ln in str(exc).strip(" '\"\n").splitlines())
        text = re.sub(r"\[[\w.]+:\d+\]\s*", "", text)  # Mitsuba's [file.cpp:line] tags
        raise DiffradError(f"{path}: cannot load scene: {text or type(exc).__name__}") from None


def load_scene(
    path: str,
    *,
    max_edge: float | None = None,
    edge_fraction: float = DEFAULT_EDGE_FRACTION,
    approximate_bsdf: bool = False,
) -> Scene:
    """Load a Mitsuba 3 XML scene as triangle shapes. ``max_edge`` (default: scene diagonal /
    ``edge_fraction``) only guides the tessellation of spheres, disks and cylinders."""
    mi_scene = load_mitsuba(path)

    # Area lights are patches; every other emitter (point, spot, directional, environment)
    # reaches the patches as direct irradiance, by shadow rays (diffrad.compute_direct_light).
    lights = tuple(e for e in mi_scene.emitters() if e.class_name() != "AreaLight")

    mi_shapes = list(mi_scene.shapes())
    if not mi_shapes:
        raise DiffradError(f"{path}: the scene has no shapes")
    bb = mi_scene.bbox()
    extent = float(np.linalg.norm(np.array(bb.max) - np.array(bb.min)))
    if not np.isfinite(extent) or extent <= 0:
        raise DiffradError(f"{path}: the scene's bounding box is empty or not finite")
    tess_edge = max_edge if max_edge is not None else extent / edge_fraction
    shapes, specular = [], []
    used: set[str] = set()
    for index, sh in enumerate(mi_shapes):
        kind = sh.class_name()
        sid = sh.id() or f"{kind.lower()}_{index}"
        while sid in used:  # Mitsuba ids are unique; generated ones must not collide with them
            sid = f"{sid}_"
        used.add(sid)
        if kind in _INSTANCING:
            raise DiffradError(
                f"shape {sid!r}: shape groups and instances are not supported; "
                "write the instanced shapes out as plain shapes"
            )
        emission_scale = 1.0
        m = normals = None
        if sh.is_mesh():
            v, f, uv = _mesh_arrays(sh)
            if sh.has_vertex_normals():
                normals = np.array(sh.vertex_normals_buffer(), dtype=np.float64).reshape(-1, 3)
            if sh.has_flipped_normals():
                f = f[:, ::-1]
                normals = None if normals is None else -normals
        elif kind in TESSELLATED:
            m = matrix(mi.traverse(sh)["to_world"])
            v, f, uv = tessellate(kind, m, tess_edge)
            v = apply(m, v)
            tri = v[f]
            tess_area = (
                0.5
                * np.linalg.norm(
                    np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1
                ).sum()
            )
            emission_scale = float(np.asarray(sh.surface_area()).ravel()[0]) / tess_area
            if sh.has_flipped_normals():
                f = f[:, ::-1]
        else:
            raise DiffradError(f"shape {sid!r}: shape type {kind} is not supported")
        if len(f) == 0:
            raise DiffradError(f"shape {sid!r}: has no triangles")
        if not np.all(np.isfinite(v)):
            raise DiffradError(f"shape {sid!r}: vertex positions contain NaN or inf")
        twosided, approximated, is_specular = classify_bsdf(sid, sh.bsdf(), approximate_bsdf)
        emitter = sh.emitter() if sh.is_emitter() else None
        if is_specular and emitter is not None:
            raise DiffradError(
                f"shape {sid!r}: an emitter with a non-diffuse BSDF ({sh.bsdf().class_name()})"
                " is not supported; radiosity needs emitters to be diffuse patches"
            )
        shape = Shape(sid, kind, v, f, uv, twosided, sh.bsdf(), emitter, approximated,
                      emission_scale, specular=is_specular,
                      to_world=m if is_specular else None,
                      flip_normals=bool(sh.has_flipped_normals()),
                      normals=normals if is_specular else None)  # fmt: skip
        (specular if is_specular else shapes).append(shape)
    if not shapes:
        raise DiffradError(f"{path}: the scene has no diffuse shape to solve radiosity on")
    return Scene(
        path=path, shapes=tuple(shapes), mi_scene=mi_scene, specular=tuple(specular), lights=lights
    )
