"""Texture detail inside a patch: what a textured surface shows at a point x.

A patch holds one radiosity B_i; its E_i and rho_i are the means of the shape's emission and
reflectance textures over the patch (``_patches._mesh``, ``TEXTURE_SAMPLES`` points). Every
display path (plain view, both eye passes, final gather, camera weights) shows at a point x of
patch i

    B(x) = E(x) + r(x) (B - E_i),   r(x) = rho(x) / rho_i,   E(x) = e(x) E_i,
    e(x) = L_e(x) / L_e,i,

with B the shown radiosity (flat, or Gouraud-interpolated), rho(x) the BSDF's own
``eval_diffuse_reflectance`` at x and L_e(x) the emitter's radiance at x, each over its mean
on the patch (the same points that gave rho_i and E_i), per RGB channel. The ratios, rather
than rho(x) and E(x) themselves, carry the detail, so that a fitted or relit patch (new rho_i,
E_i) keeps its texture. For a split BSDF rho_i is its diffuse lobe's albedo and r(x) the ratio
of its diffuse reflectance texture: exact where the lobe's albedo is linear in that
reflectance (Mitsuba's plastics with ``nonlinear=false``, the default).

Evaluated as r B + (e - r) E_i (one rounding on a patch that does not emit), it is B itself
where r = e = 1 exactly. A shape whose textures are constant is not in ``Patches.textures``
and never evaluated: it renders bit for bit as without texture detail, and so does a patch
whose texture is constant over it (its ratios are x / x = 1).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._patches._mesh import Patches

_DEFINED: set[str] = set()
PLUGIN = "diffrad_texture_detail"


def _color(a: np.ndarray):
    return mi.Color3f(*np.asarray(a, dtype=np.float64).T.astype(np.float32))


class TextureDetail:
    """The ratios r(x), e(x) at points of textured shapes (module docstring), in Dr.Jit: one
    virtual call of the textured shapes' BSDFs, a direct call of each textured emitter."""

    def __init__(self, patches: Patches):
        self.enabled = bool(patches.textures)
        if not self.enabled:
            return
        count = len(patches.shape_ids)
        # One slot per distinct BSDF and emitter, not per shape: the staircase's 324 textured
        # shapes share 8 BSDFs, and each emitter below is a direct call traced per slot.
        bsdfs, bsdf_slots = _distinct([(k, b) for k, b, _ in patches.textures if b is not None])
        emitters, emitter_slots = _distinct(
            [(k, e) for k, _, e in patches.textures if e is not None]
        )
        self.bsdfs = mi.BSDFPtr(bsdfs) if bsdfs else None
        # A switch over these BSDFs, not a virtual call through ``bsdfs``: Dr.Jit traces a
        # virtual call for every registered BSDF of the process (the scene's, its nested
        # ones, the derived scene's), a switch only for its own targets.
        self.reflectances = [_reflectance_of(b) for b in bsdfs]
        # Emitters one by one (direct calls): an emitter's virtual call nested in the derived
        # scene's own (``DetailTexture`` is its emitters' radiance) would trace them again.
        self.emitters = emitters
        self.tri_bsdf = self._slots(patches, count, bsdf_slots)
        self.tri_emitter = self._slots(patches, count, emitter_slots)
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.vertices = mi.Point3f(*patches.vertices.T.astype(np.float32))  # world frame
        self.uv = mi.Point2f(*patches.uv.T.astype(np.float32))
        tri = patches.vertices[patches.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        cross /= np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
        self.tri_normal = mi.Normal3f(*cross.T.astype(np.float32))
        self.side = mi.Float(patches.patch_side.astype(np.float32))
        self.texture_mean = _color(patches.texture_mean)
        self.radiance_mean = _color(patches.radiance_mean)
        self.emits = mi.Bool(patches.emission.max(axis=1) > 0)

    @staticmethod
    def _slots(patches: Patches, count: int, slots: dict):
        """Per triangle, the slot of its shape (``slots``: shape index -> slot; -1 if none)."""
        slot = np.full(count, -1)
        slot[list(slots)] = list(slots.values())
        return mi.Int32(slot[patches.tri_shape].astype(np.int32))

    def _interaction(self, tri, b1, b2, i, active):
        """The surface point at barycentrics (b1, b2) of ``tri`` as ``_patches._mesh`` builds
        it for the patch means: uv and position interpolated, wi along the patch's side."""
        si = dr.zeros(mi.SurfaceInteraction3f, dr.width(tri))
        p, uv = mi.Point3f(0.0), mi.Point2f(0.0)
        for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
            v = dr.gather(mi.UInt32, self.faces, tri * 3 + k, active)
            p += w * dr.gather(mi.Point3f, self.vertices, v, active)
            uv += w * dr.gather(mi.Point2f, self.uv, v, active)
        si.p, si.uv = p, uv
        si.n = dr.gather(mi.Normal3f, self.tri_normal, tri, active)
        si.sh_frame = mi.Frame3f(si.n)
        si.wi = mi.Vector3f(0.0, 0.0, dr.gather(mi.Float, self.side, i, active))
        return si

    def ratios(self, tri, b1, b2, patch, active):
        """(r, e) per channel at barycentrics (b1, b2) of triangle ``tri`` on patch ``patch``
        (Color3f each); 1 off textured shapes and where a patch's mean is 0."""
        one = dr.full(mi.Color3f, 1.0, dr.width(tri))
        i = mi.UInt32(dr.maximum(patch, 0))
        active = active & (patch >= 0)
        slot_b = dr.gather(mi.Int32, self.tri_bsdf, tri, active)
        slot_e = dr.gather(mi.Int32, self.tri_emitter, tri, active)
        si = self._interaction(tri, b1, b2, i, active & ((slot_b >= 0) | (slot_e >= 0)))
        r = e = one
        if self.bsdfs is not None:
            on = active & (slot_b >= 0)
            value = dr.switch(mi.UInt32(dr.maximum(slot_b, 0)), self.reflectances, si, on)
            mean = dr.gather(mi.Color3f, self.texture_mean, i, on)
            r = dr.select(on & (mean > 0), value / mean, one)
        if self.emitters:
            value = mi.Color3f(0.0)
            for k, emitter in enumerate(self.emitters):
                on = active & (slot_e == k)
                value = dr.select(on, emitter.eval(si, on), value)
            on = active & (slot_e >= 0)
            mean = dr.gather(mi.Color3f, self.radiance_mean, i, on)
            e = dr.select(on & (mean > 0), value / mean, one)
        return r, e

    def shown(self, value, emitted, tri, b1, b2, patch, active):
        """B(x) from the shown ``value`` B and the patch's ``emitted`` E_i (or both / pi)."""
        r, e = self.ratios(tri, b1, b2, patch, active)
        return r * value + (e - r) * emitted

    def camera_factor(self, tri, b1, b2, patch, active):
        """The factor of P's entries at a camera sample: r(x) on a patch that does not emit,
        e(x) on one that does (``_camera``: there B(x) = r B + (e - r) E_i is not linear in
        B alone, and e B is its value where the patch reflects nothing, B = E_i)."""
        r, e = self.ratios(tri, b1, b2, patch, active)
        emits = dr.gather(mi.Bool, self.emits, mi.UInt32(dr.maximum(patch, 0)), active)
        return dr.select(emits, e, r)


def _reflectance_of(bsdf):
    return lambda si, active: bsdf.eval_diffuse_reflectance(si, active)


def _distinct(entries) -> tuple[list, dict]:
    """(the distinct Mitsuba objects of ``entries`` (shape index, object), in order of first
    appearance; shape index -> slot of its object). Objects are the same by identity: a
    Mitsuba object shared by several shapes is one Python object (nanobind keeps one
    wrapper per live instance)."""
    objects: list = []
    where: dict[int, int] = {}
    slots = {}
    for k, obj in entries:
        if id(obj) not in where:
            where[id(obj)] = len(objects)
            objects.append(obj)
        slots[k] = where[id(obj)]
    return objects, slots


def _define() -> None:
    class DetailTexture(mi.Texture):
        """The radiance texture of a derived-scene emitter mesh (``_eyepass._emitter_mesh``)
        times the texture detail: the mesh's uv addresses 2 x 2 texel blocks, one per
        triangle, from which the triangle and its barycentrics are recovered."""

        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.inner = props["inner"]

        def setup(self, detail, emitted, tris, patches, cols: int, rows: int, reverse: bool):
            self.detail, self.emitted = detail, emitted
            self.tris, self.patches = tris, patches
            self.cols, self.rows, self.reverse = cols, rows, reverse
            self.count = dr.width(tris)

        def _shown(self, si, value, active):
            u, v = si.uv.x * self.cols, si.uv.y * self.rows
            cx, cy = dr.floor(u), dr.floor(v)
            # Corner texels sit at block offsets 0.5 and 1.5 (of 2): barycentrics from uv.
            b1 = dr.clip(2.0 * (u - cx) - 0.5, 0.0, 1.0)
            b2 = dr.clip(2.0 * (v - cy) - 0.5, 0.0, 1.0)
            if self.reverse:  # a back mesh winds (v2, v1, v0): b2 of the triangle is its b0
                b2 = dr.maximum(1.0 - b1 - b2, 0.0)
            k = mi.UInt32(dr.clip(cy * self.cols + cx, 0, self.count - 1))
            tri = dr.gather(mi.UInt32, self.tris, k, active)
            patch = dr.gather(mi.Int32, self.patches, k, active)
            emitted = dr.gather(mi.Color3f, self.emitted, mi.UInt32(dr.maximum(patch, 0)), active)
            return self.detail.shown(value, emitted, tri, b1, b2, patch, active)

        def eval(self, si, active=True):
            return self._shown(si, self.inner.eval(si, active), active)

        def eval_1(self, si, active=True):
            return dr.mean(self.eval(si, active))

        def mean(self):
            return self.inner.mean()

        def is_spatially_varying(self):
            return True

        def traverse(self, callback):
            pass

    mi.register_texture(PLUGIN, lambda props: DetailTexture(props))


def detail_radiance(texture, detail: TextureDetail, patches: Patches, tris, *, cols, rows,
                    back: bool):  # fmt: skip
    """The radiance ``texture`` of a derived-scene emitter mesh whose triangle k is patch
    triangle ``tris[k]`` (seen from its back side if ``back``, wound in reverse), laid out in
    ``cols`` x ``rows`` texel blocks, times the texture detail."""
    variant = mi.variant()
    if variant not in _DEFINED:
        _define()
        _DEFINED.add(variant)
    out = mi.load_dict({"type": PLUGIN, "inner": texture})
    side = patches.tri_back if back else patches.tri_front
    out.setup(detail, _color(patches.emission / math.pi),
              mi.UInt32(tris.astype(np.uint32)), mi.Int32(side[tris].astype(np.int32)),
              cols, rows, back)  # fmt: skip
    return out
