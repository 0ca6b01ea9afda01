"""The sync-out code: a seeded pseudo-random pulse train on one of the board's digital outputs.

Each pulse is ``pulse_ms`` high; the gap from one rising edge to the next is a random whole number of ``unit_ms``
between ``min_units`` and ``max_units`` (numpy's PCG64 seeded with ``seed``, so the core, the emulator and
``stringpose sync`` all draw the same code). A scanner records a gating tag per rising edge; since the gaps are
random, a few seconds of tags fit one place of the code only (what :mod:`.match` relies on).

Times are board ticks (49.152 MHz) from the code's origin (the core's first block read: its ``board_ticks`` 0).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass

import numpy as np

BOARD_TICKS_PER_S = 49_152_000
BOARD_TICKS_PER_MS = 49_152


@dataclass(frozen=True)
class SyncCode:
    """The code's parameters (stored with the mapping so a later ``stringpose sync`` draws the same code)."""

    seed: int = 17
    unit_ms: float = 5.0
    min_units: int = 4
    max_units: int = 12
    pulse_ms: float = 5.0
    start_ms: float = 100.0  # the first rising edge, after the origin

    def __post_init__(self) -> None:
        if not (self.unit_ms > 0 and 1 <= self.min_units < self.max_units):
            raise ValueError(f"sync code needs unit_ms > 0 and 1 <= min_units < max_units, got {self}")
        if not 0 < self.pulse_ms < self.unit_ms * self.min_units:
            raise ValueError(
                f"sync code pulse_ms {self.pulse_ms} must be > 0 and shorter than the shortest gap "
                f"({self.unit_ms * self.min_units} ms)"
            )
        if self.start_ms < 0:
            raise ValueError(f"sync code start_ms must be >= 0, got {self.start_ms}")

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def mean_gap_ms(self) -> float:
        return self.unit_ms * (self.min_units + self.max_units) / 2

    def _gaps(self) -> Iterator[np.ndarray]:
        """The gaps in units, in chunks of 1024 (always drawn this way, so every user sees the same code)."""
        rng = np.random.Generator(np.random.PCG64(self.seed))
        while True:
            yield rng.integers(self.min_units, self.max_units + 1, size=1024)

    def rising_ticks(self, until_ticks: int) -> np.ndarray:
        """Board ticks (int64, from the origin) of every rising edge before ``until_ticks``."""
        chunks, units, last = [], 0, -1
        start = self.start_ms * BOARD_TICKS_PER_MS
        for gaps in self._gaps():
            at = units + np.concatenate(([0], np.cumsum(gaps[:-1])))
            ticks = np.round(start + at * self.unit_ms * BOARD_TICKS_PER_MS).astype(np.int64)
            chunks.append(ticks)
            units = int(at[-1] + gaps[-1])
            last = int(ticks[-1])
            if last >= until_ticks:
                break
        out = np.concatenate(chunks)
        return out[out < until_ticks]

    def edges(self) -> Iterator[tuple[int, bool]]:
        """(board tick, level) of every edge in order, for ever: rising (True) then falling (False)."""
        pulse = round(self.pulse_ms * BOARD_TICKS_PER_MS)
        units = 0
        for gaps in self._gaps():
            for g in gaps:
                rise = int(np.round(self.start_ms * BOARD_TICKS_PER_MS + units * self.unit_ms * BOARD_TICKS_PER_MS))
                yield rise, True
                yield rise + pulse, False
                units += int(g)
