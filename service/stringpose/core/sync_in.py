"""Sync in: the core watches one home input of the board for the scanner's TTL (docs/reconstruction.md).

After each block read the tick calls :meth:`SyncIn.after_block` (the DIGIN word is in every block:
``BlockRead.digital_word``); the detector (``sync.sync_in.EdgeDetector``) does one mask and one integer compare per
tick. At an edge it publishes a :class:`~stringpose_client.messages.SyncInEdge` on ``stringpose/<rig>/sync/in``
(the recorder stores it with the samples): the edge's read interval in board ticks, on the samples' scale, and a
count ``n`` so an edge lost on the way is seen as a gap. Off (``core.sync_in.enabled: false``) nothing is read.

The line is one of the QLA's four home inputs (DIGIN bits 0..3). stringpose's homing uses the encoders' index
pulses, never the home inputs, so a home input wired to the scanner is not mistaken for a homing signal.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from stringpose_client.messages import SyncInEdge, encode_sync_in_edge

from ..sync.sync_in import EdgeDetector

log = logging.getLogger("stringpose.core")


class SyncIn:
    def __init__(self, line: int) -> None:
        self.line = line
        self.put: Callable[[bytes], object] | None = None  # the sync/in publisher's put, bound when declared
        self.published = 0
        self.publish_errors = 0
        self.detector = EdgeDetector(line, self._on_edge)
        self.after_block = self.detector.after_block  # the tick's call: (block, seq)

    def _on_edge(self, n: int, seq: int, board_ticks: int, prev_board_ticks: int, level: bool) -> None:
        put = self.put
        if put is None:
            return
        try:
            put(encode_sync_in_edge(SyncInEdge(n, seq, board_ticks, prev_board_ticks, level, self.line)))
            self.published += 1
        except Exception:  # a publish failure must not stop the tick; counted (and a gap in n for the reader)
            self.publish_errors += 1
            if self.publish_errors == 1:
                log.exception("sync-in edge publish failed")

    def stats(self) -> dict[str, int]:
        return {
            "line": self.line,
            "edges": self.detector.edges,
            "published": self.published,
            "publish_errors": self.publish_errors,
        }
