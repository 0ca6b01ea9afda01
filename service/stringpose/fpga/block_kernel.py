"""The real-time read's decoding and count unwrapping, compiled (numba): what a block reply becomes per tick.

Two kernels, each one compiled call on the tick's path (the same work in Python was about 14 us of every tick on
the 2-core VMs, the compiled calls about 3; docs/performance.md):

* :func:`decode_into` -- a checked block reply (its bytes as a uint8 array) -> the timestamp quadlet, the STATUS
  quadlet and the reset sentinel's position; each leg's signed 24-bit position, live I level and overflow bit
  into the caller's arrays. The same as :func:`stringpose.fpga.decode.decode_block`, which stays the readable
  reference (a property test checks the two agree on random replies).
* :func:`unwrap_update` -- one reading's positions -> continuous counts, in the unwrap state array of
  :class:`stringpose.fpga.unwrap.CountUnwrapper` (rows ``R_*``). The same rules as the pure reference
  :class:`stringpose.fpga.unwrap.ReferenceUnwrapper` (module docs there; a property test runs both over random
  sequences of wraps, jumps, glitches, preloads and restarts and compares every output).

Nothing here allocates, reads a clock or does I/O.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import registers as reg

__all__ = ["N_ROWS", "R_CONT", "R_DIRS", "R_HAVE", "R_OUT", "R_PEND", "R_PEND_CNT", "R_PEND_POS", "R_PRELOAD",
           "R_RAW", "decode_into", "new_state", "unwrap_update"]

# rows of the unwrap state (int64, one column per leg)
R_RAW = 0  # last signed 24-bit position (the unwrap reference)
R_CONT = 1  # continuous counts (board sign)
R_OUT = 2  # the latest reading's counts in leg sign
R_HAVE = 3  # 1: the leg has a reference
R_PEND = 4  # 1: an unconfirmed jump is pending
R_PEND_POS = 5  # its position
R_PEND_CNT = 6  # its counts
R_PRELOAD = 7  # send sequence number of the latest preload (-1: none)
R_DIRS = 8  # +1/-1 direction
R_STEP = 9  # scratch: this reading's step
R_RESTART = 10  # scratch: 1 when the leg restarts at the board's value
N_ROWS = 11

_HALF = reg.ENC_MIDRANGE  # ENC_DATA holds position + 2^23 in its low 24 bits
_MASK24 = reg.ENC_COUNT_MASK
_I_BIT = reg.ENC_I_BIT
_OVER_BIT = reg.ENC_OVERFLOW_BIT


def new_state(directions) -> np.ndarray:
    """A fresh unwrap state for legs with these directions: nothing has a reference yet."""
    n = len(directions)
    st = np.zeros((N_ROWS, n), np.int64)
    st[R_PRELOAD, :] = -1
    st[R_DIRS, :] = np.asarray(directions, np.int64)
    return st


@njit(cache=True, nogil=True)
def _u32(d, off):
    return (np.int64(d[off]) << 24) | (np.int64(d[off + 1]) << 16) | (np.int64(d[off + 2]) << 8) | np.int64(d[off + 3])


@njit(cache=True, nogil=True)
def decode_into(data, legs, offsets, sentinel_offset, header, pos, live, over):
    """``data`` (uint8) a checked block reply; ``legs``/``offsets`` (int64) each leg of this board and the byte
    offset of its ENC_DATA -> (timestamp quadlet, STATUS quadlet, the sentinel channel's position or 0);
    ``pos[leg]``, ``live[leg]``, ``over[leg]`` written (``header``: the reply header's length)."""
    for k in range(legs.shape[0]):
        q = _u32(data, offsets[k])
        leg = legs[k]
        pos[leg] = (q & _MASK24) - _HALF
        live[leg] = (q & _I_BIT) != 0
        over[leg] = (q & _OVER_BIT) != 0
    ts = _u32(data, header)
    status = _u32(data, header + 4)
    got = 0
    if sentinel_offset:
        got = (_u32(data, sentinel_offset) & _MASK24) - _HALF
    return ts, status, got


@njit(cache=True, nogil=True)
def unwrap_update(st, legs, pos, seq, max_step, reset_zero_tol):
    """Advance ``legs`` to one reading (``pos[leg]``: signed 24-bit positions; ``seq``: the send sequence number
    when its request went out) -> (legs that jumped more than ``max_step``, whether the reading is a board reset:
    a jump while every leg reads within ``reset_zero_tol`` of the power-up value 0). The rules of
    ``unwrap.ReferenceUnwrapper.update`` with ``reset_detect.at_power_up`` as the reset rule."""
    hi = max_step
    lo = -max_step
    n_big = 0
    for k in range(legs.shape[0]):  # first pass: the steps
        leg = legs[k]
        p = pos[leg]
        if st[R_HAVE, leg]:
            s = ((p - st[R_RAW, leg] + _HALF) & _MASK24) - _HALF
            if s > hi or s < lo:
                n_big += 1
            st[R_STEP, leg] = s
            st[R_RESTART, leg] = 0
        elif st[R_PRELOAD, leg] < seq:  # restart at the board's value
            st[R_RESTART, leg] = 1
        else:  # a preload was sent after this read's request: keep the old unwrap this once
            st[R_STEP, leg] = 0
            st[R_RESTART, leg] = 0
    reset = False
    if n_big > 0:
        reset = True
        for k in range(legs.shape[0]):
            p = pos[legs[k]]
            if p > reset_zero_tol or p < -reset_zero_tol:
                reset = False
                break
    for k in range(legs.shape[0]):  # second pass: advance
        leg = legs[k]
        p = pos[leg]
        s = st[R_STEP, leg]
        d = st[R_DIRS, leg]
        if reset or st[R_RESTART, leg]:
            st[R_CONT, leg] = p
            st[R_HAVE, leg] = 1
            st[R_PEND, leg] = 0
        elif lo <= s <= hi:
            st[R_CONT, leg] += s
            st[R_PEND, leg] = 0
        else:
            # a jump: reported as read, the unwrap reference only once the next reading confirms it
            confirmed = False
            if st[R_PEND, leg]:
                s2 = ((p - st[R_PEND_POS, leg] + _HALF) & _MASK24) - _HALF
                confirmed = lo <= s2 <= hi
            if not confirmed:
                st[R_PEND, leg] = 1
                st[R_PEND_POS, leg] = p
                st[R_PEND_CNT, leg] = st[R_CONT, leg] + s
                st[R_OUT, leg] = (st[R_CONT, leg] + s) * d
                continue
            st[R_CONT, leg] = st[R_PEND_CNT, leg] + (((p - st[R_PEND_POS, leg] + _HALF) & _MASK24) - _HALF)
            st[R_PEND, leg] = 0
        st[R_RAW, leg] = p
        st[R_OUT, leg] = st[R_CONT, leg] * d
    return n_big, reset


def warm_up() -> None:
    """Compile (or load from numba's cache) both kernels now, not at the first block read of a running loop."""
    st = new_state([1] * 6)
    legs = np.arange(6, dtype=np.int64)
    pos = np.zeros(6, np.int64)
    decode_into(np.zeros(300, np.uint8), legs, legs * 4 + 40, 0, 20, pos, np.zeros(6, bool), np.zeros(6, bool))
    unwrap_update(st, legs, pos, 0, 2000, 2)
