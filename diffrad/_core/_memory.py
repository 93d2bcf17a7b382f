"""This machine's memory, as Linux's /proc tells it: what a new allocation can have, and
this process's peak."""

from __future__ import annotations

import os
import resource


def _proc_kib(path: str, key: str) -> int | None:
    """The ``key:`` field (kB) of a /proc status file in bytes, or None."""
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``), or None."""
    available = _proc_kib("/proc/meminfo", "MemAvailable")
    if available is not None:
        return available
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def peak_since_reset() -> int:
    """This process's peak resident memory since ``reset_peak_memory`` (or its start):
    Linux's VmHWM (``ru_maxrss`` survives execve, so a process started by a large one would
    report its parent's peak)."""
    peak = _proc_kib("/proc/self/status", "VmHWM")
    if peak is not None:
        return peak
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


_before_resets = 0  # the process's peak as it stood at the last reset


def peak_memory_bytes() -> int:
    """This process's peak resident memory so far, across ``reset_peak_memory``'s resets."""
    return max(_before_resets, peak_since_reset())


def reset_peak_memory() -> bool:
    """Reset this process's peak resident memory to its current one (Linux: writing 5 to
    /proc/self/clear_refs), so that the next ``peak_memory_bytes`` is a stage's own peak;
    False where the system does not allow it."""
    global _before_resets
    peak = peak_since_reset()
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return False
    _before_resets = max(_before_resets, peak)
    return True
