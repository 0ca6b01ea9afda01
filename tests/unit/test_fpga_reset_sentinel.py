"""The client's reset sentinel: a marker in a spare channel proves, per block, that the board was not reset."""

from __future__ import annotations

import pytest

from stringpose.fpga import registers as reg
from stringpose.fpga.client import BoardClient, BoardError
from stringpose.fpga.reset_detect import SENTINEL_MIN_ABS, SENTINEL_SPAN
from tests.support.fake_board import FakeBoard, FakeBoardState

TIMEOUT_MS = 50.0


@pytest.fixture
async def board():
    b = await FakeBoard.start(FakeBoardState(preload_applies=True))
    yield b
    b.close()


async def _client(board: FakeBoard, **kw) -> BoardClient:
    kw.setdefault("timeout_ms", TIMEOUT_MS)
    c = BoardClient("127.0.0.1", board.port, **kw)
    await c.open()
    await c.identify()
    return c


async def test_arm_writes_a_marker_to_the_highest_spare_channel_and_reads_it_back(board):
    c = await _client(board)
    try:
        assert c.reset_sentinel_capable and c.reset_sentinel_marker is None
        marker = await c.arm_reset_sentinel()
        assert marker is not None and SENTINEL_MIN_ABS <= abs(marker) < SENTINEL_MIN_ABS + SENTINEL_SPAN
        assert board.s.positions[8] == marker  # DQLA, strings on 1-6: channel 8 holds it
        assert board.writes[-1][1] == reg.address(8, reg.OFF_ENC_LOAD)
        assert c.reset_sentinel_marker == marker
        assert c.reset_sentinels == {0: {"channel": 8, "marker": marker}}
        board.s.positions[1:7] = [100, 200, 300, 400, 500, 600]
        r = await c.read_block()
        assert r.ok and not r.reset and not r.sentinel_lost
    finally:
        await c.close()


async def test_markers_differ_between_arms(board):
    c = await _client(board)
    try:
        markers = {await c.arm_reset_sentinel() for _ in range(8)}
        assert len(markers) >= 7  # random over 2^23 values
    finally:
        await c.close()


async def test_a_power_cycle_near_the_power_up_pose_is_caught_by_the_sentinel(board):
    """The case the count checks miss: every string within a few counts of where the board powered up."""
    resets = []
    c = await _client(board, on_reset=lambda node, why: resets.append((node, why)))
    try:
        board.s.positions[1:7] = [40, -30, 20, 10, -50, 60]
        await c.arm_reset_sentinel()
        r = await c.read_block()
        assert r.ok and not r.reset
        # power cycle: every counter, the spare channel's too, restarts at 0; the strings moved a little since
        board.s.positions[1:9] = [3, -2, 1, 0, 4, -1, 0, 0]
        r = await c.read_block()
        assert not r.ok and r.error == "malformed" and not resets  # first mismatch: discarded, to be confirmed
        r = await c.read_block()
        assert r.ok and r.reset and r.sentinel_lost
        assert r.counts.tolist() == [3, -2, 1, 0, 4, -1]  # unwrapping restarted at the board's values
        assert resets and resets[0][0] == 0 and "reset sentinel" in resets[0][1] and "restarted" in resets[0][1]
        assert c.reset_sentinel_marker is None  # reported once; arm again after re-homing
        r = await c.read_block()
        assert r.ok and not r.reset and len(resets) == 1
    finally:
        await c.close()


async def test_the_same_power_cycle_without_a_sentinel_goes_unseen(board):
    """Why the sentinel exists: the count-based checks alone cannot see it (this pins the gap it closes)."""
    resets = []
    c = await _client(board, on_reset=lambda node, why: resets.append(why))
    try:
        board.s.positions[1:7] = [40, -30, 20, 10, -50, 60]
        await c.read_block()
        board.s.positions[1:7] = [3, -2, 1, 0, 4, -1]
        r = await c.read_block()
        assert r.ok and not r.reset and not resets
    finally:
        await c.close()


async def test_verify_accepts_the_marker_still_there_and_refuses_another(board):
    c1 = await _client(board)
    marker = await c1.arm_reset_sentinel()
    await c1.close()
    c2 = await _client(board)  # a restarted core: a new client, the board kept its registers
    try:
        assert c2.reset_sentinel_marker is None
        assert await c2.verify_reset_sentinel(marker) is None
        assert c2.reset_sentinel_marker == marker
        board.s.positions[8] = 0  # the board was power-cycled meanwhile
        why = await c2.verify_reset_sentinel(marker)
        assert why is not None and "channel 8" in why and str(marker) in why
    finally:
        await c2.close()


async def test_no_spare_channel_means_no_sentinel(board):
    board.s.n_channels = 6
    c = await _client(board)
    try:
        assert not c.reset_sentinel_capable
        assert await c.arm_reset_sentinel() is None
        assert "no spare" in await c.verify_reset_sentinel(12345)
    finally:
        await c.close()


async def test_sentinel_off_by_config(board):
    c = await _client(board, reset_sentinel=False)
    try:
        assert not c.reset_sentinel_capable and await c.arm_reset_sentinel() is None
    finally:
        await c.close()


async def test_a_marker_that_does_not_read_back_is_an_error_and_arms_nothing():
    b = await FakeBoard.start(FakeBoardState(preload_applies=False))  # e.g. something wired to that channel
    try:
        c = await _client(b)
        try:
            with pytest.raises(BoardError, match="did not read back"):
                await c.arm_reset_sentinel()
            assert c.reset_sentinel_marker is None
        finally:
            await c.close()
    finally:
        b.close()


async def test_the_armed_marker_survives_a_re_identify(board):
    c = await _client(board)
    try:
        marker = await c.arm_reset_sentinel()
        await c.identify()  # the core re-identifies after an outage
        assert c.reset_sentinel_marker == marker
        board.s.positions[8] = 0
        await c.read_block()
        r = await c.read_block()
        assert r.reset and r.sentinel_lost
    finally:
        await c.close()


async def test_a_one_reading_sentinel_glitch_is_discarded_not_a_reset(board):
    """Replies carry no CRC: a flipped bit in the sentinel's quadlet must not unhome the rig."""
    resets = []
    c = await _client(board, on_reset=lambda node, why: resets.append(why))
    try:
        marker = await c.arm_reset_sentinel()
        board.s.positions[1:7] = [10, 20, 30, 40, 50, 60]
        assert (await c.read_block()).ok
        board.s.positions[8] = marker ^ (1 << 5)
        board.s.positions[1:7] = [11, 21, 31, 41, 51, 61]
        r = await c.read_block()
        assert not r.ok and r.error == "malformed" and r.counts.tolist() == [10, 20, 30, 40, 50, 60]
        board.s.positions[8] = marker
        r = await c.read_block()
        assert r.ok and not r.reset and r.counts.tolist() == [11, 21, 31, 41, 51, 61]
        assert not resets and c.stats["sentinel_glitches"] == 1 and c.reset_sentinel_marker == marker
    finally:
        await c.close()


async def test_arming_waits_longer_than_a_ticks_read(board):
    """A loaded host answers later than the tick's read timeout: arming (a control path, beside the ticks) must
    still succeed -- under a CPU hog it failed three times in a row with the core's 0.6 ms and the homing with it."""
    c = await _client(board)
    try:
        c.timeout_s = 0.0006
        board.s.delay_s = 0.002
        marker = await c.arm_reset_sentinel()
        assert marker is not None and board.s.positions[8] == marker
        assert (await c.read_latches(timeout_s=0.005)) is not None  # the latches' control path too
        assert not (await c.read_block()).ok  # the tick's own reads keep their timeout
    finally:
        await c.close()
