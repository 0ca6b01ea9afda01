"""Board reset detection: the reset sentinel, the zero jump, the silence, and the block timestamp window.

What signals a board reset (the client restarts the unwrapping from the board's values, bumps ``stats['resets']``,
sets ``BlockRead.reset`` and calls ``on_reset(node, reason)``; homing offsets are void after it):

1. The zero jump (:func:`at_power_up`): the counters of a board jump back to the power-up value (every mapped
   channel within ``RESET_ZERO_TOL`` counts of 0) from a reading where some channel was more than
   ``max_step_counts`` away: strings do not move that far in one read, a board that restarted does.
2. The silence (:class:`Silence`): a reply after a silence longer than ``reset_silence_ms``: the board may have
   been power-cycled; the client re-identifies in the background and flags a reset if hardware, firmware, board id
   or channel count changed (:func:`identity_changed`), or if (1) fires on the first reading.
3. The reset sentinel (:class:`Sentinel`): a spare encoder channel of each board (one with no string on it; the
   highest free channel, 7-8 on a DQLA) is preloaded with a random marker (:func:`new_marker`) far from the
   power-up value. Nothing moves that counter, and a board reset puts it back to the power-up value, so once armed,
   every real-time block (which carries every channel's ENC_DATA) proves the board was not reset since the marker
   was written -- on the very reading after a power cycle, however short the outage was and wherever the strings
   were. Checks (1) and (2) cannot see a fast power cycle near the power-up pose. A board with no spare channel (two
   QLAs with 4+2 legs on one) has no sentinel. A mismatch must be confirmed by the next reading: a reply with a
   flipped bit there (replies carry no CRC) is discarded as malformed (``sentinel_glitches``) instead of unhoming
   the rig for nothing.

Not a reset, but checked with the same care (:class:`TimestampWindow`): the first quadlet of a real-time block is
the board's clock since its previous block read. Summed, it is ``board_ticks``, the board's own dating of every
sample -- so a flipped bit there would shift every later sample's board time for good (seen in the fault campaign:
21 ms, 1.4 s and 11 s shifts in one run of 10 % flipped replies). The host brackets that interval with hard bounds,
no tuning: the board executed the previous read it counts from no earlier than the host sent the last request whose
reply was accepted (``a``), and this one no later than its reply came back, so ``ts <= recv(k) - send(a)``; when no
other block request went to the board in between, it executed ``a`` no later than its reply came back and this one
no earlier than it was sent, so ``ts >= send(k) - recv(a)``. At 1 kHz that is a window of about 1 ms +- the round
trip. A timestamp outside it (less ``TS_SLACK_NS`` and ``TS_RATE_TOL``) is a corrupted reply: discarded as
malformed (``bad_timestamps``), it changes nothing -- its interval is missing from ``board_ticks`` as a lost
reply's is. A flip smaller than the window's width (the two round trips: ~0.1 ms on a quiet loopback, bits 0-12;
more while the host stalls) passes. Another host reading the same board resets its timestamp counter too, which
shows as bad timestamps: turn the check off (``timestamp_check=False``) only for such a setup.

Pure but for :class:`ResetSentinels` (arming and verifying every board's sentinel through the quadlet reads and
writes it is given): the state of one board per object, the clock passed in; the client does the I/O.
"""

from __future__ import annotations

import secrets
from collections.abc import Awaitable, Callable, Sequence

import numpy as np

from . import registers as reg
from .decode import position
from .types import BoardError, BoardInfo

__all__ = [
    "RESET_ZERO_TOL", "SENTINEL_MIN_ABS", "SENTINEL_SPAN", "S_ARMED", "S_MARKER", "S_OFFSET", "S_SIZE", "S_SUSPECT",
    "TS_RATE_TOL", "TS_SLACK_NS", "W_LAST_SEND", "W_REF_INDEX", "W_REF_RECV", "W_REF_SEND", "W_SENDS", "W_SIZE",
    "ZERO_JUMP_REASON",
    "ResetSentinels", "Sentinel", "Silence", "TimestampWindow", "at_power_up", "identity_changed", "new_marker",
]

RESET_ZERO_TOL = 2
ZERO_JUMP_REASON = "counters jumped back to the power-up value"
# reset-sentinel markers: |marker| in [2^21, 2^21 + 2^22), far from the power-up value 0 and from the 24-bit wrap
SENTINEL_MIN_ABS = 1 << 21
SENTINEL_SPAN = 1 << 22
# block timestamp check: board clock vs host clock rate tolerance (a crystal is good to 50 ppm) and slack for the
# tick rounding and the host clock's granularity
TS_RATE_TOL = 1e-3
TS_SLACK_NS = 50_000
_NS_PER_TICK = 1e9 / reg.FPGA_CLOCK_HZ

# the state arrays of TimestampWindow (W_*) and Sentinel (S_*), int64: the compiled read's (fpga/block_kernel.py)
W_SENDS, W_LAST_SEND, W_REF_INDEX, W_REF_SEND, W_REF_RECV, W_SIZE = 0, 1, 2, 3, 4, 5
S_OFFSET, S_ARMED, S_MARKER, S_SUSPECT, S_SIZE = 0, 1, 2, 3, 4


def _row(i: int) -> property:
    """A plain int field of a state array ``a`` (row ``i``)."""

    def get(self) -> int:
        return int(self.a[i])

    def set_(self, value: int) -> None:
        self.a[i] = value

    return property(get, set_)


def at_power_up(legs: Sequence[int], pos: Sequence[int]) -> bool:
    """Every leg's position (``pos[leg]``, signed 24-bit) is within RESET_ZERO_TOL of the power-up value 0: with a
    jump in the same reading, the board restarted (the zero jump)."""
    for leg in legs:
        p = pos[leg]
        if p > RESET_ZERO_TOL or p < -RESET_ZERO_TOL:
            return False
    return True


def identity_changed(old: BoardInfo | None, new: BoardInfo) -> bool:
    """A board re-identified after a silence is another one, or was reflashed: hardware, firmware, id or channels."""
    return old is not None and (new.hardware, new.firmware, new.board_id, new.n_channels) != (
        old.hardware, old.firmware, old.board_id, old.n_channels)


def new_marker() -> int:
    """A random sentinel marker: |marker| in [2^21, 2^21 + 2^22), either sign."""
    marker = SENTINEL_MIN_ABS + secrets.randbelow(SENTINEL_SPAN)
    return -marker if secrets.randbelow(2) else marker


class Silence:
    """When a board last answered: a reply after more than ``limit_s`` of silence may follow a power cycle."""

    __slots__ = ("last", "limit_s")

    def __init__(self, limit_s: float) -> None:
        self.limit_s = limit_s
        self.last = 0.0

    def reply(self, now: float) -> bool:
        """A reply came at ``now`` (monotonic s) -> it ended a silence longer than the limit."""
        silent = now - self.last > self.limit_s
        self.last = now
        return silent


class Sentinel:
    """One board's reset sentinel: its spare channel, where it sits in a block reply, the armed marker.

    The state the real-time read checks is the int64 array ``a`` (rows ``S_*``), which the compiled read
    (``fpga.block_kernel.apply_reply``) checks and updates as ``check`` does."""

    __slots__ = ("a", "channel", "lost_reason")

    OK, DISCARD, LOST, GLITCH = 0, 1, 2, 3  # verdicts of check()

    def __init__(self) -> None:
        self.a = np.zeros(S_SIZE, np.int64)
        self.channel: int | None = None  # spare channel holding the marker
        self.lost_reason = ""

    offset = _row(S_OFFSET)  # byte offset of its ENC_DATA in a block reply

    @property
    def marker(self) -> int | None:
        """The armed marker (a signed position), None when not armed."""
        return int(self.a[S_MARKER]) if self.a[S_ARMED] else None

    @marker.setter
    def marker(self, value: int | None) -> None:
        self.a[S_ARMED] = value is not None
        if value is not None:  # (disarmed, the last marker's value stays: ``lost`` says it)
            self.a[S_MARKER] = value

    @property
    def suspect(self) -> bool:
        """The previous reading's sentinel did not match (the next one confirms or forgets it)."""
        return bool(self.a[S_SUSPECT])

    @suspect.setter
    def suspect(self, value: bool) -> None:
        self.a[S_SUSPECT] = bool(value)

    def choose(self, spare: Sequence[int]) -> None:
        """Take the highest spare channel (none: no sentinel); an armed marker's channel is kept over a
        re-identify."""
        if self.channel not in spare:
            self.channel = spare[-1] if spare else None
            self.marker = None

    def arm(self, marker: int | None) -> None:
        self.marker = marker
        self.suspect = False

    def check(self, got: int) -> int:
        """What an armed sentinel's channel reads in one block reply (``got``, a position) -> OK; DISCARD (a first
        mismatch: maybe a corrupted reply, the next reading decides); LOST (a second one: the board restarted;
        ``lost_reason`` says so, nothing armed); GLITCH (it matches again after a first mismatch: that reply was
        corrupted)."""
        if got != self.marker:
            if not self.suspect:
                self.suspect = True
                return Sentinel.DISCARD
            self.lost(got)
            self.marker = None
            self.suspect = False
            return Sentinel.LOST
        if self.suspect:
            self.suspect = False
            return Sentinel.GLITCH
        return Sentinel.OK

    def lost(self, got: int) -> None:
        """Say why the sentinel is lost (``lost_reason``): its channel read ``got``, not the marker, twice (called as
        it is disarmed: the marker's value is still in ``a``)."""
        self.lost_reason = (f"its reset sentinel (channel {self.channel}) reads {got}, not the marker "
                            f"{int(self.a[S_MARKER])} written to it, twice: the board restarted")


class TimestampWindow:
    """The bounds the host's clock puts on one board's block timestamps (module docs).

    The client counts each block request sent (``sends``, ``last_send_ns``: host monotonic time); one request at a
    time, so a reply being applied is always the latest one's. The state is the int64 array ``a`` (rows ``W_*``),
    which the compiled read (``fpga.block_kernel.apply_reply``) checks and updates as ``plausible`` does."""

    __slots__ = ("a",)

    def __init__(self) -> None:
        self.a = np.zeros(W_SIZE, np.int64)
        self.a[W_REF_INDEX] = -1  # ``sends`` number of the latest request whose reply came back (-1: none yet)

    sends = _row(W_SENDS)
    last_send_ns = _row(W_LAST_SEND)
    ref_index = _row(W_REF_INDEX)
    ref_send_ns = _row(W_REF_SEND)  # host monotonic time it was sent
    ref_recv_ns = _row(W_REF_RECV)  # host monotonic time its reply arrived

    def plausible(self, ts: int, t_mono_ns: int, check: bool) -> bool:
        """The reply to the latest request, arrived at ``t_mono_ns``, has timestamp quadlet ``ts``: False when the
        host's clock rules it out (``check`` off: always True). Whatever its contents, the reply proves the board
        executed that request between its send and now: it becomes the reference of the next check."""
        sent_ns, index = self.last_send_ns, self.sends
        ok = True
        if check and self.ref_index >= 0:
            ts_ns = (ts + 1) * _NS_PER_TICK
            hi = (t_mono_ns - self.ref_send_ns) * (1.0 + TS_RATE_TOL) + TS_SLACK_NS
            lo = ((sent_ns - self.ref_recv_ns) * (1.0 - TS_RATE_TOL) - TS_SLACK_NS
                  if index == self.ref_index + 1 else 0.0)
            ok = lo <= ts_ns <= hi
        self.ref_index, self.ref_send_ns, self.ref_recv_ns = index, sent_ns, t_mono_ns
        return ok


class ResetSentinels:
    """Every board's reset sentinel, armed and verified as one (the control path, beside the real-time reads).

    ``boards``: (node, Sentinel) of each board; I/O through ``read_quadlet(node, address, timeout_s)`` (-> value or
    None) and ``write_quadlet(node, address, value)``, the client's. The writes are unacknowledged, so a marker is
    read back before it is trusted."""

    def __init__(self, boards: Sequence[tuple[int, Sentinel]],
                 read_quadlet: Callable[[int, int, float], Awaitable[int | None]],
                 write_quadlet: Callable[[int, int, int], Awaitable[None]]) -> None:
        self.boards = list(boards)
        self._read = read_quadlet
        self._write = write_quadlet

    @property
    def marker(self) -> int | None:
        """The marker armed on every board, or None when some board has no armed sentinel."""
        markers = {s.marker for _, s in self.boards}
        return next(iter(markers)) if len(markers) == 1 else None

    @property
    def have_channels(self) -> bool:
        """Every board has a spare channel for a sentinel (known after identify)."""
        return all(s.channel is not None for _, s in self.boards)

    def as_dict(self) -> dict[int, dict[str, int | None]]:
        return {node: {"channel": s.channel, "marker": s.marker} for node, s in self.boards}

    async def arm(self, attempts: int, timeout_s: float) -> int:
        """Write a fresh marker to every sentinel channel until it reads back (``attempts``) -> the marker, armed;
        BoardError when it never does (nothing armed)."""
        marker = new_marker()
        for _, s in self.boards:
            s.arm(None)
        seen: list[int] = []
        for _ in range(attempts):
            for node, s in self.boards:
                await self._write(node, reg.address(s.channel, reg.OFF_ENC_LOAD),  # type: ignore[arg-type]
                                  reg.preload_from_position(marker))
            try:
                seen = await self._positions(timeout_s)
            except BoardError:
                continue
            if all(v == marker for v in seen):
                for _, s in self.boards:
                    s.arm(marker)
                return marker
        raise BoardError(f"the reset-sentinel marker {marker} did not read back from the spare channel(s) "
                         f"{[s.channel for _, s in self.boards]} after {attempts} attempts (read {seen}): "
                         "is something connected there? set board.reset_sentinel false if so")

    async def verify(self, marker: int, timeout_s: float) -> str | None:
        """Every sentinel channel still reads ``marker`` -> None, and it is armed; else why the board must be taken
        as reset (nothing armed). BoardError when a board does not answer."""
        seen = await self._positions(timeout_s)
        for (node, s), v in zip(self.boards, seen, strict=True):
            if v != marker:
                return (f"board node {node}'s reset sentinel (channel {s.channel}) reads {v}, not the marker "
                        f"{marker}: the board restarted since the marker was written")
        for _, s in self.boards:
            s.arm(marker)
        return None

    async def _positions(self, timeout_s: float) -> list[int]:
        """The position each sentinel channel reads now; BoardError if a read fails."""
        out = []
        for node, s in self.boards:
            assert s.channel is not None
            q = await self._read(node, reg.address(s.channel, reg.OFF_ENC_DATA), timeout_s)
            if q is None:
                raise BoardError(f"no reply from board node {node} reading its reset-sentinel channel {s.channel}")
            out.append(position(q))
        return out
