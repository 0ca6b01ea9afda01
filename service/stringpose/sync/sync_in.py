"""Sync in: the scanner's TTL on one of the board's home inputs, its edges found in the blocks' DIGIN words.

The board samples its inputs at every real-time block read (DIGIN, block quadlet 2), so an edge is known to lie
between two reads: after the previous good read's board time, at or before this one's. :class:`EdgeDetector` is
the core's per-tick step (``core/sync_in.py`` calls it after each block read): one mask and one integer compare
per tick; only at an edge does it do more. :func:`rising_edge_times` turns the recorded edges into board times for
the fit (the middle of each edge's interval, on the samples' ``board_ticks`` scale).

``board_ticks`` never wrap: they are the core's int64 sum of the 32-bit block timestamps (fpga/client.py), so an
edge's interval is a plain difference whatever the board's counter did.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .match import SyncError


class EdgeDetector:
    """Edges of home input ``line`` (0..3) in successive block reads. ``on_edge(n, seq, board_ticks,
    prev_board_ticks, level)`` is called at each change of the input's level between two good reads: ``n`` counts
    edges from 1, ``prev_board_ticks`` is the previous good read's board time, 0 when a failed read came between
    (the edge's interval is then unknown). The first good read only sets the level (there is no edge to see)."""

    __slots__ = ("line", "mask", "on_edge", "_word", "_prev_bt", "_clean", "edges")

    def __init__(self, line: int, on_edge: Callable[[int, int, int, int, bool], None]) -> None:
        if not 0 <= line <= 3:
            raise ValueError(f"sync-in line {line} is not a home input 0..3")
        self.line = line
        self.mask = 1 << line
        self.on_edge = on_edge
        self._word = -1  # no level yet
        self._prev_bt = 0
        self._clean = False  # the previous read was good (its board time bounds the next edge)
        self.edges = 0

    def after_block(self, block, seq: int) -> None:
        """The tick's step after its block read (``block``: ok, digital_word, board_ticks; ``seq``: its sample)."""
        if not block.ok:
            self._clean = False
            return
        w = block.digital_word & self.mask
        if w != self._word:
            self._edge(w, seq, block.board_ticks)
        self._prev_bt = block.board_ticks
        self._clean = True

    def _edge(self, w: int, seq: int, board_ticks: int) -> None:
        first = self._word < 0
        self._word = w
        if first:
            return
        self.edges += 1
        prev = self._prev_bt if self._clean and 0 < self._prev_bt < board_ticks else 0
        self.on_edge(self.edges, seq, board_ticks, prev, bool(w))


@dataclass(frozen=True)
class EdgeTimes:
    """The rising edges usable for timing, from a recording's edges and samples."""

    ticks: np.ndarray  # float64: the middle of each edge's interval (recorded board_ticks scale)
    sample_index: np.ndarray  # int64: the index (in the seq-sorted samples) of the sample whose read saw it
    half_width_ticks: np.ndarray  # float64: half the interval (the edge's time is known to +- this)
    edges: int  # rising edges in the recording
    unusable: int  # rising edges left out: interval unknown, their sample missing, failed or not matching
    lost: int  # edges missing from the recording (gaps in n: lost on the way), both levels


def rising_edge_times(edge_n, edge_seq, edge_bt, edge_prev_bt, edge_level, seq, board_ticks, ok) -> EdgeTimes:
    """The recorded edges (arrays of the SyncInEdge fields) against the samples (``seq`` sorted, ``board_ticks``,
    ``ok``: the read succeeded): each rising edge whose interval is known and whose sample is in the recording, a
    good read with the same board time; its time is the interval's middle. An edge whose interval spans more than
    a few of the recording's periods (ticks the pacer skipped) is kept with its wider half-width."""
    n = np.asarray(edge_n, dtype=np.int64)
    eseq = np.asarray(edge_seq, dtype=np.int64)
    ebt = np.asarray(edge_bt, dtype=np.int64)
    eprev = np.asarray(edge_prev_bt, dtype=np.int64)
    lev = np.asarray(edge_level, dtype=bool)
    seq = np.asarray(seq, dtype=np.int64)
    bt = np.asarray(board_ticks, dtype=np.int64)
    ok = np.asarray(ok, dtype=bool)
    if len(seq) > 1 and bool((np.diff(seq) <= 0).any()):
        raise ValueError("samples must be sorted by seq, each once")
    un = np.unique(n)
    lost = int(un[-1] - un[0] + 1 - len(un)) if len(un) else 0  # (edges before the recording began are not lost)
    rising = np.nonzero(lev)[0]
    i = np.clip(np.searchsorted(seq, eseq[rising]), 0, max(len(seq) - 1, 0))
    found = (len(seq) > 0) & (seq[i] == eseq[rising]) if len(seq) else np.zeros(len(rising), bool)
    usable = found & ok[i] & (bt[i] == ebt[rising]) & (eprev[rising] > 0) & (eprev[rising] < ebt[rising])
    r, idx = rising[usable], i[usable]
    lo, hi = eprev[r].astype(np.float64), ebt[r].astype(np.float64)
    return EdgeTimes(
        ticks=(lo + hi) / 2,
        sample_index=idx.astype(np.int64),
        half_width_ticks=(hi - lo) / 2,
        edges=len(rising),
        unusable=int(len(rising) - usable.sum()),
        lost=lost,
    )


def check_line(edges_line, line: int) -> None:
    """SyncError unless every recorded edge is of ``line`` (the config's core.sync_in.line)."""
    other = sorted({int(x) for x in np.asarray(edges_line).tolist()} - {line})
    if other:
        raise SyncError(f"the recording's sync-in edges are of home input(s) {other}, not line {line}")
