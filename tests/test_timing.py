"""Peak memory per stage (``_core._timing.Timer``): each stage's own peak, nested stages
counted in the stage around them, the process's peak kept across the resets."""

from __future__ import annotations

import numpy as np
import pytest

from diffrad._core._memory import peak_memory_bytes, reset_peak_memory
from diffrad._core._timing import Timer

MB = 1 << 20


def _hold(megabytes: int) -> float:
    """Touch ``megabytes`` of fresh memory (resident while held), then free it."""
    a = np.ones(megabytes * MB // 8)
    return float(a[-1])


@pytest.mark.skipif(not reset_peak_memory(), reason="the system cannot reset a process's peak")
def test_stage_peaks_are_each_stages_own():
    timer = Timer()
    base = peak_memory_bytes()
    timer.stage("small", _hold, 1)

    def outer():
        timer.stage("inner", _hold, 400)
        return _hold(1)

    timer.stage("outer", outer)
    timer.stage("after", _hold, 1)
    peaks = timer.peaks
    # 400 MB held inside "inner" (less what was resident before it, at most the process's
    # own pages then: base): both "inner" and the stage around it reached it.
    assert peaks["inner"] >= 400 * MB
    assert peaks["outer"] >= peaks["inner"]
    # The stages before and after held 1 MB: their peaks stay below the 400 MB one (the
    # reset before each stage is what makes that hold; without it "after" would read it).
    assert peaks["small"] < peaks["inner"] - 300 * MB
    assert peaks["after"] < peaks["inner"] - 300 * MB
    # The process's peak survives the resets.
    assert timer.peak() >= peaks["inner"] >= base
