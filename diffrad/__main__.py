"""``python -m diffrad``: the command line."""

from ._cli import main

raise SystemExit(main())
