"""Sync out: the core drives the clock-sync code on one of the board's digital outputs (docs/reconstruction.md).

After each successful block read the tick calls :meth:`SyncOut.after_block`: when the code's schedule
(``sync.edges.SyncOutSchedule``: the first tick whose ``board_ticks`` reach the next edge) says the level
changes, one address-6 quadlet write goes out (no reply, no wait). The edge's board time is that read's
``board_ticks`` plus the write's way to the board; ``stringpose sync`` replays the same rule on the recording,
so nothing new goes on the wire. Off (``core.sync_out.enabled: false``) the core writes nothing.
"""

from __future__ import annotations

from typing import Any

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

    async def after_block(self, block) -> None:
        """The tick's hook, right after its block read (``block``: the fpga BlockRead)."""
        if not block.ok:
            return
        level = self.schedule.on_block(block.board_ticks)
        if level is not None:
            await self.board.write_quadlet(self.node, R.REG_DOUT, self._high if level else self._low)

    def stats(self) -> dict[str, int]:
        return {"line": self.line, "writes": self.schedule.writes, "level": int(self.schedule.level)}
