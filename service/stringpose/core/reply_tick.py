"""A board reply's bytes to the pose sample's bytes in one compiled call (six strings on one board).

The two-call path, which stays the specification: the board client's ``block_kernel.apply_reply`` (header fields,
decode, the block timestamp against the host's clock, the reset sentinel, the count unwrap), then its Python
bookkeeping (the reading's fields, its counters, a board reset's ``on_reset``, which clears the homing offsets),
then ``Acquisition.sample_from_block`` and its ``kernel.tick_kernel`` (the homing offsets, the jump check, the
lengths, FK with the trust chain, the gates, the msgpack sample).

:func:`reply_tick` makes both compiled calls inside one: ``apply_reply`` and then, when the reply is an ordinary
one, ``tick_kernel`` on the unwrapped counts. An ordinary reply is one whose timestamp is plausible, whose sentinel
(when armed) reads its marker (or reads it again after a one-read glitch) and which is no board reset (no zero
jump). Any other reply -- ruled out (a bad timestamp, a first sentinel mismatch) or a reset (the sentinel lost, the
counts back at the power-up value) -- stops after ``apply_reply`` (the unwrap state is then exactly what the
two-call path's first call leaves) and the rest is the two-call path's: the client's bookkeeping runs the reset's
callbacks, which clear the homing offsets *before* that reading becomes a sample, then the tick kernel is called
on its own. So a reset never reaches the one call's tick kernel with the old offsets.

What stays in Python either way, after the call: the client's bookkeeping (``BoardClient.finish_reply``: the
reading's fields, its counters, a reply after a long silence starting a re-identification), which changes nothing
the sample depends on for an ordinary reply, and the sample's ``last`` record (``Acquisition.one_call_after``).

Layers: fpga/ knows nothing of the core; this module (core/) calls ``fpga.block_kernel.apply_reply``'s compiled
body and then ``core.kernel.tick_kernel`` (numba functions call each other across modules), so the layers still
read one way. Seven or eight strings, or two boards, keep the two calls (``OneCall.usable``).
``tests/property/test_reply_tick.py`` runs the one call beside the two over random reply sequences (every flag
path) and compares the sample bytes, the flags and the client's state after every reply.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

from ..fpga.block_kernel import A_BAD_TIMESTAMP, A_DISCARD, A_LOST, R_OUT, apply_reply
from . import kernel
from .pacer import Tick

__all__ = ["NOT_ORDINARY", "OneCall", "reply_tick"]

NOT_ORDINARY = -1  # reply_tick's return for a reply the two-call path finishes (module docstring)
_M_OK = kernel.M_OK


@njit(cache=True, nogil=True)
def reply_tick(data, legs, offsets, header, win, sen, check, t_mono_ns, st, send_seq, max_step, zero_tol, pos, live,
               over, found, counts, board_ticks_before, seq, missed, t_ns, flags, mode, wi, wf, cal, buf, scratch,
               seeds, sols, sres):  # fmt: skip
    """``apply_reply`` (its first 15 arguments) then, for an ordinary reply, ``tick_kernel`` -> the sample's flags,
    or NOT_ORDINARY (the tick kernel did not run). ``found`` (6,) int64: what ``apply_reply`` returned (verdict,
    timestamp quadlet, STATUS, the sentinel's position, legs that jumped, reset). ``counts`` (6,): the reading's
    counts in leg sign, written (the unwrap state's latest reading); ``board_ticks_before``: the first board's
    board ticks before this reply (the reply adds its timestamp + 1)."""
    verdict, ts, status, got, n_big, reset = apply_reply(
        data, legs, offsets, header, win, sen, check, t_mono_ns, st, send_seq, max_step, zero_tol, pos, live, over
    )
    found[0] = verdict
    found[1] = ts
    found[2] = status
    found[3] = got
    found[4] = n_big
    found[5] = 1 if reset else 0
    if verdict in (A_BAD_TIMESTAMP, A_DISCARD, A_LOST) or reset:
        return NOT_ORDINARY
    for i in range(counts.shape[0]):
        counts[i] = st[R_OUT, i]
    return kernel.tick_kernel(
        counts,
        seq,
        missed,
        t_ns,
        t_mono_ns,
        board_ticks_before + ts + 1,
        flags,
        mode,
        wi,
        wf,
        cal,
        buf,
        scratch,
        seeds,
        sols,
        sres,
    )


class OneCall:
    """The core's tick read through the one call: ``read_and_build(tick, block, t_sent, stale_ns)``.

    ``board``: a client with ``wait_reply_now``/``reply_kernel_args``/``finish_reply``/``complete_reply`` (the board
    client's; a board without them keeps the two calls); ``acq``: the core's Acquisition."""

    def __init__(self, board, acq) -> None:
        self.board = board
        self.acq = acq
        self.found = np.zeros(6, np.int64)
        self.calls = 0  # ticks built by the one call
        self.two_calls = 0  # good replies the two-call path finished (not ordinary, stale, or not usable)

    @staticmethod
    def supported(board, acq) -> bool:
        """The board serves the one call (the board client, one board) and the core reads six strings."""
        return (
            getattr(board, "wait_reply_now", None) is not None
            and getattr(board, "single_board", False)
            and acq.n_strings == kernel.N
        )

    def read_and_build(self, tick, block, t_sent: int, stale_ns: int):
        """The tick's read and, for an ordinary reply in time, its sample -> (block, payload, t_resume); payload
        None when the two-call path builds the sample (the read failed, its reply arrived after the timeout, or
        the reply was not ordinary): the caller then builds it from ``block`` as for ``read_block_now``'s."""
        board, acq = self.board, self.acq
        reply = board.wait_reply_now(block)
        t_resume = time.monotonic_ns()
        if reply is None:
            return block, None, t_resume
        if reply[2] - t_sent > stale_ns or not acq.one_call:
            self.two_calls += 1
            return board.complete_reply(reply, block), None, t_resume
        # a reply that arrived in time but was read after the timeout (a stalled thread) is published LATE
        flags, mode = acq.one_call_before(tick, t_resume - t_sent > stale_ns)
        args = (
            *board.reply_kernel_args(reply, block),
            self.found,
            block.counts,
            board.board_ticks_now,
            tick.index,
            tick.missed,
            reply[1],
            flags,
            mode,
            *acq.one_call_args(),
        )
        t0 = time.perf_counter_ns()
        flags = reply_tick(*args)
        kernel_ns = time.perf_counter_ns() - t0  # (the compiled decode and unwrap are in it too: ~1.5 us)
        block = board.finish_reply(reply, block, self.found)
        if flags == NOT_ORDINARY:  # a reset or a reply ruled out: the two-call path's second half
            self.two_calls += 1
            return block, None, t_resume
        self.calls += 1
        return block, acq.one_call_after(tick, flags, kernel_ns, block), t_resume


def warm_up() -> None:
    """Compile (or load from numba's cache) the one call before the loop starts, with the argument types of the
    ticks' (a reply's bytes as a read-only array, as ``np.frombuffer`` gives them)."""
    from ..config import designed_geometry
    from ..fpga import block_kernel
    from ..fpga.reset_detect import S_SIZE, W_SIZE
    from .acquisition import Acquisition, ActiveCalibration, Limits

    acq = Acquisition(ActiveCalibration.from_geometry("warm-up", designed_geometry()), Limits(), [2400] * kernel.N)
    acq.board_identified = True
    legs = np.arange(kernel.N, dtype=np.int64)
    flags, mode = acq.one_call_before(_WARM_UP_TICK, False)
    reply_tick(
        np.frombuffer(bytes(300), np.uint8),
        legs,
        legs * 4 + 40,
        20,
        np.zeros(W_SIZE, np.int64),
        np.zeros(S_SIZE, np.int64),
        True,
        0,
        block_kernel.new_state([1] * kernel.N),
        0,
        2000,
        2,
        np.zeros(kernel.N, np.int64),
        np.zeros(kernel.N, bool),
        np.zeros(kernel.N, bool),
        np.zeros(6, np.int64),
        np.zeros(kernel.N, np.int64),
        0,
        0,
        0,
        1,
        flags,
        mode,
        *acq.one_call_args(),
    )


_WARM_UP_TICK = Tick(0, 0, 0, 0)
