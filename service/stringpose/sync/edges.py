"""The board's edge times, from what a recording holds.

Sync out: the core writes the output right after the block read of the first tick whose ``board_ticks`` reach the
next scheduled edge (``core/sync_out.py``: the rule is :func:`SyncOutSchedule.on_block`). Replaying that rule on
the recorded samples gives each rising edge's board time -- the ``board_ticks`` of the sample whose tick wrote it
-- without a new field on the wire. An edge is only used when the tick before it is in the recording too (so it
is known to be the first tick past the edge) and both reads succeeded; edges near a gap are left out.
"""

from __future__ import annotations

import numpy as np

from .code import SyncCode
from .match import SyncError


class SyncOutSchedule:
    """The core's side: which level to write after a block read (``None``: write nothing)."""

    def __init__(self, code: SyncCode) -> None:
        self.code = code
        self._edges = code.edges()
        self._next = next(self._edges)
        self.level = False  # what was last written (the output starts low)
        self.writes = 0

    def on_block(self, board_ticks: int) -> bool | None:
        target = self.level
        while self._next[0] <= board_ticks:
            target = self._next[1]
            self._next = next(self._edges)
        if target == self.level:
            return None
        self.level = target
        self.writes += 1
        return target


def sync_out_rising_ticks(seq, board_ticks, ok, code: SyncCode, write_latency_ticks: int = 0) -> np.ndarray:
    """Board ticks of the rising edges the core wrote, from the samples (``seq``, ``board_ticks``, ``ok``: the
    board read succeeded), replaying :class:`SyncOutSchedule`'s rule; edges next to a missing or failed tick
    are left out."""
    seq = np.asarray(seq, dtype=np.int64)
    bt = np.asarray(board_ticks, dtype=np.int64)
    ok = np.asarray(ok, dtype=bool) & (bt > 0)
    if len(seq) < 2:
        return np.zeros(0, np.int64)
    order = np.argsort(seq, kind="stable")
    seq, bt, ok = seq[order], bt[order], ok[order]
    # the sample before each one, if it is the previous tick and both are good
    prev_ok = np.zeros(len(seq), bool)
    prev_ok[1:] = (seq[1:] == seq[:-1] + 1) & ok[1:] & ok[:-1] & (bt[1:] > bt[:-1])
    good_bt = bt[ok]
    if len(good_bt) > 1 and bool((np.diff(good_bt) <= 0).any()):
        raise SyncError(
            "board_ticks go back within the recording (the core restarted, its board clock origin "
            "moved): sync each core run's part separately"
        )
    rises = code.rising_ticks(int(bt[ok].max()) + 1 if ok.any() else 0)
    if len(rises) == 0:
        return rises
    pulse = round(code.pulse_ms * 49_152)
    # the first sample at or past each rise, among samples sorted by board ticks (seq order is tick order)
    i = np.searchsorted(bt, rises, side="left")
    valid = i < len(bt)
    i = np.where(valid, i, 0)
    good = valid & prev_ok[i] & (bt[i] < rises + pulse) & (bt[np.maximum(i - 1, 0)] < rises)
    return bt[i[good]] + int(write_latency_ticks)
