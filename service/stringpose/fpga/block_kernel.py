"""The real-time read's decoding and count unwrapping, compiled (numba): what a block reply becomes per tick.

The tick's path makes one compiled call per block reply, :func:`apply_reply`: the decode, the block timestamp
against the host's clock (``reset_detect.TimestampWindow.plausible``), the reset sentinel's verdict
(``reset_detect.Sentinel.check``) and the unwrap, on the state arrays of those objects. Its parts, each checked
against its readable Python specification (``tests/property/test_block_kernel.py``):

* :func:`decode_into` -- a checked block reply (its bytes as a uint8 array) -> the timestamp quadlet, the STATUS
  quadlet and the reset sentinel's position; each leg's signed 24-bit position, live I level and overflow bit
  into the caller's arrays. The same as :func:`stringpose.fpga.decode.decode_block`, which stays the readable
  reference (a property test checks the two agree on random replies).
* :func:`unwrap_update` -- one reading's positions -> continuous counts, in the unwrap state array of
  :class:`stringpose.fpga.unwrap.CountUnwrapper` (rows ``R_*``). The same rules as the pure reference
  :class:`stringpose.fpga.unwrap.ReferenceUnwrapper` (module docs there; a property test runs both over random
  sequences of wraps, jumps, glitches, preloads and restarts and compares every output).

* :func:`apply_reply` -- the three above in the client's order, with the timestamp window and the sentinel; the
  Python composition of ``decode_block``, ``TimestampWindow.plausible``, ``Sentinel.check`` and
  ``ReferenceUnwrapper.update`` is its specification (a property test runs both over random reply sequences).

Nothing here allocates, reads a clock or does I/O.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import registers as reg
from .reset_detect import (
    S_ARMED,
    S_MARKER,
    S_OFFSET,
    S_SUSPECT,
    TS_RATE_TOL,
    TS_SLACK_NS,
    W_LAST_SEND,
    W_REF_INDEX,
    W_REF_RECV,
    W_REF_SEND,
    W_SENDS,
)

__all__ = ["A_BAD_TIMESTAMP", "A_DISCARD", "A_GLITCH", "A_LOST", "A_OK", "N_ROWS", "R_CONT", "R_DIRS", "R_HAVE",
           "R_OUT", "R_PEND", "R_PEND_CNT", "R_PEND_POS", "R_PRELOAD", "R_RAW", "apply_reply", "decode_into",
           "new_state", "unwrap_update"]

# what apply_reply found: the sentinel's verdicts (reset_detect.Sentinel's values), or a ruled-out timestamp
A_OK, A_DISCARD, A_LOST, A_GLITCH, A_BAD_TIMESTAMP = 0, 1, 2, 3, 4
_NS_PER_TICK = 1e9 / reg.FPGA_CLOCK_HZ
_TS_HI = 1.0 + TS_RATE_TOL
_TS_LO = 1.0 - TS_RATE_TOL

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


@njit(cache=True, nogil=True)
def _plausible(win, ts, t_mono_ns, check):
    """``reset_detect.TimestampWindow.plausible`` on its state array ``win``."""
    sent_ns = win[W_LAST_SEND]
    index = win[W_SENDS]
    ok = True
    if check and win[W_REF_INDEX] >= 0:
        ts_ns = (ts + 1) * _NS_PER_TICK
        hi = (t_mono_ns - win[W_REF_SEND]) * _TS_HI + TS_SLACK_NS
        lo = 0.0
        if index == win[W_REF_INDEX] + 1:
            lo = (sent_ns - win[W_REF_RECV]) * _TS_LO - TS_SLACK_NS
        ok = lo <= ts_ns <= hi
    win[W_REF_INDEX] = index
    win[W_REF_SEND] = sent_ns
    win[W_REF_RECV] = t_mono_ns
    return ok


@njit(cache=True, nogil=True)
def _sentinel_verdict(sen, got):
    """``reset_detect.Sentinel.check`` on its state array ``sen`` (armed); LOST leaves ``lost_reason`` to say."""
    if got != sen[S_MARKER]:
        if sen[S_SUSPECT] == 0:
            sen[S_SUSPECT] = 1
            return A_DISCARD
        sen[S_ARMED] = 0
        sen[S_SUSPECT] = 0
        return A_LOST
    if sen[S_SUSPECT] != 0:
        sen[S_SUSPECT] = 0
        return A_GLITCH
    return A_OK


@njit(cache=True, nogil=True)
def apply_reply(data, legs, offsets, header, win, sen, check, t_mono_ns, st, seq, max_step, zero_tol, pos, live,
                over):
    """One checked block reply (``data``, uint8; arrived at ``t_mono_ns``) of one board -> (what was found: A_*,
    timestamp quadlet, STATUS quadlet, the sentinel channel's position, legs that jumped, whether it was a reset).

    In the client's order: the decode (``decode_into``: ``pos``, ``live``, ``over`` written); the timestamp against
    the window ``win`` (``check`` off: any) -- ruled out: A_BAD_TIMESTAMP, nothing more changed; the armed
    sentinel's verdict (``sen``) -- A_DISCARD: nothing more changed; A_LOST: these legs restart at the board's
    values; then the unwrap of ``legs`` in ``st`` (``unwrap_update``; ``seq``: the send sequence number of the
    request)."""
    armed = sen[S_ARMED] != 0
    ts, status, got = decode_into(data, legs, offsets, sen[S_OFFSET] if armed else 0, header, pos, live, over)
    if not _plausible(win, ts, t_mono_ns, check):
        return A_BAD_TIMESTAMP, ts, status, got, 0, False
    verdict = _sentinel_verdict(sen, got) if armed else A_OK
    if verdict == A_DISCARD:
        return verdict, ts, status, got, 0, False
    if verdict == A_LOST:
        for k in range(legs.shape[0]):
            st[R_HAVE, legs[k]] = 0
    n_big, reset = unwrap_update(st, legs, pos, seq, max_step, zero_tol)
    return verdict, ts, status, got, n_big, reset


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, not at the first block read of a running loop."""
    st = new_state([1] * 6)
    legs = np.arange(6, dtype=np.int64)
    pos = np.zeros(6, np.int64)
    decode_into(np.zeros(300, np.uint8), legs, legs * 4 + 40, 0, 20, pos, np.zeros(6, bool), np.zeros(6, bool))
    unwrap_update(st, legs, pos, 0, 2000, 2)
    apply_reply(np.zeros(300, np.uint8), legs, legs * 4 + 40, 20, np.zeros(5, np.int64), np.zeros(4, np.int64), True,
                0, st, 0, 2000, 2, pos, np.zeros(6, bool), np.zeros(6, bool))
