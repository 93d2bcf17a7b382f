"""Stage 1: a Mitsuba 3 XML file becomes world-space triangle shapes with their materials.

The scene is loaded without Mitsuba's optimisations: otherwise it merges shapes that share a
BSDF and the shape ids, which every report and fit refers to, are lost. A shape without an id
is named after its file (``models/Mesh432.obj`` -> ``Mesh432``; Mitsuba itself leaves the id
empty), others after their type and index (``sphere_0``); generated ids never collide.

Shapes of zero area (every triangle degenerate) are skipped with a warning and listed in
``Scene.skipped``: they exchange no light.

Shapes with a diffuse BSDF become patches; a BSDF with a diffuse lobe and others (plastic,
rough plastic, ...) is split (``_materials``): patches of its diffuse lobe, the rest traced.
Shapes whose BSDF has no diffuse lobe (conductor, dielectric, their rough variants, ...) are
*specular objects*: they get no patches and no radiosity; form factors treat them as
occluders or, with mirror-world transport, continue through them, and the eye pass
path-traces them with their own BSDF. Emitters other than area lights are kept as
``Scene.lights``: they light the patches by shadow rays.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from ._emitters import classify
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
    # transform, meshes with their shading normals (front winding, so never flipped). The
    # patches keep a mesh's shading normals too: the eye pass shades with them, as Mitsuba.
    to_world: np.ndarray | None = None  # (4, 4) of a sphere, disk or cylinder
    flip_normals: bool = False  # of that analytic shape
    normals: np.ndarray | None = None  # (V, 3) vertex normals of a mesh, if it has them
    # A BSDF with a diffuse lobe and others: the patches take the diffuse lobe's albedo, the
    # eye pass traces the rest (``diffrad._render._gloss``).
    split: bool = False


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene: its diffuse shapes, its specular objects and the Mitsuba scene (for
    sensors and reference renders)."""

    path: str
    shapes: tuple[Shape, ...]
    mi_scene: object
    specular: tuple[Shape, ...] = ()
    lights: tuple = ()  # emitters other than area lights (mi.Emitter)
    skipped: tuple[tuple[str, str], ...] = ()  # (shape id, why) of shapes left out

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


def degenerate(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(T,) True for triangles whose area is zero up to float precision of their edges."""
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    edge2 = (np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2) ** 2).max(axis=1)
    return ~((np.linalg.norm(cross, axis=1) > 1e-12 * edge2) & (edge2 > 0))


def unique_id(name: str, taken: set[str]) -> str:
    """``name``, or ``name_2``, ``name_3``, ... : the first not in ``taken`` (which gets it)."""
    sid, k = name, 1
    while sid in taken:
        k += 1
        sid = f"{name}_{k}"
    taken.add(sid)
    return sid


def _name_after_files(state) -> None:
    """Give each shape node without an id its file's stem as id: Mitsuba 3 leaves the id of an
    unnamed mesh empty and keeps the file name only in its printout. Explicit ids (of any
    object: Mitsuba's ids share one namespace) stay as they are and are never reused."""
    taken = {n.props.id() for n in state.nodes if n.props.id()}
    for node in state.nodes:
        if node.type != mi.ObjectType.Shape or node.props.id() or "filename" not in node.props:
            continue
        # '.' separates the levels of mi.traverse keys: not part of an id.
        stem = Path(str(node.props["filename"])).stem.replace(".", "_") or "shape"
        node.props.set_id(unique_id(stem, taken))


def load_mitsuba(path: str):
    """The Mitsuba scene of ``path`` as ``mi.load_file(path, optimize=False)`` loads it, with
    unnamed shapes named after their files, and a one-line error for a bad file."""
    if not os.path.isfile(path):
        raise DiffradError(f"{path}: no such scene file")
    # mi.load_file's own steps (parse, transform, instantiate with the file's folder first on
    # the resolver), with the ids set in between.
    config = mi.parser.ParserConfig(mi.variant())
    config.merge_equivalent = config.merge_meshes = False
    resolver = mi.file_resolver()
    local = mi.FileResolver(resolver)
    local.prepend(os.path.dirname(os.path.abspath(path)))
    mi.set_file_resolver(local)
    try:
        state = mi.parser.parse_file(config, path)
        mi.parser.transform_all(config, state)
        _name_after_files(state)
        return mi.parser.instantiate(config, state)
    except Exception as exc:  # Mitsuba raises RuntimeError with a multi-line message
        text = " ".join(ln.strip() for ln in str(exc).strip(" '\"\n").splitlines())
        text = re.sub(r"\[[\w.]+:\d+\]\s*", "", text)  # Mitsuba's [file.cpp:line] tags
        raise DiffradError(f"{path}: cannot load scene: {text or type(exc).__name__}") from None
    finally:
        mi.set_file_resolver(resolver)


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
    lights = tuple(e for e in mi_scene.emitters() if classify(e).traced)

    mi_shapes = list(mi_scene.shapes())
    if not mi_shapes:
        raise DiffradError(f"{path}: the scene has no shapes")
    bb = mi_scene.bbox()
    extent = float(np.linalg.norm(np.array(bb.max) - np.array(bb.min)))
    if not np.isfinite(extent) or extent <= 0:
        raise DiffradError(f"{path}: the scene's bounding box is empty or not finite")
    tess_edge = max_edge if max_edge is not None else extent / edge_fraction
    shapes, specular, skipped = [], [], []
    taken = {sh.id() for sh in mi_shapes if sh.id()}
    splits: dict = {}  # the split test's answer per BSDF (shapes share BSDFs)
    for index, sh in enumerate(mi_shapes):
        kind = sh.class_name()
        sid = sh.id() or unique_id(f"{kind.lower()}_{index}", taken)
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
            area = float(np.asarray(sh.surface_area()).ravel()[0])
            if area > 0:  # (a zero radius or scale leaves nothing to tessellate)
                v, f, uv = tessellate(kind, m, tess_edge)
                v = apply(m, v)
                tri = v[f]
                tess_area = (
                    0.5
                    * np.linalg.norm(
                        np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1
                    ).sum()
                )
                emission_scale = area / tess_area if tess_area > 0 else 1.0
                if sh.has_flipped_normals():
                    f = f[:, ::-1]
            else:
                v, f, uv = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), None
        else:
            raise DiffradError(f"shape {sid!r}: shape type {kind} is not supported")
        if not np.all(np.isfinite(v)):
            raise DiffradError(f"shape {sid!r}: vertex positions contain NaN or inf")
        why = None
        if kind in TESSELLATED and not area > 0:
            why = "zero area"
        elif len(f) == 0:
            why = "has no triangles"
        elif degenerate(v, f).all():
            why = f"zero area: all {len(f)} triangles are degenerate"
        if why is not None:
            skipped.append((sid, why))
            continue
        twosided, approximated, is_specular, split = classify_bsdf(
            sid, sh.bsdf(), approximate_bsdf, splits
        )
        emitter = sh.emitter() if sh.is_emitter() else None
        if is_specular and emitter is not None:
            raise DiffradError(
                f"shape {sid!r}: an emitter with a non-diffuse BSDF ({sh.bsdf().class_name()})"
                " is not supported; radiosity needs emitters to be diffuse patches (give the "
                "light a diffuse BSDF)"
            )
        shape = Shape(sid, kind, v, f, uv, twosided, sh.bsdf(), emitter, approximated,
                      emission_scale, specular=is_specular,
                      to_world=m if is_specular else None,
                      flip_normals=bool(sh.has_flipped_normals()),
                      normals=normals, split=split)  # fmt: skip
        (specular if is_specular else shapes).append(shape)
    _warn_skipped(skipped)
    if not shapes:
        names = ", ".join(repr(s) for s, _ in skipped)
        also = f" ({len(skipped)} of zero area skipped: {names})" if skipped else ""
        raise DiffradError(f"{path}: the scene has no diffuse shape to solve radiosity on{also}")
    return Scene(
        path=path, shapes=tuple(shapes), mi_scene=mi_scene, specular=tuple(specular), lights=lights,
        skipped=tuple(skipped),
    )  # fmt: skip


# Skipped shapes warned one by one up to this many; an artist's scene can hold hundreds.
WARN_EACH = 5


def _warn_skipped(skipped: list[tuple[str, str]]) -> None:
    """One warning per skipped shape, or, past ``WARN_EACH``, the first few and a count (every
    one is in ``Scene.skipped`` and the report's ``skipped``)."""
    shown = skipped if len(skipped) <= WARN_EACH else skipped[: WARN_EACH - 1]
    for sid, why in shown:
        warnings.warn(f"shape {sid!r}: skipped, {why}", stacklevel=3)
    if len(shown) < len(skipped):
        rest = skipped[len(shown) :]
        reasons = ", ".join(sorted({why.split(":")[0] for _, why in rest}))
        names = ", ".join(repr(sid) for sid, _ in rest[:8]) + (", ..." if len(rest) > 8 else "")
        warnings.warn(f"{len(rest)} more shapes skipped ({reasons}): {names} (the report lists "
                      "every one under 'skipped')", stacklevel=3)  # fmt: skip
