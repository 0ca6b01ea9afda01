"""Sync out: the core drives the clock-sync code on one of the board's digital outputs (docs/reconstruction.md).

After each block read the tick calls :meth:`SyncOut.due`; when the code's schedule
(``sync.edges.SyncOutSchedule``: the first tick whose ``board_ticks`` reach the next edge) says the level
changes, :meth:`SyncOut.write` sends one address-6 quadlet write (no reply, no wait). The edge's board time is
that read's ``board_ticks`` plus the write's delay after the reply and its way to the board. The delay is usually
tens of microseconds, but on a loaded host the core can be held up between the read and the write for milliseconds
(measured: 17 % of the writes over 0.5 ms, up to 5 ms, at a load of 5 on 2 cores), so each write is published
with its measured delay (``SyncOutWrite`` on ``stringpose/<rig>/sync/out``; the recorder stores it as a W frame)
and ``stringpose sync`` uses it. A recording without W frames (an older core, or the records lost) falls back
to replaying the schedule's rule on the samples' ``board_ticks``, which cannot see a late write. Off
(``core.sync_out.enabled: false``) the core writes nothing.
"""

from __future__ import annotations

import time
from typing import Any

from stringpose_client.messages import SyncOutWrite, encode_sync_out_write

from ..fpga import registers as R
from ..sync.edges import SyncOutSchedule


class SyncOut:
    def __init__(self, board: Any, node: int, line: int, code) -> None:
        self.board = board
        self.node = node
        self.line = line
        self.schedule = SyncOutSchedule(code)
        self._high = R.dout_write_value(line, True)
        self._low = R.dout_write_value(line, False)
        # the write's delay after the reply it follows (the edge's board time is that read's board_ticks plus
        # this plus the way to the board): the largest, and how many exceeded half a millisecond
        self.turnaround_max_ns = 0
        self.late_writes = 0
        self.put = None  # the sync/out publisher's put, bound when declared
        self.publish_errors = 0

    def due(self, block) -> bool | None:
        """The tick's check, right after its block read (``block``: the fpga BlockRead): the level to write now, or
        None (no edge due, or a failed read). Plain code: most ticks stop here, with no coroutine to run."""
        return self.schedule.on_block(block.board_ticks) if block.ok else None

    async def write(self, block, level: bool, seq: int, t_sent_ns: int) -> None:
        """Write the ``level`` that :meth:`due` gave for ``block`` (``seq``: its sample; ``t_sent_ns``: when the read
        was started, the core's monotonic clock) and publish the write's record."""
        now = time.monotonic_ns()
        late = now - block.t_mono_ns
        await self.board.write_quadlet(self.node, R.REG_DOUT, self._high if level else self._low)
        if late > self.turnaround_max_ns:
            self.turnaround_max_ns = late
        if late > 500_000:
            self.late_writes += 1
        put = self.put
        # the record: the write's delay after the read's request (the board latched the block about one way
        # after it, the write reaches the board about one way after being sent: the two cancel). A read that
        # needed a retry was latched at the retry, whose send time is not known here: no record
        if put is not None and block.attempts == 1 and 0 < t_sent_ns <= now:
            try:
                put(encode_sync_out_write(
                    SyncOutWrite(self.schedule.writes, seq, block.board_ticks, now - t_sent_ns, level, self.line)))
            except Exception:  # never stops the tick; a gap in n for the reader
                self.publish_errors += 1

    def stats(self) -> dict[str, int]:
        return {
            "line": self.line,
            "writes": self.schedule.writes,
            "level": int(self.schedule.level),
            "turnaround_max_us": self.turnaround_max_ns / 1e3,
            "late_writes_over_500us": self.late_writes,
            "publish_errors": self.publish_errors,
        }
