"""The package layout is the pipeline: import-linter's contracts in pyproject.toml (each stage
imports only the stages before it and the shared core; no import cycles anywhere)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_hold():
    lint = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run(
        [str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "Contracts: 2 kept, 0 broken." in out.stdout


def test_stage_packages_name_what_flows_in_and_out():
    """Each stage's docstring says what it takes and what it gives (docs/architecture.md)."""
    import diffrad

    pkg = Path(diffrad.__file__).parent
    stages = sorted(p.name for p in pkg.iterdir() if p.is_dir() and (p / "__init__.py").exists())
    assert stages == [
        "_cli", "_core", "_formfactors", "_inverse", "_patches", "_pipeline", "_render",
        "_scene", "_solvers",
    ]  # fmt: skip
    for name in stages:
        doc = __import__(f"diffrad.{name}", fromlist=["_"]).__doc__ or ""
        if name != "_core":
            assert "In:" in doc and "Out:" in doc, name
