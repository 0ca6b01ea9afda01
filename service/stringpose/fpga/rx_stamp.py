"""When a board reply reached the host, not when a thread got round to reading it: the kernel's receive stamp.

On a loaded host the thread that reads the board's socket may run milliseconds after the reply arrived. Dated by
the read, a reply that came in time looks late (and the tick's staleness rule then turns it into BOARD_TIMEOUT);
dated by its arrival it is judged by when the board really answered. The kernel stamps every datagram as it
receives it when the socket has ``SO_TIMESTAMPNS`` set; ``recvmsg`` hands the stamp over as ancillary data, a
``struct timespec`` on CLOCK_REALTIME.

The stamp is mapped onto CLOCK_MONOTONIC (the clock of every ``t_mono_ns``) by its age on the wall clock: the two
clocks are read side by side right after the datagram, and the arrival is the monotonic reading less that age.
Where that mapping cannot be trusted the datagram is dated by its read, as before the stamps (never fresher than
it was read), and counted in ``unstamped``:

* no stamp (the option refused; a test's socket);
* the two clocks were read more than ``CLOCKS_APART_NS`` apart (the thread was preempted between them);
* an age below 0 or above ``MAX_AGE_NS`` (not this datagram's stamp);
* the wall clock was stepped (its offset from the monotonic clock moved by more than a slew allows) within the
  last ``MAX_AGE_NS``: a datagram stamped before the step would be misdated by the step.
"""

from __future__ import annotations

import socket
import struct
import time

__all__ = ["CLOCKS_APART_NS", "MAX_AGE_NS", "RxStamps", "enable"]

# linux asm-generic/socket.h: SO_TIMESTAMPNS_OLD (== SCM_TIMESTAMPNS), a struct timespec of two longs on 64-bit
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
ANC_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)
MAX_AGE_NS = 1_000_000_000
CLOCKS_APART_NS = 20_000
# how far the wall clock's offset from the monotonic one may move without being a step: a fixed allowance plus an
# NTP slew (at most 500 ppm) over the time since the last datagram
STEP_ALLOW_NS = 50_000
SLEW_PER_NS = 0.0005

_SOL_SOCKET = socket.SOL_SOCKET
_mono, _wall = time.monotonic_ns, time.time_ns


def enable(sock: socket.socket) -> bool:
    """Ask the kernel to stamp this socket's datagrams -> False where it refuses (datagrams are then dated by
    their read)."""
    try:
        sock.setsockopt(_SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


class RxStamps:
    """``arrival(ancdata)`` -> (t_ns, t_mono_ns) of a datagram just read with ``recvmsg``: its arrival when the
    stamp can be trusted (module docstring), else now. Counters: ``stamped``, ``unstamped``, ``steps`` (wall-clock
    steps seen); ``max_wait_ns``: the longest a stamped datagram waited in the socket."""

    __slots__ = ("stamped", "unstamped", "steps", "max_wait_ns", "_offset_ns", "_offset_at_ns", "_step_at_ns")

    def __init__(self) -> None:
        self.stamped = 0
        self.unstamped = 0
        self.steps = 0
        self.max_wait_ns = 0
        self._offset_ns = 0  # wall minus monotonic at the last datagram
        self._offset_at_ns = -1  # its monotonic time (-1: none yet)
        self._step_at_ns = -MAX_AGE_NS - 1  # the last step seen (monotonic)

    def arrival(self, ancdata: list) -> tuple[int, int]:
        m0 = _mono()
        w = _wall()
        m1 = _mono()
        stamp = -1
        for level, kind, data in ancdata:
            if level == _SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(data)
                stamp = sec * 1_000_000_000 + nsec
        if m1 - m0 > CLOCKS_APART_NS:  # preempted between the clocks: no mapping, and no offset to learn from
            self.unstamped += 1
            return w, m1
        offset = w - m0
        last_at = self._offset_at_ns
        if last_at >= 0 and abs(offset - self._offset_ns) > STEP_ALLOW_NS + SLEW_PER_NS * (m0 - last_at):
            self.steps += 1
            self._step_at_ns = m0
        self._offset_ns, self._offset_at_ns = offset, m0
        age = w - stamp
        if stamp < 0 or not 0 <= age <= MAX_AGE_NS or m0 - self._step_at_ns <= MAX_AGE_NS:
            self.unstamped += 1
            return w, m0
        self.stamped += 1
        if age > self.max_wait_ns:
            self.max_wait_ns = age
        return stamp, m0 - age
