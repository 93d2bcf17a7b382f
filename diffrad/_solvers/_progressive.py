"""Progressive refinement radiosity (Cohen, Chen, Wallace & Greenberg 1988): method
``progressive``.

State: radiosity B and unshot radiosity dB per patch (both start at E), float64 on the host,
O(n). Each *shot* takes a patch i with the most unshot power A_i sum_c |dB_ic| and
distributes it: every receiver j gets

    dB_j += rho_j F_ji dB_i,   B_j += the same,   F_ji = A_i F_ij / A_j (reciprocity),

and dB_i = 0. No form-factor matrix is stored: F_ij is estimated on the fly from ``rays``
rays traced from the shooter with the same stratified cosine rays as the ``raytrace``
form factors (``Tracer.rays``): a ray of i whose first hit is the front of j carries the
power A_i dB_i / rays to j. With the same ``rays`` and ``seed`` the rays, and so the F, are
exactly those of ``compute_form_factors(patches, rays=rays, seed=seed)``: progressive
refinement then solves B = E + diag(rho) F' B with F' = A^-1 F^T A
(``diffrad._solvers._southwell.reciprocal_form_factors``), the system Southwell's ``reciprocity``
mode solves; it is Southwell relaxation in power (Gortler, Cohen & Slusallek 1993), and
B - dB is exactly Southwell's iterate. A patch shoots the same rays every time it shoots.

Solids (``_patches._solids``): a ray that starts buried inside one carries nothing, and A_i
is the patch's exposed area, A_i kept_i / rays from the same rays (``_exposure``), so that
the rows are again those of ``raytrace`` (fractions of the kept rays).

Batches. One kernel traces the rays of the ``batch`` patches with the most unshot power (only
patches with unshot power > 0). They shoot simultaneously from their unshot radiosity before
the batch; power one of them receives from another in the same batch is kept for a later
shot. This is block Southwell: it converges the same way (every shot lowers the total unshot
power by at least (1 - rho_max) times its own power) but may spend shots on patches a
one-by-one order would have skipped; ``batch=1`` is the classical algorithm. Shots are
counted per patch (a batch of k is k shots).

Ambient term (Cohen et al. 1988), for display only: ambient = R sum_i dB_i A_i / sum_i A_i
with R = 1 / (1 - rho_avg), rho_avg the area-weighted mean reflectance (per channel); the
displayed value is B + rho * ambient. Before the first shot B = dB = E, so it is
E_i + rho_i R sum_j A_j E_j / sum_j A_j: in a closed box with uniform rho and E exactly
E / (1 - rho), the furnace answer. It vanishes with the unshot power:
|ambient_c| <= R_c sum_i A_i |dB_ic| / sum_i A_i.

Cohen's R assumes a closed scene: all reflected power is reflected again. Where rays escape
(the Cornell box is open at the front) it over-brightens the early images. ``ambient="open"``
lets a fraction e of the power escape at every bounce: ambient = (1 - e) sum_i dB_i A_i /
sum_i A_i / (1 - (1 - e) rho_avg), with e the area-weighted mean escape fraction (rays that
hit nothing / rays) of the patches that have shot so far, known from their own rays. Before
the first shot e = 0, and in a closed scene e = 0 up to rays lost in float32 cracks, so it is
then Cohen's term; it is never larger than Cohen's (same sign and (1 - e) / (1 - (1 - e)
rho) <= 1 / (1 - rho)).

Overshooting (over-relaxation): the shooter sends more than its unshot radiosity, by an
estimate of what it will receive later, so that dB_i becomes negative (negative power is
then shot like positive; patches are chosen by |power|). ``overshoot="gather"`` (or True)
uses rho_i sum_j F_ij dB_j, the radiosity i would gather from the current unshot radiosity
through its own rays (Gortler, Cohen & Slusallek 1993's overshooting; free here: the
shooter's rays are traced anyway); ``overshoot="ambient"`` uses rho_i * ambient (Feda &
Purgathofer 1992), with the term ``ambient`` selects (Cohen's where ``ambient`` is False).
Both converge to the same solution; the gain in shots is measured in
``experiments/convergence.py``.

Stopping: unshot power / emitted power = sum_i A_i sum_c |dB_ic| / sum_i A_i sum_c E_ic < tol.
Power is accounted exactly: per shot, the power of its rays that hit a patch (incident power
H, before reflectance) plus that of rays that hit nothing (``escaped_power``: through an
opening, or lost in float32 cracks) equals the power shot, so that emitted power =
absorbed sum (1 - rho) H + escaped + unshot, up to float64 rounding.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import drjit as dr
import mitsuba as mi
import numpy as np

from .._core._errors import DiffradError, OptionError
from .._core._progress import progress
from .._formfactors._matrix import MIN_RAYS_SHARE
from .._formfactors._raytrace import CHUNK_RAYS, DEFAULT_RAYS
from .._formfactors._specular import DEFAULT_MAX_BOUNCES, mirror_world_hits
from .._formfactors._tracing import Tracer, kept_rays
from .._patches._mesh import Patches
from ._solution import DEFAULT_MAX_ITER, DEFAULT_TOL, Solution, check_direct_light, check_tol

DEFAULT_BATCH = 16  # shooters per kernel (16 x 1024 rays)
OVERSHOOT = (False, True, "gather", "ambient")
AMBIENT = (False, True, "cohen", "open")


@dataclass(frozen=True, eq=False)
class Frame:
    """State after ``shots`` shots, passed to the ``callback``."""

    # The fields in W/m^2 or W, which scale with the source (``_solution.rescaled``).
    SCALED: ClassVar[tuple[str, ...]] = ("radiosity", "with_ambient", "ambient", "escaped_power")

    shots: int
    batches: int
    radiosity: np.ndarray  # (n, 3) B without the ambient term
    with_ambient: np.ndarray  # (n, 3) B + rho * ambient
    ambient: np.ndarray  # (3,) the ambient radiosity (Cohen's, or "open" if chosen)
    unshot: float  # unshot power / emitted power
    escaped_power: np.ndarray  # (3,) W shot so far by rays that hit nothing
    show_ambient: bool  # the ``ambient`` option is not False
    escape: float  # area-weighted mean escape fraction of the patches that have shot

    @property
    def displayed(self) -> np.ndarray:
        """What to render: ``with_ambient`` if the ambient option is on, else ``radiosity``."""
        return self.with_ambient if self.show_ambient else self.radiosity


@dataclass(frozen=True, eq=False)
class ProgressiveSolution(Solution):
    """A Solution with progressive refinement's state. ``radiosity`` is B (no ambient term);
    ``iterations`` counts shots; ``history`` is unshot power / emitted power before each
    batch and at the end; ``residual`` is max|dB| / max|E| (Southwell's residual of B - dB;
    B's own residual in the F' system is diag(rho) F' dB)."""

    SCALED: ClassVar[tuple[str, ...]] = (
        "radiosity", "displayed", "unshot_radiosity", "incident_power", "ambient",
        "shot_power", "escaped_power", "emitted_power",
    )  # fmt: skip

    displayed: np.ndarray | None = None  # B + rho * ambient (B if ambient=False)
    unshot_radiosity: np.ndarray | None = None  # (n, 3) dB
    incident_power: np.ndarray | None = None  # (n, 3) H: power received before reflectance
    ambient: np.ndarray | None = None  # (3,)
    escape: float = 0.0  # area-weighted mean escape fraction of the patches that have shot
    unshot: float = math.nan  # final unshot power / emitted power
    shots: int = 0
    batches: int = 0
    shot_power: np.ndarray | None = None  # (3,) W shot in all (signed, with overshooting)
    escaped_power: np.ndarray | None = None  # (3,) W of rays that hit nothing
    emitted_power: np.ndarray | None = None  # (3,) sum A E
    rays: int = DEFAULT_RAYS
    seed: int = 0
    batch: int = DEFAULT_BATCH
    overshoot: str | bool = False
    history_shots: tuple[int, ...] = ()  # shots before each history point
    history_residual: tuple[float, ...] = ()  # max|dB| / max|E| at each point
    history_seconds: tuple[float, ...] = ()


def _positive_int(value, name: str, *, zero: bool = False) -> None:
    low = 0 if zero else 1
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
        what = "a non-negative" if zero else "a positive"
        raise OptionError(name, f"must be {what} integer", value)


def shooter_rays(tracer: Tracer, ids: np.ndarray, rays: int, seed: int):
    """The rays of patches ``ids`` (any order), identical to those ``Tracer.rays`` makes for
    each of them (and so to the ``raytrace`` form factors of the same rays and seed).

    ``Tracer.rays(first, count, ...)`` takes patch ``first + k // rays`` for ray k; passing
    ``first`` as a per-ray array ``ids[k // rays] - k // rays`` (mod 2^32) makes that patch
    ``ids[k // rays]`` without touching the generator, and keeps the patch ids out of the
    kernel's source, so every batch reuses one compiled kernel."""
    count = len(ids)
    k = dr.arange(mi.UInt32, count * rays) // rays
    first = dr.gather(mi.UInt32, mi.UInt32(np.asarray(ids, dtype=np.uint32)), k) - k
    return tracer.rays(first, count, rays, seed)


def _exposure(tracer: Tracer, n: int, rays: int, seed: int) -> np.ndarray | float:
    """(n,) the share of each patch's shooting rays that are not buried inside a solid
    (``_patches._solids``; at least half a ray's, as ``FormFactors.exposed_area``): its
    exposed area over its area, from the same rays ``raytrace`` normalises its rows by. 1
    where the scene has no solid."""
    if tracer.tri_solid is None:
        return 1.0
    kept = np.empty(n)
    per_chunk = max(1, CHUNK_RAYS // rays)
    for first in range(0, n, per_chunk):
        count = min(per_chunk, n - first)
        buried = tracer.first_hit(tracer.rays(first, count, rays, seed), details=True)[3]
        kept[first : first + count] = np.maximum(kept_rays(buried, count, rays), MIN_RAYS_SHARE)
    return kept / rays  # (``FormFactors.exposed_area``'s)


def _check(patches, tol, max_shots, rays, seed, batch, overshoot, ambient, frames, callback):
    check_tol(tol)
    if max_shots is not None:
        _positive_int(max_shots, "max_shots", zero=True)
    _positive_int(rays, "rays")
    if not (isinstance(seed, int) and 0 <= seed < 2**32):
        raise OptionError("seed", "must be an integer in [0, 2^32)", seed)
    _positive_int(batch, "batch")
    if not any(overshoot is o or (isinstance(o, str) and overshoot == o) for o in OVERSHOOT):
        raise OptionError("overshoot", "choose False, True, 'gather' or 'ambient'", overshoot)
    if not any(ambient is a or (isinstance(a, str) and ambient == a) for a in AMBIENT):
        raise OptionError("ambient", "choose False, True, 'cohen' or 'open'", ambient)
    if frames is not None:
        _positive_int(frames, "frames")
        if callback is None:
            raise OptionError("frames", "needs a callback to receive the frames")
    if callback is not None and not callable(callback):
        raise DiffradError("callback must be callable")
    if patches.n >= 2**31:
        raise DiffradError(f"{patches.n} patches: progressive refinement supports < 2^31")


def progressive(
    patches: Patches,
    *,
    tol: float = DEFAULT_TOL,
    max_shots: int | None = None,
    rays: int = DEFAULT_RAYS,
    seed: int = 0,
    batch: int = DEFAULT_BATCH,
    overshoot: bool | str = False,
    ambient: bool | str = True,
    frames: int | None = None,
    callback: Callable[[Frame], None] | None = None,
    mirror_world: bool = True,
    max_bounces: int = DEFAULT_MAX_BOUNCES,
    show_progress: bool = False,
) -> ProgressiveSolution:
    """Progressive refinement with form factors traced on the fly (module docstring).

    ``max_shots`` defaults to ``DEFAULT_MAX_ITER`` sweeps (n shots each); 0 returns the
    initial state. With ``frames=K`` the ``callback`` gets a ``Frame`` after every K shots
    (batches are cut so that K divides the shot count exactly); without ``frames`` it is
    called after every batch. ``ambient`` (True or "cohen": Cohen et al.'s term, "open": with
    the measured escape, False: none) picks what ``Frame.displayed`` and ``Solution.displayed``
    show; ``radiosity`` never includes an ambient term. With ``mirror_world`` the shot rays
    continue through specular objects (``_specular.transport``), as ``raytrace`` does."""
    _check(patches, tol, max_shots, rays, seed, batch, overshoot, ambient, frames, callback)
    check_direct_light(patches)
    if patches.glossy:
        warnings.warn(
            "progressive refinement does not follow the coatings of split BSDFs (raytrace "
            "form factors do): their glossy reflection is left out of the transport, and "
            "their diffuse lobe takes light evenly from all directions (no g(mu))",
            stacklevel=2,
        )
    mode = "gather" if overshoot is True else overshoot
    open_ambient = ambient == "open"
    t0 = time.perf_counter()
    n = patches.n
    if max_shots is None:
        max_shots = DEFAULT_MAX_ITER * n
    rho = np.asarray(patches.reflectance, dtype=np.float64)
    E = np.asarray(patches.source, dtype=np.float64)
    # Nothing to shoot (returned below) needs no tracer. A patch partly inside a solid sends
    # and takes light on its exposed area alone.
    tracer = Tracer(patches) if np.any(E > 0) else None
    area = np.asarray(patches.area, dtype=np.float64)
    if tracer is not None:
        area = area * _exposure(tracer, n, rays, seed)
    emitted = (area[:, None] * E).sum(axis=0)
    total = float(emitted.sum())
    B, dB = E.copy(), E.copy()
    H = np.zeros((n, 3))
    shot_power, escaped = np.zeros(3), np.zeros(3)
    rho_avg = (area[:, None] * rho).sum(axis=0) / area.sum()
    escape = np.zeros(n)  # escape fraction of each patch's rays, known once it has shot
    has_shot = np.zeros(n, dtype=bool)

    def escape_estimate() -> float:
        shot_area = area[has_shot].sum()
        return float((area * escape)[has_shot].sum() / shot_area) if shot_area > 0 else 0.0

    def ambient_term() -> np.ndarray:
        """Cohen et al.'s R sum dB A / sum A, or with escape e: (1 - e) / (1 - (1 - e) rho)."""
        keep = 1.0 - escape_estimate() if open_ambient else 1.0
        return keep * (area[:, None] * dB).sum(axis=0) / ((1.0 - keep * rho_avg) * area.sum())

    def solution(status: str, shots: int, batches: int, hist) -> ProgressiveSolution:
        amb = ambient_term()
        shown = B + rho * amb if ambient is not False else B.copy()
        scale = float(E.max()) if total > 0 else 1.0
        return ProgressiveSolution(
            B,
            "progressive",
            shots,
            float(np.abs(dB).max()) / scale,
            tuple(hist[0]),
            status,
            time.perf_counter() - t0,
            displayed=shown,
            unshot_radiosity=dB,
            incident_power=H,
            ambient=amb,
            escape=escape_estimate(),
            unshot=hist[0][-1] if hist[0] else 0.0,
            shots=shots,
            batches=batches,
            shot_power=shot_power,
            escaped_power=escaped,
            emitted_power=emitted,
            rays=rays,
            seed=seed,
            batch=batch,
            overshoot=mode,
            history_shots=tuple(hist[1]),
            history_residual=tuple(hist[2]),
            history_seconds=tuple(hist[3]),
        )

    hist = ([], [], [], [])
    if total <= 0:
        return solution("no_emission", 0, 0, hist)
    mirror = mirror_world and bool(patches.specular)
    batch = min(batch, max(1, CHUNK_RAYS // rays), n)
    scale = float(E.max())
    shots = batches = 0
    status = "max_shots"
    bar = progress(
        None, desc="progressive", unit="shot", total=max_shots, disable=not show_progress
    )
    # Per patch, kept up to date where dB changes: unshot power A sum_c |dB| and max_c |dB|.
    power = area * np.abs(dB).sum(axis=1)
    peak = np.abs(dB).max(axis=1)
    while True:
        unshot = float(power.sum()) / total
        hist[0].append(unshot)
        hist[1].append(shots)
        hist[2].append(float(peak.max()) / scale)
        hist[3].append(time.perf_counter() - t0)
        if unshot < tol:
            status = "converged"
            break
        if shots >= max_shots:
            break
        k = min(batch, max_shots - shots, int(np.count_nonzero(power)))
        if frames is not None:
            k = min(k, frames - shots % frames)
        ids = np.argpartition(power, n - k)[n - k :] if k < n else np.arange(n)

        ray = shooter_rays(tracer, ids, rays, seed)
        if mirror:  # each ray's stream is its raytrace index: the same F, shot or stored
            r = dr.arange(mi.UInt32, k * rays)
            shooter = dr.gather(mi.UInt32, mi.UInt32(ids.astype(np.uint32)), r // rays)
            stream = shooter * rays + r % rays
            hit, weight, _, buried = mirror_world_hits(tracer, ray, stream, seed, max_bounces,
                                                       (k, rays))  # fmt: skip
        else:
            hit, _, _, buried = tracer.first_hit(ray, details=True)
            hit = np.array(hit, dtype=np.int64).reshape(k, rays)
            weight = (hit >= 0).astype(np.float64)
            buried = None if buried is None else np.array(buried, dtype=bool).reshape(k, rays)
        # Each shooter's rays that leave its exposed area (``raytrace``'s).
        own = rays if buried is None else np.maximum(kept_rays(buried, k, rays), 1)[:, None]
        if buried is not None:
            hit[buried], weight[buried] = -1, 0.0
        # (k, rays, 1) grey or (k, rays, 3) RGB ray weights (coloured mirrors or glass).
        weight = weight if weight.ndim == 3 else weight[..., None]
        valid = hit >= 0
        target = np.where(valid, hit, 0)
        amount = dB[ids].copy()
        if mode == "gather":  # rho_i sum_j F_ij dB_j from the shooter's own rays
            gathered = (dB[target] * weight).sum(axis=1) / own
            amount += rho[ids] * gathered
        elif mode == "ambient":
            amount += rho[ids] * ambient_term()
        dB[ids] -= amount
        per_ray = area[ids, None] * amount / own  # (k, 3) power carried by each ray
        hits_per_shooter = weight.sum(axis=1)  # (k, 1) or (k, 3)
        escape[ids] = 1.0 - hits_per_shooter.mean(axis=1) / np.ravel(own)
        has_shot[ids] = True
        # Incident power per receiver: rays of the batch summed per distinct receiver u, so
        # that only the rows that change are touched (O(k rays) plus O(n) integer passes).
        receivers = hit[valid]
        owner = np.nonzero(valid)[0]
        w = weight[valid]
        u = np.flatnonzero(np.bincount(receivers, minlength=n))
        slot = np.searchsorted(u, receivers)
        incident = np.stack(
            [
                np.bincount(slot, per_ray[owner, c] * w[:, min(c, w.shape[1] - 1)], len(u))
                for c in range(3)
            ],
            axis=1,
        )
        H[u] += incident
        shot_power += (per_ray * own).sum(axis=0)
        escaped += ((own - hits_per_shooter) * per_ray).sum(axis=0)
        gain = rho[u] * incident / area[u, None]
        B[u] += gain
        dB[u] += gain
        for rows in (ids, u):
            power[rows] = area[rows] * np.abs(dB[rows]).sum(axis=1)
            peak[rows] = np.abs(dB[rows]).max(axis=1)
        shots += k
        batches += 1
        bar.update(k)
        if callback is not None and (frames is None or shots % frames == 0):
            amb = ambient_term()
            callback(
                Frame(
                    shots,
                    batches,
                    B.copy(),
                    B + rho * amb,
                    amb,
                    float(power.sum()) / total,
                    escaped.copy(),
                    ambient is not False,
                    escape_estimate(),
                )
            )
    bar.close()
    return solution(status, shots, batches, hist)
