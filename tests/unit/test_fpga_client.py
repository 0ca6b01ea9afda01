"""BoardClient against a tiny in-process fake board: identify, block reads, unwrap, faults, preload, latches."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from stringpose.config import BoardConfig
from stringpose.fpga import codec
from stringpose.fpga import registers as reg
from stringpose.fpga.board import Board
from stringpose.fpga.client import BoardClient
from stringpose.fpga.types import BlockRead, BoardConfigError, BoardError, LatchUnsupported
from tests.support.fake_board import FakeBoard, FakeBoardState

TIMEOUT_MS = 15.0


async def _client(board: FakeBoard, **kw) -> BoardClient:
    kw.setdefault("timeout_ms", TIMEOUT_MS)
    c = BoardClient("127.0.0.1", board.port, **kw)
    await c.open()
    return c


@pytest.fixture
async def board():
    b = await FakeBoard.start()
    yield b
    b.close()


async def test_identify_dqla(board):
    board.s.board_id = 5
    c = await _client(board)
    try:
        info = await c.identify()
        assert (info.hardware, info.hardware_name, info.firmware, info.board_id, info.n_channels) == (
            reg.HW_DQLA, "DQLA", 9, 5, 8)
        assert info.has_index_latch and c.has_index_latch and c.index_source == "latch"
        assert (info.n_motors, info.n_encoders, info.block_quadlets, info.fpga_major) == (8, 8, 60, 3)
        assert c.block_nbytes == {0: 240}
        assert isinstance(c, Board)
    finally:
        await c.close()


async def test_block_read_full_and_short(board):
    board.s.positions[1:7] = [10, -20, 30, -40, 50, 60]
    board.s.index[3] = True
    board.s.overflow[6] = True
    board.s.timestamp = 49152  # a fresh client takes its first block's timestamp as it is
    # short: through the last mapped ENC_DATA, or through channel 8 when it holds the reset sentinel
    for mode, sentinel, nbytes in (("full", True, 240), ("short", True, 80), ("short", False, 72)):
        c = await _client(board, read_mode=mode, reset_sentinel=sentinel)
        try:
            await c.identify()
            r = await c.read_block()
            assert r.ok and r.error is None and r.attempts == 1
            assert r.counts.dtype == np.int64
            assert r.counts.tolist() == [10, -20, 30, -40, 50, 60]
            assert r.index_live.tolist() == [False, False, True, False, False, False]
            assert r.enc_overflow.tolist() == [False] * 5 + [True]
            assert r.timestamp_ticks == 49152 and r.board_ticks == 49153
            assert reg.channels_from_status(r.status) == 8
            assert r.t_ns > 0 and r.t_mono_ns > 0
            assert board.block_reads[-1] == (0, nbytes)
        finally:
            await c.close()


async def test_channel_map_and_directions(board):
    board.s.positions[1:9] = [1, 2, 3, 4, 5, 6, 7, 8]
    c = await _client(board, channels=(8, 1, 3, 2, 7, 5), directions=(1, -1, 1, -1, 1, 1), read_mode="short")
    try:
        await c.identify()
        assert c.block_nbytes == {0: 4 * (12 + 8)}
        r = await c.read_block()
        assert r.counts.tolist() == [8, -1, 3, -2, 7, 5]
    finally:
        await c.close()


async def test_unwrap_across_24_bit_wrap(board):
    """Counters wrap at +-2^23 steps; the client's counts stay continuous in both directions."""
    start = (1 << 23) - 25
    c = await _client(board, directions=(1, -1, 1, 1, 1, 1))
    try:
        await c.identify()
        seen = []
        pos = start
        for _ in range(8):
            board.s.positions[1] = ((pos + (1 << 23)) % (1 << 24)) - (1 << 23)  # what a 24-bit counter shows
            board.s.positions[2] = board.s.positions[1]
            r = await c.read_block()
            assert r.ok
            seen.append((int(r.counts[0]), int(r.counts[1])))
            pos += 10
        assert [s[0] for s in seen] == [start + 10 * i for i in range(8)]  # past 2^23 without a jump
        assert [s[1] for s in seen] == [-(start + 10 * i) for i in range(8)]
        assert seen[-1][0] > (1 << 23)
        # and back down across the wrap again
        back = []
        for _ in range(12):
            pos -= 10
            board.s.positions[1] = ((pos + (1 << 23)) % (1 << 24)) - (1 << 23)
            back.append(int((await c.read_block()).counts[0]))
        assert back == [pos + 10 * (11 - i) for i in range(12)]
        assert back[-1] < (1 << 23) and c.stats["jumps"] == 0
    finally:
        await c.close()


async def test_unwrap_negative_wrap_small_steps(board):
    c = await _client(board)
    try:
        await c.identify()
        values = []
        for p in [-(1 << 23) + 3, -(1 << 23) + 1, -(1 << 23)]:
            board.s.positions[1] = p
            values.append(int((await c.read_block()).counts[0]))
        for p in [(1 << 23) - 2, (1 << 23) - 5]:  # one step below -2^23 shows as +2^23 - k on the board
            board.s.positions[1] = p
            values.append(int((await c.read_block()).counts[0]))
        assert values == [-(1 << 23) + 3, -(1 << 23) + 1, -(1 << 23), -(1 << 23) - 2, -(1 << 23) - 5]
    finally:
        await c.close()


async def test_silent_board_times_out_with_bounded_retries(board):
    c = await _client(board, retries=2)
    try:
        await c.identify()
        board.s.positions[1] = 7
        good = await c.read_block()
        board.s.mode = "silent"
        board.s.positions[1] = 99
        r = await c.read_block()
        assert not r.ok and r.error == "timeout" and r.attempts == 3
        assert r.counts[0] == good.counts[0] == 7  # last good values, flagged not ok
        st = c.stats
        assert st["timeouts"] == 3 and st["retries"] == 2 and st["failed_reads"] == 1
        board.s.mode = None
        r = await c.read_block()
        assert r.ok and r.counts[0] == 99
    finally:
        await c.close()


async def test_identify_without_board_raises_board_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, never answers
        c = BoardClient("127.0.0.1", port, timeout_ms=5, retries=1)
        await c.open()
        try:
            with pytest.raises(BoardError, match="no reply from board node 0"):
                await c.identify()
            with pytest.raises(BoardConfigError, match="before identify"):
                await c.read_block()
        finally:
            await c.close()


async def test_wrong_tl_replies_are_discarded_and_counted(board):
    c = await _client(board, retries=0)
    try:
        await c.identify()
        board.s.mode = "wrong_tl"
        r = await c.read_block()
        assert not r.ok and r.error == "timeout"
        assert c.stats["stale_tl"] == 1
        board.s.mode = "stale_then_ok"
        board.s.positions[1] = 42
        r = await c.read_block()
        assert r.ok and r.counts[0] == 42
        assert c.stats["stale_tl"] == 2
    finally:
        await c.close()


async def test_malformed_and_dropped_replies(board):
    c = await _client(board, retries=1)
    try:
        await c.identify()
        board.s.mode = "malformed"
        r = await c.read_block()
        assert not r.ok and r.error == "malformed" and r.attempts == 2
        assert c.stats["malformed"] == 2
        board.s.mode = "corrupt_node"  # reply claims another source node
        r = await c.read_block()
        assert not r.ok and r.error == "malformed"
        board.s.mode = "dropped"
        r = await c.read_block()
        assert not r.ok and r.error == "dropped" and c.stats["dropped"] == 2
        board.s.mode, board.s.mode_count = "malformed", 1  # first attempt garbage, the retry succeeds
        r = await c.read_block()
        assert r.ok and r.attempts == 2
    finally:
        await c.close()


async def test_duplicate_replies_are_counted_not_used_twice(board):
    c = await _client(board)
    try:
        await c.identify()
        board.s.mode = "duplicate"
        for k in range(5):
            board.s.positions[1] = k
            r = await c.read_block()
            assert r.ok and r.counts[0] == k
        await asyncio.sleep(0.01)
        assert c.stats["duplicates"] >= 4 and c.stats["stale_tl"] == c.stats["duplicates"]
    finally:
        await c.close()


async def test_late_replies_never_pass_for_fresh(board):
    c = await _client(board, retries=1)
    try:
        await c.identify()
        board.s.delay_s = 0.05  # longer than timeout: every reply comes late
        board.s.positions[1] = 1
        for _ in range(3):
            r = await c.read_block()
            assert not r.ok and r.error == "timeout"
        board.s.delay_s = 0.0
        board.s.positions[1] = 2
        await asyncio.sleep(0.08)  # the late replies (value 1) arrive now
        r = await c.read_block()
        assert r.ok and r.counts[0] == 2
        assert c.stats["late"] == 6 and c.stats["timeouts"] == 6
    finally:
        await c.close()


async def test_foreign_datagrams_are_ignored(board):
    c = await _client(board)
    try:
        await c.identify()
        sockname = c._transport.get_extra_info("sockname")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            s.sendto(b"hello", sockname)
        await asyncio.sleep(0.01)
        assert c.stats["foreign"] == 1
        assert (await c.read_block()).ok
    finally:
        await c.close()


async def test_preload(board):
    c = await _client(board, channels=(2, 1, 3, 4, 5, 6), directions=(-1, 1, 1, 1, 1, 1))
    try:
        await c.identify()
        board.s.positions[2] = 500
        assert (await c.read_block()).counts[0] == -500
        await c.preload(0, 1234)
        await asyncio.sleep(0.005)
        node, address, value = board.writes[-1]
        assert (node, address, value) == (0, 0x24, -1234 + 0x800000)
        board.s.positions[2] = -1234  # what the board does with the preload
        r = await c.read_block()
        assert r.counts[0] == 1234
        with pytest.raises(BoardConfigError, match="24-bit"):
            await c.preload(1, 1 << 23)
    finally:
        await c.close()


async def test_preload_restarts_unwrapping_only_after_the_write(board):
    """A read whose request left before the preload write must not restart unwrapping at the old value."""
    c = await _client(board)
    try:
        await c.identify()
        board.s.positions[1] = 100
        await c.read_block()
        board.s.delay_s = 0.005
        pending = asyncio.ensure_future(c.read_block())
        await asyncio.sleep(0)
        await c.preload(0, 5000)  # sent while the read is in flight; its reply still shows 100
        board.s.positions[1] = 5000
        r = await pending
        assert r.ok and r.counts[0] == 100
        board.s.delay_s = 0.0
        board.s.positions[1] = 5003
        assert (await c.read_block()).counts[0] == 5003
    finally:
        await c.close()


async def test_latches(board):
    board.s.latch_counter[1:7] = [1, 0, 2, 3, 1, 255]
    board.s.latched[1:7] = [720, 0, 675, 840, -765, 780]
    c = await _client(board, directions=(1, 1, 1, 1, -1, 1))
    try:
        await c.identify()
        board.s.positions[1:7] = [700, 0, 600, 800, 765, 900]
        await c.read_block()
        counter, latched = await c.read_latches()
        assert counter.tolist() == [1, 0, 2, 3, 1, 255]
        assert latched[[0, 2, 3, 4, 5]].tolist() == [720, 675, 840, 765, 780]
    finally:
        await c.close()


async def test_latches_unwrapped_against_continuous_counts(board):
    c = await _client(board)
    try:
        await c.identify()
        p = (1 << 23) - 10
        board.s.positions[1] = p
        await c.read_block()
        board.s.positions[1] = -(1 << 23) + 10  # 20 counts further up, across the wrap
        r = await c.read_block()
        assert r.counts[0] == (1 << 23) + 10
        board.s.latch_counter[1] = 1
        board.s.latched[1] = -(1 << 23) + 2  # latched 8 counts below now, also across the wrap
        counter, latched = await c.read_latches()
        assert latched[0] == (1 << 23) + 2
    finally:
        await c.close()


async def test_stock_board_has_no_latch(board):
    board.s.latch = False
    c = await _client(board)
    try:
        info = await c.identify()
        assert not info.has_index_latch and c.index_source == "live"
        with pytest.raises(LatchUnsupported, match="live I bit"):
            await c.read_latches()
    finally:
        await c.close()
    c = await _client(board, index_mode="latch")
    try:
        with pytest.raises(BoardConfigError, match="index-latch"):
            await c.identify()
    finally:
        await c.close()


async def test_misconfiguration_is_fatal_and_clear(board):
    board.s.hardware, board.s.n_channels = reg.HW_QLA1, 4
    c = await _client(board)  # channels 1..6 on a 4-channel QLA
    try:
        with pytest.raises(BoardConfigError, match="4 encoder channels"):
            await c.identify()
    finally:
        await c.close()
    board.s.hardware = 0x12345678
    c = await _client(board)
    try:
        with pytest.raises(BoardConfigError, match="QLA1 or DQLA"):
            await c.identify()
    finally:
        await c.close()
    with pytest.raises(BoardConfigError, match="two strings"):
        BoardClient(channels=(1, 1, 2, 3, 4, 5))
    with pytest.raises(BoardConfigError, match="directions"):
        BoardClient(directions=(1, 0, 1, 1, 1, 1))


async def test_two_qla_boards_at_two_addresses():
    a = await FakeBoard.start(FakeBoardState(hardware=reg.HW_QLA1, n_channels=4, board_id=0, nodes=(0,)))
    b = await FakeBoard.start(FakeBoardState(hardware=reg.HW_QLA1, n_channels=4, board_id=0, nodes=(1,)))
    a.s.positions[1:4] = [11, 12, 13]
    b.s.positions[1:4] = [21, 22, 23]
    c = BoardClient(nodes=(0, 0, 0, 1, 1, 1), channels=(1, 2, 3, 1, 2, 3), timeout_ms=TIMEOUT_MS,
                    addresses={0: ("127.0.0.1", a.port), 1: ("127.0.0.1", b.port)})
    await c.open()
    try:
        await c.identify()
        assert set(c.board_infos) == {0, 1} and c.board_infos[1].board_id == 1
        assert c.block_nbytes == {0: 128, 1: 128}  # 4 + 2*4 + 5*4 quadlets each
        r = await c.read_block()
        assert r.ok and r.counts.tolist() == [11, 12, 13, 21, 22, 23]
        assert len(a.block_reads) == 1 and len(b.block_reads) == 1  # one block read per board
        b.s.mode = "silent"
        r = await c.read_block()
        assert not r.ok and r.error == "timeout"  # one board missing fails the whole reading
    finally:
        await c.close()
        a.close()
        b.close()


async def test_two_nodes_behind_one_hub():
    hub = await FakeBoard.start(FakeBoardState(hardware=reg.HW_QLA1, n_channels=4, nodes=(2, 5)))
    hub.s.positions[1:4] = [1, 2, 3]
    c = BoardClient("127.0.0.1", hub.port, nodes=(2, 2, 2, 5, 5, 5), channels=(1, 2, 3, 1, 2, 3),
                    timeout_ms=TIMEOUT_MS, noforward=False)
    await c.open()
    try:
        await c.identify()
        r = await c.read_block()
        assert r.ok and r.counts.tolist() == [1, 2, 3, 1, 2, 3]
        assert sorted(n for n, _ in hub.block_reads) == [2, 5]
        assert all(not q.noforward for q in hub.requests)
    finally:
        await c.close()
        hub.close()


async def test_reset_detected_when_counters_return_to_power_up(board):
    resets = []
    c = await _client(board, on_reset=lambda node, why: resets.append((node, why)))
    try:
        await c.identify()
        board.s.positions[1:7] = [9000, 8000, 7000, 6000, 5000, 4000]
        r = await c.read_block()
        assert not r.reset
        board.s.positions[1:7] = [0, 0, 1, 0, 0, 0]  # power cycle: counters restart at 0x800000
        r = await c.read_block()
        assert r.ok and r.reset and c.stats["resets"] == 1
        assert r.counts.tolist() == [0, 0, 1, 0, 0, 0]
        assert resets and resets[0][0] == 0 and "power-up" in resets[0][1]
    finally:
        await c.close()


async def test_identity_change_after_silence_is_a_reset(board):
    resets = []
    c = await _client(board, reset_silence_ms=30, on_reset=lambda node, why: resets.append(why))
    try:
        await c.identify()
        await c.read_block()
        board.s.mode = "silent"
        await asyncio.sleep(0.05)
        board.s.mode = None
        board.s.board_id = 9  # a different board answers now
        r = await c.read_block()
        assert r.ok
        for _ in range(50):
            if resets:
                break
            await asyncio.sleep(0.005)
        assert resets and "identity changed" in resets[0]
    finally:
        await c.close()


async def test_read_block_into_preallocated(board):
    c = await _client(board)
    try:
        await c.identify()
        out = BlockRead()
        counts = out.counts
        board.s.positions[4] = -3
        r = await c.read_block(out)
        assert r is out and out.counts is counts and out.counts[3] == -3
    finally:
        await c.close()


async def test_from_config(board):
    cfg = BoardConfig(port=board.port, timeout_ms=TIMEOUT_MS, retries=0, channels=(6, 5, 4, 3, 2, 1))
    c = BoardClient.from_config(cfg)
    await c.open()
    try:
        await c.identify()
        board.s.positions[1:7] = [1, 2, 3, 4, 5, 6]
        assert (await c.read_block()).counts.tolist() == [6, 5, 4, 3, 2, 1]
        assert c.retries == 0
    finally:
        await c.close()


async def test_requests_on_the_wire_are_what_the_host_library_sends(board):
    c = await _client(board)
    try:
        await c.identify()
        await c.read_block()
        req = board.requests[-1]
        assert (req.tcode, req.address, req.nbytes, req.noforward, req.crc_ok) == (
            codec.TCODE_BREAD, 0, 240, True, True)
        assert {q.address for q in board.requests if q.tcode == codec.TCODE_QREAD} >= {0, 4, 7}
    finally:
        await c.close()
