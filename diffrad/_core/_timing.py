"""Wall time and peak memory per stage of a run."""

from __future__ import annotations

import threading
import time

import drjit as dr

from ._memory import peak_memory_bytes, resident_bytes

# How often a stage samples the process's resident memory (seconds).
SAMPLE_S = 0.02


class _Sampler(threading.Thread):
    """The largest resident memory seen every ``SAMPLE_S`` until ``stop``: a stage's peak
    where it sets no new high-water mark for the process. (Resetting the mark instead would
    also lower the peak a parent reads for this process with ``wait4``.)"""

    def __init__(self):
        super().__init__(daemon=True)
        self.peak = resident_bytes() or 0
        self._done = threading.Event()

    def run(self):
        while not self._done.wait(SAMPLE_S):
            self.peak = max(self.peak, resident_bytes() or 0)

    def stop(self) -> int:
        self._done.set()
        self.join()
        return max(self.peak, resident_bytes() or 0)


# The samplers of the stages in progress, outermost first (of every Timer: a target run's
# pilot runs inside the run's "target" stage): a stage's peak counts in those around it.
_OPEN: list[_Sampler] = []


class Timer:
    """Seconds per stage (``times``) and the peak resident memory during each stage
    (``peaks``, bytes): the process's high-water mark where the stage raised it (exact),
    else the largest resident memory sampled while it ran. A stage run again keeps the
    larger peak; a stage inside another counts in both."""

    def __init__(self):
        self.times: dict[str, float] = {}
        self.peaks: dict[str, int] = {}
        self._t0 = time.perf_counter()

    def stage(self, name: str, fn, *args, **kwargs):
        before = peak_memory_bytes()
        sampler = _Sampler()
        sampler.start()
        _OPEN.append(sampler)
        t = time.perf_counter()
        try:
            out = fn(*args, **kwargs)
            dr.sync_thread()  # Dr.Jit is asynchronous: finish the work before reading the clock
        finally:
            _OPEN.remove(sampler)
            sampled = sampler.stop()
            after = peak_memory_bytes()
            own = after if after > before else sampled
            for outer in _OPEN:
                outer.peak = max(outer.peak, own)
        # A stage run again (adaptive refinement's rounds) adds to its time.
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t
        self.peaks[name] = max(self.peaks.get(name, 0), own)
        return out

    def total(self) -> dict:
        return {**self.times, "total": time.perf_counter() - self._t0}

    @staticmethod
    def peak() -> int:
        """The process's peak resident memory so far."""
        return peak_memory_bytes()
