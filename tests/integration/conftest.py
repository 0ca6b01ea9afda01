"""Integration tests start real processes on a 2-core shared VM, where a stall of the host can starve the 1 kHz
loop. Each integration test gets ONE rerun (pytest-rerunfailures): a test that fails twice fails the suite, and
every rerun is listed in the summary (``R``), so a flaky safety check stays visible instead of hidden."""

from __future__ import annotations

from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        if HERE in Path(item.path).resolve().parents and item.get_closest_marker("flaky") is None:
            item.add_marker(pytest.mark.flaky(reruns=1, reruns_delay=1))


def pytest_runtest_logreport(report):
    """Print why a test is being rerun (the rerun summary lists only its name): the first failure of a flaky
    test is the evidence for what made it flaky."""
    if report.outcome == "rerun":
        import sys

        text = report.longreprtext
        sys.stderr.write(f"\n---- RERUN {report.nodeid} ({report.when}): first failure ----\n{text[-4000:]}\n")
