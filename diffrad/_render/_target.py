"""Settings for an error target (issue 27): from a pilot run's error estimate (its terms,
``_error``) and stage times, the samples per pixel, form-factor rays and patch edge that
reach a target relative MSE at the least predicted time.

Each term is modelled by how its stage's work changes it, the work by how its time grows:

* ``eye`` falls as 1/spp (independent eye samples); the render's time grows as spp;
* ``solution`` falls as rays^-RAY_EXPONENT (quasi-random rays: 4x the rays cut B's variance
  5.7-6.2x on the Cornell box and the occlusion room, 4^1.25 = 5.7); the tracing stages'
  time (direct light, form factors, solve, and the estimate's replica of them) grows as
  rays x patches;
* ``discretisation`` falls as 1/patches (the bias of piecewise-constant radiosity, first order
  in the edge h, squared; patches grow as h^-2); the tracing time grows with the patches.

Starting from the pilot's settings, the knob whose doubling buys the most predicted error
per predicted second is doubled until the prediction meets the target (``max_steps`` at
most). Knobs the user fixed stay as they are. With ``reused``, the run after the pilot
reads the pilot's traced work (form factors, the replica's and the coarse meshes') from the
cache where neither rays nor patches change: that plan's tracing costs nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .._core._errors import DiffradError

RAY_EXPONENT = 1.25
KNOBS = ("spp", "rays", "patches")


@dataclass(frozen=True)
class Plan:
    """The chosen ``spp``, ``rays`` and ``max_edge``, the ``predicted`` relative MSE and
    seconds, and the doublings taken (``steps``, knob names in order)."""

    spp: int
    rays: int
    max_edge: float
    predicted: float
    seconds: float
    steps: tuple[str, ...]

    def as_dict(self) -> dict:
        return {"spp": self.spp, "rays": self.rays, "max_edge": self.max_edge,
                "predicted_rel_mse": self.predicted, "predicted_seconds": self.seconds,
                "steps": list(self.steps)}  # fmt: skip


def plan_for_target(
    target: float,
    *,
    terms: dict,
    times: dict,
    spp: int,
    rays: int,
    max_edge: float,
    fixed: tuple[str, ...] = (),
    max_steps: int = 24,
    reused: bool = False,
    max_seconds: float | None = None,
) -> Plan:
    """The plan (module docstring) from a pilot's estimate ``terms`` (eye, solution,
    discretisation) and ``times`` (render, trace: seconds; other: the rest) at ``spp``,
    ``rays`` and ``max_edge``; ``fixed``, knobs not to change; ``max_seconds``, no doubling
    past that predicted time (the plan then misses the target)."""
    if not (target > 0 and math.isfinite(target)):
        raise DiffradError(f"target {target}: must be a positive number")
    eye, sol = (max(float(terms.get(k, 0.0)), 0.0) for k in ("eye", "solution"))
    # A plain view's discretisation measured against its gather is that view's term too.
    disc = max(float(terms.get("discretisation", terms.get("discretisation_by_gather", 0.0))), 0.0)
    t_render = max(float(times.get("render", 0.0)), 1e-3)
    t_trace = max(float(times.get("trace", 0.0)), 1e-3)
    t_other = max(float(times.get("other", 0.0)), 0.0)
    free = [k for k in KNOBS if k not in fixed]

    def error(m):
        return eye / m["spp"] + sol * m["rays"] ** -RAY_EXPONENT + disc / m["patches"]

    def seconds(m):
        traced = m["rays"] * m["patches"]
        trace = 0.0 if reused and traced == 1 else t_trace * traced
        return t_render * m["spp"] + trace + t_other

    m = dict.fromkeys(KNOBS, 1)
    steps = []
    while error(m) > target and len(steps) < max_steps and free:

        def gain(knob):
            doubled = {**m, knob: m[knob] * 2}
            return (error(m) - error(doubled)) / (seconds(doubled) - seconds(m))

        best = max(free, key=gain)
        if gain(best) <= 0:
            break  # nothing left to buy: the remaining error is in no knob's term
        if max_seconds is not None and seconds({**m, best: m[best] * 2}) > max_seconds:
            free = [k for k in free if k != best]  # past the time: a cheaper knob may still fit
            continue
        m[best] *= 2
        steps.append(best)
    return Plan(
        spp=int(spp * m["spp"]),
        rays=int(rays * m["rays"]),
        max_edge=float(max_edge / math.sqrt(m["patches"])),
        predicted=float(error(m)),
        seconds=float(seconds(m)),
        steps=tuple(steps),
    )
