"""BoardClient.read_block_now -- the core's real-time read, waiting on the socket itself -- keeps every check of
the awaited read_block: transaction labels, stale, late and duplicate replies, the codec, dropped requests, bounded
retries, foreign senders, two boards, resets, and other transactions' replies arriving while it waits.

The fake board runs in its own thread (tests.support.fake_board.FakeBoardThread): the client blocks its own.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from stringpose.fpga import registers as reg
from stringpose.fpga.client import BoardClient
from stringpose.fpga.types import BlockRead, BoardConfigError
from tests.support.fake_board import FakeBoardState, FakeBoardThread

TIMEOUT_MS = 15.0


@pytest.fixture
def served():
    t = FakeBoardThread()
    yield t
    t.close()


async def _client(served: FakeBoardThread, **kw) -> BoardClient:
    kw.setdefault("timeout_ms", TIMEOUT_MS)
    c = BoardClient("127.0.0.1", served.port, **kw)
    await c.open()
    await c.identify()
    return c


async def test_reads_what_the_awaited_read_reads(served):
    board = served.board
    c = await _client(served, channels=(8, 1, 3, 2, 7, 5), directions=(1, -1, 1, -1, 1, 1))
    try:
        board.s.positions[1:9] = [10, 20, 30, 40, 50, 60, 70, 80]
        now = c.read_block_now()
        awaited = await c.read_block()
        assert now.ok and awaited.ok
        assert now.counts.tolist() == awaited.counts.tolist() == [80, -10, 30, -20, 70, 50]
        assert now.attempts == 1 and now.board_ticks < awaited.board_ticks
        out = BlockRead()
        counts = out.counts
        r = c.read_block_now(out)
        assert r is out and out.counts is counts and r.ok
    finally:
        await c.close()


async def test_the_block_s_digital_word_is_read_with_the_counts(served):
    # sync in (core/sync_in.py) reads the home inputs from every block's DIGIN quadlet
    c = await _client(served)
    try:
        served.board.s.digin = 0xF00B
        r = c.read_block_now()
        assert r.ok and r.digital_word == 0xF00B
        served.board.s.digin = 0xF000
        assert (await c.read_block()).digital_word == 0xF000
    finally:
        await c.close()


async def test_silent_board_times_out_after_the_bounded_attempts(served):
    board = served.board
    c = await _client(served, retries=2)
    try:
        board.s.positions[1] = 7
        assert c.read_block_now().ok
        board.s.mode = "silent"
        board.s.positions[1] = 99
        t0 = time.monotonic()
        r = c.read_block_now(timeout_s=0.004)
        waited_s = time.monotonic() - t0
        assert not r.ok and r.error == "timeout" and r.attempts == 3
        assert waited_s >= 3 * 0.004  # each attempt waited its whole timeout (no upper bound: a loaded host)
        assert r.counts[0] == 7  # the last good values, flagged not ok
        st = c.stats
        assert st["timeouts"] == 3 and st["retries"] == 2 and st["failed_reads"] == 1
        board.s.mode = None
        r = c.read_block_now()
        assert r.ok and r.counts[0] == 99
    finally:
        await c.close()


async def test_wrong_and_stale_tl_replies_are_discarded(served):
    board = served.board
    c = await _client(served, retries=0)
    try:
        board.s.mode = "wrong_tl"
        r = c.read_block_now()
        assert not r.ok and r.error == "timeout" and c.stats["stale_tl"] == 1
        board.s.mode = "stale_then_ok"  # a reply with the previous tl, then the right one
        board.s.positions[1] = 42
        r = c.read_block_now()
        assert r.ok and r.counts[0] == 42 and c.stats["stale_tl"] == 2
    finally:
        await c.close()


async def test_malformed_dropped_and_retried(served):
    board = served.board
    c = await _client(served, retries=1)
    try:
        board.s.mode = "malformed"
        r = c.read_block_now()
        assert not r.ok and r.error == "malformed" and r.attempts == 2 and c.stats["malformed"] == 2
        board.s.mode = "corrupt_node"
        assert c.read_block_now().error == "malformed"
        board.s.mode = "dropped"
        r = c.read_block_now()
        assert not r.ok and r.error == "dropped" and c.stats["dropped"] == 2
        board.s.mode, board.s.mode_count = "malformed", 1  # the first attempt garbage, the retry answered
        r = c.read_block_now()
        assert r.ok and r.attempts == 2
    finally:
        await c.close()


async def test_duplicates_and_late_replies_never_pass_for_fresh(served):
    board = served.board
    c = await _client(served, retries=1)
    try:
        board.s.mode = "duplicate"
        for k in range(5):
            board.s.positions[1] = k
            r = c.read_block_now()
            assert r.ok and r.counts[0] == k  # never the previous read's duplicate
        board.s.mode = None
        board.s.delay_s = 0.05  # every reply after the timeout
        board.s.positions[1] = 1
        for _ in range(3):
            r = c.read_block_now()
            assert not r.ok and r.error == "timeout"
        board.s.delay_s = 0.0
        board.s.positions[1] = 2
        await asyncio.sleep(0.1)  # the late replies (value 1) arrive now; the loop's reader takes them
        r = c.read_block_now()
        assert r.ok and r.counts[0] == 2
        st = c.stats
        assert st["late"] == 6 and st["timeouts"] == 6 and st["duplicates"] >= 4
    finally:
        await c.close()


async def test_late_replies_read_during_a_wait_are_not_taken(served):
    """The late replies are still queued when the next read waits: it reads and discards them itself."""
    board = served.board
    c = await _client(served, retries=0)
    try:
        board.s.delay_s = 0.03
        board.s.positions[1] = 1
        assert c.read_block_now(timeout_s=0.005).error == "timeout"
        board.s.delay_s = 0.0
        board.s.positions[1] = 2
        time.sleep(0.05)  # no loop iteration: the late reply waits in the socket for the next read
        r = c.read_block_now()
        assert r.ok and r.counts[0] == 2 and c.stats["late"] == 1
    finally:
        await c.close()


async def test_foreign_datagrams_are_ignored(served):
    c = await _client(served)
    try:
        sockname = c._transport.get_extra_info("sockname")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            s.sendto(b"hello", sockname)
        time.sleep(0.01)
        assert c.read_block_now().ok and c.stats["foreign"] == 1
    finally:
        await c.close()


async def test_another_transaction_completes_while_the_read_waits(served):
    """A quadlet read awaited by a task beside the ticks: its reply, read by read_block_now, completes its future."""
    board = served.board
    c = await _client(served)
    try:
        board.s.delay_s = 0.002  # the quadlet reply comes while the block read below waits for its own
        task = asyncio.ensure_future(c.read_quadlet(0, reg.REG_HARDWARE_VERSION))
        await asyncio.sleep(0)  # the task sends its request
        received = c.stats["received"]
        r = c.read_block_now()
        assert r.ok
        # both replies were handled inside the blocking wait (no loop iteration in between): the quadlet's
        # future is complete, and the task resumes at the loop's next iteration
        assert c.stats["received"] == received + 2 and c.stats["stale_tl"] == 0
        assert await asyncio.wait_for(task, 1.0) == reg.HW_DQLA
    finally:
        await c.close()


async def test_two_boards_are_asked_at_once():
    a = FakeBoardThread(FakeBoardState(hardware=reg.HW_QLA1, n_channels=4, board_id=0, nodes=(0,)))
    b = FakeBoardThread(FakeBoardState(hardware=reg.HW_QLA1, n_channels=4, board_id=0, nodes=(1,)))
    a.board.s.positions[1:4] = [11, 12, 13]
    b.board.s.positions[1:4] = [21, 22, 23]
    c = BoardClient(nodes=(0, 0, 0, 1, 1, 1), channels=(1, 2, 3, 1, 2, 3), timeout_ms=TIMEOUT_MS, retries=1,
                    addresses={0: ("127.0.0.1", a.port), 1: ("127.0.0.1", b.port)})
    await c.open()
    try:
        await c.identify()
        r = c.read_block_now()
        assert r.ok and r.counts.tolist() == [11, 12, 13, 21, 22, 23] and r.attempts == 2
        b.board.s.mode, b.board.s.mode_count = "silent", 1  # board 1 misses once: only it is asked again
        r = c.read_block_now()
        assert r.ok and r.attempts == 3 and len(a.board.block_reads) == 2 and len(b.board.block_reads) == 3
        b.board.s.mode, b.board.s.mode_count = "silent", None
        r = c.read_block_now()
        assert not r.ok and r.error == "timeout"  # one board missing fails the whole reading
    finally:
        await c.close()
        a.close()
        b.close()


async def test_reset_detected_on_the_blocking_path(served):
    board = served.board
    resets = []
    c = await _client(served, on_reset=lambda node, why: resets.append(why))
    try:
        board.s.positions[1:7] = [9000, 8000, 7000, 6000, 5000, 4000]
        assert not c.read_block_now().reset
        board.s.positions[1:7] = [0, 0, 1, 0, 0, 0]
        r = c.read_block_now()
        assert r.ok and r.reset and c.stats["resets"] == 1 and "power-up" in resets[0]
    finally:
        await c.close()


async def test_misuse_is_a_clear_error(served):
    c = BoardClient("127.0.0.1", served.port, timeout_ms=TIMEOUT_MS)
    await c.open()
    try:
        with pytest.raises(BoardConfigError, match="before identify"):
            c.read_block_now()
        await c.identify()
    finally:
        await c.close()
    with pytest.raises(BoardConfigError, match="closed"):
        c.read_block_now()
