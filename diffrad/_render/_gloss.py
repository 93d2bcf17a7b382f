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

_DEFINED: set[str] = set()
PLUGIN = "diffrad_non_diffuse"
TEXTURE = "diffrad_directional"
TABLE = 32  # cos(theta_o) strata of the directional albedo table
TABLE_SAMPLES = 4096  # BSDF samples per stratum: standard error <= 0.5 / 64 of a(mu)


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


def diffuse_shape(bsdf, *, seed: int = 0) -> np.ndarray:
    """(TABLE,) g at mu = (k + 0.5) / TABLE: the diffuse lobe's directional albedo over its
    cosine-weighted mean (module docstring); Mitsuba's ``bsdf.sample`` with only the diffuse
    lobes enabled, at a surface point of texture coordinate (0.5, 0.5), one front side."""
    mu = (np.arange(TABLE) + 0.5) / TABLE
    n = TABLE * TABLE_SAMPLES
    lane = dr.arange(mi.UInt32, n)
    m = mi.Float(np.repeat(mu, TABLE_SAMPLES).astype(np.float32))
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0.0, 0.0, 1.0)
    si.sh_frame = mi.Frame3f(si.n)
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = mi.Vector3f(dr.sqrt(dr.maximum(1.0 - m * m, 0.0)), 0.0, m)
    rng = mi.PCG32()
    rng.seed(mi.sample_tea_64(mi.UInt32(seed), lane), mi.UInt64(lane))
    ctx = mi.BSDFContext(mi.TransportMode.Radiance, int(mi.BSDFFlags.Diffuse))
    bs, w = bsdf.sample(ctx, si, rng.next_float32(), mi.Point2f(rng.next_float32(),
                                                                rng.next_float32()))  # fmt: skip
    ok = (bs.pdf > 0) & (mi.Frame3f.cos_theta(bs.wo) > 0)
    w = dr.select(ok & dr.all(dr.isfinite(w)), dr.mean(w), 0.0)  # channel mean
    a = np.array(w, dtype=np.float64).reshape(TABLE, TABLE_SAMPLES).mean(axis=1)
    mean = float(np.sum(a * 2.0 * mu) / TABLE)  # 2 int a mu dmu, midpoint rule
    return a / mean if mean > 0 else np.ones(TABLE)


def directional_radiance(texture, table: np.ndarray):
    """The radiance ``texture`` of a split shape's emitter mesh, scaled by g(mu)."""
    _ensure_defined()
    return mi.load_dict(
        {"type": TEXTURE, "inner": texture, "table": mi.Float(table.astype(np.float32))}
    )
