"""The ``diffrad`` command line: one module per command, each with ``add_parser(sub)`` and
``run(args)``. Bad input ends in one line on stderr and exit code 2."""

from __future__ import annotations

import os
import sys
import warnings

from .._core._errors import DiffradError, OptionError, OptionWarning
from . import _compare, _fit, _form_factors, _reference, _render, _solve, _sweep
from ._common import Parser, in_flags

EXIT_USAGE = 2

# In the order of ``diffrad --help``.
_MODULES = {
    "solve": _solve,
    "form-factors": _form_factors,
    "reference": _reference,
    "render": _render,
    "fit": _fit,
    "compare": _compare,
    "sweep": _sweep,
}
_COMMANDS = {name: module.run for name, module in _MODULES.items()}


def build_parser() -> Parser:
    parser = Parser(
        prog="diffrad",
        description="Differentiable radiosity for Mitsuba 3 scenes: diffuse patches lit by "
        "any Mitsuba emitter, with mirrors, glass and glossy coatings by ray tracing: form "
        "factors, solve, render, fit, and comparison with Mitsuba's path tracer.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in _MODULES.values():
        module.add_parser(sub)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    text = in_flags(message) if isinstance(message, OptionWarning) else message
    print(f"diffrad: warning: {text}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    warnings.showwarning = _show_warning
    try:
        args = build_parser().parse_args(argv)
        return _COMMANDS[args.command](args)
    except DiffradError as exc:  # a library error about a setting names the flag here
        msg = in_flags(exc) if isinstance(exc, OptionError) else str(exc)
        print(msg if msg.startswith("diffrad") else f"diffrad: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # output piped into e.g. head, which stopped reading
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("diffrad: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print("diffrad: out of memory (try a larger --max-edge or fewer --rays)", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug, not bad input: still one line unless asked for more
        if os.environ.get("DIFFRAD_DEBUG"):
            raise
        first = (str(exc).strip().splitlines() or [""])[0]
        print(
            f"diffrad: internal error: {type(exc).__name__}: {first} "
            "(set DIFFRAD_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
