"""The import contracts of pyproject.toml ([tool.importlinter]: the layers, the client apart, no cycles) hold.

Runs ``lint-imports`` (import-linter, a dev dependency) on this checkout's packages: service/ and clients/ come first
on its PYTHONPATH, whatever copy of the project the environment has installed.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_import_contracts_hold():
    exe = Path(sys.executable).with_name("lint-imports")
    assert exe.exists(), f"{exe} not found: install the dev extras (pip install -e '.[dev]'; ./scripts/test does)"
    path = [str(REPO / "service"), str(REPO / "clients"), os.environ.get("PYTHONPATH", "")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in path if p)}
    r = subprocess.run([str(exe), "--no-cache", "--no-logo"], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, f"lint-imports exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
