"""Stage 5: images of a radiosity solution and path-traced references, through Mitsuba.

Both use the scene's own sensor, film (resolution, reconstruction filter) and sample count,
so a radiosity image compares pixel for pixel with Mitsuba's path tracer on the same file.
Patches are Lambertian emitters of radiance B / pi that reflect nothing: the radiosity
integrator returns, for each camera ray, the radiance of the patch side it hits first,
flat (per patch) or Gouraud-interpolated from area-weighted vertex values, and on a textured
shape times the texture's detail at the hit (``_texture``).
"""

from __future__ import annotations

import copy

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._formfactors._specular import DEFAULT_MAX_BOUNCES
from .._formfactors._tracing import PatchSides, TraceScene, trace_mesh
from .._patches._mesh import Patches
from ._adaptive import render_adaptive
from ._eyepass import DerivedScene, choose_eye_pass, eye_pass_integrator, eye_rng
from ._passes import pass_counts, render_passes, sensor_of
from ._pixel_direct import PixelDirect, drawn_lights, shown_radiosity
from ._shading import PatchShading, environment_radiance

_INTEGRATORS: dict[str, type] = {}
# What ``adaptive=None`` means (``_adaptive``: per-pixel counts from a pilot's variance).
ADAPTIVE_DEFAULT = False


def radiosity_integrator(
    patches: Patches, radiosity: np.ndarray, scene, *, smooth: bool = True, drawn=()
):
    """A Mitsuba integrator showing the solution, traced in ``scene`` (``trace_mesh`` in the
    world frame). Its class is made per variant, because Mitsuba's integrator base class
    exists only once a variant is set."""
    variant = mi.variant()
    if variant not in _INTEGRATORS:
        _INTEGRATORS[variant] = _define_integrator()
    return _INTEGRATORS[variant](patches, radiosity, scene, smooth=smooth, drawn=drawn)


def _define_integrator() -> type:
    class RadiosityIntegrator(mi.SamplingIntegrator):
        """Primary rays only: the radiance B / pi of the first patch side hit (with the
        direct light of the emitters ``drawn`` drawn at the hit, ``_pixel_direct``)."""

        def __init__(self, patches, radiosity, scene, *, smooth=True, drawn=()):
            super().__init__(mi.Properties())
            self.sides = PatchSides(patches)
            lights = list(drawn)
            shown = shown_radiosity(patches, radiosity, lights)
            self.shading = PatchShading(patches, shown, smooth=smooth)
            self.environments = patches.sources.environments
            self.direct = None
            if lights:
                self.direct = PixelDirect(patches, scene, self.shading.detail, lights)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            hit = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            valid = hit.is_valid()
            tri = dr.select(valid, hit.prim_index, 0)
            front, patch = self.sides.patch(ray.d, tri)
            shown = valid & (patch >= 0)
            L = self.shading.radiance(tri, hit.prim_uv, front, patch, shown)
            if self.direct is not None:
                rng = eye_rng(sampler, dr.width(ray.d), active)
                L += self.direct.radiance(tri, hit.prim_uv, front, patch, rng, shown)
            L = dr.select(shown, L, 0.0)
            if self.environments:  # a ray that leaves the scene sees the sky
                L += environment_radiance(self.environments, ray.d, active & ~valid)
            return L, valid | bool(self.environments), []

    return RadiosityIntegrator


class SolutionView:
    """A solution ready to render from any sensor: the scene it traces (the patch mesh, or
    Mitsuba's derived scene) is built once and each integrator once per choice of lights
    drawn at the pixel, so that views after the first reuse them (and Dr.Jit its kernels:
    nothing of a sensor is baked into them). ``sensor``: the first view's, which the scene
    holds as its own. Options as ``render``'s."""

    def __init__(
        self,
        patches: Patches,
        radiosity: np.ndarray,
        sensor,
        *,
        smooth: bool = True,
        final_gather: int = 0,
        max_bounces: int | None = None,
        eye_pass: str = "auto",
        direct: str = "auto",
    ):
        self.patches, self.radiosity, self.sensor = patches, radiosity, sensor
        self.smooth, self.final_gather, self.direct = smooth, final_gather, direct
        self.max_bounces = max_bounces
        self.bounces = DEFAULT_MAX_BOUNCES if max_bounces is None else max_bounces
        self.eye_pass = choose_eye_pass(patches, eye_pass, final_gather)
        self.trace = self.derived = None
        if self.eye_pass == "mitsuba":
            self.derived = DerivedScene(patches, radiosity, sensor, smooth=smooth)
            self.scene = self.derived.scene
        elif patches.specular or patches.glossy or final_gather:  # chains, coatings, gathers
            self.trace = TraceScene(patches, np.zeros(3), sensor=sensor)  # world frame
            self.scene = self.trace.scene
            # A literal pointer was placed in the kernel where its first pass first used it
            # and elsewhere after, so the second pass (and view) compiled the kernel again.
            dr.make_opaque(self.trace.patch_shape)
        else:
            self.scene = trace_mesh(patches, np.zeros(3), sensor=sensor)  # world frame
        self._integrators: dict[tuple, object] = {}
        self.last_samples: np.ndarray | None = None  # (H, W) samples per pixel (``render``)

    def with_radiosity(self, radiosity: np.ndarray) -> SolutionView:
        """The same view of another B (an error estimate's draws): the patch mesh or trace
        scene is shared, since it does not depend on B; so is Mitsuba's derived scene, whose
        radiance textures each render sets to its view's B (``DerivedScene.show``), and its
        integrator (Mitsuba's ``path``, which B does not enter)."""
        other = copy.copy(self)
        other.radiosity = radiosity
        if self.eye_pass != "mitsuba":
            other._integrators = {}
        return other

    def integrator(self, drawn: tuple):
        """The integrator that draws the emitters ``drawn`` at the pixel (made once)."""
        if drawn not in self._integrators:
            self._integrators[drawn] = self._make_integrator(list(drawn))
        return self._integrators[drawn]

    def _make_integrator(self, drawn: list[int]):
        if self.eye_pass == "mitsuba":
            # Paths end at the first (black) diffuse hit, so their length is the specular
            # chain's: bound it like diffrad's eye pass and skip Russian roulette (its 1/q
            # weights would add noise where every weight is exactly known).
            depth = self.bounces + 1
            return mi.load_dict({"type": "path", "max_depth": depth, "rr_depth": depth + 1})
        if self.trace is not None:
            return eye_pass_integrator(
                self.trace, self.patches, self.radiosity, smooth=self.smooth,
                final_gather=self.final_gather, max_bounces=self.bounces, drawn=drawn,
            )  # fmt: skip
        return radiosity_integrator(self.patches, self.radiosity, self.scene,
                                    smooth=self.smooth, drawn=drawn)  # fmt: skip

    def render(self, sensor, *, spp: int | None = None, seed: int = 0,
               show_progress: bool = True, drawn: list[int] | None = None,
               desc: str = "render", adaptive: bool | None = None,
               return_samples: bool = False, skip_passes: int = 0):  # fmt: skip
        """Image (H, W, 3) float32 from ``sensor`` (a Mitsuba sensor; its film and filter),
        at ``spp`` samples per pixel (None: its sampler's). ``adaptive``: spread the same
        spp x pixels samples by a pilot's per-pixel variance (``_adaptive``; None:
        ADAPTIVE_DEFAULT). ``return_samples``: return (image, samples), samples the (H, W)
        int64 count of samples in each pixel of the image (uniform: spp everywhere; adaptive:
        the pilot's samples are not in the image, so samples.sum() is spp x pixels less the
        pilot's). ``self.last_samples`` holds the same map of the last render.
        ``skip_passes`` (uniform only): the image of the passes after the first so many
        (``_passes.render_passes``), to add to a render at those passes' samples."""
        spp = spp or sensor.sampler().sample_count()
        drawn = drawn_lights(self.patches, self.direct, spp) if drawn is None else list(drawn)
        integrator = self.integrator(tuple(drawn))
        if self.derived is not None:
            self.derived.show(self.radiosity)
        adaptive = ADAPTIVE_DEFAULT if adaptive is None else adaptive
        if adaptive and skip_passes:
            raise DiffradError("skip_passes: uniform renders only (not adaptive)")
        if adaptive:
            done = render_adaptive(self.scene, integrator, sensor, spp, seed=seed, desc=desc,
                                   show_progress=show_progress)  # fmt: skip
            image, samples = done.image, done.samples
        else:
            image = render_passes(self.scene, integrator, sensor, spp, seed=seed, desc=desc,
                                  show_progress=show_progress, skip=skip_passes)  # fmt: skip
            done = sum(pass_counts(spp)[skip_passes:])
            samples = np.full(image.shape[:2], done, dtype=np.int64)
        self.last_samples = samples
        return (image, samples) if return_samples else image


def view_of(patches: Patches, radiosity: np.ndarray, mi_scene, view: dict) -> SolutionView:
    """The ``SolutionView`` that ``render(patches, radiosity, mi_scene, **view)`` renders
    through, from ``view``'s sensor (``render``'s keywords; those left out take its defaults)."""
    keys = ("smooth", "final_gather", "max_bounces", "eye_pass", "direct")
    return SolutionView(patches, radiosity, sensor_of(mi_scene, view.get("sensor", 0)),
                        **{k: view[k] for k in keys if k in view})  # fmt: skip


def render(
    patches: Patches,
    radiosity: np.ndarray,
    mi_scene,
    *,
    sensor: int = 0,
    spp: int | None = None,
    smooth: bool = True,
    seed: int = 0,
    final_gather: int = 0,
    max_bounces: int | None = None,
    eye_pass: str = "auto",
    direct: str = "auto",
    show_progress: bool = True,
    drawn: list[int] | None = None,
    adaptive: bool | None = None,
    return_samples: bool = False,
):
    """Image (H, W, 3) float32 of the solution from the scene's sensor ``sensor``.

    A scene of diffuse patches only is shown directly (B / pi of the first patch hit). With
    specular objects, split BSDFs or ``final_gather`` > 0 the eye pass (``_eyepass``)
    ray-traces through mirrors and glass, samples the coatings of split BSDFs and, with
    ``final_gather`` = N, gathers N rays at the first diffuse hit. ``eye_pass="mitsuba"``
    path-traces the derived scene with Mitsuba's ``path`` instead (no final gather);
    ``"auto"`` chooses as ``_eyepass.choose_eye_pass`` says. ``direct`` says which emitters'
    direct light is drawn at each hit instead of per patch (``_pixel_direct.drawn_lights``):
    ``"auto"`` the point, spot and directional lights (and a guided sky from
    ``SKY_PIXEL_SPP`` spp on), ``"pixel"`` every emitter, ``"patch"`` none
    (Mitsuba's pass shows it per patch); ``drawn`` overrides that choice with a list of
    indices into ``patches.lights`` (an image's own, for renders that must match it at other
    sample counts). ``adaptive`` and ``return_samples``: as ``SolutionView.render``'s (the
    samples map for the error estimate's eye term). Many views of one solution:
    ``SolutionView``.
    """
    cam = sensor_of(mi_scene, sensor)
    view = SolutionView(patches, radiosity, cam, smooth=smooth, final_gather=final_gather,
                        max_bounces=max_bounces, eye_pass=eye_pass, direct=direct)  # fmt: skip
    return view.render(cam, spp=spp, seed=seed, show_progress=show_progress, drawn=drawn,
                       adaptive=adaptive, return_samples=return_samples)  # fmt: skip


def render_reference(
    mi_scene,
    *,
    spp: int,
    max_depth: int = -1,
    sensor: int = 0,
    seed: int = 1 << 20,
    show_progress=True,
) -> np.ndarray:
    """Mitsuba's path tracer on the same scene (unbounded depth by default)."""
    if max_depth < -1 or max_depth == 0:
        raise DiffradError(f"--max-depth {max_depth}: use -1 (unbounded) or a positive depth")
    cam = sensor_of(mi_scene, sensor)
    integrator = mi.load_dict({"type": "path", "max_depth": max_depth})
    return render_passes(
        mi_scene, integrator, cam, spp, seed=seed, desc="path tracing", show_progress=show_progress
    )
