"""Shared helpers of the experiment scripts (not part of the diffrad package)."""

from __future__ import annotations

import subprocess
import sys

# A parent that only waits for one child: its RUSAGE_CHILDREN maximum is that child's peak.
_PEAK = (
    "import resource, subprocess, sys, time; t = time.perf_counter(); "
    "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); "
    "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
    "r.returncode)"
)


def run_peak(argv: list[str]) -> tuple[float, float]:
    """(wall seconds, peak resident memory in MB) of one command run as its own process."""
    out = subprocess.run([sys.executable, "-c", _PEAK, *argv], capture_output=True, text=True)
    seconds, kb, code = out.stdout.split()
    if int(code) != 0:
        raise RuntimeError(f"{' '.join(argv)} failed with exit code {code}")
    return float(seconds), int(kb) / 1024


def _status_mb(key: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_rss_mb() -> float:
    """This process's resident-set high-water mark (Linux VmHWM)."""
    return _status_mb("VmHWM")


def rss_mb() -> float:
    """This process's resident set now (Linux VmRSS)."""
    return _status_mb("VmRSS")


def reset_peak_rss() -> None:
    try:  # Linux: "5" resets the resident-set high-water mark to the current resident set
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
