"""Index-pulse detection from the live I level, for stock boards without the index-latch extension.

Stock firmware exposes only the encoder's live I level (ENC_DATA bit 30). Fed with successive readings of
(count, I level) of one encoder, :class:`IndexEdgeDetector` reports each completed index pulse: the count at
its rising edge and the centre of the counts seen while I was high. The centre does not depend on the
direction of travel (the rising edge does: moving up it is the pulse's low end, moving down its high end),
so homing should use ``centre_count``. A pulse is only seen if at least one reading falls inside it: poll
faster (or move slower) during homing — with a one-count-wide pulse at 1 kHz, below 60 mm/s at 60 counts/mm.

Pure: no I/O, no clock; counts are continuous (unwrapped) leg counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class IndexEdge:
    """One completed index pulse of one encoder.

    leg:          leg index 0..5 (or the channel the detector was made for)
    rise_count:   count of the first reading with I high
    centre_count: midpoint of the lowest and highest counts read while I was high (counts; may end in .5)
    width_counts: highest - lowest count read while I was high (0 for a single reading)
    direction:    +1 counting up into the pulse, -1 down, 0 unknown (first reading already high)
    """

    leg: int
    rise_count: int
    centre_count: float
    width_counts: int
    direction: int


class IndexEdgeDetector:
    """Index-pulse detector for one encoder; ``update(count, level)`` returns an IndexEdge when a pulse ends."""

    __slots__ = ("leg", "_prev_level", "_prev_count", "_rise", "_lo", "_hi", "_dir")

    def __init__(self, leg: int = 0) -> None:
        self.leg = leg
        self.reset()

    def reset(self) -> None:
        """Forget history (e.g. after a preload or a board reset: counts jumped)."""
        self._prev_level: bool | None = None
        self._prev_count = 0
        self._rise = 0
        self._lo = 0
        self._hi = 0
        self._dir = 0

    @property
    def high(self) -> bool:
        """I is high now (a pulse is in progress)."""
        return bool(self._prev_level)

    def update(self, count: int, level: bool) -> IndexEdge | None:
        count = int(count)
        prev = self._prev_level
        edge = None
        if level:
            if not prev:
                self._rise = self._lo = self._hi = count
                if prev is None:
                    self._dir = 0
                else:
                    d = count - self._prev_count
                    self._dir = (d > 0) - (d < 0)
            else:
                if count < self._lo:
                    self._lo = count
                if count > self._hi:
                    self._hi = count
        elif prev:
            edge = IndexEdge(self.leg, self._rise, (self._lo + self._hi) / 2.0, self._hi - self._lo, self._dir)
        self._prev_level = bool(level)
        self._prev_count = count
        return edge


class IndexEdgeDetectors:
    """Six (or n) detectors fed with a block read's (counts (n,), index_live (n,)) arrays."""

    def __init__(self, n: int = 6) -> None:
        self.detectors = [IndexEdgeDetector(i) for i in range(n)]

    def reset(self, leg: int | None = None) -> None:
        for d in self.detectors if leg is None else [self.detectors[leg]]:
            d.reset()

    def update(self, counts: np.ndarray, index_live: np.ndarray) -> list[IndexEdge]:
        """(n,) int counts, (n,) bool levels -> the pulses that completed at this reading (usually [])."""
        out: list[IndexEdge] = []
        for d, c, lv in zip(self.detectors, counts.tolist(), index_live.tolist(), strict=True):
            e = d.update(c, lv)
            if e is not None:
                out.append(e)
        return out
