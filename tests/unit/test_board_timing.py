"""The board's timeouts decided in one place (fpga/timing.py) from the config, and what the core is built with."""

from __future__ import annotations

import argparse

import pytest

from stringpose.config import Settings
from stringpose.fpga.timing import CONTROL_TIMEOUT_S, EXTRA_READ_TIMEOUT_S, LATCH_TIMEOUT_S, BoardTiming


@pytest.mark.parametrize(
    ("board_ms", "rate_hz", "read_ms"),
    [(20.0, 1000.0, 0.85), (20.0, 500.0, 1.7), (20.0, 4000.0, 0.3), (0.5, 1000.0, 0.5), (20.0, 100.0, 8.5)],
)
def test_the_ticks_read_timeout_is_inside_the_tick_and_never_above_the_boards(board_ms, rate_hz, read_ms):
    t = BoardTiming.for_loop(board_ms, int(round(1e9 / rate_hz)))
    assert t.read_timeout_ms == pytest.approx(read_ms)
    assert t.control_timeout_ms == board_ms and t.control_timeout_s == pytest.approx(board_ms / 1000)
    assert t.stale_reply_ns == int(t.read_timeout_ms * 1e6)


def test_the_windows_beside_the_ticks():
    t = BoardTiming.for_loop(20.0, 1_000_000)
    assert t.extra_read_timeout_s() == EXTRA_READ_TIMEOUT_S < t.read_timeout_ms / 1000  # ends well inside the tick
    assert t.extra_read_timeout_s(0.01) == pytest.approx(t.read_timeout_ms / 1000)  # never above the tick's read
    assert t.latch_timeout_s() == LATCH_TIMEOUT_S > t.read_timeout_ms / 1000  # a loaded host answers late
    slow = BoardTiming.for_loop(20.0, 10_000_000)  # 100 Hz: the tick's read is 8.5 ms
    assert slow.latch_timeout_s() == pytest.approx(slow.read_timeout_ms / 1000)  # never below the tick's read
    assert t.read_timeout_ms / 1000 < CONTROL_TIMEOUT_S


def test_the_core_is_built_with_the_timing_of_its_config():
    from stringpose.core.main import _options

    settings = Settings.model_validate({"board": {"timeout_ms": 12.0}, "core": {"rate_hz": 2000.0}})
    args = argparse.Namespace(stats_file=None, duration=None)
    timing = BoardTiming.for_loop(settings.board.timeout_ms, int(round(1e9 / settings.core.rate_hz)))
    opts = _options(settings, args, timing)
    assert opts.timing == BoardTiming(12.0, 0.425)
