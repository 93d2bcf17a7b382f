"""``solve_scene``: a scene file solved and rendered with its ``Settings``, as ``diffrad
solve`` runs it (the command line adds only the files and the report)."""

from __future__ import annotations

import dataclasses
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._core._errors import DiffradError, OptionError
from .._core._timing import Timer
from .._formfactors._arealight import area_light_irradiance
from .._formfactors._cache import (
    cache_inputs,
    default_cache_dir,
    inputs_key,
    load_cached,
    store_cached,
)
from .._formfactors._compute import compute_form_factors, effective_options
from .._formfactors._direct import compute_direct_light
from .._formfactors._matrix import FormFactors
from .._patches._mesh import Patches, make_patches
from .._patches._refine import split_with_parents
from .._render._camera import seen_patches
from .._render._error import (
    SEED_OFFSET,
    ErrorEstimate,
    SolutionTerms,
    against_gather,
    at_spp,
    for_image,
    image_error,
    solution_terms,
)
from .._render._passes import PASS_SPP
from .._render._pixel_direct import drawn_lights
from .._render._target import plan_for_target
from .._render._view import render, view_of
from .._scene._load import Scene, load_scene
from .._solvers._adaptive import min_area_for, refinement_marks
from .._solvers._progressive import progressive
from .._solvers._solution import DEFAULT_MAX_ITER
from .._solvers._solve import Solution, solve
from ._policy import candidate_views, for_patches, for_scene
from ._presets import quality
from ._settings import FORM_FACTOR_OPTIONS, Settings
from ._size import check_run_size


@dataclass(frozen=True)
class SceneSolution:
    """A whole run's results: the ``settings`` it ran with (every ``auto`` chosen; ``given``
    as asked), its stages' objects, the image (``None`` without a render) with its error
    estimate, and the wall time per stage."""

    settings: Settings
    given: Settings
    scene: Scene
    patches: Patches
    form_factors: FormFactors | None  # None: progressive, traced per shot
    solution: Solution
    image: np.ndarray | None
    error: ErrorEstimate | None  # None: no image, or no estimate
    terms: SolutionTerms | None  # the solution's own error terms (None: no estimate)
    view: dict  # the keywords ``render`` drew the image with
    film_spp: int | None
    view_estimates: dict | None  # the estimated error of each candidate view, where compared
    refinement: tuple[dict, ...]
    cached: bool  # the form factors came from the cache
    timings: dict
    # Per stage the peak resident memory during it (bytes; empty where the system cannot
    # reset a process's peak), and the whole process's peak at the run's end.
    stage_peaks: dict
    peak_bytes: int
    run_estimate: dict  # patches, rays and peak memory estimated before the work
    target: dict | None  # target_error: the pilot and the plan

    @property
    def radiosity(self) -> np.ndarray:
        return self.solution.radiosity

    @property
    def met_tol(self) -> bool:
        """Converged with its residual within ``tol``. Jacobi and Gauss-Seidel stop on their
        update, which float32 rounding of B can shrink below tol (to 0 at a float32 fixed
        point) while the residual of B stays above it."""
        s = self.solution
        if s.status != "converged":
            return s.status == "no_emission"
        return not (s.method in ("jacobi", "gauss-seidel") and s.residual > self.settings.tol)


def _cache_dir(cache) -> str | None:
    if cache is True:
        return default_cache_dir()
    return os.fspath(cache) if cache else None


def cached_form_factors(patches: Patches, method: str, options: dict, *, cache=True,
                        timer: Timer | None = None, show_progress: bool = True,
                        cluster=None):  # fmt: skip
    """Form factors by ``method`` with its ``options`` (``Settings.form_factor_options``)
    from the cache (keyed by geometry and the method's settings, its defaults included: a
    changed default must not reuse old results) or computed and stored; (form factors,
    whether cached). The entry records its inputs: one copied under another key is
    recomputed. ``cluster``: a ``ClusterRun`` that traces raytrace's rows on Dask workers."""
    timer = timer or Timer()
    directory = _cache_dir(cache)
    inputs = cache_inputs(patches, method, effective_options(method, options))
    key = inputs_key(inputs)
    ff = load_cached(directory, key, expect=inputs) if directory else None
    if ff is not None:
        timer.times["form_factors"] = timer.times.get("form_factors", 0.0)
        return ff, True
    on = {} if cluster is None else {"cluster": cluster}  # rows in blocks: the same F
    ff = timer.stage("form_factors", compute_form_factors, patches, method=method,
                     show_progress=show_progress, **on, **options)  # fmt: skip
    if directory:
        store_cached(directory, key, ff, inputs=inputs)  # warns if it cannot
    return ff, False


def lit_patches(patches: Patches, settings: Settings, *, timer: Timer | None = None,
                show_progress: bool = True, cluster=None) -> Patches:  # fmt: skip
    """``patches`` with the direct irradiance of the scene's non-area emitters (if any);
    ``cluster``: a ``ClusterRun`` whose workers trace it in blocks of patches (the same
    irradiance bit for bit, ``_formfactors._distributed``)."""
    if not patches.lights:
        return patches
    timer = timer or Timer()
    options = {"samples": settings.light_samples, "seed": settings.seed,
               "show_progress": show_progress, **settings.bounces()}  # fmt: skip
    if cluster is None:
        return timer.stage("direct_light", compute_direct_light, patches, **options)
    from .._formfactors._distributed import direct_light_on_cluster

    return timer.stage("direct_light", direct_light_on_cluster, patches, cluster, **options)


def solve_scene(
    scene: str | os.PathLike | Scene,
    settings: Settings | None = None,
    *,
    cache: str | os.PathLike | bool = True,
    show_progress: bool = True,
    frames: int | None = None,
    on_frame: Callable[[str, np.ndarray], None] | None = None,
    on_patches: Callable[[Scene, Patches], None] | None = None,
    cluster=None,
) -> SceneSolution:
    """Load ``scene`` (a Mitsuba XML file, or a loaded ``Scene``), make its patches, light
    them, compute (or read from ``cache``: ``True`` for the user cache, a folder, or
    ``False``) the form factors, solve, refine, estimate the error and render from the
    scene's sensor, as ``settings`` say. ``frames``: every so many iterations (progressive:
    shots) an image is given to ``on_frame(name, image)``; ``on_patches(scene, patches)`` is
    called before the expensive stages (to check room for outputs, say). ``cluster``: a
    ``distributed.Client`` whose workers trace the form factors in row blocks (raytrace
    only; the same F bit for bit as in this process, ``_formfactors._distributed``)."""
    given = settings if settings is not None else Settings()
    if not isinstance(given, Settings):
        raise OptionError("settings", f"expected a diffrad Settings, not {type(given).__name__}")
    if frames is not None and not given.render:
        raise OptionError("render", "frames are images: not with render off", False)
    if frames is not None and given.area_lights == "sampled":
        raise OptionError("area_lights", "shows no reflected-only frames", "sampled")
    if given.explicit_target is not None and not _cache_dir(cache):
        # The pilot's traced work is the final run's where the plan keeps rays and patches:
        # without a cache of the user's, it is kept for this run alone.
        with tempfile.TemporaryDirectory(prefix="diffrad-target-") as folder:
            return solve_scene(scene, given, cache=folder, show_progress=show_progress,
                               frames=frames, on_frame=on_frame, on_patches=on_patches,
                               cluster=cluster)  # fmt: skip
    timer = Timer()
    s, target = given, None
    if given.explicit_target is not None:
        s, target = timer.stage("target", _plan_target, scene, given, cache=cache,
                                cluster=cluster)  # fmt: skip
    asked = s  # the user's settings with the target's plan: what was not chosen for the scene
    source = scene  # as given: a run made again loads the file at its own patch edge
    if not isinstance(scene, Scene):
        scene = timer.stage("load", load_scene, os.fspath(scene), max_edge=s.max_edge,
                            edge_fraction=quality(s.quality).edge_fraction,
                            approximate_bsdf=s.approximate_bsdf)  # fmt: skip
    s = for_scene(s, scene)
    run_estimate = check_run_size(s, scene, show=show_progress)
    if s.render:  # the sensor, checked before the expensive stages
        if not scene.sensors:
            raise DiffradError(f"{scene.path}: the scene has no sensor (render off to solve it)")
        if s.sensor >= len(scene.sensors):
            raise OptionError("sensor", f"the scene has {len(scene.sensors)} sensor(s)",
                              s.sensor)  # fmt: skip
    # The workers load the scene while this process makes its patches.
    on_cluster = _cluster_run(cluster, s, asked, scene)
    patches = timer.stage("patches", make_patches, scene, max_edge=s.max_edge,
                          budget=s.patches)  # fmt: skip
    s = for_patches(s, patches)
    sampled = s.area_lights == "sampled"
    if sampled and (patches.specular or patches.glossy):
        raise OptionError("area_lights", "not with specular objects or glossy coatings (light "
                          "by mirrors, glass and coatings needs the form-factor rays)",
                          "sampled")  # fmt: skip
    if on_patches is not None:
        on_patches(scene, patches)
    patches = lit_patches(patches, s, timer=timer, show_progress=show_progress,
                          cluster=on_cluster)  # fmt: skip
    view = {"sensor": s.sensor, "spp": s.spp, "smooth": s.smooth, "seed": s.seed,
            "final_gather": s.final_gather, "max_bounces": s.max_bounces,
            "eye_pass": s.eye_pass, "direct": s.direct}  # fmt: skip
    run = _Run(s, scene, timer, show_progress, cache, on_cluster)

    def frame(name: str, patches, radiosity) -> None:
        if on_frame is not None:
            on_frame(name, render(patches, radiosity, scene.mi_scene, **view,
                                  show_progress=False))  # fmt: skip

    ff, cached, refinement = None, False, []
    if s.solver == "progressive":
        solution = run.progressive(patches, frames, frame)
    else:
        ff, cached = cached_form_factors(patches, s.form_factors, s.form_factor_options(),
                                         cache=cache, timer=timer, show_progress=show_progress,
                                         cluster=run.cluster)  # fmt: skip
        solution = run.solve(
            patches,
            ff,
            frames=frames,
            callback=(lambda k, b: frame(f"iteration_{k:05d}", patches, b)) if frames else None,
        )
        patches, ff, solution, cached, refinement = run.refine(patches, ff, solution, cached)
    terms = None
    if s.error_estimate:
        terms = timer.stage("error_estimate", run.terms, patches, ff, solution)
    image = error = estimates = film_spp = None
    if s.render:
        image, error, view, estimates, film_spp = run.image(patches, solution, terms, view,
                                                             asked)  # fmt: skip
    if target is not None:
        reached = None if error is None else error.image_rel_mse
        target = {**target, "met": reached is not None and reached <= s.explicit_target}

    def result() -> SceneSolution:
        return SceneSolution(
            settings=s.replace(final_gather=view["final_gather"], spp=view["spp"],
                               eye_pass=view["eye_pass"]),
            given=given,
            scene=scene, patches=patches, form_factors=ff, solution=solution, image=image,
            error=error, terms=terms, view=view, film_spp=film_spp, view_estimates=estimates,
            refinement=tuple(refinement), cached=cached, timings=timer.total(),
            stage_peaks=dict(timer.peaks), peak_bytes=timer.peak(),
            run_estimate=run_estimate, target=target,
        )  # fmt: skip

    if given.target_error != "quality" or error is None:
        return result()
    # The preset's target: its run is the pilot. Where its estimate misses, the plan from it
    # (``_render._target``); where the plan changes the samples alone, the same solution is
    # rendered at them (its estimate's draws with the eye term at those samples), else the
    # run is made again with the plan and the pilot's view.
    goal = quality(s.quality).target
    target = {"target": goal, "from": f"quality {s.quality}"}
    if error.image_rel_mse <= goal:
        target = {**target, "met": True, "escalated": False}
        return result()
    given_knobs = _given_knobs(given)
    if frames is not None:
        given_knobs.append("frames")  # (the frames shown are of the preset's solution)
    if given_knobs:
        # Settings given by hand are the user's choice of cost: the preset's target does
        # not overrule them (a number given as target_error plans around them).
        why = f"{', '.join(given_knobs)} given: the preset's target is not planned"
        target = {**target, "met": False, "escalated": False, "why": why}
        return result()
    pilot = result()
    # The plan keeps the pilot's view: its samples cost what that view's render did, not
    # the candidates' it was compared with.
    chosen, info = _plan_from(pilot, given, goal,
                              max_seconds=PRESET_TIME_FACTOR * pilot.timings["total"],
                              render_seconds=run.view_seconds)  # fmt: skip
    target = {**target, **info}
    steps = info["plan"]["steps"]
    if set(steps) <= {"spp"}:
        if steps:
            image, error, view = run.more_samples(patches, solution, terms, view, error,
                                                  chosen.spp, asked, film_spp, image)  # fmt: skip
        # ``met`` by the draws at the preset's samples, the eye term scaled (no new draws).
        target = {**target, "escalated": bool(steps), "met": error.image_rel_mse <= goal}
        return result()
    # The pilot's view (compared again, each candidate would take the plan's spp).
    chosen = chosen.replace(final_gather=view["final_gather"], eye_pass=view["eye_pass"],
                            target_error=None)  # fmt: skip
    try:
        check_run_size(for_scene(chosen, scene), scene, show=False)
    except OptionError as exc:  # the plan does not fit the machine: the preset's run stands
        target = {**target, "met": False, "escalated": False, "why": str(exc)}
        return dataclasses.replace(pilot, target=target)
    spent, peak = pilot.timings["total"], pilot.peak_bytes
    # Nothing of the pilot is kept while the run is made again (its peak memory is its own).
    pilot = patches = ff = solution = terms = image = error = estimates = run = scene = None
    again = solve_scene(source, chosen, cache=cache, show_progress=show_progress,
                        on_patches=on_patches, cluster=cluster)  # fmt: skip
    timings = dict(again.timings)
    timings["target"] = timings.get("target", 0.0) + spent
    timings["total"] += spent
    target = {**target, "escalated": True, "met": again.error.image_rel_mse <= goal}
    return dataclasses.replace(again, given=given, timings=timings, target=target,
                               peak_bytes=max(again.peak_bytes, peak))  # fmt: skip


class _Run:
    """The solve of one run's patches, as its settings say: sampled area lights, adaptive
    refinement and the solution's error terms."""

    def __init__(self, settings: Settings, scene: Scene, timer: Timer, show: bool, cache,
                 cluster=None):  # fmt: skip
        self.s, self.scene, self.timer, self.show, self.cache = settings, scene, timer, show, cache
        self.cluster = cluster  # a ClusterRun, or None: in this process
        self.partial = None  # patches whose area-light shadow rays are partly blocked
        # Seconds of the image's own view (its scene built and its image rendered), apart
        # from the candidates' it was compared with: what more samples of it cost.
        self.view_seconds: float | None = None

    def progressive(self, patches: Patches, frames, frame) -> Solution:
        """Progressive refinement (shooting, form factors traced per shot); ``frame(name,
        patches, B)`` every ``frames`` shots."""
        s = self.s

        def shot_frame(f):
            frame(f"shot_{f.shots:06d}", patches, f.radiosity)
            frame(f"shot_{f.shots:06d}_ambient", patches, f.with_ambient)

        ambient = {"cohen": True, "open": "open", "none": False}[s.ambient]
        overshoot = {"none": False, "gather": "gather", "ambient": "ambient"}[s.overshoot]
        return self.timer.stage(
            "solve", progressive, patches, tol=s.tol,
            max_shots=(s.max_iter or DEFAULT_MAX_ITER) * patches.n, rays=s.rays, seed=s.seed,
            overshoot=overshoot, ambient=ambient, frames=frames,
            callback=shot_frame if frames else None, mirror_world=s.mirror_world,
            show_progress=self.show,
            **s.bounces(),
        )  # fmt: skip

    def image(self, patches: Patches, solution: Solution, terms, view: dict, asked: Settings):
        """(image, its error estimate, the view that drew it, the estimates of the candidate
        views where compared, the film's spp). ``asked``: the settings as given (with a
        target's plan), whose final gather and spp the scene's choice did not set. Each
        candidate view (``_policy.candidate_views``) is rendered and estimated; the image is
        the one of the lowest estimate."""
        timer, mi_scene = self.timer, self.scene.mi_scene
        film_spp = self.scene.sensors[self.s.sensor].sampler().sample_count()
        candidates = candidate_views(asked, patches, view) if terms is not None else [view]
        shown = []  # [view, image (None: not rendered yet), estimate, eye pass, its renderer]
        for v in candidates:
            # One solution view for the image and its estimate's renders: one scene to trace
            # (Mitsuba's derived scene, where it is the eye pass) and one set of kernels.
            start = timer.times.get("render", 0.0)
            by = timer.stage("render", view_of, patches, solution.radiosity, mi_scene, v)
            # Mitsuba's pass, the dearest per sample, after the first candidate: estimated
            # from its draws with the first image's pixels as weights, rendered if it wins.
            # A later candidate rendered for the comparison takes other seeds, so that its
            # eye noise is independent of the first image's (``against_gather``); if it
            # wins it is rendered again with the view's seed.
            full = not shown or by.eye_pass != "mitsuba"
            image = None
            if full:
                seed = v["seed"] + (SEED_OFFSET if shown else 0)
                image = timer.stage("render", by.render, by.sensor, spp=v["spp"], seed=seed,
                                    show_progress=self.show)  # fmt: skip
            error = None
            if terms is not None:
                error = timer.stage("error_estimate", image_error, patches, solution.radiosity,
                                    terms, mi_scene, view=v, spp=v["spp"] or film_spp,
                                    image=image if full else shown[0][1],
                                    solution_view=by)  # fmt: skip
            seconds = timer.times["render"] - start  # (only its renders: the estimate apart)
            # A later candidate keeps its renderer, to render it again should it win.
            shown.append([v, image, error, by.eye_pass, by if shown else None, seconds])
            del by
        self.view_seconds = shown[0][5]
        if len(shown) == 1:
            return shown[0][1], shown[0][2], view, None, film_spp

        def drawn(v: dict) -> list[int]:  # the lights a view draws at the pixel
            return drawn_lights(patches, v.get("direct", "auto"), v["spp"] or film_spp)

        gathered = shown[0] if shown[0][0]["final_gather"] else None
        for c in shown[1:]:
            # The gather's own bias is second order only where both views draw the same
            # lights at the pixel (a sky is drawn there from some spp on).
            plain = gathered is not None and not c[0]["final_gather"] and gathered[3] == c[3]
            if plain and drawn(gathered[0]) == drawn(c[0]):
                c[2] = against_gather(c[2], gathered[2])
        estimates = {("final_gather" if c[0]["final_gather"] else "plain"): c[2].image_rel_mse
                     for c in shown}  # fmt: skip
        best = min(shown, key=lambda c: c[2].image_rel_mse)
        v, image, error, _, by, self.view_seconds = best
        if best is not shown[0]:  # its image with the view's own seed
            start = timer.times["render"]
            image = timer.stage("render", by.render, by.sensor, spp=v["spp"], seed=v["seed"],
                                show_progress=self.show)  # fmt: skip
            error = for_image(error, image)
            if by.eye_pass == "mitsuba":  # estimated from its draws only: this is its render
                self.view_seconds += timer.times["render"] - start
        return image, error, v, estimates, film_spp

    def more_samples(self, patches, solution, terms, view, error, spp, asked, film_spp,
                     image=None):  # fmt: skip
        """The image of ``view`` (``image``, estimated as ``error``) at ``spp`` samples,
        with its estimate: the same draws with the eye term at those samples
        (``_render._error.at_spp``), where the view draws the same lights at the pixel at
        both sample counts (a sky is drawn there from some spp on), else estimated anew.
        (image, estimate, view)."""
        before = view["spp"] or film_spp
        v = {**view, "spp": spp}
        if drawn_lights(patches, view.get("direct", "auto"), before) != drawn_lights(
            patches, view.get("direct", "auto"), spp
        ):
            asked = asked.replace(spp=spp, final_gather=view["final_gather"],
                                  eye_pass=view["eye_pass"])  # fmt: skip
            return self.image(patches, solution, terms, v, asked)[:3]
        by = self.timer.stage("render", view_of, patches, solution.radiosity,
                              self.scene.mi_scene, v)  # fmt: skip
        # The render at ``before`` samples is the first passes of one at ``spp`` where its
        # passes are all full (the same pass seeds): only the rest is rendered.
        skip = before // PASS_SPP if before % PASS_SPP == 0 and image is not None else 0
        rest = self.timer.stage("render", by.render, by.sensor, spp=spp, seed=v["seed"],
                                show_progress=self.show, skip_passes=skip)  # fmt: skip
        if skip:
            rest = (before * image.astype(np.float64) + (spp - before) * rest) / spp
            rest = rest.astype(np.float32)
        return rest, at_spp(error, before, spp, rest), v

    def solve(self, patches: Patches, ff, **options) -> Solution:
        """The solve; with sampled area lights, B = E + R with R = rho H + rho F R and H the
        area lights' direct irradiance by shadow and cosine rays (``_arealight``)."""
        s = self.s
        options = {"method": s.solver, "tol": s.tol, "max_iter": s.max_iter,
                   "precision": s.precision, "show_progress": self.show, **options}  # fmt: skip
        if s.area_lights != "sampled":
            return self.timer.stage("solve", solve, patches, ff, **options)
        H, self.partial = self.timer.stage(
            "area_lights", area_light_irradiance, patches, samples=s.area_light_samples, seed=s.seed
        )
        if patches.irradiance is not None:
            H = H + patches.irradiance
        reflected = patches.with_sources(emission=np.zeros_like(patches.emission), irradiance=H)
        sol = self.timer.stage("solve", solve, reflected, ff, **options)
        return dataclasses.replace(sol, radiosity=sol.radiosity + patches.emission)

    def refine(self, patches, ff, solution, cached):
        """``refine`` rounds of splitting the patches with a shadow edge or a jump of B to a
        neighbour above ``refine_gradient`` (only those the sensor sees, with refine_where
        'seen' and a render), each lit, traced and solved again."""
        s, timer, rounds = self.s, self.timer, []
        if not s.refine:
            return patches, ff, solution, cached, rounds
        min_area = min_area_for(patches)
        seen = None  # traced once: a child of an unseen patch is unseen, of a seen one may be
        if s.refine_where == "seen" and s.render:
            seen = timer.stage("refine", seen_patches, patches, self.scene.mi_scene,
                               sensor=s.sensor)  # fmt: skip
        for k in range(s.refine):
            marks = timer.stage("refine", refinement_marks, patches, solution.radiosity,
                                min_area=min_area, gradient=s.refine_gradient, seed=s.seed + k,
                                shadow=self.partial)  # fmt: skip
            if seen is not None:
                marks &= seen
            rounds.append({"round": k + 1, "split": int(marks.sum())})
            if not marks.any():
                break
            patches, parent = split_with_parents(patches, marks)
            if seen is not None:
                seen = seen[parent]
            patches = lit_patches(patches, s, timer=timer, show_progress=self.show,
                                  cluster=self.cluster)  # fmt: skip
            ff, cached = cached_form_factors(patches, s.form_factors, s.form_factor_options(),
                                             cache=self.cache, timer=timer,
                                             show_progress=self.show,
                                             cluster=self.cluster)  # fmt: skip
            solution = self.solve(patches, ff)
        return patches, ff, solution, cached, rounds

    def terms(self, patches, ff, solution) -> SolutionTerms:
        """The replica and the coarse solution behind the error estimate (``_render._error``),
        traced as this run traced its own."""
        s = self.s
        if s.solver == "progressive" or s.area_lights == "sampled":
            why = "the progressive solver" if s.solver == "progressive" else "sampled area lights"
            return SolutionTerms(notes=(f"solution, discretisation: not estimated with {why}",))
        return solution_terms(
            self.scene, patches, ff, solution.radiosity, max_edge=patches.max_edge,
            budget=s.patches, light_samples=s.light_samples, seed=s.seed,
            solve_options={"method": s.solver, "tol": s.tol, "precision": s.precision,
                           "max_iter": s.max_iter},
            direct_options=s.bounces(),
            form_factors=lambda p, method, options: cached_form_factors(
                p, method, options, cache=self.cache, show_progress=False,
                cluster=self.cluster)[0],
            lighting=None if self.cluster is None else self._light_on_cluster,
            show_progress=self.show,
        )  # fmt: skip

    def _light_on_cluster(self, patches: Patches, **options) -> Patches:
        from .._formfactors._distributed import direct_light_on_cluster

        return direct_light_on_cluster(patches, self.cluster, **options)


def _cluster_run(client, settings: Settings, asked: Settings, scene: Scene):
    """The form factors' ``ClusterRun`` on ``client`` (None: in this process), its workers
    loading the scene file as this run did (from now on, a task each); they receive the
    patches' arrays (refined and coarse meshes too)."""
    if client is None:
        return None
    if settings.form_factors != "raytrace":
        raise OptionError("form_factors", "a cluster traces raytrace form factors only",
                          settings.form_factors)  # fmt: skip
    import mitsuba as mi

    from .._formfactors._distributed import ClusterRun, SceneSource

    source = SceneSource(scene.path, max_edge=settings.max_edge, budget=settings.patches,
                         load_max_edge=asked.max_edge,
                         edge_fraction=quality(settings.quality).edge_fraction,
                         approximate_bsdf=settings.approximate_bsdf,
                         variant=mi.variant())  # fmt: skip
    return ClusterRun(client, source).prepare()


# A preset's target plans at most this many times the preset run's own time (a scene the
# preset misses by far gets what that buys, and the report says it missed).
PRESET_TIME_FACTOR = 4.0


# What the target's pilot keeps of the user's settings (the rest are the draft preset's).
_PILOT = ("rays", "spp", "max_edge", "patches", "final_gather", "eye_pass", "direct",
          "max_bounces", "light_samples", "solver", "precision", "tol", "max_iter",
          "form_factors", "sensor", "approximate_bsdf", *FORM_FACTOR_OPTIONS)  # fmt: skip


def _plan_target(scene, settings: Settings, *, cache, cluster=None) -> tuple[Settings, dict]:
    """target_error: a pilot run at the draft preset (the run's seed: where the plan keeps
    its rays and patch edge, the run reads the pilot's form factors from ``cache``), then the
    plan (``_plan_from``)."""
    pilot_settings = Settings(quality="draft", seed=settings.seed, target_error=None,
                              **{k: getattr(settings, k) for k in _PILOT})  # fmt: skip
    pilot = solve_scene(scene, pilot_settings, cache=cache, show_progress=False,
                        cluster=cluster)  # fmt: skip
    if pilot.error is None:
        why = "; ".join(pilot.terms.notes if pilot.terms else ())
        raise OptionError("target_error", f"the pilot's image has no error estimate ({why})")
    chosen, info = _plan_from(pilot, settings, settings.explicit_target)
    return chosen, {"target": settings.explicit_target, **info}


# The plan's knob (``_render._target.KNOBS``) that each of these settings fixes.
_KNOB_OF = {"spp": "spp", "rays": "rays", "max_edge": "patches", "patches": "patches"}


def _given_knobs(settings: Settings) -> list[str]:
    """The settings of the plan's knobs that ``settings`` give (spp, rays, and the patch size
    as max_edge or a patch count), by name."""
    given = [k for k in ("spp", "rays", "max_edge") if getattr(settings, k) is not None]
    return given + (["patches"] if settings.patches != "auto" else [])


def _plan_from(pilot: SceneSolution, settings: Settings, goal: float,
               max_seconds: float | None = None,
               render_seconds: float | None = None) -> tuple[Settings, dict]:  # fmt: skip
    """The plan (``_render._target``) from the run ``pilot`` for the error ``goal``:
    ``settings`` (as the user gave them) with spp, rays and the patch edge chosen (those the
    user did not give) and the pilot's view; and the pilot and the plan, for the report.
    ``max_seconds``: the plan's predicted time at most. ``render_seconds``: what the render
    the plan scales cost, where not the pilot's whole render stage (a plan that keeps the
    pilot's view renders that view alone, not every candidate it was compared with)."""
    timings = pilot.timings
    trace = sum(timings.get(k, 0.0) for k in ("direct_light", "form_factors", "solve",
                                               "error_estimate"))  # fmt: skip
    rendered = timings.get("render", 0.0)
    times = {"render": rendered, "trace": trace, "other": timings["total"] - trace - rendered}
    scaled = dict(times)  # what the plan scales
    if render_seconds is not None:
        scaled["render"] = min(render_seconds, rendered)
    fixed = tuple(dict.fromkeys(_KNOB_OF[k] for k in _given_knobs(settings)))
    ff = pilot.form_factors
    rays = ff.options.get("rays", pilot.settings.rays) if ff is not None else pilot.settings.rays
    pilot_spp = pilot.view["spp"]
    plan = plan_for_target(
        goal, terms=pilot.error.terms, times=scaled,
        spp=pilot_spp or pilot.film_spp, rays=rays, max_edge=pilot.patches.max_edge,
        fixed=fixed, reused=True, max_seconds=max_seconds,
    )  # fmt: skip
    # The pilot's view; where the pilot chose it by the views' estimates, the run compares
    # them again (a plain view's estimate is measured against the gather).
    gather = settings.final_gather if pilot.view_estimates else pilot.view["final_gather"]
    chosen = settings.replace(spp=plan.spp, rays=plan.rays, final_gather=gather)
    if "patches" not in fixed:
        chosen = chosen.replace(max_edge=plan.max_edge)
    return chosen, {
        "pilot": {
            "estimated_rel_mse": pilot.error.image_rel_mse,
            "terms": pilot.error.terms,
            "times_s": times,
            "view_render_s": scaled["render"],
            "spp": pilot_spp,
            "film_spp": pilot.film_spp,
            "rays": rays,
            "max_edge": pilot.patches.max_edge,
            "final_gather": pilot.view["final_gather"],
        },
        "plan": plan.as_dict(),
    }
