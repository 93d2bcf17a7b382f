"""``--json`` prints JSON alone on stdout, even where Mitsuba logs a warning while loading
(``pane_wall``'s texture holds values above 1: Mitsuba warns, and its own log appender
wrote to stdout, so ``diffrad solve --json | jq`` failed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_solve_json_is_json_alone_while_mitsuba_warns(tmp_path):
    cmd = [sys.executable, "-m", "diffrad", "solve", "scenes/pane_wall.xml", "--out",
           str(tmp_path / "o"), "--max-edge", "1", "--rays", "16", "--no-error-estimate",
           "--quiet", "--json", "--no-cache"]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "exceed the [0, 1] range" in done.stderr  # Mitsuba did warn, on stderr
    report = json.loads(done.stdout)  # and stdout is the report alone
    assert report["scene"] == "scenes/pane_wall.xml"
