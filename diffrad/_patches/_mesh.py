"""Stage 2: shapes become patches (triangles no longer than ``max_edge``, small triangles
merged into patches of several) with rho and E.

A one-sided shape has one patch per triangle (its front); a two-sided shape has two, one per
side, sharing the triangle. Light reaching the back of a one-sided shape is absorbed, as in
Mitsuba's path tracer.

Merging (``merge_patches``, clusters from ``_clusters``): triangles far below a target area
are merged into patches of about that area. Every triangle is kept, for tracing and display:
a merged patch is a set of triangles (``patch_tris``, ``patch_start``) with the area-weighted
means of its triangles' rho and E, the sum of their areas and their area-weighted normal.

Reflectance is the BSDF's diffuse reflectance; a split BSDF's patches take the sampled albedo
of its diffuse lobe, and a non-diffuse BSDF that ``--approximate-bsdf`` keeps as patches its
whole hemispherical albedo (``_scene._materials.albedo``), so rho lies in [0, 1] for every
BSDF.

Textures: per patch, rho and E are their means over ``TEXTURE_SAMPLES`` points. A shape whose
diffuse reflectance or emitted radiance varies among those points is *textured*: its BSDF or
emitter is kept in ``Patches.textures``, with the vertices' texture coordinates and each
patch's mean of the texture itself, so that the renderer (``_render._texture``) shows the
texture's detail inside the patch, B(x) = E(x) + (rho(x) / rho_patch) (B - E).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np
import trimesh.remesh

from .._core._errors import DiffradError, OptionError
from .._scene._load import Scene, Shape, degenerate
from .._scene._materials import albedo
from ._clusters import cluster_triangles
from ._points import hammersley
from ._solids import emitting_points, light_points, solid_shapes
from ._sources import Sources

# Points per patch at which textured reflectance and emission are averaged.
TEXTURE_SAMPLES = 16
# BSDF samples per texture point for an approximated BSDF's albedo: 16 x 32 per patch, with
# the same random numbers on every patch (no patch-to-patch noise). Standard error
# sd(weight) / sqrt(512): about 0.004 for Mitsuba's roughplastic, 0.013 for a dielectric.
ALBEDO_SAMPLES = 32
# Reflectance above 1 by less than this is float32 rounding of 1 (textures, sums): set to 1.
RHO_ROUNDING = 1e-6
# Texture values that differ by less than this (relative) are float32 rounding of one value
# (bilinear interpolation of equal texels): such a shape is not textured.
TEXTURE_ROUNDING = 1e-6
_MAX_SUBDIVISIONS = 24
# --patches auto: scenes with more patches than this at --max-edge merge their small
# triangles toward it (an artist's mesh); scenes below it are left as they are.
PATCH_BUDGET = 65536


@dataclass(frozen=True, eq=False)
class Patches:
    """All patches of a scene: the mesh with its materials, and the light on it (``sources``).
    Triangles index ``vertices``; vertices are shared within a shape.

    ``Patches(...)`` and ``dataclasses.replace(patches, ...)`` still take the ``Sources``
    fields (``emission``, ``lights``, ``irradiance``, ``light_irradiance``, ``sky_guide``) as
    keywords: they replace those of ``sources`` (``_taking_source_fields``)."""

    shape_ids: tuple[str, ...]
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (T, 3) int64, front winding
    tri_shape: np.ndarray  # (T,) shape index of each triangle
    tri_front: np.ndarray  # (T,) patch on the front side
    tri_back: np.ndarray  # (T,) patch on the back side, -1 where the shape is one-sided
    # (n,) triangle of each patch; of a merged patch, its centre triangle (the one whose
    # centroid is nearest the patch's), where the point methods (hemicube) look from.
    patch_tri: np.ndarray
    patch_side: np.ndarray  # (n,) +1 front, -1 back
    area: np.ndarray  # (n,)
    normal: np.ndarray  # (n, 3) unit normal of the side the patch faces
    reflectance: np.ndarray  # (n, 3) RGB rho in [0, 1]
    # What lighting determines: E, the other emitters, their traced direct light and the sky
    # guide (``_sources``). Relighting replaces it alone (``with_sources``).
    sources: Sources
    max_edge: float
    dropped_degenerate: int  # zero-area input triangles removed
    # Specular objects of the scene (no patches): occluders, or mirror-world transport.
    specular: tuple[Shape, ...] = ()
    # Shapes whose BSDF was split: (shape index, BSDF). Their diffuse lobe is the patches'
    # reflectance; the eye pass traces the rest (coating, gloss) with Mitsuba's path tracer.
    glossy: tuple = ()
    skipped: tuple[tuple[str, str], ...] = ()  # (shape id, why) of shapes left out on loading
    # Textured shapes: (shape index, BSDF or None, area emitter or None), the BSDF where its
    # diffuse reflectance varies over the shape, the emitter where its radiance does.
    textures: tuple = ()
    # (V, 2) texture coordinates (0 where a shape has none), if a shape has them: textures
    # and the texel grids of map fits read them.
    uv: np.ndarray | None = None
    # (V, 3) shading normals of the front side (0 where a shape has none), if a mesh has
    # them: the eye pass shades with them as Mitsuba does (``_formfactors._tracing``). New
    # vertices of a subdivision hold the midpoint unnormalised, so that blending them is
    # blending the input triangle's corners, as Mitsuba does.
    vertex_normals: np.ndarray | None = None
    # (S,) the shapes that are solids (closed, wound outward, no light inside: ``_solids``),
    # or None where none is: a point inside one is buried, and patches are means over the
    # rest of their area.
    solid: np.ndarray | None = None
    # (n, 3) per patch, if ``textures``: the mean over its texture points of the BSDF's
    # ``eval_diffuse_reflectance`` (rho itself for a diffuse BSDF; a split BSDF's rho is its
    # lobe's albedo) and of the emitter's radiance (0 on sides that do not emit).
    texture_mean: np.ndarray | None = None
    radiance_mean: np.ndarray | None = None
    # Merged patches only (else None: patch k is triangle patch_tri[k] alone): the triangles
    # of patch k are patch_tris[patch_start[k]:patch_start[k + 1]].
    patch_tris: np.ndarray | None = None  # (m,)
    patch_start: np.ndarray | None = None  # (n + 1,)
    target_area: float | None = None  # the area merging aimed at (None: no merging asked)
    # The Mitsuba scene that owns the Mitsuba objects above, where they were read from a
    # scene the caller does not keep (``load_solution``): an area emitter holds its shape by a
    # raw pointer, and Dr.Jit's calls over emitters trace every live one, so an emitter kept
    # without its scene crashes later renders (docs/upstream/render-segfault.md).
    mitsuba_owner: object | None = field(default=None, repr=False)

    def with_sources(self, **changes) -> Patches:
        """These patches under other light: ``sources`` with ``changes`` (``Sources`` fields),
        the mesh and materials the same objects (form factors, keyed by geometry, still hold)."""
        return dataclasses.replace(self, sources=self.sources.replace(**changes))

    @property
    def source(self) -> np.ndarray:
        """(n, 3) the radiosity system's right-hand side: E + rho * (direct irradiance from
        the non-area emitters). Equal to E in a scene lit by area lights only."""
        return self.sources.rhs(self.reflectance)

    # The fields that moved to ``sources``, read through (the fits, the solvers and the tests
    # read E and H of the patches in well over a hundred places).
    @property
    def emission(self) -> np.ndarray:
        return self.sources.emission

    @property
    def lights(self) -> tuple:
        return self.sources.lights

    @property
    def irradiance(self) -> np.ndarray | None:
        return self.sources.irradiance

    @property
    def light_irradiance(self) -> np.ndarray | None:
        return self.sources.light_irradiance

    @property
    def sky_guide(self) -> np.ndarray | None:
        return self.sources.sky_guide

    @property
    def n(self) -> int:
        return len(self.patch_tri)

    @property
    def shape(self) -> np.ndarray:
        """(n,) shape index of each patch."""
        return self.tri_shape[self.patch_tri]

    @property
    def merged(self) -> bool:
        """Whether some patch holds several triangles."""
        return self.patch_tris is not None

    def members(self) -> tuple[np.ndarray, np.ndarray]:
        """(patch, triangle) of every (m,) triangle side of a patch, grouped by patch."""
        if not self.merged:
            return np.arange(self.n), self.patch_tri
        counts = np.diff(self.patch_start)
        return np.repeat(np.arange(self.n), counts), self.patch_tris

    def member_area(self) -> np.ndarray:
        """(m,) area of each ``members`` triangle (the patch areas where none is merged)."""
        if not self.merged:
            return self.area
        return triangle_areas(self.vertices, self.faces[self.patch_tris])

    @property
    def merged_triangles(self) -> int:
        """How many triangles lie in patches of more than one triangle."""
        if not self.merged:
            return 0
        counts = np.diff(self.patch_start)
        return len(np.unique(self.patch_tris[np.repeat(counts > 1, counts)]))

    @property
    def centroid(self) -> np.ndarray:
        """(n, 3) area-weighted centroid of each patch (off the surface of a curved one)."""
        if not self.merged:
            return self.vertices[self.faces[self.patch_tri]].mean(axis=1)
        patch, tri = self.members()
        c = self.vertices[self.faces[tri]].mean(axis=1) * self.member_area()[:, None]
        sums = np.stack([np.bincount(patch, c[:, d], self.n) for d in range(3)], axis=1)
        return sums / self.area[:, None]

    def sample_points(self, patch: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(k, 3) points distributed uniformly by area over patches ``patch`` (k,), from
        uniform numbers ``u`` (k, 3) in [0, 1): ``u[:, 0]`` chooses among a patch's
        triangles by area, ``u[:, 1:]`` places the point on the triangle (square-root warp)."""
        patch = np.asarray(patch)
        if self.merged:
            # Cumulative member area over the whole scene: patch k's triangles cover
            # [cum[start_k], cum[start_k+1]), so one search over all of them finds the triangle.
            cum = np.concatenate([[0.0], np.cumsum(self.member_area())])
            start, end = self.patch_start[patch], self.patch_start[patch + 1]
            x = cum[start] + u[:, 0] * (cum[end] - cum[start])
            member = np.clip(np.searchsorted(cum, x, side="right") - 1, start, end - 1)
            tri = self.patch_tris[member]
        else:
            tri = self.patch_tri[patch]
        corners = self.vertices[self.faces[tri]]  # (k, 3, 3)
        t = np.sqrt(1.0 - u[:, 1])
        b1, b2 = 1.0 - t, t * u[:, 2]
        b0 = 1.0 - b1 - b2
        return (
            b0[:, None] * corners[:, 0] + b1[:, None] * corners[:, 1] + b2[:, None] * corners[:, 2]
        )


_SOURCE_FIELDS = tuple(f.name for f in dataclasses.fields(Sources))


def _taking_source_fields(init):
    """``Patches.__init__`` that also takes the ``Sources`` fields as keywords (where E or H
    of patches is set: the fits, shipped patches given their emitters, tests), applied over
    ``sources``."""

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):
        moved = {name: kwargs.pop(name) for name in _SOURCE_FIELDS if name in kwargs}
        if moved:
            given = kwargs.get("sources")
            kwargs["sources"] = Sources(**moved) if given is None else given.replace(**moved)
        init(self, *args, **kwargs)

    return __init__


Patches.__init__ = _taking_source_fields(Patches.__init__)


def triangle_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(T,) areas of triangles ``f`` of vertices ``v``."""
    tri = v[f]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _subdivide(v: np.ndarray, f: np.ndarray, attrs: dict, max_edge: float):
    """Midpoint-subdivide triangles with an edge longer than ``max_edge`` (trimesh); the
    vertex attributes ``attrs`` (uv, normals) are interpolated to the new vertices."""
    attrs = {k: a for k, a in attrs.items() if a is not None} or None
    for _ in range(_MAX_SUBDIVISIONS):
        tri = v[f]
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
        too_long = np.nonzero(longest > max_edge)[0]
        if len(too_long) == 0:
            break
        if attrs is None:
            v, f = trimesh.remesh.subdivide(v, f, face_index=too_long)
        else:
            v, f, attrs = trimesh.remesh.subdivide(
                v, f, face_index=too_long, vertex_attributes=attrs
            )
    attrs = attrs or {}
    return v, f, attrs.get("uv"), attrs.get("normals")


def _drop_degenerate(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int]:
    """Remove triangles whose area is zero up to float precision of their edges."""
    bad = degenerate(v, f)
    return f[~bad], int(bad.sum())


def triangle_points(count: int) -> np.ndarray:
    """Barycentrics (b0, b1, b2) of ``count`` Hammersley points warped onto a triangle."""
    u, v = hammersley(count).T
    t = np.sqrt(1.0 - u)
    b1, b2 = 1.0 - t, t * v
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


def _samples(color, n: int) -> np.ndarray:
    """(3, n, S) values of a Color3f at each patch's samples (constant textures: width 1)."""
    color = mi.Color3f(color) + dr.zeros(mi.Color3f, n * TEXTURE_SAMPLES)
    return np.array(color, dtype=np.float64).reshape(3, n, TEXTURE_SAMPLES)


def _per_patch(color, n: int) -> np.ndarray:
    """Mean over each patch's samples of a Color3f."""
    return _samples(color, n).mean(axis=2).T


def _varies(values: np.ndarray) -> bool:
    """Whether (3, n, S) samples differ anywhere on the shape by more than float32 rounding
    (a bilinear lookup of equal texels): a textured shape."""
    flat = values.reshape(3, -1)
    high = flat.max(axis=1)
    return bool(np.any(high - flat.min(axis=1) > TEXTURE_ROUNDING * high))


@dataclass(frozen=True)
class _Evaluated:
    rho: np.ndarray  # (n, 3)
    emission: np.ndarray  # (n, 3)
    texture_mean: np.ndarray  # (n, 3) mean diffuse reflectance
    radiance_mean: np.ndarray  # (n, 3) mean emitted radiance of the emitting sides
    textured_rho: bool
    textured_emission: bool


def _evaluate(shape: Shape, v, f, uv, tri, side, normal) -> _Evaluated:
    """Average the shape's reflectance and emission over ``TEXTURE_SAMPLES`` points per patch."""
    bary = triangle_points(TEXTURE_SAMPLES)  # (S, 3)
    n = len(tri)
    corners = v[f[tri]]  # (n, 3, 3)
    p = np.einsum("sk,nkd->nsd", bary, corners).reshape(-1, 3)
    nrm = np.repeat(normal, TEXTURE_SAMPLES, axis=0)
    si = dr.zeros(mi.SurfaceInteraction3f, n * TEXTURE_SAMPLES)
    si.p = mi.Point3f(*p.T.astype(np.float32))
    si.n = mi.Normal3f(*nrm.T.astype(np.float32))
    si.sh_frame = mi.Frame3f(si.n)
    if uv is not None:
        uvs = np.einsum("sk,nkd->nsd", bary, uv[f[tri]]).reshape(-1, 2)
        si.uv = mi.Point2f(*uvs.T.astype(np.float32))
    # The BSDF's local frame follows the geometric front: a back patch sees wi along -z.
    wz = np.repeat(side, TEXTURE_SAMPLES).astype(np.float32)
    si.wi = mi.Vector3f(0.0, 0.0, mi.Float(wz))
    diffuse = _samples(shape.bsdf.eval_diffuse_reflectance(si), n)
    texture_mean = diffuse.mean(axis=2).T
    # An approximated BSDF's albedo has no texture of its own that rho(x) could follow.
    textured_rho = not shape.approximated and _varies(diffuse)
    if shape.approximated or shape.split:
        # The whole BSDF's albedo, or for a split BSDF that of its diffuse lobe alone.
        lobes = mi.BSDFFlags.Diffuse if shape.split else mi.BSDFFlags.All
        value, error = albedo(
            shape.bsdf, si, samples=ALBEDO_SAMPLES, period=TEXTURE_SAMPLES, type_mask=lobes
        )
        rho = _per_patch(value, n)
        # A passive BSDF reflects at most what it receives: an estimate above 1 is Monte-Carlo
        # error, unless it is above by more than 4 standard errors (not energy-conserving).
        sem = _per_patch(error, n) / math.sqrt(TEXTURE_SAMPLES)
        if np.any(rho > 1.0 + 4.0 * sem):
            warnings.warn(
                f"shape {shape.id!r}: BSDF {shape.bsdf.class_name()} reflects up to "
                f"{rho.max():.4g} of the light it receives; reflectance clipped to 1",
                stacklevel=3,
            )
        rho = np.clip(rho, 0.0, 1.0)
    else:
        rho = texture_mean
    emission = radiance_mean = np.zeros((n, 3))
    textured_emission = False
    if shape.emitter is not None:
        values = _samples(shape.emitter.eval(si), n)
        textured_emission = _varies(values)
        # Area lights emit from the front; scaled to the true area of tessellated shapes.
        radiance_mean = values.mean(axis=2).T * (side > 0)[:, None]
        emission = shape.emission_scale * math.pi * radiance_mean
    return _Evaluated(rho, emission, texture_mean, radiance_mean, textured_rho, textured_emission)


def _check_values(sid: str, rho: np.ndarray, emission: np.ndarray) -> np.ndarray:
    """rho, with values within float32 rounding above 1 set to 1; refuses what is not
    physical. Reflectance 1 is accepted: only a closed reflectance-1 enclosure holding light
    has no solution, which ``_solvers._convergence`` decides once form factors are known."""
    if not np.all(np.isfinite(rho)) or not np.all(np.isfinite(emission)):
        raise DiffradError(f"shape {sid!r}: reflectance or emission is NaN or inf")
    if rho.size and (rho.min() < 0.0 or rho.max() > 1.0 + RHO_ROUNDING):
        raise DiffradError(
            f"shape {sid!r}: reflectance in [{rho.min():.7g}, {rho.max():.7g}] "
            "is outside [0, 1]; a surface cannot reflect more light than it receives"
        )
    if emission.size and emission.min() < 0.0:
        raise DiffradError(f"shape {sid!r}: negative emission {emission.min():.4g}")
    return np.minimum(rho, 1.0)


def glossy_of(scene: Scene) -> tuple:
    """(shape index, BSDF) of the shapes whose BSDF is split (``Patches.glossy``)."""
    return tuple((k, s.bsdf) for k, s in enumerate(scene.shapes) if s.split)


def textures_of(scene: Scene, kinds) -> tuple:
    """``Patches.textures`` from (shape index, reflectance textured, emission textured)."""
    return tuple(
        (k, scene.shapes[k].bsdf if rho else None, scene.shapes[k].emitter if emit else None)
        for k, rho, emit in kinds
    )


def texture_kinds(patches: Patches) -> list[tuple[int, bool, bool]]:
    """(shape index, reflectance textured, emission textured) of ``patches.textures``."""
    return [(k, b is not None, e is not None) for k, b, e in patches.textures]


def check_budget(budget) -> int | str:
    """``budget`` as ``make_patches`` takes it: "auto", "off" or a positive patch count."""
    if budget in ("auto", "off"):
        return budget
    given = budget
    if isinstance(budget, str):
        try:
            budget = int(budget)
        except ValueError:
            budget = None
    if isinstance(budget, bool) or not isinstance(budget, int) or budget <= 0:
        raise OptionError("patches", "use auto, off or a positive patch count", given)
    return budget


def _total_area(scene: Scene) -> float:
    """Area of every patch side of the scene (two-sided shapes twice)."""
    return float(
        sum(
            triangle_areas(s.vertices, s.faces).sum() * (2 if s.twosided else 1)
            for s in scene.shapes
        )
    )


def make_patches(
    scene: Scene, *, max_edge: float | None = None, budget: int | str = "auto"
) -> Patches:
    """Subdivide every shape to ``max_edge``, evaluate rho and E per patch, and merge small
    triangles (``merge_patches``) as ``budget`` says: a patch count N (target area = total
    area / N; without ``max_edge``, triangles are also split to about that area), "auto"
    (toward ``PATCH_BUDGET`` patches when the scene's own triangles, and the patches, are
    more; else nothing) or "off"."""
    budget = check_budget(budget)
    patches = _split_patches(scene, max_edge=budget_edge(scene, max_edge, budget))
    target = merge_target(scene, budget, patches.n)
    if target is None:
        return patches
    return merge_patches(patches, target)


def budget_edge(scene: Scene, max_edge: float | None, budget) -> float | None:
    """The edge ``make_patches`` subdivides to: ``max_edge``, or for a patch count without
    it, the edge whose triangles have about the budget's area."""
    if isinstance(budget, int) and max_edge is None:
        # Subdivided right triangles of hypotenuse h have areas in (h^2/16, h^2/4]: a
        # geometric mean of h^2/8 = target. None of them is below SMALL_FRACTION of it.
        return math.sqrt(8.0 * _total_area(scene) / budget)
    return max_edge


def merge_target(scene: Scene, budget, subdivided: int) -> float | None:
    """The patch area ``make_patches`` merges toward, for ``subdivided`` patches before
    merging (None: no merging)."""
    if isinstance(budget, int):
        return _total_area(scene) / budget
    # "auto" serves meshes that *come* with more triangles than the budget (an artist's);
    # a mesh made fine by --max-edge is the resolution asked for and is not merged back.
    given = sum(len(shape.faces) * (2 if shape.twosided else 1) for shape in scene.shapes)
    if budget == "auto" and min(subdivided, given) > PATCH_BUDGET:
        return _total_area(scene) / PATCH_BUDGET
    return None


def merge_patches(patches: Patches, target: float) -> Patches:
    """``patches`` with triangles of less than ``SMALL_FRACTION * target`` merged into
    clusters (``_clusters.cluster_triangles``) of at most ``target`` area, one patch per
    cluster and side. Area is summed; rho, E and the texture means are area-weighted means
    (so area-weighted totals are kept exactly); the normal is the area-weighted mean."""
    if not (target > 0 and math.isfinite(target)):
        raise OptionError("patches", f"target patch area {target} must be a positive number")
    if patches.merged:
        raise DiffradError("patches are merged already")
    tri_area = triangle_areas(patches.vertices, patches.faces)
    # The front normal of each triangle: the normal of its front patch, or of the back one
    # reversed (every triangle has a front patch).
    tri_normal = patches.normal[patches.tri_front]
    labels = cluster_triangles(
        patches.vertices, patches.faces, patches.tri_shape, tri_normal, tri_area, target
    )
    if labels.max() + 1 == len(labels):  # nothing merged: the patches as they were
        return dataclasses.replace(patches, target_area=float(target))
    # A new patch per (cluster, side), in the order of the old patches (shape by shape, front
    # sides first), so that patch order, shapes and sides keep their layout.
    key = 2 * labels[patches.patch_tri] + (patches.patch_side < 0)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    new = rank[inverse.reshape(-1)]  # new patch of each old one
    first = first[np.argsort(first, kind="stable")]  # an old patch of each new one
    n = len(first)
    area = np.bincount(new, patches.area, n)

    def mean(values):
        if values is None:
            return None
        w = patches.area[:, None] * values
        return np.stack([np.bincount(new, w[:, c], n) for c in range(3)], axis=1) / area[:, None]

    normal = mean(patches.normal)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    order = np.argsort(new, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(new, minlength=n))]).astype(np.int64)
    members = patches.patch_tri[order]
    # Centre triangle: the member whose centroid is nearest the patch's area-weighted one.
    tri_centroid = patches.vertices[patches.faces[members]].mean(axis=1)
    member_patch = new[order]
    weighted = tri_centroid * patches.area[order][:, None]
    centroid = np.stack([np.bincount(member_patch, weighted[:, d], n) for d in range(3)], 1)
    centroid /= area[:, None]
    dist = np.linalg.norm(tri_centroid - centroid[member_patch], axis=1)
    nearest = np.lexsort((dist, member_patch))
    head = np.ones(len(nearest), dtype=bool)
    head[1:] = member_patch[nearest][1:] != member_patch[nearest][:-1]
    centre = members[nearest[head]]
    back, lit = patches.tri_back, patches.sources
    return dataclasses.replace(
        patches,
        tri_front=new[patches.tri_front],
        tri_back=np.where(back >= 0, new[np.maximum(back, 0)], -1),
        patch_tri=centre.astype(np.int64),
        patch_side=patches.patch_side[first],
        area=area,
        normal=normal,
        # A mean of values <= 1 rounds to at most 1 ulp above 1.
        reflectance=np.minimum(mean(patches.reflectance), 1.0),
        sources=lit.replace(
            emission=mean(lit.emission),
            irradiance=mean(lit.irradiance),
            light_irradiance=None
            if lit.light_irradiance is None
            else np.stack([mean(h) for h in lit.light_irradiance]),
            sky_guide=None,  # a sampling aid only: without it the sky is sampled by luminance
        ),
        texture_mean=mean(patches.texture_mean),
        radiance_mean=mean(patches.radiance_mean),
        patch_tris=members.astype(np.int64),
        patch_start=start,
        target_area=float(target),
    )


def _split_patches(scene: Scene, *, max_edge: float | None = None) -> Patches:
    """Subdivide every shape to ``max_edge`` and evaluate rho and E per patch."""
    if max_edge is None:
        max_edge = scene.default_max_edge
    if not (max_edge > 0 and math.isfinite(max_edge)):
        raise OptionError("max_edge", "must be a positive number", max_edge)
    verts, faces, tri_shape, fronts, backs = [], [], [], [], []
    rhos, emissions, tris, sides, normals, areas = [], [], [], [], [], []
    uvs, texture_means, radiance_means, kinds, any_uv = [], [], [], [], False
    vns, any_vn = [], False
    dropped = 0
    v_off = t_off = p_off = 0
    for index, shape in enumerate(scene.shapes):
        f, bad = _drop_degenerate(shape.vertices, shape.faces)
        dropped += bad
        if len(f) == 0:
            raise DiffradError(f"shape {shape.id!r}: all triangles are degenerate")
        attrs = {"uv": shape.uv, "normals": shape.normals}
        v, f, uv, vn = _subdivide(shape.vertices, f, attrs, max_edge)
        tri = v[f]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(cross, axis=1)
        t = len(f)
        local_tri = np.arange(t)
        front = p_off + local_tri
        back = p_off + t + local_tri if shape.twosided else np.full(t, -1)
        p_tri = np.concatenate([local_tri, local_tri]) if shape.twosided else local_tri
        p_side = np.concatenate([np.ones(t), -np.ones(t)]) if shape.twosided else np.ones(t)
        unit = cross / length[:, None]
        p_normal = unit[p_tri] * p_side[:, None]
        ev = _evaluate(shape, v, f, uv, p_tri, p_side, p_normal)
        rho, emission = _check_values(shape.id, ev.rho, ev.emission), ev.emission
        if ev.textured_rho or ev.textured_emission:
            kinds.append((index, ev.textured_rho, ev.textured_emission))
        uvs.append(uv if uv is not None else np.zeros((len(v), 2)))
        any_uv |= uv is not None
        vns.append(vn if vn is not None else np.zeros((len(v), 3)))
        any_vn |= vn is not None
        texture_means.append(ev.texture_mean)
        radiance_means.append(ev.radiance_mean)
        verts.append(v)
        faces.append(f + v_off)
        tri_shape.append(np.full(t, index))
        fronts.append(front)
        backs.append(back)
        tris.append(p_tri + t_off)
        sides.append(p_side)
        normals.append(p_normal)
        areas.append(0.5 * length[p_tri])
        rhos.append(rho)
        emissions.append(emission)
        v_off += len(v)
        t_off += t
        p_off += len(p_tri)
    vertices, faces = np.concatenate(verts), np.concatenate(faces).astype(np.int64)
    patch_tri, normal = np.concatenate(tris).astype(np.int64), np.concatenate(normals)
    emission = np.concatenate(emissions)
    tri_shape = np.concatenate(tri_shape)
    lit = emitting_points(vertices, faces, patch_tri, normal, emission, tri_shape[patch_tri])
    lights_at = light_points(scene.lights, lit)
    return Patches(
        shape_ids=tuple(s.id for s in scene.shapes),
        vertices=vertices,
        faces=faces,
        tri_shape=tri_shape,
        tri_front=np.concatenate(fronts).astype(np.int64),
        tri_back=np.concatenate(backs).astype(np.int64),
        patch_tri=patch_tri,
        patch_side=np.concatenate(sides).astype(np.int8),
        area=np.concatenate(areas),
        normal=normal,
        reflectance=np.concatenate(rhos),
        sources=Sources(emission=emission, lights=scene.lights),
        max_edge=float(max_edge),
        dropped_degenerate=dropped,
        specular=scene.specular,
        skipped=scene.skipped,
        glossy=glossy_of(scene),
        # The texture fields are kept only where a shape is textured (the other scenes'
        # patches stay as they were); uv wherever a shape has it (grid maps read it).
        textures=textures_of(scene, kinds),
        uv=np.concatenate(uvs) if any_uv else None,
        vertex_normals=np.concatenate(vns) if any_vn else None,
        solid=solid_shapes(scene.shapes, lights_at),
        texture_mean=np.concatenate(texture_means) if kinds else None,
        radiance_mean=np.concatenate(radiance_means) if kinds else None,
    )
