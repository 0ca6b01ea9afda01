"""When a datagram reached the emulated board's socket, not when the emulator got round to it.

A real board (an FPGA) acts on a packet as it arrives. The emulator is a process on a shared host: on a loaded
machine its loop may take a datagram milliseconds after the kernel received it. For an output write that matters
-- the edge is what the scanner sees, and the real board would have set the pin on arrival (sync out,
docs/reconstruction.md) -- so the emulator applies it at the kernel's receive time stamp, mapped onto the
emulator's clock by the time elapsed since. The stamp comes with the datagram where the emulator reads its socket
itself (``SO_TIMESTAMPNS``: the stamp as ancillary data of the same ``recvmsg``, no extra system call:
``from_ancillary``), else from the ``SIOCGSTAMPNS`` ioctl right after asyncio's ``recvfrom`` (the last
datagram's stamp; the first call switches the socket's stamping on: ``arrival_ns``). Where the stamp cannot be had
(no socket: a test calling the endpoint directly) the handling time is used, as before.
"""

from __future__ import annotations

import fcntl
import socket
import struct
import time
from collections.abc import Callable

SIOCGSTAMPNS = 0x8907  # linux/sockios.h: the last packet's receive time, struct timespec (CLOCK_REALTIME)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # asm-generic/socket.h; also the cmsg type SCM_TIMESTAMPNS
ANCILLARY_SIZE = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 0  # one struct timespec
_TIMESPEC = struct.Struct("@ll")
MAX_DELAY_NS = 1_000_000_000  # a stamp older than this is not the datagram just read: not used


def enable_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram of ``sock`` as ancillary data (``from_ancillary``); False where it
    cannot (then ``arrival_ns`` is the way)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return ANCILLARY_SIZE > 0


class ArrivalStamps:
    """``arrival_ns(now_ns)``: the last datagram's arrival on the emulator's clock (whose current time is
    ``now_ns``), or ``now_ns`` when unknown. ``delays``: the handling delays seen (ns), for the stats."""

    def __init__(self, sock: socket.socket | None, wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.fd = -1
        self.wall_ns = wall_ns
        self.max_delay_ns = 0
        self.late = 0  # datagrams handled more than 1 ms after they arrived
        self._buf = bytearray(_TIMESPEC.size)
        if sock is not None:
            try:
                fd = sock.fileno()
            except (OSError, AttributeError, ValueError):
                return
            try:  # switches the kernel's stamping of this socket's datagrams on (ENOENT: none received yet)
                fcntl.ioctl(fd, SIOCGSTAMPNS, self._buf, True)
            except FileNotFoundError:
                pass
            except OSError:
                return
            self.fd = fd

    def arrival_ns(self, now_ns: int) -> int:
        if self.fd < 0:
            return now_ns
        try:
            fcntl.ioctl(self.fd, SIOCGSTAMPNS, self._buf, True)
        except OSError:
            return now_ns
        sec, nsec = _TIMESPEC.unpack(self._buf)
        return self._map(sec * 1_000_000_000 + nsec, now_ns)

    def from_ancillary(self, ancdata: list, now_ns: int) -> int:
        """The arrival of a datagram read with ``recvmsg`` on a socket with ``SO_TIMESTAMPNS`` on (its ancillary
        data), on the emulator's clock; ``now_ns`` when it carries no stamp."""
        for level, kind, data in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(data)
                return self._map(sec * 1_000_000_000 + nsec, now_ns)
        return now_ns

    def _map(self, stamp_wall_ns: int, now_ns: int) -> int:
        delay = self.wall_ns() - stamp_wall_ns
        if not 0 <= delay <= MAX_DELAY_NS:
            return now_ns
        if delay > self.max_delay_ns:
            self.max_delay_ns = delay
        if delay > 1_000_000:
            self.late += 1
        return now_ns - delay
