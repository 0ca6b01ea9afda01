"""Regression (fault campaign): one corrupted reading must not shift the client's unwrapped counts for good.

A flipped bit 23 of ENC_DATA (a bit the protocol cannot protect: replies carry no CRC) moves the 24-bit reading by
exactly 2^23, the one step whose sign the unwrap cannot tell. Unwrapping that reading and then the next, correct
one both as -2^23 used to leave the continuous count 2^24 off for good: every later sample LENGTH_OUT_OF_RANGE and
re-homing refused, until the core was restarted. The glitch reading must be reported as read (the core flags
it), but the next good reading must unwrap against the last plausible one.
"""

from __future__ import annotations

import pytest

from stringpose.fpga.client import BoardClient
from tests.support.fake_board import FakeBoard

HALF = 1 << 23


@pytest.fixture
async def board():
    b = await FakeBoard.start()
    yield b
    b.close()


async def _read(c: BoardClient, board: FakeBoard, pos: int) -> int:
    board.s.positions[1] = pos
    r = await c.read_block()
    assert r.ok
    return int(r.counts[0])


@pytest.mark.parametrize("start", [100, -100, HALF - 50, -HALF + 50])
async def test_bit23_flip_in_one_reading_does_not_shift_the_unwrap(board, start):
    c = BoardClient("127.0.0.1", board.port, timeout_ms=15.0)
    await c.open()
    try:
        await c.identify()
        assert await _read(c, board, start) == start
        flipped = start - HALF if start >= 0 else start + HALF  # bit 23 of (pos + 0x800000) flipped
        glitch = await _read(c, board, flipped)
        assert abs(glitch - start) == HALF  # reported as read: the core sees a jump and flags it
        assert await _read(c, board, start + 5) == start + 5  # the next good reading is where it belongs
        assert await _read(c, board, start + 9) == start + 9
    finally:
        await c.close()


async def test_two_glitches_in_a_row_then_good(board):
    c = BoardClient("127.0.0.1", board.port, timeout_ms=15.0)
    await c.open()
    try:
        await c.identify()
        assert await _read(c, board, 300) == 300
        await _read(c, board, 300 - HALF)
        await _read(c, board, 301 - HALF)  # the same glitch twice: confirmed as a real jump of -2^23
        # a persistent jump is followed: the readings stay continuous from there (the core latches LENGTH_JUMP)
        assert await _read(c, board, 302 - HALF) == 302 - HALF
    finally:
        await c.close()


async def test_a_real_persistent_jump_is_followed_from_its_first_reading(board):
    c = BoardClient("127.0.0.1", board.port, timeout_ms=15.0)
    await c.open()
    try:
        await c.identify()
        assert await _read(c, board, 1000) == 1000
        assert await _read(c, board, 9000) == 9000  # 8000 counts in one read: a jump, reported as read
        assert await _read(c, board, 9004) == 9004
        assert await _read(c, board, 9010) == 9010
        assert c.stats["jumps"] >= 1
    finally:
        await c.close()


async def test_one_read_spike_of_any_size_comes_back(board):
    c = BoardClient("127.0.0.1", board.port, timeout_ms=15.0)
    await c.open()
    try:
        await c.identify()
        assert await _read(c, board, 50) == 50
        for spike in (5000, -5000, 1 << 22, -(1 << 22), HALF - 1):
            await _read(c, board, ((50 + spike + HALF) % (1 << 24)) - HALF)
            assert await _read(c, board, 50) == 50, spike
    finally:
        await c.close()
