"""``Settings``: every option of a whole run (scene to image), declared and checked once.

``diffrad.solve_scene(path, Settings(...))`` and ``diffrad solve path ...`` take the same
settings and give the same answer: the command line only builds this object. ``None`` and
``"auto"`` mean "chosen for the scene" (``_policy``): ``resolved`` settings have them filled.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field

from .._core._errors import OptionError
from .._formfactors._arealight import DEFAULT_AREA_SAMPLES
from .._formfactors._compute import FORM_FACTOR_METHODS
from .._render._pixel_direct import DIRECT_CHOICES
from .._solvers._adaptive import DEFAULT_GRADIENT
from .._solvers._solve import SOLVERS
from . import _checks as c
from ._presets import DEFAULT_QUALITY, QUALITY


def _option(default, check=None, *choices):
    """A setting: its default and its check (``None`` values are not checked: "choose")."""
    if choices:
        return field(default=default, metadata={"check": lambda n, v: c.choice(n, v, choices)})
    return field(default=default, metadata={"check": check})


# The form-factor methods' own options: each applies only to the methods that take it.
FORM_FACTOR_OPTIONS = ("resolution", "samples", "shadow_rays", "link_tol", "mirror_world")
_FF_KEYWORD = {"link_tol": "tol"}  # the method's own name of an option


@dataclass(frozen=True)
class Settings:
    # patches
    quality: str = _option(DEFAULT_QUALITY, None, *QUALITY)
    max_edge: float | None = _option(None, c.positive_float)
    patches: int | str = _option("auto", c.patch_budget)
    approximate_bsdf: bool = _option(False, c.flag)
    # form factors and light
    form_factors: str = _option("raytrace", None, *FORM_FACTOR_METHODS)
    rays: int | None = _option(None, c.positive_int)
    resolution: int | None = _option(None, c.positive_int)
    samples: int | None = _option(None, c.positive_int)
    shadow_rays: int | None = _option(None, c.positive_int)
    link_tol: float | None = _option(None, c.open_unit_float)
    mirror_world: bool = _option(True, c.flag)
    light_samples: int | None = _option(None, c.positive_int)
    max_bounces: int | None = _option(None, c.uint32_int)
    area_lights: str = _option("rays", None, "rays", "sampled")
    area_light_samples: int = _option(DEFAULT_AREA_SAMPLES, c.positive_int)
    seed: int = _option(0, c.uint32_int)
    # solve
    solver: str = _option("auto", None, *SOLVERS)
    tol: float = _option(1e-6, c.open_unit_float)
    max_iter: int | None = _option(None, c.positive_int)
    precision: str = _option("float32", None, "float32", "float64")
    ambient: str = _option("open", None, "cohen", "open", "none")  # progressive's display term
    overshoot: str = _option("none", None, "none", "gather", "ambient")  # progressive
    refine: int = _option(0, c.nonneg_int)
    refine_where: str = _option("seen", None, "seen", "all")
    refine_gradient: float = _option(DEFAULT_GRADIENT, c.relative_jump)
    # the image
    render: bool = _option(True, c.flag)
    sensor: int = _option(0, c.nonneg_int)
    spp: int | None = _option(None, c.spp_count)
    final_gather: int | None = _option(None, c.uint32_int)
    smooth: bool = _option(True, c.flag)
    eye_pass: str = _option("auto", None, "auto", "diffrad", "mitsuba")
    direct: str | None = _option(None, None, *DIRECT_CHOICES)
    error_estimate: bool = _option(True, c.flag)
    # A relative MSE (planned from a draft pilot), "quality" (the preset's target: its run is
    # the pilot, planned again where it misses) or None / "off" (the preset's settings).
    target_error: float | str | None = _option("quality", c.target)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None and f.metadata["check"] is not None:
                object.__setattr__(self, f.name, f.metadata["check"](f.name, value))
        self._check_together()

    def _check_together(self) -> None:
        if self.eye_pass == "mitsuba" and self.final_gather:
            raise OptionError("final_gather", "is diffrad's own eye pass: not with Mitsuba's "
                                              "(eye_pass 'mitsuba')")  # fmt: skip
        progressive = self.solver == "progressive"
        if progressive and self.form_factors != "raytrace":
            raise OptionError("solver", "progressive traces its own rays: use form factors "
                                        "'raytrace'", self.solver)  # fmt: skip
        if progressive and self.refine:
            raise OptionError("refine", "needs stored form factors: not with the progressive "
                                        "solver", self.refine)  # fmt: skip
        if progressive and self.area_lights == "sampled":
            raise OptionError("area_lights", "not with the progressive solver (it traces its "
                                             "own rays)", "sampled")  # fmt: skip
        if self.explicit_target is not None and not (self.render and self.error_estimate):
            raise OptionError("target_error", "needs the error estimate of an image (render "
                                              "and error_estimate on)")  # fmt: skip
        self.form_factor_options()

    @property
    def explicit_target(self) -> float | None:
        """The target_error given as a number (None: the preset's, or none)."""
        return None if isinstance(self.target_error, str) else self.target_error

    def form_factor_options(self) -> dict:
        """The options the form-factor method takes, as its keywords (rays and seed, which
        every stage uses, where it takes them). Naming an option it does not take is an error,
        not a silent no-op."""
        accepted = inspect.signature(FORM_FACTOR_METHODS[self.form_factors]).parameters
        options = {}
        for name in ("rays", "seed", "max_bounces", *FORM_FACTOR_OPTIONS):
            value = getattr(self, name)
            if name == "mirror_world":
                value = None if value else False  # the method's default is on
            keyword = _FF_KEYWORD.get(name, name)
            if value is None:
                continue
            if keyword in accepted:
                options[keyword] = value
            elif name in FORM_FACTOR_OPTIONS:
                raise OptionError(name, f"does not apply to form factors "
                                        f"{self.form_factors!r}")  # fmt: skip
        return options

    def bounces(self) -> dict:
        """``max_bounces`` as the tracing stages' keyword, where given (else their default)."""
        return {} if self.max_bounces is None else {"max_bounces": self.max_bounces}

    def replace(self, **changes) -> Settings:
        return dataclasses.replace(self, **changes)
