"""A board read for the core's sample builder (``Acquisition.sample_from_block``) without a board.

It has the members of ``stringpose.fpga.client.BlockRead`` the core reads, and nothing else.
"""

from __future__ import annotations

import numpy as np

WALL_CLOCK_OFFSET_NS = 1_700_000_000_000_000_000  # t_ns = t_mono_ns + this, unless given


class Block:
    """One read: ``counts`` (6,) board counts at ``t_mono_ns``; ``ok=False`` with ``error`` for a failed one.

    ``board_ticks``: the board's clock (49.152 MHz ticks; 0: none, the core dates the reading by ``t_mono_ns``);
    ``t_ns``: the wall clock of the reply (default ``t_mono_ns + WALL_CLOCK_OFFSET_NS``).
    """

    def __init__(self, counts, t_mono_ns: int, ok: bool = True, error: str | None = None, board_ticks: int = 0,
                 t_ns: int | None = None) -> None:  # fmt: skip
        self.ok = ok
        self.error = error
        self.counts = np.asarray(counts, dtype=np.int64)
        self.index_live = np.zeros(6, bool)
        self.board_ticks = board_ticks
        self.t_ns = t_mono_ns + WALL_CLOCK_OFFSET_NS if t_ns is None else t_ns
        self.t_mono_ns = t_mono_ns

