"""What an emitter is to radiosity: the one place that tells Mitsuba's emitters apart.

An emitter lights the patches in one of two ways. An area emitter is the emission E of its
shape's patches (``_patches._mesh``); every other one reaches them as direct irradiance H,
traced by shadow rays before the solve (``_formfactors._direct``), and its light can be drawn
anew at the pixel (``_render._pixel_direct``): exactly, with one shadow ray, for a delta light
(a point or spot light's position, a directional light's direction); through the sky guide
for an environment (envmap, constant, sunsky), which is also what rays that leave the scene
see. An emitter's light is linear in its strength, so it can be a linear unknown of a fit
wherever ``fitted.xml`` can write that strength back: the XML property that holds it.

Every answer but the last comes from Mitsuba's own flags (``mi.EmitterFlags``) and
``is_environment()``. The kind, Mitsuba's plugin, only says how the strength is written,
which the flags cannot tell (point and spot, envmap and sunsky share theirs); an emitter of
a plugin missing from ``KINDS`` is still classified by its flags, and cannot be fitted. A new
emitter kind is a row of ``KINDS``.

A ``sunsky`` has no RGB strength: its light is the sum of two parts, the sun and the sky, each
with a scalar scale in the XML (``sun_scale``, ``sky_scale``), so it is fitted by ``parts``: a
part's light is the emitter's with the other parts' scales set to 0, and its strength is one
number for all three channels (what the XML can hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi

# The strength of an envmap is its bitmap: fitted.xml writes the image scaled, to a new file.
BITMAP = "bitmap"


@dataclass(frozen=True)
class EmitterKind:
    """A Mitsuba emitter plugin: its XML ``type``, the ``class_name()`` of its instances, and
    the property that holds its strength in the XML (``BITMAP``: its bitmap file), or None
    where fitted.xml cannot scale it."""

    plugin: str
    mitsuba_class: str
    strength: str | None = None
    # Separately scaled parts of its light, (name, the XML float property of its scale,
    # whether it is what rays that leave the scene show where the cameras see the emitter).
    parts: tuple[tuple[str, str, bool], ...] = ()


KINDS = (
    EmitterKind("area", "AreaLight", "radiance"),
    EmitterKind("point", "PointLight", "intensity"),
    EmitterKind("spot", "SpotLight", "intensity"),
    EmitterKind("directional", "DirectionalEmitter", "irradiance"),
    EmitterKind("constant", "ConstantBackgroundEmitter", "radiance"),
    EmitterKind("envmap", "EnvironmentMapEmitter", BITMAP),
    # No RGB strength (the sun and sky model's colours come from turbidity, albedo and the
    # sun's position); the sun and the sky each have a scalar scale. The cameras are taken to
    # see its sky, not the sun's disc (``_inverse._unknowns`` refuses a view that shows it).
    EmitterKind(
        "sunsky", "SunskyEmitter", None, (("sun", "sun_scale", False), ("sky", "sky_scale", True))
    ),
)
_BY_PLUGIN = {k.plugin: k for k in KINDS}
_BY_CLASS = {k.mitsuba_class: k for k in KINDS}


def kind_of(plugin: str) -> EmitterKind:
    """The kind of an XML ``<emitter type=plugin>`` (a strength-less one if not in ``KINDS``)."""
    return _BY_PLUGIN.get(plugin, EmitterKind(plugin, ""))


@dataclass(frozen=True)
class Light:
    """How one emitter lights a scene for radiosity (module docstring)."""

    kind: EmitterKind
    # A delta light: all its light at a point comes from one direction (DeltaPosition: point,
    # spot; DeltaDirection: directional), so one shadow ray finds it exactly.
    delta: bool
    # What rays that leave the scene see (``is_environment()``: envmap, constant, sunsky).
    environment: bool
    # At infinity (Infinite: environments, directional): no position inside the scene.
    infinite: bool
    # It emits from a shape's surface diffusely enough to be the emission E of that shape's
    # patches (Surface, not Delta: a ``directionalarea`` emits along one direction only, which
    # E = pi L cannot hold, and is traced like a directional light).
    area: bool

    @property
    def traced(self) -> bool:
        """Whether it reaches the patches as direct irradiance H, traced by shadow rays before
        the solve (every emitter but an area one), which the eye pass can also draw anew at
        the pixel (``_render._pixel_direct``)."""
        return not self.area

    @property
    def exact_at_pixel(self) -> bool:
        """Whether one shadow ray at the pixel finds its light without noise (a delta light)."""
        return self.traced and self.delta

    @property
    def sky(self) -> bool:
        """Whether the eye pass draws it at the pixel through the patches' sky guide
        (``_formfactors._skyguide``): a traced environment."""
        return self.traced and self.environment

    @property
    def fittable(self) -> bool:
        """Whether its RGB strength can be a linear unknown of a fit: light is linear in it,
        and fitted.xml can write it back (``kind.strength``). A kind with ``parts`` is fitted
        by them instead, one scalar each."""
        return self.kind.strength is not None


def classify(emitter, plugin: str | None = None) -> Light:
    """How the Mitsuba ``emitter`` lights the scene; ``plugin``, its XML type where known
    (else Mitsuba's class names it)."""
    flags = int(emitter.flags())
    delta = bool(flags & int(mi.EmitterFlags.Delta))
    if plugin is not None:
        kind = kind_of(plugin)
    else:
        name = emitter.class_name()
        kind = _BY_CLASS.get(name, EmitterKind("", name))
    return Light(
        kind=kind,
        delta=delta,
        environment=bool(emitter.is_environment()),
        infinite=bool(flags & int(mi.EmitterFlags.Infinite)),
        area=bool(flags & int(mi.EmitterFlags.Surface)) and not delta,
    )


def environments(emitters) -> list[int]:
    """Indices of the environments among ``emitters``: what rays that leave the scene see."""
    return [k for k, e in enumerate(emitters) if classify(e).environment]
