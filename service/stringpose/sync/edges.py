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


def segment_ids(seq, board_ticks, ok) -> np.ndarray:
    """Per sample (sorted by seq): the id of its stretch of unbroken board time, -1 for a failed read.

    ``board_ticks`` is the sum of the block timestamps the core received: a read whose reply was lost (or late)
    had reset the board's timestamp counter all the same, so its interval is missing from every later
    ``board_ticks`` -- board time steps back by about a tick there. A stretch ends at every failed or missing
    sample; within one, board_ticks are the board's clock exactly."""
    seq = np.asarray(seq, dtype=np.int64)
    ok = np.asarray(ok, dtype=bool) & (np.asarray(board_ticks) > 0)
    brk = np.ones(len(seq), bool)
    brk[1:] = (seq[1:] != seq[:-1] + 1) | ~ok[:-1]
    ids = np.cumsum(brk & ok) - 1
    return np.where(ok, ids, -1)


def segment_ranges(seq, seg) -> list[tuple[int, int, int]]:
    """(segment id, first seq, last seq) of each segment."""
    seq = np.asarray(seq)
    seg = np.asarray(seg)
    out = []
    good = seg >= 0
    if not good.any():
        return out
    s, q = seg[good], seq[good]
    starts = np.nonzero(np.r_[True, s[1:] != s[:-1]])[0]
    ends = np.r_[starts[1:] - 1, len(s) - 1]
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        out.append((int(s[a]), int(q[a]), int(q[b])))
    return out


def sync_out_rising_ticks(
    seq, board_ticks, ok, code: SyncCode, write_latency_ticks: int = 0, with_segments: bool = False
):
    """Board ticks of the rising edges the core wrote, from the samples (``seq``, ``board_ticks``, ``ok``: the
    board read succeeded), replaying :class:`SyncOutSchedule`'s rule; edges next to a missing or failed tick
    are left out. ``with_segments``: (ticks, the segment id of each edge, every sample's segment id)."""
    seq = np.asarray(seq, dtype=np.int64)
    bt = np.asarray(board_ticks, dtype=np.int64)
    ok = np.asarray(ok, dtype=bool) & (bt > 0)
    empty = np.zeros(0, np.int64)
    if len(seq) < 2:
        return (empty, empty, np.full(len(seq), -1)) if with_segments else empty
    order = np.argsort(seq, kind="stable")
    seq, bt, ok = seq[order], bt[order], ok[order]
    seg = segment_ids(seq, bt, ok)
    # the sample before each one is the previous tick and both are good
    prev_ok = np.zeros(len(seq), bool)
    prev_ok[1:] = (seq[1:] == seq[:-1] + 1) & ok[1:] & ok[:-1] & (bt[1:] > bt[:-1])
    okidx = np.nonzero(ok)[0]
    bt_ok = bt[okidx]
    if len(bt_ok) > 1 and bool((np.diff(bt_ok) <= 0).any()):
        raise SyncError(
            "board_ticks go back within the recording (the core restarted, its board clock origin "
            "moved): sync each core run's part separately"
        )
    rises = code.rising_ticks(int(bt_ok[-1]) + 1) if len(bt_ok) else empty
    if len(rises) == 0:
        return (empty, empty, seg) if with_segments else empty
    pulse = round(code.pulse_ms * 49_152)
    # the first good sample at or past each rise
    i = np.searchsorted(bt_ok, rises, side="left")
    inside = i < len(bt_ok)
    j = okidx[np.where(inside, i, 0)]
    good = inside & prev_ok[j] & (bt[j] < rises + pulse) & (bt[np.maximum(j - 1, 0)] < rises)
    ticks = bt[j[good]] + int(write_latency_ticks)
    return (ticks, seg[j[good]], seg) if with_segments else ticks
