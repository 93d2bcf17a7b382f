"""The two parts of a split BSDF in the eye pass: its non-diffuse lobes, and the angular shape
of its diffuse lobe.

A BSDF with a diffuse lobe and others (``plastic``, ``roughplastic``, a ``blendbsdf`` of
diffuse and metal, ...) is split as in the classic two-pass method: its
diffuse lobe goes to the patches (their reflectance is that lobe's albedo), the rest stays
for the eye pass. ``non_diffuse(bsdf)`` is that rest: a Mitsuba BSDF that forwards every call
to ``bsdf`` with the diffuse lobes masked out of the context's ``type_mask``, which the split
checked the BSDF honours (a plastic then samples only its coating, with its Fresnel weight).

A plastic's diffuse lobe is not Lambertian: light leaves through the coating with weight
1 - F(theta_o), so a patch seen at grazing angles is darker than its B / pi. By reciprocity
the lobe's outgoing radiance under the (nearly uniform) light a patch receives follows its
directional albedo a(mu), mu = cos(theta_o); ``directional_radiance`` scales a patch's
radiance texture by g(mu) = a(mu) / (2 int_0^1 a(mu) mu dmu), whose cosine-weighted mean is 1,
so the patch still emits exactly B.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .._formfactors._lobes import TABLE, TABLE_SAMPLES, diffuse_shape

__all__ = ["TABLE", "TABLE_SAMPLES", "diffuse_shape", "directional_radiance", "non_diffuse"]

_DEFINED: set[str] = set()
PLUGIN = "diffrad_non_diffuse"
TEXTURE = "diffrad_directional"


def _masked(ctx):
    keep = int(ctx.type_mask) & ~int(mi.BSDFFlags.Diffuse)
    return mi.BSDFContext(ctx.mode, keep, ctx.component)


def _define() -> None:
    class NonDiffuse(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.nested = props["nested"]
            diffuse = int(mi.BSDFFlags.Diffuse)
            count = self.nested.component_count()
            self.m_components = [int(self.nested.flags(k)) & ~diffuse for k in range(count)]
            self.m_flags = int(self.nested.flags()) & ~diffuse

        def sample(self, ctx, si, sample1, sample2, active=True):
            return self.nested.sample(_masked(ctx), si, sample1, sample2, active)

        def eval(self, ctx, si, wo, active=True):
            return self.nested.eval(_masked(ctx), si, wo, active)

        def pdf(self, ctx, si, wo, active=True):
            return self.nested.pdf(_masked(ctx), si, wo, active)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.nested.eval_pdf(_masked(ctx), si, wo, active)

        def eval_diffuse_reflectance(self, si, active=True):
            return mi.Color3f(0.0)

        def traverse(self, callback):
            pass

        def to_string(self):
            return f"NonDiffuse[{self.nested}]"

    mi.register_bsdf(PLUGIN, lambda props: NonDiffuse(props))

    class Directional(mi.Texture):
        """``inner`` times g(cos(theta_o)), looked up in ``table`` (linear in mu)."""

        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.inner = props["inner"]
            self.table = props["table"]

        def _scale(self, si):
            x = dr.clip(dr.abs(si.wi.z), 0.0, 1.0) * TABLE - 0.5
            i = mi.UInt32(dr.clip(dr.floor(x), 0, TABLE - 2))
            t = dr.clip(x - mi.Float(i), 0.0, 1.0)
            g0 = dr.gather(mi.Float, self.table, i)
            return g0 + t * (dr.gather(mi.Float, self.table, i + 1) - g0)

        def eval(self, si, active=True):
            return self.inner.eval(si, active) * self._scale(si)

        def eval_1(self, si, active=True):
            return self.inner.eval_1(si, active) * self._scale(si)

        def mean(self):
            return self.inner.mean()

        def traverse(self, callback):
            pass

    mi.register_texture(TEXTURE, lambda props: Directional(props))


def _ensure_defined() -> None:
    variant = mi.variant()
    if variant not in _DEFINED:
        _define()
        _DEFINED.add(variant)


def non_diffuse(bsdf):
    """``bsdf`` without its diffuse lobes (module docstring), for the current variant."""
    _ensure_defined()
    return mi.load_dict({"type": PLUGIN, "nested": bsdf})


def directional_radiance(texture, table: np.ndarray):
    """The radiance ``texture`` of a split shape's emitter mesh, scaled by g(mu)."""
    _ensure_defined()
    return mi.load_dict(
        {"type": TEXTURE, "inner": texture, "table": mi.Float(table.astype(np.float32))}
    )
