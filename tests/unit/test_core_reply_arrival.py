"""The tick judges a board reply by when it arrived, and says when it was published late.

A reply that arrived within the read's timeout but was read later (the core's thread stalled: a loaded host) is a
fresh reading: it keeps its arrival as ``t_ns``/``t_mono_ns`` and is flagged LATE (published later than those say),
never BOARD_TIMEOUT. A reply that arrived after the timeout is BOARD_TIMEOUT, never a fresh pose. (Core._tick with
a scripted board whose ``read_block_now`` reports the reply's arrival, as fpga/rx_stamp.py dates it.)
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from stringpose.config import published_calibration
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.pacer import Tick
from stringpose.core.runtime import Core, CoreOptions
from stringpose.fpga.timing import BoardTiming
from stringpose.fpga.types import BlockRead
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose_client.messages import Flags, decode_pose

TRUE = published_calibration()
COUNTS = np.floor(raw_lengths_from_pose(np.zeros(6), TRUE) * 60.0).astype(np.int64)
READ_TIMEOUT_MS = 0.85
MS = 1_000_000


class ArrivalBoard:
    """``read_block_now``: the reply arrives ``arrive_ns`` after the call; the call returns ``stall_ns`` after it."""

    index_source = "latch"
    timeout_s = READ_TIMEOUT_MS / 1000.0
    retries = 0

    def __init__(self) -> None:
        self.arrive_ns = 100_000
        self.stall_ns = 0
        self.board_ticks = 0

    def read_block_now(self, out: BlockRead) -> BlockRead:
        t_call = time.monotonic_ns()
        while time.monotonic_ns() < t_call + self.stall_ns:
            pass
        out.ok = True
        out.error = None
        out.reset = False
        out.counts[:] = COUNTS
        out.t_mono_ns = t_call + self.arrive_ns
        out.t_ns = time.time_ns() - (time.monotonic_ns() - out.t_mono_ns)
        self.board_ticks += 49_152  # 1 ms of the board's clock per read
        out.board_ticks = out.timestamp_ticks = self.board_ticks
        return out


class Pacer:
    fired_ns = 0

    def slack_ns(self) -> int:
        return 0  # no slack work (no collection) in the test


def _core(board: ArrivalBoard) -> tuple[Core, list[bytes]]:
    acq = Acquisition(ActiveCalibration.from_geometry("cal", TRUE), Limits(), offsets_counts=(0,) * 6, period_ns=MS)
    acq.board_identified = True
    opt = CoreOptions(history_samples=0, timing=BoardTiming(20.0, READ_TIMEOUT_MS))
    core = Core(acq, board, session=None, options=opt, designed=TRUE)  # type: ignore[arg-type]
    core.link.state = "ok"
    core.pacer = Pacer()  # type: ignore[assignment]
    core.telemetry.next_status_ns = 1 << 62  # no status (no Zenoh here)
    out: list[bytes] = []
    core._put = out.append
    return core, out


def _ticks(core: Core, first: int, n: int) -> None:
    async def run():
        for k in range(first, first + n):
            now = time.monotonic_ns()
            await core._tick(Tick(k, now, now, 0))

    asyncio.run(run())


def test_a_reply_that_arrived_in_time_is_fresh_even_when_read_late():
    board = ArrivalBoard()
    core, out = _core(board)
    _ticks(core, 0, 5)
    calm = [decode_pose(p) for p in out]
    assert calm[-1].valid and not calm[-1].flags & Flags.LATE
    board.stall_ns = 3 * MS  # the thread got to the reply 3 ms after sending: 2.9 ms after it arrived
    _ticks(core, 5, 1)
    s = decode_pose(out[-1])
    assert not s.flags & Flags.BOARD_TIMEOUT and s.flags & Flags.LATE
    # valid -- unless this (loaded) host took more than core.blind_gap_ms between the test's two ticks: then the
    # reading is held after that gap like any other (AFTER_GAP), which is not what this test is about
    assert s.valid or s.flags == Flags.LATE | Flags.AFTER_GAP, s
    assert s.t_mono_ns == core._block.t_mono_ns  # dated by its arrival, not by the read
    assert core.telemetry.stale_replies == 0


def test_a_reply_that_arrived_after_the_timeout_is_a_timeout():
    board = ArrivalBoard()
    core, out = _core(board)
    _ticks(core, 0, 5)
    board.arrive_ns = board.stall_ns = 2 * MS  # it came 2 ms after the request, past the 0.85 ms timeout
    _ticks(core, 5, 1)
    s = decode_pose(out[-1])
    assert s.flags & Flags.BOARD_TIMEOUT and not s.valid
    assert core.telemetry.stale_replies == 1
