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


def peak_memory_bytes() -> int:
    """This process's peak resident memory so far: Linux's VmHWM (``ru_maxrss`` survives
    execve, so a process started by a large one would report its parent's peak)."""
    peak = _proc_kib("/proc/self/status", "VmHWM")
    if peak is not None:
        return peak
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def resident_bytes() -> int | None:
    """This process's resident memory now (Linux VmRSS), or None."""
    return _proc_kib("/proc/self/status", "VmRSS")
