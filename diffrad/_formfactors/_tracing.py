"""Shared ray tracing through Mitsuba for form-factor methods and rendering.

One Mitsuba mesh holds every patch triangle, so a hit's ``prim_index`` is the triangle id and
the side it was hit from (the ray against the geometric normal) picks the patch. Specular
objects are further shapes of the same scene: a hit on one is no patch.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .._patches._mesh import Patches
from .._scene._load import Shape

PATCH_MESH = "patches"  # scene key, and so the Mitsuba id, of the patch mesh

OFFSET_ULPS = 32.0
SEAM_TURN = 1e-5  # radians a missing form-factor ray is turned by for its second try


def nudge_inward(p, p0, e1, e2, step):
    """``p`` on the triangle (p0, p0 + e1, p0 + e2) moved towards its centroid by ``step``
    (at most half the way). A point on or next to an edge (float32 rounding, a stratum
    boundary) would start its ray in the plane of a perpendicular neighbour (a corner, a
    contact) and slip past it or hit it."""
    inward = p0 + (e1 + e2) * (1.0 / 3.0) - p
    dist = dr.norm(inward)
    return p + inward * (dr.minimum(step, 0.5 * dist) / dr.maximum(dist, 1e-30))


def _orthogonal(d):
    """A unit vector orthogonal to each unit direction ``d`` (Duff et al. 2017)."""
    return mi.Frame3f(d).s


def _frac(x):
    """x mod 1 in [0, 1); float32 rounding must not give exactly 1."""
    return dr.minimum(x - dr.floor(x), 0.99999994)


def _radical_inverse(index):
    return mi.radical_inverse_2(index, mi.UInt32(0))


def specular_shapes(shapes: tuple[Shape, ...], origin: np.ndarray) -> dict:
    """Mitsuba shapes of the specular objects, translated by -origin, with their BSDFs."""
    out = {}
    for k, s in enumerate(shapes):
        if s.to_world is not None:  # analytic: the exact surface, not its tessellation
            m = np.array(s.to_world, dtype=np.float64)
            m[:3, 3] -= origin
            out[f"specular_{k}"] = mi.load_dict(
                {
                    "type": s.kind.lower(),
                    "to_world": mi.ScalarTransform4f(m.tolist()),
                    "flip_normals": s.flip_normals,
                    "bsdf": s.bsdf,
                }
            )
            continue
        props = mi.Properties()
        props["bsdf"] = s.bsdf
        mesh = mi.Mesh(
            f"diffrad_specular_{k}",
            len(s.vertices),
            len(s.faces),
            props,
            has_vertex_normals=s.normals is not None,
            has_vertex_texcoords=s.uv is not None,
        )
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float((s.vertices - origin).astype(np.float32).ravel())
        params["faces"] = mi.UInt32(s.faces.astype(np.uint32).ravel())
        if s.normals is not None:
            params["vertex_normals"] = mi.Float(s.normals.astype(np.float32).ravel())
        if s.uv is not None:
            params["vertex_texcoords"] = mi.Float(s.uv.astype(np.float32).ravel())
        params.update()
        out[f"specular_{k}"] = mesh
    return out


def trace_mesh(patches: Patches, origin: np.ndarray, **entries):
    """A Mitsuba scene of one mesh holding every triangle (shifted by -origin), so a hit's
    prim_index is the triangle id, plus the specular objects; ``entries`` adds scene objects
    (e.g. a sensor)."""
    v = (patches.vertices - origin).astype(np.float32)
    mesh = mi.Mesh("diffrad_patches", len(v), len(patches.faces))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.ravel())
    params["faces"] = mi.UInt32(patches.faces.astype(np.uint32).ravel())
    params.update()
    specular = specular_shapes(patches.specular, origin)
    return mi.load_dict({"type": "scene", PATCH_MESH: mesh, **specular, **entries})


def patch_shape(scene):
    """The patch mesh of a ``trace_mesh`` scene, as a pointer to compare hits' shapes with."""
    (mesh,) = [s for s in scene.shapes() if s.id() == PATCH_MESH]
    return mi.ShapePtr(mesh)


class PatchSides:
    """Which patch a ray hitting triangle ``tri`` sees: the front one when it comes against
    the geometric normal, else the back one (-1 for the back of a one-sided shape)."""

    def __init__(self, patches: Patches):
        tri = patches.vertices[patches.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # only its sign matters
        self.tri_normal = mi.Vector3f(*cross.T.astype(np.float32))
        self.tri_front = mi.Int32(patches.tri_front.astype(np.int32))
        self.tri_back = mi.Int32(patches.tri_back.astype(np.int32))

    def patch(self, d, tri):
        """(front, patch id) for rays of direction ``d`` hitting triangles ``tri``."""
        front = dr.dot(d, dr.gather(mi.Vector3f, self.tri_normal, tri)) < 0
        j = dr.select(
            front, dr.gather(mi.Int32, self.tri_front, tri), dr.gather(mi.Int32, self.tri_back, tri)
        )
        return front, j


def surface_offset(p):
    """How far a ray leaves the surface point ``p``: OFFSET_ULPS float32 ulps of its largest
    coordinate, as the form-factor rays leave their patches."""
    return OFFSET_ULPS * dr.maximum(dr.max(dr.abs(p)), 1e-30) * 1.1920929e-07


def blend_corners(faces, values, kind, tri, uv, active=True):
    """The barycentric blend at ``uv`` (b1, b2) of triangles ``tri`` of the per-vertex
    ``values`` (a Dr.Jit array of type ``kind``) through the flat index buffer ``faces``."""
    out = kind(0.0)
    for k, w in enumerate((1.0 - uv.x - uv.y, uv.x, uv.y)):
        v = dr.gather(mi.UInt32, faces, tri * 3 + k, active)
        out += w * dr.gather(kind, values, v, active)
    return out


class ShadingNormals:
    """The shading normal where a ray meets a patch triangle: the barycentric blend of its
    vertex normals (``Patches.vertex_normals``), as Mitsuba shades a mesh that has them.
    Patches stay flat (form factors and the solve use the triangles' own planes); only
    what Mitsuba evaluates in the shading frame (a BSDF's lobes, the cosine of the light at
    the pixel) takes it. Where a shape has no vertex normals (or they cancel), the normal
    ``n`` the caller gives is kept."""

    def __init__(self, patches: Patches):
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.normals = mi.Vector3f(*patches.vertex_normals.T.astype(np.float32))

    def at(self, tri, uv, n, active=True):
        """The unit shading normal at barycentrics ``uv`` (b1, b2) of triangles ``tri``, on
        the side of the geometric normal ``n`` (a back side's is flipped)."""
        ns = blend_corners(self.faces, self.normals, mi.Vector3f, tri, uv, active)
        length = dr.norm(ns)
        ns = dr.select(dr.dot(ns, n) < 0, -ns, ns) / dr.maximum(length, 1e-30)
        return dr.select(length > 1e-6, ns, n)


def spawn_side(origin, plane, d):
    """The origin of a ray of direction ``d`` from a surface point: ``origin`` is the point
    just in front of the plane of normal ``plane`` (``OFFSET_ULPS`` ulps off it); a ray that
    points behind that plane leaves from just behind it instead, as Mitsuba's ``spawn_ray``
    does. Only a shading normal's hemisphere, tilted past the plane, has such rays: they go
    into the object (or through a sheet), where Mitsuba's path tracer takes them too."""
    off = surface_offset(origin)
    return dr.select(dr.dot(d, plane) < 0, origin - (2.0 * off) * plane, origin)


def kept_rays(buried, count: int, rays: int) -> np.ndarray:
    """(count,) how many of each of ``count`` patches' ``rays`` rays are kept: not buried
    (``TraceScene.buried``, a mask of count * rays, Dr.Jit or numpy; None keeps them all)."""
    if buried is None:
        return np.full(count, rays)
    return rays - np.array(buried, dtype=bool).reshape(count, rays).sum(axis=1)


def shading_normals(patches: Patches) -> ShadingNormals | None:
    """A ``ShadingNormals`` of ``patches``, or None where no shape has vertex normals."""
    return None if patches.vertex_normals is None else ShadingNormals(patches)


class TraceScene:
    """A ``trace_mesh`` scene with what a hit needs: is it a patch, and which side of it."""

    def __init__(self, patches: Patches, origin: np.ndarray, **entries):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.scene = trace_mesh(patches, self.origin, **entries)
        self.patch_shape = patch_shape(self.scene)
        self.sides = PatchSides(patches)
        # Scene shape index -> specular object index (-1 for the patch mesh).
        ids = [s.id() for s in self.scene.shapes()]
        self.specular_index = np.array(
            [int(i.split("_")[1]) if i.startswith("specular_") else -1 for i in ids]
        )
        self.specular = patches.specular
        # Triangles of solids: a ray that first meets one from behind starts buried.
        solid = patches.solid
        self.tri_solid = None if solid is None else mi.Bool(solid[patches.tri_shape])
        # What rays that leave the scene see (envmap, constant, sky emitters).
        self.environments = patches.sources.environments
        # Split BSDFs' coatings (their non-diffuse lobes) reflect what reaches their patches.
        self.glossy = bool(patches.glossy)
        if self.glossy:
            slot = np.full(len(patches.shape_ids), -1)
            slot[[k for k, _ in patches.glossy]] = np.arange(len(patches.glossy))
            self.tri_glossy = mi.Int32(slot[patches.tri_shape].astype(np.int32))
            self.glossy_bsdfs = mi.BSDFPtr([b for _, b in patches.glossy])
            tri = patches.vertices[patches.faces] - self.origin
            self.tri_p0 = mi.Point3f(*tri[:, 0].T.astype(np.float32))
            self.tri_e1 = mi.Vector3f(*(tri[:, 1] - tri[:, 0]).T.astype(np.float32))
            self.tri_e2 = mi.Vector3f(*(tri[:, 2] - tri[:, 0]).T.astype(np.float32))
            self.shading = shading_normals(patches)  # the coatings' shading frames

    def buried(self, tri, front, on_patch):
        """Which rays start buried: they first met the back of a solid's triangle (``tri``,
        ``front`` where ``on_patch``), so their origins lie inside it (``_patches._solids``).
        None where the scene has no solid."""
        if self.tri_solid is None:
            return None
        return on_patch & ~front & dr.gather(mi.Bool, self.tri_solid, tri, on_patch)

    def buried_of(self, out):
        """``buried`` of the first segments of a ``_specular.transport`` result: rays that
        reached a patch side (t > 0) before any specular bounce."""
        return self.buried(out.tri, out.front, (out.t > 0) & (out.bounces == 0))


class Tracer(TraceScene):
    """Dr.Jit state for tracing rays from patches (built once per geometry)."""

    def __init__(self, patches: Patches):
        # Trace in a frame centred on the scene: float32 keeps its precision far from the origin.
        super().__init__(
            patches, 0.5 * (patches.vertices.min(axis=0) + patches.vertices.max(axis=0))
        )
        tri = patches.vertices[patches.faces] - self.origin
        # The point methods (hemicube, ...) look from each patch's (centre) triangle.
        corners = tri[patches.patch_tri]
        self.p0 = mi.Point3f(*corners[:, 0].T.astype(np.float32))
        self.e1 = mi.Vector3f(*(corners[:, 1] - corners[:, 0]).T.astype(np.float32))
        self.e2 = mi.Vector3f(*(corners[:, 2] - corners[:, 0]).T.astype(np.float32))
        self.normal = mi.Normal3f(*patches.normal.T.astype(np.float32))
        # Ray origins leave the patch along its normal by OFFSET_ULPS float32 ulps of the
        # patch's largest coordinate: enough to clear Embree's intersection rounding, small
        # enough for surfaces 1e-5 of their size apart. (Mitsuba's spawn_ray offsets by
        # (1 + max|p|) * 8.9e-5, which passes through such gaps.)
        extent = np.abs(corners).max(axis=(1, 2)).astype(np.float32)
        self.offset = mi.Float(OFFSET_ULPS * np.spacing(np.maximum(extent, 1e-30)))
        self.merged = patches.merged
        if self.merged:
            self._setup_members(patches, tri)

    def _setup_members(self, patches: Patches, tri: np.ndarray):
        """A merged patch's rays start on its triangles, chosen by area, each from its own
        triangle's plane: the per-triangle arrays and each patch's area CDF over them."""
        patch, member = patches.members()
        corners = tri[member]
        self.m_p0 = mi.Point3f(*corners[:, 0].T.astype(np.float32))
        self.m_e1 = mi.Vector3f(*(corners[:, 1] - corners[:, 0]).T.astype(np.float32))
        self.m_e2 = mi.Vector3f(*(corners[:, 2] - corners[:, 0]).T.astype(np.float32))
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        side = patches.patch_side[patch].astype(np.float64)[:, None]
        unit = side * cross / np.linalg.norm(cross, axis=1, keepdims=True)
        self.m_normal = mi.Normal3f(*unit.T.astype(np.float32))
        extent = np.abs(corners).max(axis=(1, 2)).astype(np.float32)
        self.m_offset = mi.Float(OFFSET_ULPS * np.spacing(np.maximum(extent, 1e-30)))
        # Within-patch CDF by area, its last value exactly 1 (float64 sums, then float32).
        area = patches.member_area()
        cum = np.cumsum(area)
        start = patches.patch_start
        base = np.concatenate([[0.0], cum])[start[:-1]][patch]
        cdf = (cum - base) / patches.area[patch]
        last = np.zeros(len(member), dtype=bool)
        last[start[1:] - 1] = True
        cdf[last] = 1.0
        self.m_cdf = mi.Float(cdf.astype(np.float32))
        self.m_patch = mi.UInt32(patch.astype(np.uint32))
        self.m_start = mi.UInt32(start[:-1].astype(np.uint32))
        self.m_count = len(member)

    def _member(self, patch, x):
        """(member, x remapped to [0, 1) within it) of the triangle of ``patch`` that the
        uniform number ``x`` picks by area: one binary search over all members, which are
        sorted by patch, then by the patch's CDF."""

        def before(i):
            p = dr.gather(mi.UInt32, self.m_patch, i)
            return (p < patch) | ((p == patch) & (dr.gather(mi.Float, self.m_cdf, i) <= x))

        m = dr.binary_search(0, self.m_count - 1, before)
        hi = dr.gather(mi.Float, self.m_cdf, m)
        first = m == dr.gather(mi.UInt32, self.m_start, patch)
        lo = dr.select(first, 0.0, dr.gather(mi.Float, self.m_cdf, m - 1, ~first))
        return m, dr.clip((x - lo) / dr.maximum(hi - lo, 1e-30), 0.0, 0.99999994)

    def rays(self, first: int, count: int, rays: int, seed: int, *, normals: bool = False):
        """Rays of patches [first, first + count): stratified points and cosine directions;
        with ``normals``, (rays, the normal at each origin)."""
        idx = dr.arange(mi.UInt32, count * rays)
        # Opaque scalars: one compiled kernel serves every chunk and seed (a literal would be
        # baked into the kernel source and force a recompilation per chunk).
        if not isinstance(first, mi.UInt32):
            first = dr.opaque(mi.UInt32, first)
        patch = first + idx // rays
        k = idx % rays
        key = patch * 4
        seed_v = dr.opaque(mi.UInt32, seed)
        r = [mi.sample_tea_float32(key + c, seed_v, 4) for c in range(4)]
        perm_seed = mi.sample_tea_32(patch, seed_v ^ 0x9E3779B9, 4)[0]
        inv = 1.0 / rays
        # Position: rotated Hammersley point, warped onto the triangle (uniform in area).
        x1 = _frac((mi.Float(k) + 0.5) * inv + r[0])
        y1 = _frac(_radical_inverse(k) + r[1])
        if self.merged:  # x1 picks the triangle, then places the point on it
            m, x1 = self._member(patch, x1)
            p0 = dr.gather(mi.Point3f, self.m_p0, m)
            e1 = dr.gather(mi.Vector3f, self.m_e1, m)
            e2 = dr.gather(mi.Vector3f, self.m_e2, m)
            n = dr.gather(mi.Normal3f, self.m_normal, m)
            offset = dr.gather(mi.Float, self.m_offset, m)
        else:
            p0 = dr.gather(mi.Point3f, self.p0, patch)
            e1 = dr.gather(mi.Vector3f, self.e1, patch)
            e2 = dr.gather(mi.Vector3f, self.e2, patch)
            n = dr.gather(mi.Normal3f, self.normal, patch)
            offset = dr.gather(mi.Float, self.offset, patch)
        t = dr.sqrt(1.0 - x1)
        b1, b2 = 1.0 - t, t * y1
        # Direction: a second rotated Hammersley set, paired by a per-patch permutation.
        k2 = mi.permute_kensler(k, rays, perm_seed)
        x2 = _frac((mi.Float(k2) + 0.5) * inv + r[2])
        y2 = _frac(_radical_inverse(k2) + r[3])
        local = mi.warp.square_to_cosine_hemisphere(mi.Point2f(x2, y2))
        d = mi.Frame3f(n).to_world(local)
        p = nudge_inward(p0 + b1 * e1 + b2 * e2, p0, e1, e2, offset)
        ray = mi.Ray3f(p + offset * n, d)
        return (ray, n) if normals else ray

    def first_hit(self, ray, *, details: bool = False):
        """Patch whose front the ray hits first; -1 for a miss or the back of a one-sided shape.
        With ``details``, (that, the triangle and barycentrics hit, ``TraceScene.buried``).

        A ray that misses everything is traced once more with its direction turned by
        ``SEAM_TURN`` radians: Embree (built without its robust flag) lets about one ray in
        10^6 slip through the seam of two triangles that share an edge, which a closed scene
        of reflectance 0.9999 turns into a 1% loss of B; the turned ray hits, while a ray
        that truly leaves the scene still leaves it (up to rays grazing an edge within the
        turn, which either way are a valid sample)."""
        hit = self.scene.ray_intersect_preliminary(ray, coherent=False)
        miss = ~hit.is_valid()
        turned = mi.Ray3f(ray.o, dr.normalize(ray.d + SEAM_TURN * _orthogonal(ray.d)))
        again = self.scene.ray_intersect_preliminary(turned, coherent=False, active=miss)
        use = miss & again.is_valid()
        shape = dr.select(use, again.shape, hit.shape)
        prim = dr.select(use, again.prim_index, hit.prim_index)
        on_patch = (hit.is_valid() | use) & (shape == self.patch_shape)
        prim = dr.select(on_patch, prim, 0)
        front, j = self.sides.patch(ray.d, prim)
        j = dr.select(on_patch, j, -1)
        if not details:
            return j
        uv = dr.select(use, again.prim_uv, hit.prim_uv)
        return j, prim, uv, self.buried(prim, front, on_patch)
