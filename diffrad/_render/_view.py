"""Stage 5: images of a radiosity solution and path-traced references, through Mitsuba.

Both use the scene's own sensor, film (resolution, reconstruction filter) and sample count,
so a radiosity image compares pixel for pixel with Mitsuba's path tracer on the same file.
Patches are Lambertian emitters of radiance B / pi that reflect nothing: the radiosity
integrator returns, for each camera ray, the radiance of the patch side it hits first,
flat (per patch) or Gouraud-interpolated from area-weighted vertex values.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError
from .._core._progress import progress
from .._formfactors._tracing import PatchSides, trace_mesh
from .._patches._mesh import Patches

PASS_SPP = 64  # samples per pixel per render pass: bounds memory, drives the progress bar


def vertex_radiosity(patches: Patches, radiosity: np.ndarray) -> np.ndarray:
    """(2V, 3): area-weighted mean B of the patches around each vertex, front then back side."""
    nv = len(patches.vertices)
    corners = patches.faces[patches.patch_tri]  # (n, 3)
    slot = (corners + nv * (patches.patch_side < 0)[:, None]).ravel()
    w = np.repeat(patches.area, 3)
    total = np.bincount(slot, weights=w, minlength=2 * nv)
    out = np.stack(
        [
            np.bincount(slot, weights=w * np.repeat(radiosity[:, c], 3), minlength=2 * nv)
            for c in range(3)
        ],
        axis=1,
    )
    return out / np.maximum(total, np.finfo(float).tiny)[:, None]


class PatchShading:
    """The radiance B / pi a camera ray sees where it hits a patch side: flat (per patch) or
    Gouraud-interpolated from the area-weighted vertex values of that side."""

    def __init__(self, patches: Patches, radiosity: np.ndarray, *, smooth: bool = True):
        self.smooth = smooth
        self.faces = mi.UInt32(patches.faces.astype(np.uint32).ravel())
        self.nv = len(patches.vertices)
        radiance = np.asarray(radiosity, dtype=np.float64) / math.pi
        self.patch_radiance = mi.Color3f(*radiance.T.astype(np.float32))
        self.vertex_radiance = mi.Color3f(
            *(vertex_radiosity(patches, radiosity) / math.pi).T.astype(np.float32)
        )

    def radiance(self, tri, uv, front, patch, shown):
        """At barycentrics ``uv`` of triangle ``tri``, side ``front``, patch ``patch``."""
        if not self.smooth:
            j = mi.UInt32(dr.maximum(patch, 0))
            return dr.gather(mi.Color3f, self.patch_radiance, j, shown)
        side = dr.select(front, 0, self.nv)
        b1, b2 = uv.x, uv.y
        L = mi.Color3f(0.0)
        for k, w in enumerate((1.0 - b1 - b2, b1, b2)):
            v = dr.gather(mi.UInt32, self.faces, tri * 3 + k) + side
            L += w * dr.gather(mi.Color3f, self.vertex_radiance, v, shown)
        return L


_INTEGRATORS: dict[str, type] = {}


def radiosity_integrator(patches: Patches, radiosity: np.ndarray, *, smooth: bool = True):
    """A Mitsuba integrator showing the solution. Its class is made per variant, because
    Mitsuba's integrator base class exists only once a variant is set."""
    variant = mi.variant()
    if variant not in _INTEGRATORS:
        _INTEGRATORS[variant] = _define_integrator()
    return _INTEGRATORS[variant](patches, radiosity, smooth=smooth)


def _define_integrator() -> type:
    class RadiosityIntegrator(mi.SamplingIntegrator):
        """Primary rays only: the radiance B / pi of the first patch side hit."""

        def __init__(self, patches: Patches, radiosity: np.ndarray, *, smooth: bool = True):
            super().__init__(mi.Properties())
            self.sides = PatchSides(patches)
            self.shading = PatchShading(patches, radiosity, smooth=smooth)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            hit = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            valid = hit.is_valid()
            tri = dr.select(valid, hit.prim_index, 0)
            front, patch = self.sides.patch(ray.d, tri)
            shown = valid & (patch >= 0)
            L = self.shading.radiance(tri, hit.prim_uv, front, patch, shown)
            return dr.select(shown, L, 0.0), valid, []

    return RadiosityIntegrator


def _sensor(scene, index: int):
    """Sensor ``index`` of a Mitsuba scene; a sensor object is returned as it is."""
    if isinstance(scene, mi.Sensor):
        return scene
    sensors = scene.sensors()
    if not sensors:
        raise DiffradError("the scene has no sensor to render from (use --no-render)")
    if not (0 <= index < len(sensors)):
        raise DiffradError(f"--sensor {index}: the scene has {len(sensors)} sensor(s)")
    return sensors[index]


def render_passes(
    scene, integrator, sensor, spp: int, *, seed: int = 0, desc: str, show_progress=True
):
    """Render ``spp`` samples per pixel in passes of at most ``PASS_SPP``; mean of the passes."""
    if not (isinstance(spp, int) and spp > 0):
        raise DiffradError(f"--spp {spp}: must be a positive integer")
    passes = [PASS_SPP] * (spp // PASS_SPP) + ([spp % PASS_SPP] if spp % PASS_SPP else [])
    acc = None
    bar = progress(passes, desc=desc, unit="pass", disable=not show_progress or len(passes) < 2)
    # mi.render(spp=...) sets the sensor's sample count: restore it for the next caller.
    sampler = (
        sensor.sampler() if isinstance(sensor, mi.Sensor) else scene.sensors()[sensor].sampler()
    )
    original = sampler.sample_count()
    try:
        for k, count in enumerate(bar):
            img = mi.render(scene, sensor=sensor, integrator=integrator, spp=count, seed=seed + k)
            img = np.array(img, dtype=np.float64) * count
            acc = img if acc is None else acc + img
    finally:
        sampler.set_sample_count(original)
    return (acc / spp)[..., :3].astype(np.float32)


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
    show_progress: bool = True,
) -> np.ndarray:
    """Image (H, W, 3) float32 of the solution from the scene's sensor ``sensor``.

    A scene of diffuse patches only is shown directly (B / pi of the first patch hit). With
    specular objects or ``final_gather`` > 0 the eye pass (``_eyepass``) ray-traces through
    mirrors and glass and, with ``final_gather`` = N, gathers N rays at the first diffuse hit.
    ``eye_pass="mitsuba"`` path-traces the derived scene with Mitsuba's ``path`` instead
    (no final gather); ``"auto"`` does so when a specular object is rough or glossy.
    """
    # _eyepass builds on this module: imported here, not at the top.
    from .._formfactors._specular import DEFAULT_MAX_BOUNCES
    from .._formfactors._tracing import TraceScene
    from ._eyepass import choose_eye_pass, derived_scene, eye_pass_integrator

    cam = _sensor(mi_scene, sensor)
    spp = spp or cam.sampler().sample_count()
    bounces = DEFAULT_MAX_BOUNCES if max_bounces is None else max_bounces
    eye_pass = choose_eye_pass(patches, eye_pass, final_gather)
    if eye_pass == "mitsuba":
        scene = derived_scene(patches, radiosity, cam, smooth=smooth)
        # Paths end at the first (black) diffuse hit, so their length is the specular chain's:
        # bound it like diffrad's eye pass and skip Russian roulette (its 1/q weights would
        # add noise where every weight is exactly known).
        depth = bounces + 1
        integrator = mi.load_dict({"type": "path", "max_depth": depth, "rr_depth": depth + 1})
    elif patches.specular or final_gather:
        trace = TraceScene(patches, np.zeros(3), sensor=cam)  # the sensor's world frame
        scene = trace.scene
        integrator = eye_pass_integrator(
            trace, patches, radiosity, smooth=smooth, final_gather=final_gather,
            max_bounces=bounces,
        )  # fmt: skip
    else:
        scene = trace_mesh(patches, np.zeros(3), sensor=cam)  # the sensor's world frame
        integrator = radiosity_integrator(patches, radiosity, smooth=smooth)
    return render_passes(
        scene,
        integrator,
        scene.sensors()[0],
        spp,
        seed=seed,
        desc="render",
        show_progress=show_progress,
    )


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
    cam = _sensor(mi_scene, sensor)
    integrator = mi.load_dict({"type": "path", "max_depth": max_depth})
    return render_passes(
        mi_scene, integrator, cam, spp, seed=seed, desc="path tracing", show_progress=show_progress
    )
