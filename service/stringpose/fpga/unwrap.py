"""Continuous encoder counts from the board's 24-bit counters: the pure count unwrapper.

ENC_DATA holds a 24-bit counter (position + 0x800000). :class:`CountUnwrapper` turns each leg's successive signed
24-bit positions into continuous int64 counts: a step between two readings is taken modulo 2^24 into
[-2^23, 2^23). A step larger than ``max_step_counts`` is a jump (strings do not move that far in one read): it is
reported as read, but becomes the unwrap reference only once the next reading confirms it -- a one-read glitch of
exactly 2^23 (a flipped bit 23: replies carry no CRC) would otherwise unwrap as -2^23 twice and leave the counts
2^24 off for good. A leg restarts at the board's value when it has no reference yet, after a preload (only from
the first reading whose request followed the write: ``preloaded``), or when the caller says the board was reset.

Pure: no I/O, no clock; one reading's legs in two passes (:meth:`CountUnwrapper.update`): the steps, then -- once
the caller's rule (``stringpose.fpga.reset_detect.at_power_up``) has said whether a reading with a jump is a board
reset -- the advance. The state is in the board's sign; ``out``, the reading's counts, in each leg's
(``directions``: +1 when a longer string counts up).

Two implementations of the same rules: :class:`ReferenceUnwrapper`, plain Python, readable, the specification;
and :class:`CountUnwrapper`, the client's, whose ``update`` is one compiled call
(:func:`stringpose.fpga.block_kernel.unwrap_update`: in Python it cost the tick microseconds) on a state array. A
property test (tests/property/test_block_kernel.py) runs both over random sequences and compares every output.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from . import block_kernel as bk

__all__ = ["CountUnwrapper", "ReferenceUnwrapper", "wrap_step"]

_HALF = 1 << 23
_MASK24 = 0xFFFFFF


def wrap_step(pos: int, ref: int) -> int:
    """The step from 24-bit position ``ref`` to ``pos``, modulo 2^24 in [-2^23, 2^23)."""
    return ((pos - ref + _HALF) & _MASK24) - _HALF


class ReferenceUnwrapper:
    """Per-leg unwrap state (leg order), in plain Python: the specification :class:`CountUnwrapper` is checked
    against.

    raw: last signed 24-bit positions; cont: continuous counts; out: the counts of the latest reading in leg sign
    (= cont * direction unless it was an unconfirmed jump); have: the leg has a reference; preload_seq: send
    sequence number of the latest preload of each leg (a reading whose request was sent before it does not restart
    the leg)."""

    def __init__(self, directions: Sequence[int], max_step_counts: int) -> None:
        n_legs = len(directions)
        self.dirs = [int(d) for d in directions]
        self.max_step = int(max_step_counts)
        self.raw = [0] * n_legs
        self.cont = [0] * n_legs
        self.out = [0] * n_legs
        self.pend: list[tuple[int, int] | None] = [None] * n_legs  # (position, counts) of an unconfirmed jump
        self.have = [False] * n_legs
        self.preload_seq = [-1] * n_legs
        # this reading's steps (first pass of update); None: the leg restarts at the board's value
        self._step: list[int | None] = [0] * n_legs

    def forget(self, legs: Sequence[int]) -> None:
        """Restart these legs at the board's values on their next reading (the board restarted its counters)."""
        have = self.have
        for leg in legs:
            have[leg] = False

    def preloaded(self, leg: int, send_seq: int) -> None:
        """A preload of ``leg`` went out as datagram ``send_seq``: restart it at the first reading sent after it."""
        self.preload_seq[leg] = send_seq
        self.have[leg] = False

    def update(self, legs: Sequence[int], pos: Sequence[int], seq: int,
               is_reset: Callable[[Sequence[int], Sequence[int]], bool]) -> int:
        """Advance ``legs`` to one reading (``pos[leg]``: signed 24-bit positions; ``seq``: the send sequence number
        when its request went out) -> how many legs jumped more than ``max_step`` counts. When some did,
        ``is_reset(legs, pos)`` decides whether the board restarted: then every leg restarts at its value. Legs still
        waiting for their preload keep their old unwrap."""
        raw, cont, out, pend, have, dirs = self.raw, self.cont, self.out, self.pend, self.have, self.dirs
        step, pseq = self._step, self.preload_seq
        hi = self.max_step
        lo = -hi
        n_big = 0
        for leg in legs:  # first pass: the steps
            p = pos[leg]
            if have[leg]:
                s = ((p - raw[leg] + _HALF) & _MASK24) - _HALF
                if s > hi or s < lo:
                    n_big += 1
                step[leg] = s
            else:  # restart at the board's value (None), unless a preload was sent after this read's request (0)
                step[leg] = None if pseq[leg] < seq else 0
        reset = n_big > 0 and is_reset(legs, pos)
        for leg in legs:  # second pass: advance
            p = pos[leg]
            s = step[leg]
            if reset or s is None:
                cont[leg] = p
                have[leg] = True
                pend[leg] = None
            elif lo <= s <= hi:
                cont[leg] += s
                pend[leg] = None
            else:
                # A jump. Report it as read (the core flags it), but make it the unwrap reference only once the
                # next reading confirms it.
                q = pend[leg]
                if q is None or not lo <= ((p - q[0] + _HALF) & _MASK24) - _HALF <= hi:
                    pend[leg] = (p, cont[leg] + s)
                    out[leg] = (cont[leg] + s) * dirs[leg]
                    continue
                cont[leg] = q[1] + ((p - q[0] + _HALF) & _MASK24) - _HALF
                pend[leg] = None
            raw[leg] = p
            out[leg] = cont[leg] * dirs[leg]
        return n_big

    def unwrap_near(self, leg: int, pos: int) -> int:
        """A position of ``leg`` read elsewhere (an index latch) -> continuous counts in leg sign, unwrapped against
        the latest reading (valid within 2^23 counts of it); the position itself when the leg has no reference."""
        if self.have[leg]:
            return (self.cont[leg] + wrap_step(pos, self.raw[leg])) * self.dirs[leg]
        return pos * self.dirs[leg]


class CountUnwrapper:
    """The client's unwrapper: :class:`ReferenceUnwrapper`'s rules on a state array (``state``, rows
    ``block_kernel.R_*``), ``update`` compiled. The reset rule is ``reset_detect.at_power_up``'s, with its tolerance
    given here (``reset_zero_tol``); ``update`` says whether the reading was a reset in ``reset``."""

    def __init__(self, directions: Sequence[int], max_step_counts: int, reset_zero_tol: int) -> None:
        self.state = bk.new_state(directions)
        self.max_step = int(max_step_counts)
        self.reset_zero_tol = int(reset_zero_tol)
        self.out = self.state[bk.R_OUT]  # (a view: the latest reading's counts in leg sign)
        self.reset = False

    def forget(self, legs: Sequence[int]) -> None:
        """Restart these legs at the board's values on their next reading (the board restarted its counters)."""
        for leg in legs:
            self.state[bk.R_HAVE, leg] = 0

    def preloaded(self, leg: int, send_seq: int) -> None:
        """A preload of ``leg`` went out as datagram ``send_seq``: restart it at the first reading sent after it."""
        self.state[bk.R_PRELOAD, leg] = send_seq
        self.state[bk.R_HAVE, leg] = 0

    def update(self, legs: np.ndarray, pos: np.ndarray, seq: int) -> int:
        """Advance ``legs`` (int64 array) to one reading (``pos``: int64 signed 24-bit positions, leg order; ``seq``:
        the send sequence number when its request went out) -> how many legs jumped; ``reset`` tells whether the
        reading was a board reset (then every leg restarted at its value)."""
        n_big, self.reset = bk.unwrap_update(self.state, legs, pos, seq, self.max_step, self.reset_zero_tol)
        return n_big

    def unwrap_near(self, leg: int, pos: int) -> int:
        """A position of ``leg`` read elsewhere (an index latch) -> continuous counts in leg sign, unwrapped against
        the latest reading (valid within 2^23 counts of it); the position itself when the leg has no reference."""
        st = self.state
        d = int(st[bk.R_DIRS, leg])
        if st[bk.R_HAVE, leg]:
            return (int(st[bk.R_CONT, leg]) + wrap_step(pos, int(st[bk.R_RAW, leg]))) * d
        return pos * d
