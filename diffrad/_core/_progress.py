"""Progress bars for long stages (tqdm on stderr, silent when disabled)."""

from __future__ import annotations

from tqdm.auto import tqdm


def progress(iterable, *, desc: str, unit: str = "it", disable: bool = False, total=None):
    return tqdm(iterable, desc=desc, unit=unit, disable=disable, total=total, leave=False)
