"""How long each kind of board transaction waits for its reply: decided once, from the config, and passed down.

The config gives the board's timeout (``board.timeout_ms``, the host library's 20 ms: identify and the control
quadlets) and the loop's rate (``core.rate_hz``). From them ``BoardTiming.for_loop`` derives the tick's block-read
timeout (inside the tick: 0.85 of the period, at least 0.3 ms, never above the board's) and the windows the other
transactions use beside the ticks. The core builds one (core/main.py) and every part of it reads its windows here:
the tick's staleness rule (core/runtime.py), identify (core/board_link.py), the homing mode's extra reads and the
latch reads (core/homing_state.py); the board client's control transactions use ``CONTROL_TIMEOUT_S`` as a floor.
"""

from __future__ import annotations

from dataclasses import dataclass

# a homing-mode extra block read's timeout at most: it must end well before the next tick ...
EXTRA_READ_TIMEOUT_S = 0.0003
# ... with this much to spare (the pacer's slack must hold the read's timeout plus this)
EXTRA_READ_GUARD_NS = 150_000
# a latch quadlet read's timeout at least (a loaded host answers later than a tick's read)
LATCH_TIMEOUT_S = 0.003
# control-path transactions (arming and verifying the reset sentinel) wait at least this long for a reply: nothing
# waits on them at 1 kHz, and a loaded host answers later than the tick's read timeout (under a CPU hog the 0.6 ms
# of the core's ticks made arming fail three times in a row, and a homing with it)
CONTROL_TIMEOUT_S = 0.005


@dataclass(frozen=True)
class BoardTiming:
    """control_timeout_ms: identify and control quadlets (the config's ``board.timeout_ms``); read_timeout_ms: the
    tick's block read, one attempt inside the tick (a reply handled later than this is stale)."""

    control_timeout_ms: float = 20.0
    read_timeout_ms: float = 0.85

    @classmethod
    def for_loop(cls, board_timeout_ms: float, period_ns: int) -> BoardTiming:
        """The timing of a loop with this period: the tick's read gets 0.85 of it (at least 0.3 ms), never more
        than the board's own timeout."""
        return cls(board_timeout_ms, min(board_timeout_ms, max(0.85 * period_ns / 1e6, 0.3)))

    @property
    def control_timeout_s(self) -> float:
        return self.control_timeout_ms / 1000.0

    @property
    def stale_reply_ns(self) -> int:
        """A reply taken this long after its request was sent is stale (the loop stalled): never a fresh pose."""
        return int(self.read_timeout_ms * 1e6)

    def extra_read_timeout_s(self, asked_s: float = EXTRA_READ_TIMEOUT_S) -> float:
        """A homing-mode extra read's timeout: what was asked, never above the tick's read timeout."""
        return min(self.read_timeout_ms / 1000.0, asked_s)

    def latch_timeout_s(self, asked_s: float = LATCH_TIMEOUT_S) -> float:
        """A latch read's timeout: what was asked, never below the tick's read timeout."""
        return max(self.read_timeout_ms / 1000.0, asked_s)
