"""Wall time and peak memory per stage of a run."""

from __future__ import annotations

import time

import drjit as dr

from ._memory import peak_memory_bytes, peak_since_reset, reset_peak_memory

# The running peak of each stage in progress in this process, outermost first, of every
# Timer (a target run's pilot runs inside the run's own "target" stage).
_OPEN: list[int] = []


def _note(peak: int) -> None:
    _OPEN[:] = [max(p, peak) for p in _OPEN]


class Timer:
    """Seconds per stage (``times``) and, where Linux lets a process reset its peak resident
    memory, the peak during each stage (``peaks``, bytes; empty where it cannot). A stage
    inside another counts toward both."""

    def __init__(self):
        self.times: dict[str, float] = {}
        self.peaks: dict[str, int] = {}
        self._t0 = time.perf_counter()

    def stage(self, name: str, fn, *args, **kwargs):
        _note(peak_since_reset())  # what the stages around this one reached so far
        resettable = reset_peak_memory()
        _OPEN.append(0)
        t = time.perf_counter()
        try:
            out = fn(*args, **kwargs)
            dr.sync_thread()  # Dr.Jit is asynchronous: finish the work before reading the clock
        finally:
            own = max(_OPEN.pop(), peak_since_reset())
            _note(own)
        # A stage run again (adaptive refinement's rounds) adds to its time.
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t
        if resettable:
            self.peaks[name] = max(self.peaks.get(name, 0), own)
        return out

    def total(self) -> dict:
        return {**self.times, "total": time.perf_counter() - self._t0}

    @staticmethod
    def peak() -> int:
        """The process's peak resident memory so far (across the stages' resets)."""
        return peak_memory_bytes()
