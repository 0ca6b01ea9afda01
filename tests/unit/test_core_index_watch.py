"""The core's homing-mode watch of the live I bit (Core.homing.watch_index), with a scripted board and pacer."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import numpy as np

from stringpose.core.runtime import Core, CoreOptions
from stringpose.fpga.types import BlockRead


class ScriptedBoard:
    """Each read moves leg 0 one count down through a pulse centred on 700 (half-width 2)."""

    def __init__(self, source: str = "live") -> None:
        self.index_source = source
        self.timeout_s = 0.00085
        self.retries = 0
        self.pos = 720
        self.reads = 0
        self.timeouts_seen: list[float] = []

    def block(self) -> BlockRead:
        b = BlockRead()
        self.fill(b)
        return b

    def fill(self, b: BlockRead) -> BlockRead:
        self.pos -= 1
        b.ok = True
        b.reset = False
        b.counts[:] = [self.pos, 0, 0, 0, 0, 0]
        b.index_live[:] = [abs(self.pos - 700) <= 2, False, False, False, False, False]
        return b

    async def read_block(self, out: BlockRead | None = None, *, timeout_s: float | None = None,
                         retries: int | None = None) -> BlockRead:
        self.reads += 1
        self.timeouts_seen.append(self.timeout_s if timeout_s is None else timeout_s)
        await asyncio.sleep(0)
        return self.fill(out if out is not None else BlockRead())


class Pacer:
    def __init__(self, slack_ns: int) -> None:
        self.slack = slack_ns

    def slack_ns(self) -> int:
        return self.slack


def _core(board, homing_extra_reads=3, slack_ns=900_000) -> Core:
    acq = SimpleNamespace(homing_mode=False, n_strings=6)
    core = Core(acq, board, session=None, options=CoreOptions(homing_extra_reads=homing_extra_reads),
                designed=None)  # type: ignore[arg-type]
    core.link.state = "ok"
    core.pacer = Pacer(slack_ns)
    return core


def _ticks(core: Core, board: ScriptedBoard, n: int) -> None:
    async def run():
        for _ in range(n):
            await core.homing.watch_index(board.block(), core.pacer)

    asyncio.run(run())


def test_stock_board_in_homing_mode_reads_extra_and_finds_the_pulse():
    board = ScriptedBoard("live")
    core = _core(board)
    _ticks(core, board, 3)  # not in homing mode: nothing is watched, nothing extra read
    assert core.homing.index_watch.readings == 0 and board.reads == 0
    core.acq.homing_mode = True
    _ticks(core, board, 10)
    # every tick's reading plus 3 extra reads each: 40 readings, one count apart -> the pulse exactly
    assert core.homing.index_watch.readings == 40 and core.homing.extra_reads == 30 and board.reads == 30
    e = core.homing.index_watch.estimate(0)
    assert e.complete and e.index_count == 700.0 and e.uncertainty_counts == 0.0
    assert set(board.timeouts_seen) == {0.0003} and board.timeout_s == 0.00085  # short timeout, restored
    reply = core.homing.index_state()
    assert reply["index_source"] == "live"
    assert reply["index_watch"]["legs"][0]["index_count"] == 700.0 and reply["index_watch"]["extra_reads"] == 30
    # leaving homing mode keeps the result for the API; entering again starts afresh
    core.acq.homing_mode = False
    _ticks(core, board, 1)
    assert core.homing.index_state()["index_watch"]["legs"][0]["index_count"] == 700.0
    core.acq.homing_mode = True
    _ticks(core, board, 1)
    assert core.homing.index_watch.readings == 4 and core.homing.index_watch.estimate(0) is None


def test_no_extra_reads_on_a_latch_board_or_without_slack():
    latch = ScriptedBoard("latch")
    core = _core(latch)
    core.acq.homing_mode = True
    _ticks(core, latch, 5)
    assert core.homing.index_watch.readings == 5 and latch.reads == 0
    tight = ScriptedBoard("live")
    core = _core(tight, slack_ns=300_000)  # less than a read's timeout + margin before the next tick
    core.acq.homing_mode = True
    _ticks(core, tight, 5)
    assert core.homing.index_watch.readings == 5 and tight.reads == 0


def test_a_count_jump_forgets_the_pulse():
    board = ScriptedBoard("live")
    core = _core(board, homing_extra_reads=0)
    core.acq.homing_mode = True
    _ticks(core, board, 30)
    assert core.homing.index_watch.estimate(0).complete
    board.pos = 100_000  # the board restarted its counters somewhere else
    _ticks(core, board, 1)
    assert core.homing.index_watch.estimate(0) is None
    assert np.isfinite(core.homing.index_watch.readings)
