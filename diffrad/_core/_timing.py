"""Wall time per stage of a run."""

from __future__ import annotations

import time

import drjit as dr


class Timer:
    def __init__(self):
        self.times: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def stage(self, name: str, fn, *args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        dr.sync_thread()  # Dr.Jit is asynchronous: finish the work before reading the clock
        # A stage run again (adaptive refinement's rounds) adds to its time.
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t
        return out

    def total(self) -> dict:
        return {**self.times, "total": time.perf_counter() - self._t0}
