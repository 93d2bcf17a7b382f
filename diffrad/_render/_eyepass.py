"""The eye pass of two-pass rendering: ray tracing on top of the radiosity solution.

The pass traces a *derived scene*: every diffuse surface is its patches, which emit their
radiosity (B / pi) and reflect nothing, while specular objects keep their own BSDFs. An eye
ray is followed through mirrors and glass by sampling their BSDFs (``_specular.transport``)
until it reaches a diffuse patch, so paths through glass and mirrors end on radiosity.

Two integrators trace it. ``eye_pass_integrator`` (the default) follows the chain by BSDF
sampling alone: at smooth mirrors and glass that is what Mitsuba's path tracer does too, and
the derived scene never has to be built. ``DerivedScene`` builds it for Mitsuba's own
``path`` integrator (``eye_pass="mitsuba"``), which adds next-event estimation and MIS at
rough and glossy objects. Its patches emit through a ``bitmap`` radiance texture: each
triangle owns a 2 x 2 texel block whose bilinear interpolation is exactly the barycentric
(Gouraud) one (the fourth texel is v10 + v01 - v00), or one constant block (flat). A
per-vertex ``mesh_attribute`` radiance would be simpler, but Mitsuba 3.9 evaluates it at the
wrong place when the emitter is sampled (measured 2-7x off against BSDF sampling alone on a
two-quad probe), while a texture is looked up by uv, which emitter sampling does get right.
On meshes that hold textured shapes that bitmap is wrapped in ``_texture``'s detail texture,
which recovers the triangle and barycentrics from the uv and shows B(x) exactly.

**Final gather** (``final_gather=N``): at the first diffuse hit x of an eye path, instead of
showing the patch's value, B(x) = E_i + rho_i H(x) is computed at x from N cosine-weighted
rays that gather the radiosity solution. The emitted part of radiosity is taken by
next-event estimation (N shadow rays to points on emissive patches, chosen by power) and the
reflected part B - E by the gather rays; a gather ray that reaches an emitter through a
mirror or glass adds its full B, which the shadow rays cannot reach. Each part is counted
once, so H(x) is unbiased given B, and the blotches of noisy form factors average out. On
textured shapes the gather point takes rho(x) and E(x), the points that gather rays and
shadow rays reach their B(y) and E(y) (``_texture``).

**Coatings** of split BSDFs (a rough plastic's gloss): diffrad's pass shows a split patch's
diffuse lobe with its angular shape g(mu) (``_gloss.diffuse_shape``, as the derived scene's
radiance texture does) and continues the eye path off the coating by sampling its non-diffuse
lobes (``_specular.coating_rays``, up to ``COATING_BOUNCES`` reflections): what the coating
reflects is the patch view (B / pi times g) of the patch reached, or the sky; the full B,
even where the eye pass draws emitters' light at the pixel (``_pixel_direct``), which a
blurred reflection does not need drawn again. Gather rays that reach a split patch also
continue off its coating once and take the full B there (the shadow rays only cover the
direct path). With it the final gather serves scenes with rough plastic floors too.

**Shading normals**: where a mesh has vertex normals, the lobes, the light drawn at the
pixel, the gather's hemisphere and g(mu) use the interpolated normal, as Mitsuba's path
tracer does (``_formfactors._tracing.ShadingNormals``); the patches stay flat. A split
lobe is rho_d / pi g(mu_i) g(mu_o), so light arriving at a split patch's point (gather rays,
drawn lights) is weighted by g of its direction too (``_light_shape``).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._lobes import LobeShapes
from .._formfactors._specular import (
    COATING_BOUNCES,
    DEFAULT_MAX_BOUNCES,
    coating_rays,
    transport,
)
from .._formfactors._tracing import (
    TraceScene,
    _frac,
    _radical_inverse,
    spawn_side,
    specular_shapes,
)
from .._patches._mesh import Patches
from ._gloss import diffuse_shape, directional_radiance, non_diffuse
from ._pixel_direct import PixelDirect, shown_radiosity
from ._shading import PatchShading, SurfacePoints, environment_radiance, vertex_radiosity
from ._texture import TextureDetail, detail_radiance

_INTEGRATORS: dict[str, type] = {}
# The back sides of two-sided patches are a second emitter mesh (area lights emit from the
# front only), moved off the front one by this many float32 ulps of the scene's extent so
# that a ray from either side meets its own side first.
BACK_OFFSET_ULPS = 256.0
# A gather ray that reaches patch j closer than this many patch sizes (sqrt A_j) takes the
# drawn emitters' light at the point it reached (one more sample, as at the pixel) instead
# of patch j's mean rho_j H_j. Next to a contact or a shadow line j's mean is not what the
# gather point sees: the living room's window rails, 8 mm above a sill whose sky-lit patch
# filled half their hemisphere, showed 20-60% bright. There (1024 spp, 1-ray gather) 2
# gives a relative MSE of 8.95e-3 for 9.74e-3 without, in 8% more render time; every
# gather ray would add its noise far from the point for nothing (1.02e-2). (Its sky takes the
# pixel's RIS candidates: 1 instead of 4 costs as much and gives 8.04e-3 for 7.90e-3.)
NEAR_GATHER = 2.0


def _corner_normals(patches: Patches, faces: np.ndarray) -> np.ndarray | None:
    """(T, 3, 3) shading normals at the corners of triangles ``faces`` (front winding), the
    triangle's own normal where its shape has none; None where no shape has any."""
    vn = patches.vertex_normals
    if vn is None:
        return None
    tri = patches.vertices[faces]
    own = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    own /= np.maximum(np.linalg.norm(own, axis=1, keepdims=True), 1e-300)
    corner = vn[faces]
    missing = np.linalg.norm(corner, axis=2) < 1e-6
    return np.where(missing[..., None], own[:, None, :], corner)


def _blocks(t: int):
    """The texel layout of ``t`` triangles: triangle k owns the 2 x 2 block at column
    k % cols, row k // cols (module docstring); (cols, rows, its blocks' x, y)."""
    cols = max(1, math.ceil(math.sqrt(t)))
    k = np.arange(t)
    return cols, math.ceil(t / cols), 2 * (k % cols), 2 * (k // cols)


def _texel_image(texels_v: np.ndarray) -> np.ndarray:
    """The bitmap (H, W, 3) of per-vertex radiance ``texels_v`` (T, 3, 3) (``_blocks``)."""
    cols, rows, bx, by = _blocks(len(texels_v))
    img = np.zeros((2 * rows, 2 * cols, 3), dtype=np.float32)
    v00, v10, v01 = texels_v[:, 0], texels_v[:, 1], texels_v[:, 2]
    img[by, bx] = v00
    img[by, bx + 1] = v10
    img[by + 1, bx] = v01
    img[by + 1, bx + 1] = v10 + v01 - v00  # makes the bilinear patch the linear one
    return img


def _emitter_mesh(name, v, f, texels_v, bsdf=None, table=None, detail=None, normals=None):
    """A mesh emitting the per-vertex radiance ``texels_v`` (T, 3, 3) of its triangles through
    a bitmap texture of 2 x 2 texel blocks (module docstring), and that bitmap; black diffuse
    unless ``bsdf`` (the non-diffuse part of a split BSDF) is given, with ``table`` the
    angular shape of its diffuse lobe (``_gloss.directional_radiance``). ``detail`` =
    (TextureDetail, patches, patch triangle of each triangle, back side) multiplies in the
    texture detail. ``normals`` (T, 3, 3): the corners' shading normals, which Mitsuba then
    shades the BSDF with."""
    t = len(f)
    cols, rows, bx, by = _blocks(t)
    width, height = 2 * cols, 2 * rows
    corners = np.array([[0, 0], [1, 0], [0, 1]], dtype=np.float64)
    uv = np.empty((t, 3, 2))
    uv[..., 0] = (bx[:, None] + corners[None, :, 0] + 0.5) / width
    uv[..., 1] = (by[:, None] + corners[None, :, 1] + 0.5) / height
    # Mitsuba's bitmap puts row 0 at v = 0 (no flip for a raw TensorXf).
    props = mi.Properties()
    props["bsdf"] = bsdf or mi.load_dict({"type": "diffuse", "reflectance": 0.0})  # black
    bitmap = mi.load_dict(
        {
            "type": "bitmap",
            "data": mi.TensorXf(_texel_image(texels_v)),
            "raw": True,
            "filter_type": "bilinear",
            "wrap_mode": "clamp",
        }
    )
    radiance = bitmap
    if detail is not None:
        radiance = detail_radiance(radiance, *detail[:3], cols=cols, rows=rows, back=detail[3])
    if table is not None:
        radiance = directional_radiance(radiance, table)
    props["emitter"] = mi.load_dict({"type": "area", "radiance": radiance})
    mesh = mi.Mesh(name, 3 * t, t, props, has_vertex_normals=normals is not None,
                   has_vertex_texcoords=True)  # fmt: skip
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v[f].reshape(-1, 3).astype(np.float32).ravel())
    if normals is not None:
        params["vertex_normals"] = mi.Float(normals.reshape(-1).astype(np.float32))
    params["faces"] = mi.UInt32(np.arange(3 * t, dtype=np.uint32))
    params["vertex_texcoords"] = mi.Float(uv.reshape(-1, 2).astype(np.float32).ravel())
    params.update()
    return mesh, bitmap


def _mesh_groups(patches: Patches) -> list[tuple]:
    """(BSDF or None, g table or None, triangle mask) of each emitter mesh of the derived
    scene: one for the unsplit patches, one per distinct split BSDF (the non-diffuse lobes it
    keeps) and whether its shapes emit (an area light emits uniformly: flat g). Per distinct
    BSDF, not per shape: Dr.Jit traces a virtual call for every registered instance of its
    domain, so the staircase's 337 split shapes (6 BSDFs) as 674 emitter meshes, each with
    its own textures and BSDF, made its kernel minutes to trace and compile."""
    emits = np.bincount(patches.shape, patches.emission.sum(axis=1), len(patches.shape_ids)) > 0
    split = [k for k, _ in patches.glossy]
    groups = [(None, None, ~np.isin(patches.tri_shape, split))]
    keys: dict[tuple, list[int]] = {}
    bsdfs = {}
    for k, b in patches.glossy:
        key = (id(b), bool(emits[k]))
        keys.setdefault(key, []).append(k)
        bsdfs[key] = b
    for key, shapes in keys.items():
        b = bsdfs[key]
        table = None if key[1] else diffuse_shape(b)
        groups.append((non_diffuse(b), table, np.isin(patches.tri_shape, shapes)))
    return groups


def _corner_values(patches: Patches, radiosity: np.ndarray, smooth: bool):
    """(T, 3, 3) the radiance B / pi at the corners of every triangle's front and back."""
    radiosity = np.asarray(radiosity, dtype=np.float64)
    faces = patches.faces
    if smooth:
        vert = vertex_radiosity(patches, radiosity) / math.pi  # (2V, 3): front, then back
        return vert[faces], vert[faces + len(patches.vertices)]
    flat = radiosity / math.pi
    front = np.repeat(flat[patches.tri_front][:, None], 3, axis=1)
    back = np.repeat(flat[np.maximum(patches.tri_back, 0)][:, None], 3, axis=1)
    return front, back


class DerivedScene:
    """The derived scene as a Mitsuba scene (``scene``, world frame): every diffuse patch side
    emits its radiosity B / pi and reflects nothing; specular objects keep their BSDFs.
    Meshes holding textured shapes emit B(x) / pi with the texture detail at x
    (``_texture``), exactly: their radiance texture recovers the patch triangle and
    barycentrics from the hit's uv.

    ``show(B)`` writes another B into the emitter meshes' bitmaps in place: the same scene,
    and so the same Dr.Jit kernels, serve every B of an error estimate's draws (a scene built
    per B compiled its kernels again, and traced the old scenes' instances beside its own)."""

    def __init__(self, patches: Patches, radiosity: np.ndarray, sensor, *, smooth: bool = True):
        self.patches, self.smooth = patches, smooth
        faces = patches.faces
        front_vals, back_vals = _corner_values(patches, radiosity, smooth)
        groups = _mesh_groups(patches)
        texture = TextureDetail(patches)
        textured = np.isin(patches.tri_shape, [k for k, _, _ in patches.textures])

        def detail(sel, back):
            if not textured[sel].any():
                return None
            return texture, patches, np.flatnonzero(sel), back

        corner_n = _corner_normals(patches, faces)

        def normals(sel, back):
            if corner_n is None:
                return None
            return -corner_n[sel][:, ::-1] if back else corner_n[sel]

        black = mi.load_dict({"type": "diffuse", "reflectance": 0.0})  # one, for every group
        entries = {}
        # (bitmap, triangle mask, back side) of each emitter mesh: what ``show`` rewrites.
        self._bitmaps: list[tuple] = []
        for g, (bsdf, table, tris) in enumerate(groups):
            if tris.any():
                name = f"patches_{g}"
                entries[name], bitmap = _emitter_mesh(
                    name, patches.vertices, faces[tris], front_vals[tris], bsdf or black, table,
                    detail(tris, False), normals(tris, False),
                )  # fmt: skip
                self._bitmaps.append((bitmap, tris, False))
        two = patches.tri_back >= 0
        if two.any():
            tri = patches.vertices[faces]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            normal_v = np.zeros_like(patches.vertices)
            for c in range(3):  # vertex normals of the two-sided triangles
                np.add.at(normal_v, faces[two, c], n[two])
            normal_v /= np.maximum(np.linalg.norm(normal_v, axis=1, keepdims=True), 1e-300)
            extent = float(np.abs(patches.vertices).max())
            shift = BACK_OFFSET_ULPS * float(np.spacing(np.float32(extent)))
            back_v = patches.vertices - shift * normal_v
            # Reversed winding: the back side's front, so the area light emits from it.
            for g, (bsdf, table, tris) in enumerate(groups):
                sel = two & tris
                if sel.any():
                    name = f"patches_back_{g}"
                    entries[name], bitmap = _emitter_mesh(
                        name, back_v, faces[sel][:, ::-1], back_vals[sel][:, ::-1],
                        bsdf or black, table, detail(sel, True), normals(sel, True),
                    )  # fmt: skip
                    self._bitmaps.append((bitmap, sel, True))
        entries.update(specular_shapes(patches.specular, np.zeros(3)))
        # The other emitters light rough and glossy objects and are seen through them.
        entries.update({f"light_{k}": e for k, e in enumerate(patches.lights)})
        self.scene = mi.load_dict({"type": "scene", **entries, "sensor": sensor})
        self.shown = radiosity

    def show(self, radiosity: np.ndarray) -> None:
        """Make the scene emit ``radiosity`` (nothing to do where it already does)."""
        if radiosity is self.shown:
            return
        front, back = _corner_values(self.patches, radiosity, self.smooth)
        for bitmap, sel, is_back in self._bitmaps:
            img = _texel_image(back[sel][:, ::-1] if is_back else front[sel])
            params = mi.traverse(bitmap)
            params["data"] = mi.TensorXf(img)
            params.update()
        self.shown = radiosity


def check_eye_pass(eye_pass: str, final_gather: int) -> None:
    if eye_pass not in ("auto", "diffrad", "mitsuba"):
        raise DiffradError(f"--eye-pass {eye_pass!r}: choose auto, diffrad or mitsuba")
    if eye_pass == "mitsuba" and final_gather:
        raise DiffradError("--final-gather is diffrad's own eye pass: drop --eye-pass mitsuba")


def lit_by_sky_only(patches: Patches) -> bool:
    """No area light (emitting patch) and no emitter but environments: the light is what
    rays that leave the scene see, which next-event estimation by the sky's luminance mostly
    misses behind windows (its samples end on the walls)."""
    no_area = not bool(np.any(patches.emission > 0))
    return no_area and len(patches.sources.environments) == len(patches.lights)


def choose_eye_pass(patches: Patches, eye_pass: str, final_gather: int) -> str:
    """``auto``: Mitsuba's path tracer when a specular object has a rough or glossy lobe or a
    split BSDF a coating (where next-event estimation pays) and no final gather is asked for,
    else diffrad's. Coatings in a scene lit by the sky alone go to diffrad's pass, which
    traces them by sampling as well: on the living room (sky through windows, which
    Mitsuba's shadow rays to the sky mostly miss) the two agree per shape within 0.5% and
    diffrad's pass takes about a third of the time per sample (docs/benchmarks/real_scene.md)."""
    check_eye_pass(eye_pass, final_gather)
    if eye_pass != "auto":
        return eye_pass
    lobes = int(mi.BSDFFlags.Glossy | mi.BSDFFlags.Diffuse)
    rough = any(int(s.bsdf.flags()) & lobes for s in patches.specular)
    if final_gather or not (rough or patches.glossy):
        return "diffrad"
    return "diffrad" if patches.glossy and lit_by_sky_only(patches) else "mitsuba"


def eye_pass_integrator(
    trace: TraceScene,
    patches: Patches,
    radiosity: np.ndarray,
    *,
    smooth: bool = True,
    final_gather: int = 0,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    drawn=(),
):
    """A Mitsuba integrator for the eye pass over ``trace`` (built in the sensor's frame);
    ``drawn``: the emitters (indices into ``patches.lights``) whose direct light it draws at
    each patch it shows (``_pixel_direct``)."""
    if not (isinstance(final_gather, int) and not isinstance(final_gather, bool)):
        raise DiffradError(f"--final-gather {final_gather}: must be a non-negative integer")
    if final_gather < 0:
        raise DiffradError(f"--final-gather {final_gather}: must be a non-negative integer")
    variant = mi.variant()
    if variant not in _INTEGRATORS:
        _INTEGRATORS[variant] = _define_integrator()
    return _INTEGRATORS[variant](
        trace, patches, radiosity, smooth=smooth, final_gather=final_gather,
        max_bounces=max_bounces, drawn=drawn,
    )  # fmt: skip


def eye_rng(sampler, width: int, active=True):
    """The eye pass's random stream per camera sample: one draw of the camera's sampler
    seeds it (``_camera`` replays this exactly to build P)."""
    seed = mi.UInt64(mi.UInt32(sampler.next_1d(active) * 4294967296.0))
    return mi.PCG32(width, initstate=seed, initseq=seed ^ 0x5851F42D4C957F2D)


def _color(a: np.ndarray):
    return mi.Color3f(*np.asarray(a, dtype=np.float64).T.astype(np.float32))


def _define_integrator() -> type:
    class EyePassIntegrator(mi.SamplingIntegrator):
        def __init__(self, trace, patches, radiosity, *, smooth, final_gather, max_bounces,
                     drawn):  # fmt: skip
            super().__init__(mi.Properties())
            self.trace = trace
            self.gather = final_gather
            self.max_bounces = max_bounces
            lights = list(drawn)
            self.shading = PatchShading(patches, shown_radiosity(patches, radiosity, lights),
                                        smooth=smooth)  # fmt: skip
            self.direct_light = None  # emitters drawn at the pixel (``_pixel_direct``)
            if lights:
                self.direct_light = PixelDirect(patches, trace.scene, self.shading.detail,
                                                lights, trace.origin)  # fmt: skip
            self.environments = patches.sources.environments
            radiosity = np.asarray(radiosity, dtype=np.float64)
            # What coatings reflect: the full B per patch (the drawn emitters' light not drawn
            # again at each coating hit, which cost a quarter of the living room's render for
            # a change in its relative MSE of 5e-5: coating reflections are blurred anyway).
            self.reflection = self.shading
            if lights:
                self.reflection = PatchShading(patches, radiosity, smooth=smooth,
                                               detail=self.shading.detail)  # fmt: skip
            self.coated = trace.glossy
            if self.coated:
                # g(mu) of each split shape's diffuse lobe, flat where it emits (as the
                # derived scene's radiance texture is).
                self.lobes = LobeShapes(patches, flat_emitters=True)
            if final_gather:
                self._setup_gather(patches, radiosity)

        def _g(self, tri, uv, d, active):
            """g(mu) where a ray of direction ``d`` reaches triangle ``tri`` at barycentrics
            ``uv``, mu against the shading normal: 1 off split shapes (interpolated in mu as
            ``_gloss``'s radiance texture does)."""
            return self._lobe_at(tri, uv, active)(d)

        def _lobe_at(self, tri, uv, active):
            """d -> g(mu) at barycentrics ``uv`` of triangles ``tri``: the normal found once,
            for every direction asked of it (``_g``, ``_light_shape``)."""
            return self.lobes.seen(self.trace, tri, uv, active)

        def _seen(self, hit, active, drng):
            """The patch view where ``hit`` reaches a patch: B / pi (flat or Gouraud), with
            the emitters' direct light drawn there when it is per pixel."""
            L = self.shading.radiance(hit.tri, hit.uv, hit.front, hit.patch, active)
            if self.direct_light is not None:
                L += self.direct_light.radiance(hit.tri, hit.uv, hit.front, hit.patch, drng,
                                                active, self._light_shape(hit, active))  # fmt: skip
            return L

        def _light_shape(self, hit, active):
            """g(mu) of the light's direction at ``hit``, where light arriving there is drawn
            (pixel direct light, gather rays): a split BSDF's diffuse lobe is
            rho_d / pi g(mu_i) g(mu_o) (it is reciprocal and, for Mitsuba's plastics,
            separable), so light from grazing directions enters it less; the patches assume
            their light uniform (rho_d is the lobe's mean albedo). None off split shapes."""
            return self._lobe_at(hit.tri, hit.uv, active) if self.coated else None

        def _coating(self, hit, active):
            """Radiance the coating of a split patch reached by ``hit`` reflects (per unit
            throughput of the chain to it): up to COATING_BOUNCES reflections, each ending on
            the patch view (the full B / pi, times g) of the patch reached, or on the sky."""
            L = dr.zeros(mi.Color3f, dr.width(hit.patch))
            throughput = dr.full(mi.Color3f, 1.0, dr.width(hit.patch))
            out = hit
            for _ in range(COATING_BOUNCES):
                ray, w, active, rng = coating_rays(self.trace, out, active)
                throughput = throughput * w
                out = transport(self.trace, ray, rng, self.max_bounces, active)
                reached = active & (out.patch >= 0)
                seen = self.reflection.radiance(out.tri, out.uv, out.front, out.patch, reached)
                seen *= self._g(out.tri, out.uv, out.ray.d, reached)
                L += dr.select(reached, throughput * out.weight * seen, 0.0)
                if self.environments:
                    sky = environment_radiance(self.environments, out.ray.d, active & out.escaped)
                    L += throughput * out.throughput * sky
                throughput = throughput * out.throughput
                active = reached
            return L, out.rng

        def _setup_gather(self, patches, radiosity):
            e = patches.emission
            self.emission = _color(e)
            self.reflected = _color(radiosity - e)  # what gather rays take; NEE takes E
            self.rho = _color(patches.reflectance)
            self.size = mi.Float(np.sqrt(patches.area).astype(np.float32))  # NEAR_GATHER's
            self.detail = self.shading.detail
            # Light of the non-area emitters (and the sky), per patch: gather rays that leave
            # the scene take nothing, since this already holds it.
            direct = patches.irradiance if patches.irradiance is not None else np.zeros_like(e)
            self.direct = _color(direct)
            self.points = SurfacePoints(patches, self.trace.origin)
            # Lights are the triangles of emitting patches (a merged patch's E is uniform over
            # its triangles), each with its own area and normal.
            member_patch, member_tri = patches.members()
            member_area = patches.member_area()
            power = member_area * e[member_patch].mean(axis=1)
            self.has_lights = bool(power.sum() > 0)
            if self.has_lights:
                lights = np.flatnonzero(power > 0)
                self.lights = mi.UInt32(member_patch[lights].astype(np.uint32))
                self.light_tri = mi.UInt32(member_tri[lights].astype(np.uint32))
                self.light_dist = mi.DiscreteDistribution(
                    mi.Float((power[lights] / power.sum()).astype(np.float32))
                )
                # Area / probability of each light: turns a point sample into irradiance.
                self.light_scale = mi.Float(
                    (member_area[lights] * power.sum() / power[lights]).astype(np.float32)
                )
                corners = patches.vertices[patches.faces[member_tri[lights]]]
                corners -= self.trace.origin
                self.l0 = mi.Point3f(*corners[:, 0].T.astype(np.float32))
                self.l1 = mi.Vector3f(*(corners[:, 1] - corners[:, 0]).T.astype(np.float32))
                self.l2 = mi.Vector3f(*(corners[:, 2] - corners[:, 0]).T.astype(np.float32))
                normal = patches.normal[member_patch[lights]]
                if patches.merged:  # each triangle's own side normal
                    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
                    side = patches.patch_side[member_patch[lights]][:, None]
                    normal = side * cross / np.linalg.norm(cross, axis=1, keepdims=True)
                self.light_normal = mi.Vector3f(*normal.T.astype(np.float32))

        def _final_gather(self, hit, shown, rng, drng=None):
            """L = (E_i + rho_i H(x)) / pi at the hit point x of patch i."""
            i = mi.UInt32(dr.maximum(hit.patch, 0))
            origin, plane = self.points.at(hit.tri, hit.uv, hit.front, shown)
            n = self.points.shading(hit.tri, hit.uv, plane, shown)
            b1, b2 = hit.uv.x, hit.uv.y
            frame = mi.Frame3f(n)
            count = self.gather
            inv = 1.0 / count
            r = [rng.next_float32(shown) for _ in range(3)]
            shape = self._light_shape(hit, shown)

            def body(k, acc, rng):
                # Directions: a Hammersley set rotated per eye sample (stratified gathers).
                u = mi.Point2f(_frac((mi.Float(k) + 0.5) * inv + r[0]),
                               _frac(_radical_inverse(k) + r[1]))  # fmt: skip
                d = frame.to_world(mi.warp.square_to_cosine_hemisphere(u))
                o = spawn_side(origin, plane, d)
                g = transport(self.trace, mi.Ray3f(o, d), rng, self.max_bounces, shown)
                rng = g.rng
                j = mi.UInt32(dr.maximum(g.patch, 0))
                reached = shown & (g.patch >= 0)
                w = g.weight if shape is None else g.weight * shape(d)
                value = dr.gather(mi.Color3f, self.reflected, j, reached)
                if self.direct_light is not None:  # near the gather point: H at y, not H_j
                    size = dr.gather(mi.Float, self.size, j, reached)
                    near = reached & (g.t < NEAR_GATHER * size)
                    rho_j = dr.gather(mi.Color3f, self.rho, j, near)
                    h_j = dr.gather(mi.Color3f, self.direct_light.h, j, near)
                    f = self.direct_light.irradiance(g.tri, g.uv, g.front, g.patch, rng, near,
                                                     self._light_shape(g, near))  # fmt: skip
                    value += dr.select(near, rho_j * (f - h_j), 0.0)
                seen = dr.select(
                    g.bounces > 0, dr.gather(mi.Color3f, self.emission, j, reached), 0.0
                )
                if self.detail.enabled:  # B(y) - E_j of the texture at the point reached
                    ry, ey = self.detail.ratios(g.tri, g.uv.x, g.uv.y, g.patch, reached)
                    value, seen = ry * value, ey * seen
                if self.coated:  # a split patch's lobe leaves towards the point with g(mu)
                    value *= self._g(g.tri, g.uv, g.ray.d, reached)  # (after any mirror)
                acc += w * (value + seen)
                if self.coated:  # off a split patch's coating: the full B where it lands
                    ray2, w2, on, rng = coating_rays(self.trace, g, reached)
                    c = transport(self.trace, ray2, rng, self.max_bounces, on)
                    rng = c.rng
                    j2 = mi.UInt32(dr.maximum(c.patch, 0))
                    on &= c.patch >= 0
                    reflected = dr.gather(mi.Color3f, self.reflected, j2, on)
                    emitted = dr.gather(mi.Color3f, self.emission, j2, on)
                    if self.detail.enabled:
                        ry, ey = self.detail.ratios(c.tri, c.uv.x, c.uv.y, c.patch, on)
                        reflected, emitted = ry * reflected, ey * emitted
                    acc += dr.select(on, w * w2 * c.weight * (reflected + emitted), 0.0)
                if self.has_lights:
                    acc += self._direct(origin, n, plane, k, r[2], inv, rng, shown, shape)
                return k + 1, acc, rng

            _, acc, rng = dr.while_loop(
                (mi.UInt32(0), dr.zeros(mi.Color3f, dr.width(origin)), rng),
                lambda k, acc, rng: k < count,
                body,
                label="diffrad_final_gather",
            )
            e = dr.gather(mi.Color3f, self.emission, i, shown)
            rho = dr.gather(mi.Color3f, self.rho, i, shown)
            if self.detail.enabled:  # rho(x) and E(x) at the gather point
                rx, ex = self.detail.ratios(hit.tri, b1, b2, hit.patch, shown)
                rho, e = rx * rho, ex * e
            direct = dr.gather(mi.Color3f, self.direct, i, shown)
            if self.direct_light is not None:  # f(x) of the drawn emitters for their H_i
                direct -= dr.gather(mi.Color3f, self.direct_light.h, i, shown)
                direct += self.direct_light.irradiance(hit.tri, hit.uv, hit.front, hit.patch,
                                                       drng, shown, shape=shape)  # fmt: skip
            return (e + rho * (acc * inv + direct)) * (1.0 / math.pi), rng

        def _direct(self, origin, n, plane, k, r, inv, rng, active, shape=None):
            """Irradiance at ``origin`` from one point on an emissive patch (one shadow ray);
            ``n`` the shading normal, ``plane`` the surface's own, ``shape`` as
            ``_light_shape``'s."""
            u = _frac((mi.Float(k) + 0.5) * inv + r)  # stratified choice of the light
            idx = self.light_dist.sample(u, active)
            light = dr.gather(mi.UInt32, self.lights, idx, active)
            s = mi.Point2f(rng.next_float32(active), rng.next_float32(active))
            b = mi.warp.square_to_uniform_triangle(s)  # barycentrics (b1, b2), uniform in area
            y = (dr.gather(mi.Point3f, self.l0, idx, active)
                 + b.x * dr.gather(mi.Vector3f, self.l1, idx, active)
                 + b.y * dr.gather(mi.Vector3f, self.l2, idx, active))  # fmt: skip
            ny = dr.gather(mi.Vector3f, self.light_normal, idx, active)
            to = y - origin
            dist2 = dr.squared_norm(to)
            dist = dr.sqrt(dist2)
            d = to / dist
            cos_x = dr.dot(n, d)
            cos_y = -dr.dot(ny, d)
            ok = active & (cos_x > 0) & (cos_y > 0)
            shadow = mi.Ray3f(mi.Ray3f(spawn_side(origin, plane, d), d), dist * (1.0 - 1e-4))
            ok &= ~self.trace.scene.ray_test(shadow, ok)
            e = dr.gather(mi.Color3f, self.emission, light, ok)
            if self.detail.enabled:  # E(y) of a textured emitter at the point sampled
                tri = dr.gather(mi.UInt32, self.light_tri, idx, ok)
                e *= self.detail.ratios(tri, b.x, b.y, mi.Int32(light), ok)[1]
            scale = dr.gather(mi.Float, self.light_scale, idx, ok)
            g = cos_x * cos_y / dr.maximum(dist2, 1e-30) * scale * (1.0 / math.pi)
            if shape is not None:
                g *= shape(d)
            return dr.select(ok, e * g, 0.0)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            rng = eye_rng(sampler, dr.width(ray.d), active)
            # The direct light's own stream: the eye path's stays as ``_camera`` replays it.
            drng = None if self.direct_light is None else eye_rng(sampler, dr.width(ray.d), active)
            hit = transport(self.trace, ray, rng, self.max_bounces, active)
            shown = active & (hit.patch >= 0)
            if self.gather:
                L, rng = self._final_gather(hit, shown, hit.rng, drng)
            else:
                L = self._seen(hit, shown, drng)
                rng = hit.rng
            if self.coated:  # a split patch: its diffuse lobe's angular shape, and its coating
                L *= self._g(hit.tri, hit.uv, hit.ray.d, shown)
                coat, _ = self._coating(hit._replace(rng=rng), shown)
                L += coat
            L = dr.select(shown, hit.weight * L, 0.0)
            if self.environments:  # eye paths that leave the scene see the sky
                sky = environment_radiance(self.environments, hit.ray.d, active & hit.escaped)
                L += hit.throughput * sky
            return L, shown | ~active | bool(self.environments), []

    return EyePassIntegrator
