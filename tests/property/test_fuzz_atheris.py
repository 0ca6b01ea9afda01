"""Runs the atheris (libFuzzer) harnesses in fuzz/ for a bounded number of inputs with a fixed seed.

Skipped unless atheris (the optional extra ``fuzz``) is installed. Each harness runs in its own process (libFuzzer
owns the process and exits at the end); a crash input is written to the test's tmp dir and the test fails.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("atheris")

ROOT = Path(__file__).resolve().parents[2]
HARNESSES = {"fuzz_codec.py": 20_000, "fuzz_client_parser.py": 1_500}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("harness", list(HARNESSES))
def test_harness_runs_clean(harness, tmp_path):
    runs = HARNESSES[harness]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "fuzz" / harness), f"-runs={runs}", "-seed=1", "-max_len=1200", "-len_control=0",
         f"-artifact_prefix={tmp_path}/", "-print_final_stats=1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=100)
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, tail
    assert f"Done {runs} runs" in tail, tail
    assert not list(tmp_path.glob("crash-*")) and not list(tmp_path.glob("timeout-*")), tail
