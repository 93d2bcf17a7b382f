"""Stage 7, the command line (``diffrad``): parses options, runs the stages, writes files.

In: argv. Out: files under ``--out`` and an exit code (0, 2 for bad input). One module per
command (``_solve``, ``_render``, ``_form_factors``, ``_reference``, ``_compare``, ``_fit``);
option groups shared by several commands are declared once in ``_common``.
"""

from ._main import build_parser, main

__all__ = ["build_parser", "main"]
