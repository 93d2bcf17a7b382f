"""The non-diffuse part of a BSDF, for the eye pass of a shape whose BSDF was split.

A BSDF with a diffuse lobe and others (``plastic``, ``roughplastic``, ``principled``, a
``blendbsdf`` of diffuse and metal, ...) is split as in the classic two-pass method: its
diffuse lobe goes to the patches (their reflectance is that lobe's albedo), the rest stays
for the eye pass. ``non_diffuse(bsdf)`` is that rest: a Mitsuba BSDF that forwards every call
to ``bsdf`` with the diffuse lobes masked out of the context's ``type_mask``, which every
Mitsuba BSDF honours (a plastic then samples only its coating, with its Fresnel weight).
"""

from __future__ import annotations

import mitsuba as mi

_DEFINED: set[str] = set()
PLUGIN = "diffrad_non_diffuse"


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


def non_diffuse(bsdf):
    """``bsdf`` without its diffuse lobes (module docstring), for the current variant."""
    variant = mi.variant()
    if variant not in _DEFINED:
        _define()
        _DEFINED.add(variant)
    return mi.load_dict({"type": PLUGIN, "nested": bsdf})
