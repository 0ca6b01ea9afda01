"""The client's block-timestamp check: a timestamp the host's own clock rules out is a corrupted reply.

Regression (fault campaign, one data bit flipped in 10 % of replies): flipped timestamp bits shifted the summed
``board_ticks`` by 21 ms, 1.4 s and 11 s in one run, for good -- every later sample's board time wrong, and the
campaign's truth check, which dates samples by board time, saw ~0.5 mm "errors" on a walking subject. Such a reply
must be discarded (counted ``bad_timestamps``, the read fails as malformed) and leave ``board_ticks`` as a lost
reply would; truthful timestamps -- back-to-back reads, reads after a lost reply, late replies -- must all pass.
"""

from __future__ import annotations

import asyncio
import time

import pytest

from stringpose.fpga import registers as reg
from stringpose.fpga.client import BoardClient
from tests.support.fake_board import FakeBoard

NS_PER_TICK = 1e9 / reg.FPGA_CLOCK_HZ


@pytest.fixture
async def board():
    b = await FakeBoard.start()
    yield b
    b.close()


async def _client(board: FakeBoard, **kw) -> BoardClient:
    kw.setdefault("timeout_ms", 50.0)
    kw.setdefault("retries", 0)
    c = BoardClient("127.0.0.1", board.port, **kw)
    await c.open()
    await c.identify()
    return c


async def _reads(c: BoardClient, n: int, period_s: float = 0.001) -> list:
    out = []
    for _ in range(n):
        r = await c.read_block()
        out.append((r.ok, r.error, r.board_ticks, r.t_mono_ns))
        await asyncio.sleep(period_s)
    return out


def _drift_ns(a: tuple, b: tuple) -> float:
    """How far board time ran ahead of host time between two good reads."""
    return (b[2] - a[2]) * NS_PER_TICK - (b[3] - a[3])


async def test_truthful_timestamps_pass_at_any_pace(board):
    c = await _client(board)
    try:
        rs = await _reads(c, 30, 0.001) + await _reads(c, 10, 0.0) + await _reads(c, 5, 0.02)
        assert all(ok for ok, *_ in rs), rs
        assert c.stats["bad_timestamps"] == 0
        assert abs(_drift_ns(rs[0], rs[-1])) < 1_000_000  # the board clock follows the host's
    finally:
        await c.close()


# 21 ms and up: caught unless the host stalls that long within one read (smaller flips are caught only while the
# window -- two round trips -- is narrower than the flip, which a loaded test host does not promise; the
# "too short" case below pins a small one with a 5 ms margin)
@pytest.mark.parametrize("bit", [20, 22, 26, 31])
async def test_a_flipped_timestamp_bit_is_discarded_and_does_not_shift_board_time(board, bit):
    c = await _client(board)
    try:
        before = await _reads(c, 10)
        board.s.timestamp_xor = 1 << bit
        r = await c.read_block()
        assert not r.ok and r.error == "malformed"
        assert c.stats["bad_timestamps"] == 1
        assert r.board_ticks in (0, before[-1][2])  # a failed read: not the flipped value
        await asyncio.sleep(0.001)
        after = await _reads(c, 10)
        assert all(ok for ok, *_ in after) and c.stats["bad_timestamps"] == 1
        # the board time lost about one read interval (the discarded one), never the flipped bit's worth
        assert -20_000_000 < _drift_ns(before[-1], after[-1]) <= 100_000
    finally:
        await c.close()


async def test_after_a_lost_reply_the_longer_interval_passes(board):
    # 20 ms: the 3 ms replies below must come within the timeout on a loaded host too (5 ms did not, sometimes)
    c = await _client(board, timeout_ms=20.0)
    try:
        await _reads(c, 5)
        board.s.mode, board.s.mode_count = "silent", 2  # the board read twice but both replies were lost
        r1, r2 = await c.read_block(), await c.read_block()
        assert not r1.ok and not r2.ok and r1.error == "timeout"
        board.s.delay_s = 0.003  # then a late-ish reply (within the timeout)
        rs = await _reads(c, 5)
        assert all(ok for ok, *_ in rs), rs
        assert c.stats["bad_timestamps"] == 0
    finally:
        await c.close()


async def test_a_timestamp_too_short_for_a_consecutive_read_is_refused(board):
    """E.g. bit 15 of a 1 ms timestamp (49152 = 0xC000) flipped to 0: 0.33 ms where at least ~1 ms passed."""
    c = await _client(board)
    try:
        await _reads(c, 5)
        await asyncio.sleep(0.005)
        board.s.timestamp = 16384  # 0.33 ms, but the host waited 5 ms since the previous reply
        r = await c.read_block()
        assert not r.ok and c.stats["bad_timestamps"] == 1
        board.s.timestamp = None
        assert all(ok for ok, *_ in await _reads(c, 5))
    finally:
        await c.close()


async def test_check_can_be_turned_off(board):
    c = await _client(board, timestamp_check=False)
    try:
        await _reads(c, 3)
        board.s.timestamp_xor = 1 << 24
        t0 = time.monotonic()
        r = await c.read_block()
        assert r.ok and c.stats["bad_timestamps"] == 0 and time.monotonic() - t0 < 5
    finally:
        await c.close()
