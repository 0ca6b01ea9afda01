"""What a board read gives and how a board call fails: the types and errors of the fpga package.

Both the Protocol the core depends on (:mod:`stringpose.fpga.board`) and its UDP implementation
(:mod:`stringpose.fpga.client`) import them from here, so a test double or another board needs neither the client
nor its transport.

* :class:`ReadFailure` -- why a real-time read did not give this tick's counts (``BlockRead.error``). One enum for
  every cause, from the transport (timeout, dropped, malformed) up to the core's own (a stale reply, no link yet,
  an unusable board); the core maps it to the sample's flags in one function
  (``stringpose.core.acquisition.failure_mode``). A ``str`` enum: a member equals its value (``"timeout"``, ...),
  so logs, counters and older callers that compare strings keep working.
* :class:`BlockRead` -- one real-time read of the six strings, filled in place by ``read_block(out=...)``.
* :class:`BoardInfo` -- what identify() learned from one board.
* :class:`BoardConfigError` (fatal misconfiguration), :class:`LatchUnsupported`, :class:`BoardError` (a control
  request that got no answer).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "MAX_LEGS",
    "N_LEGS",
    "BlockRead",
    "BoardConfigError",
    "BoardError",
    "BoardInfo",
    "LatchUnsupported",
    "ReadFailure",
]

N_LEGS = 6  # the strings of a Stewart platform (the default rig)
MAX_LEGS = 8  # a DQLA's encoder channels: seven or eight strings on one board (docs/redundant-strings.md)


class ReadFailure(enum.StrEnum):
    """Why a read gave no counts for this tick (``BlockRead.error``; ``None`` when it did).

    From the client (:mod:`stringpose.fpga.client`):
      TIMEOUT        no reply within the attempt's timeout (after every retry), or the request could not be sent
      DROPPED        the board answered "request dropped" (a trailer without data)
      MALFORMED      a reply that failed the codec, or whose contents the client rules out: a block timestamp the
                     host clock contradicts (``stats['bad_timestamps']``) or a first reset-sentinel mismatch
                     (``stats['sentinel_glitches']`` once the next reading clears it)
    From the core (:mod:`stringpose.core.runtime`), for ticks the client did not fail:
      STALE          a reply the loop only got to after the tick's read timeout (its arrival stamp is not when the
                     board sampled: ``stale_replies``)
      NOT_CONNECTED  no read was made: the board is not identified yet, or the link is re-identifying
      UNUSABLE       no read was made, or it raised: the board is not usable as configured
    """

    TIMEOUT = "timeout"
    DROPPED = "dropped"
    MALFORMED = "malformed"
    STALE = "stale"
    NOT_CONNECTED = "not_connected"
    UNUSABLE = "error"


class BoardConfigError(ValueError):
    """A fatal misconfiguration: the message says what, with the value, and what to change."""


class LatchUnsupported(BoardConfigError):
    """read_latches() on a board without the index-latch extension."""


class BoardError(RuntimeError):
    """A non-hot-path request (identify) failed after its retries."""


@dataclass(frozen=True)
class BoardInfo:
    """What identify() learned from one board.

    n_channels is STATUS bits 31:28; n_motors/n_encoders as the host library assigns them from the hardware;
    block_quadlets the full real-time block for this firmware; has_index_latch whether LATCH_ID (0x1E) read
    the extension's signature.
    """

    hardware: int
    firmware: int
    board_id: int
    n_channels: int
    has_index_latch: bool
    node: int = 0
    hardware_name: str = ""
    n_motors: int = 0
    n_encoders: int = 0
    block_quadlets: int = 0
    fpga_major: int = 0
    status: int = 0


@dataclass(slots=True)
class BlockRead:
    """One real-time read of the six strings (all arrays in leg order).

    ok:            True when every board answered; otherwise the arrays hold the last good values
    error:         None, or the ReadFailure of the last failure seen
    counts:        (6,) int64 continuous counts, sign per configured direction
    index_live:    (6,) bool live I levels
    enc_overflow:  (6,) bool sticky overflow bits
    board_ticks:   cumulative board clock (49.152 MHz ticks) of the first board: sum of (block timestamp + 1)
                   over the replies received (a lost reply loses its interval)
    timestamp_ticks: the block's raw timestamp quadlet (ticks since the board's previous block read)
    t_ns / t_mono_ns: time.time_ns() / time.monotonic_ns() when the (last) reply arrived, or at failure
    status:        STATUS quadlet of the first board
    digital_word:  DIGIN quadlet of the first board's block (home inputs in bits 0-3: fpga.decode.home_inputs);
                   sampled by the board at the block read, like the counts (sync in, docs/reconstruction.md)
    reset:         a board reset was detected at this reading (counts restarted from the board's values)
    sentinel_lost: that reset was detected by the reset sentinel (its channel no longer reads the marker)
    attempts:      requests sent for this read (1 + retries used)
    """

    ok: bool = False
    error: ReadFailure | None = None
    counts: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, np.int64))
    index_live: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, bool))
    enc_overflow: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, bool))
    board_ticks: int = 0
    timestamp_ticks: int = 0
    t_ns: int = 0
    t_mono_ns: int = 0
    status: int = 0
    digital_word: int = 0
    reset: bool = False
    sentinel_lost: bool = False
    attempts: int = 0
