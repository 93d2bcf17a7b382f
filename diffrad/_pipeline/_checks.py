"""Value checks of the settings, each written once: ``Settings`` runs them on every value it
is given, and the command line's argument types are these checks after parsing the text
(``_cli._common``). Each raises ``OptionError`` naming the parameter."""

from __future__ import annotations

import math
import numbers

from .._core._errors import OptionError
from .._patches._mesh import check_budget
from .._render._passes import PASS_SPP

UINT32 = 1 << 32  # seeds and loop counters (bounces, gather rays) are 32-bit in Dr.Jit
# Render passes of PASS_SPP samples (``_render._passes``) have distinct seeds across renders
# for up to 2^16 passes: beyond that more samples repeat another seed's, and the list of
# passes alone ran out of memory at spp 1e11.
MAX_SPP = PASS_SPP << 16


def _integer(name: str, value) -> int:
    # bool is an int in Python; True rays is a mistake, not 1.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise OptionError(name, f"{value!r} is not an integer")
    return int(value)


def _real(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise OptionError(name, f"{value!r} is not a number")
    return float(value)


def positive_int(name: str, value) -> int:
    value = _integer(name, value)
    if value <= 0:
        raise OptionError(name, f"{value} must be a positive integer")
    return value


def nonneg_int(name: str, value) -> int:
    value = _integer(name, value)
    if value < 0:
        raise OptionError(name, f"{value} must be >= 0")
    return value


def uint32_int(name: str, value) -> int:
    """A seed or a loop count: an integer in [0, 2^32), Dr.Jit's and Mitsuba's unsigned 32-bit
    range (a larger seed wrapped around silently, max_bounces failed inside Dr.Jit)."""
    value = _integer(name, value)
    if not 0 <= value < UINT32:
        raise OptionError(name, f"{value} must be an integer in [0, 2^32)")
    return value


def spp_count(name: str, value) -> int:
    value = positive_int(name, value)
    if value > MAX_SPP:
        raise OptionError(name, f"{value} must be at most {MAX_SPP} (2^16 render passes of "
                                f"{PASS_SPP})")  # fmt: skip
    return value


def positive_float(name: str, value) -> float:
    value = _real(name, value)
    if not (value > 0 and math.isfinite(value)):
        raise OptionError(name, f"{value} must be a positive finite number")
    return value


def target(name: str, value) -> float | str | None:
    """An error target: a relative MSE in (0, 1), "quality" (the preset's) or "off" (None)."""
    if isinstance(value, str):
        return None if choice(name, value, ("quality", "off")) == "off" else "quality"
    return open_unit_float(name, value)


def open_unit_float(name: str, value) -> float:
    """A relative tolerance: a number in (0, 1). At 1 or above the start already meets it
    (``tol=2`` stopped after one sweep as "converged", B 47-100% low)."""
    value = _real(name, value)
    if not 0 < value < 1:  # NaN too
        raise OptionError(name, f"{value} must be a number in (0, 1)")
    return value


def relative_jump(name: str, value) -> float:
    """A jump |a - b| relative to the mean (a + b) / 2 of non-negative a, b: in (0, 2), since
    |a - b| <= a + b; at 2 or above no jump could exceed it."""
    value = _real(name, value)
    if not 0 < value < 2:
        raise OptionError(name, f"{value} must be a number in (0, 2): a jump between "
                                "non-negative values is at most twice their mean")  # fmt: skip
    return value


def patch_budget(name: str, value) -> int | str:
    """A patch budget as ``make_patches`` takes it: "auto", "off" or a positive count (its
    own check, which names the parameter ``patches``)."""
    return check_budget(value)


def choice(name: str, value, choices) -> str:
    if value not in choices:
        raise OptionError(name, f"choose one of {', '.join(choices)}", value)
    return value


def flag(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise OptionError(name, f"{value!r} is not True or False")
    return value
