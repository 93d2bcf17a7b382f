"""Peak memory per stage (``_core._timing.Timer``): each stage's own peak, nested stages
counted in the stage around them, and the process's high-water mark left as it is (a parent
reading this process's peak with ``wait4`` sees all of it)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from diffrad._core._memory import resident_bytes
from diffrad._core._timing import Timer

MB = 1 << 20


def _hold(megabytes: int) -> float:
    """Touch ``megabytes`` of fresh memory and hold it for 0.1 s (five of the stage's
    samples), then free it."""
    a = np.ones(megabytes * MB // 8)
    time.sleep(0.1)
    return float(a[-1])


@pytest.mark.skipif(resident_bytes() is None, reason="no /proc/self/status to read")
def test_stage_peaks_are_each_stages_own():
    timer = Timer()
    timer.stage("small", _hold, 1)

    def outer():
        timer.stage("inner", _hold, 400)
        return _hold(1)

    timer.stage("outer", outer)
    timer.stage("after", _hold, 1)
    peaks = timer.peaks
    # 400 MB held inside "inner", on top of what was resident before it: "inner" reached it,
    # and so did the stage around it.
    assert peaks["inner"] >= 400 * MB
    assert peaks["outer"] >= peaks["inner"]
    # The stages before and after held 1 MB: their peaks stay below the 400 MB one ("after"
    # sets no new high-water mark, so its peak is what was sampled while it ran, not the
    # process's mark, which "inner" set).
    assert peaks["small"] < peaks["inner"] - 300 * MB
    assert peaks["after"] < peaks["inner"] - 300 * MB
    # The process's mark is untouched: it still holds the 400 MB.
    assert timer.peak() >= peaks["inner"]
