"""The emulated board's UDP socket: datagrams in, replies out, through the reply faults.

The emulator reads its socket itself (``BoardEndpoint.serve``): a reader on the event loop, ``recvmsg`` until the
socket is empty, each datagram with its kernel receive stamp as ancillary data (``SO_TIMESTAMPNS``: the arrival
costs no system call of its own; emulator/arrival.py), the reply sent with ``sendto`` straight on the socket. It
was asyncio's datagram protocol with an ioctl per datagram for the stamp -- that ioctl alone cost more than the
whole compiled reply (docs/performance.md). ``datagram_received`` stays the entry of a datagram handed over by an
asyncio transport (tests drive it with a transport of their own; the stamp then comes from the ioctl).

**Waiting on the socket itself** (``wait_next``; ``stringpose emulator`` sets it while its board loop runs
real-time): after a reply the reader does not hand back to the loop to learn, through the loop's next ``epoll_wait``
and a callback, that the next request came; it waits for it in ``poll`` on the socket and the tick's timer (at
most ``WAIT_NEXT_MS``), and returns to the loop as soon as the tick is due, a reply fault is set or ``BATCH``
datagrams were answered. A request then costs ``poll``, ``recvmsg`` and ``sendto``, where it cost the loop's
iteration, ``epoll_wait``, the callback, ``recvmsg``, ``sendto`` and a ``recvmsg`` that found the socket empty.
With the board loop real-time (SCHED_FIFO) that difference is the whole of it: the client, at normal priority,
cannot run until the loop sleeps, so everything the loop does after a reply is on the client's round trip
(docs/performance.md, "The real-time board loop"). The price: a command or a timer that becomes due while the
reader waits runs up to ``WAIT_NEXT_MS`` later. Off by default, and never where the emulator shares its loop with
its clients (tests, in-process benches): there the next request cannot come while the reader waits.
"""

from __future__ import annotations

import asyncio
import select
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .arrival import ANCILLARY_SIZE, ArrivalStamps, enable_stamps

MAX_DATAGRAM = 4096  # larger than any request (a block write of 2024 bytes is 2054)
BATCH = 16  # datagrams read per wake-up at most before the loop runs its other work (the tick, commands)
WAIT_NEXT_MS = 1  # how long the reader waits for the next datagram itself after a reply (wait_next), at most


@dataclass
class UdpStats:
    datagrams: int = 0
    replies: int = 0
    sent: int = 0
    internal_errors: int = 0
    socket_errors: int = 0
    down: int = 0
    last_error: str = ""
    extra: dict[str, int] = field(default_factory=dict)


class SocketTransport:
    """What the endpoint sends through when it reads its socket itself: ``sendto`` on the non-blocking socket."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._closing = False

    def sendto(self, data: bytes, addr) -> None:
        self.sock.sendto(data, addr)  # OSError (a full send buffer): counted by the endpoint, never silent

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        self._closing = True
        self.sock.close()

    def get_extra_info(self, name: str, default=None):
        if name == "socket":
            return self.sock
        if name == "sockname":
            return self.sock.getsockname()
        return default


def bind_udp(host: str, port: int) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (as asyncio's ``create_datagram_endpoint`` binds)."""
    family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setblocking(False)
        sock.bind(addr)
    except OSError:
        sock.close()
        raise
    return sock


class BoardEndpoint(asyncio.DatagramProtocol):
    """The board's UDP socket: one reply per read request, through the reply faults.

    ``emu`` is the ``app.Emulator`` (its faults, board, loop, power state). Each datagram is stamped on arrival
    with ``clock_ns``, by default the emulator's clock -- the one its twin, board and tick run on. (It used to be
    ``time.monotonic_ns`` whatever the emulator's clock: a test's fake clock starting at 1000 s then asked the twin
    for times before its start on a machine up for less than that.)"""

    def __init__(self, emu: Any, clock_ns: Callable[[], int] | None = None) -> None:
        self.emu = emu
        self.clock_ns = emu.clock_ns if clock_ns is None else clock_ns
        self.transport: asyncio.DatagramTransport | SocketTransport | None = None
        self.stats = UdpStats()
        self.arrivals = ArrivalStamps(None)  # the kernel's receive stamps, once the socket is there
        self._sock: socket.socket | None = None
        self._sock_fd = -1
        self._poll: select.poll | None = None  # the socket and the tick's timer (serve)
        self.wait_next = False  # after a reply, wait for the next datagram on the socket itself (module docstring)
        self._loop: asyncio.AbstractEventLoop | None = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport
        extra = getattr(transport, "get_extra_info", None)
        self.arrivals = ArrivalStamps(_raw(extra("socket")) if extra is not None else None)

    # ---------------------------------------------------------------- reading the socket itself
    def serve(self, sock: socket.socket, loop: asyncio.AbstractEventLoop, *, tick_fd: int = -1) -> None:
        """Serve ``sock`` (non-blocking, bound) from ``loop``: a reader, ``recvmsg`` with the receive stamps.
        ``tick_fd``: the tick's timer (-1: none); it ends a wait for the next datagram (``wait_next``), so the tick
        is never kept waiting (module docstring)."""
        stamped = enable_stamps(sock)
        self.connection_made(SocketTransport(sock))
        self._sock = sock
        self._loop = loop
        self._ancillary = ANCILLARY_SIZE if stamped else 0
        self._sock_fd = sock.fileno()
        self._poll = select.poll()
        self._poll.register(self._sock_fd, select.POLLIN)
        if tick_fd >= 0:
            self._poll.register(tick_fd, select.POLLIN)
        loop.add_reader(self._sock_fd, self.on_readable)

    def on_readable(self) -> None:
        """The socket has datagrams: each read with its stamp and answered, until it is empty -- with ``wait_next``,
        until no next one came within the wait or the tick is due -- at most BATCH."""
        recvmsg = self._sock.recvmsg  # type: ignore[union-attr]
        anc_size = self._ancillary
        arrivals = self.arrivals
        for _ in range(BATCH):
            try:
                data, anc, _flags, addr = recvmsg(MAX_DATAGRAM, anc_size)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # an error queued on the socket (e.g. ICMP): count, carry on
                self.error_received(exc)
                return
            t = self.clock_ns()
            self._handle(data, addr, t, arrivals.from_ancillary(anc, t) if anc else t)
            if not self._next_datagram():
                return

    def _next_datagram(self) -> bool:
        """True when the next datagram is on the socket (waited for, at most ``WAIT_NEXT_MS``, with ``wait_next``);
        False when the loop has other work first: the tick is due, a reply fault is set (its delayed replies are
        the loop's timers), nothing came within the wait, or the socket was closed."""
        poll = self._poll
        if not self.wait_next or poll is None:
            return True  # read until the socket is empty, as the loop's reader always did
        try:
            ready = poll.poll(0 if self.emu.faults.any else WAIT_NEXT_MS)
        except (OSError, ValueError):
            return False
        return len(ready) == 1 and ready[0][0] == self._sock_fd

    def close(self) -> None:
        if self._sock is not None and self._loop is not None:
            self._loop.remove_reader(self._sock.fileno())
        self._poll = None
        if self.transport is not None:
            self.transport.close()

    # ---------------------------------------------------------------- one datagram
    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        t = self.clock_ns()
        self._handle(data, addr, t, None)

    def _handle(self, data: bytes, addr, t: int, arrival_ns: int | None) -> None:
        st = self.stats
        st.datagrams += 1
        emu = self.emu
        try:
            faults = emu.faults
            if faults.any and faults.silent:
                faults.counts["silenced"] += 1
                return
            if t < emu.down_until_ns:
                st.down += 1
                return
            # the board acts on a datagram as it arrives (an output write's edge: emulator/arrival.py)
            if arrival_ns is None:
                arrival_ns = self.arrivals.arrival_ns(t)
            reply = emu.board.replies.respond(data, t, arrival_ns)
            if reply is None:
                return
            st.replies += 1
            if not faults.any:
                self._send(reply, addr)
                return
            loop = emu.loop
            for delay, d in faults.apply(reply):
                if delay > 0:
                    loop.call_later(delay, self._send_late, d, addr)  # type: ignore[union-attr]
                else:
                    self._send(d, addr)
        except Exception as exc:  # nothing a datagram does may stop the board
            st.internal_errors += 1
            st.last_error = f"{type(exc).__name__}: {exc}"

    def _send(self, data: bytes, addr) -> None:
        try:
            self.transport.sendto(data, addr)  # type: ignore[union-attr]
        except OSError as exc:  # the socket's send buffer full: the reply is lost, and counted
            self.error_received(exc)
            return
        self.stats.sent += 1

    def _send_late(self, data: bytes, addr) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self._send(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable after a client went away: count, carry on
        self.stats.socket_errors += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"


def _raw(sock):
    """The socket object asyncio's transport exposes (a TransportSocket: its fileno), or None."""
    return sock if sock is not None and hasattr(sock, "fileno") else None
