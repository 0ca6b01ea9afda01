"""The board client's UDP transport: one datagram endpoint, transaction labels, send/receive, expiry.

Every request carries a transaction label (tl, 6 bits). :class:`Transport` keeps one reusable slot per tl with the
future its reply completes, matches each datagram to its slot (by tl and sender address), and expires a slot whose
reply did not come in time. What a transaction gives is the reply ``(payload, t_ns, t_mono_ns)`` -- the block
reply's bytes, checked by the codec, or a quadlet's value -- or the :class:`~stringpose.fpga.types.ReadFailure`
that ended it (TIMEOUT, DROPPED, MALFORMED). Nothing here knows what a block holds.

Stale replies
    A reply whose tl is not awaited is discarded and counted (``stale_tl``; also ``duplicates`` when that tl
    already completed, ``late`` when it had timed out). A tl whose transaction timed out is not reused for
    ``TL_QUARANTINE_S`` (or until its late reply arrives), so a late reply cannot be taken for a new one.

Two ways to wait for a reply
    ``transact`` (a coroutine) awaits a future the datagram completes: the control path (identify, quadlet reads,
    latches, the homing-mode extra reads) and any caller beside other tasks. ``begin`` + ``wait`` is the real-time
    path (the tick's): the request is sent and the caller waits on the socket itself for at most the timeout -- no
    future, no timer, no event-loop iteration between the reply and the caller. The wait is ``select`` on the one
    socket with the time left (microseconds), then ``recvmsg`` of everything queued. (A blocking ``recvfrom``
    bounded by ``SO_RCVTIMEO`` would save the select, but the kernel rounds that timeout up to whole jiffies --
    4-10 ms: a silent board then held every tick for several periods; an integration test caught it.) Every
    datagram read while waiting goes through the same ``on_datagram`` as the loop's reader, so a reply to another
    transaction (a quadlet read of a task beside the ticks) completes that transaction's future as it would have;
    the tl, sender, stale and late checks are the same code for both. The socket is the transport's own
    (non-blocking, registered with the loop by ``add_reader``), so the loop reads it whenever the caller is not
    waiting on it; the core's tick loop, which runs without the event loop between ticks, polls ``fileno()`` and
    calls ``drain`` (the loop's reader) itself.

When a reply arrived
    Both ways read with ``recvmsg`` and date each datagram by the kernel's receive stamp (``SO_TIMESTAMPNS``,
    mapped onto the monotonic clock: fpga/rx_stamp.py), so a reply read late by a starved thread still carries
    the time it arrived; where the stamp cannot be trusted, the time it was read.

Quadlet reads (with retries) and writes are whole transactions here; block reads are the client's (it dates
each attempt for the timestamp check). Counters: the transport adds to the client's ``stats`` dict (sent, received,
timeouts, malformed, dropped, stale_tl, duplicates, late, foreign, send_errors, socket_errors, quadlet_reads,
quadlet_writes, retries of quadlet reads). Also here: resolving a board's address to one
unicast IPv4 address (:func:`resolve_ipv4`) and parsing ``host[:port]`` (:func:`split_host_port`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import select
import socket
import time
from typing import Any

from . import codec, rx_stamp
from .types import BoardConfigError, ReadFailure

__all__ = ["TL_QUARANTINE_S", "Transport", "resolve_ipv4", "split_host_port"]

TL_QUARANTINE_S = 0.5

# tl states
_FREE, _PENDING, _DONE, _EXPIRED = 0, 1, 2, 3
_TIMEOUT, _DROPPED, _MALFORMED = ReadFailure.TIMEOUT, ReadFailure.DROPPED, ReadFailure.MALFORMED
_BRESPONSE = codec.TCODE_BRESPONSE
_validate_block = codec.validate_block_response


class _Slot:
    """The state of one transaction label (reused; no allocation per transaction)."""

    __slots__ = ("state", "fut", "result", "kind", "node", "nbytes", "addr", "timer", "expired_at")

    def __init__(self) -> None:
        self.state = _FREE
        self.fut: asyncio.Future | None = None  # an awaited transaction's (None for one waited on by ``wait``)
        self.result: tuple | ReadFailure | None = None  # what ended the transaction (``wait``'s callers read it)
        self.kind = 0  # codec.TCODE_QRESPONSE or TCODE_BRESPONSE
        self.node = 0
        self.nbytes = 0
        self.addr: tuple[str, int] | None = None
        self.timer: asyncio.TimerHandle | None = None
        self.expired_at = 0.0


# replies are at most a few hundred bytes (a 60-quadlet block: 272); anything longer is not the board's
_RECV_BYTES = 4096
_ANC_BYTES = rx_stamp.ANC_BYTES  # room for the kernel's receive stamp
_FD_SETSIZE = 1024  # select() takes descriptors below this
_select = select.select


class Transport:
    """One datagram endpoint shared by every transaction with the board(s) at ``known_addrs``.

    ``stats``: the counters dict to add to (the client's). ``send_seq`` counts every datagram sent (a preload is
    ordered against block reads by it)."""

    def __init__(self, stats: dict[str, int]) -> None:
        self.stats = stats
        self.known_addrs: set[tuple[str, int]] = set()
        self.send_seq = 0
        self._slots = [_Slot() for _ in range(64)]
        self._one = [(s,) for s in self._slots]  # each slot as the 1-tuple wait_one waits on (no allocation per tick)
        self._rlist: list[int] = []  # [the socket's fd] for select (built once, at open)
        self._next_tl = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sock: socket.socket | None = None
        self._fd = -1
        self.rx = rx_stamp.RxStamps()  # each datagram dated by its arrival (the kernel's stamp) where it can be

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def fileno(self) -> int:
        """The endpoint's socket descriptor (-1 when closed): readable when a datagram is queued for ``drain``."""
        return self._fd

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        """``sockname`` of the endpoint (as an asyncio transport answers it); ``default`` for anything else."""
        if self._sock is None or name != "sockname":
            return default
        return self._sock.getsockname()

    async def open(self, addrs: set[tuple[str, int]]) -> None:
        """Open the endpoint for the boards at ``addrs`` (resolved IPv4): bound to 127.0.0.1 when all are loopback."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self.known_addrs = set(addrs)
        loopback = all(ipaddress.ip_address(ip).is_loopback for ip, _ in addrs)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)  # only ``wait``'s select ever waits
            rx_stamp.enable(sock)
            sock.bind(("127.0.0.1", 0) if loopback else ("0.0.0.0", 0))
            loop.add_reader(sock.fileno(), self.drain)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self._fd = sock.fileno()
        self._rlist = [self._fd]

    def close(self) -> None:
        """End every pending transaction (as a timeout) and close the endpoint."""
        for s in self._slots:
            if s.state == _PENDING and s.fut is not None and not s.fut.done():
                s.fut.set_result(None)
            if s.timer is not None:
                s.timer.cancel()
        if self._sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._fd)
            self._sock.close()
            self._sock = None
            self._fd = -1

    def alloc_tl(self) -> int:
        """The next free tl: never a pending one, and a timed-out one only after its quarantine."""
        self._next_tl = tl = _next_free_tl(self._slots, self._next_tl)
        return tl

    async def read_quadlet(self, node: int, address: int, addr: tuple[str, int], timeout_s: float, retries: int,
                           noforward: bool) -> int | None:
        """Quadlet read of board ``node`` at ``addr``, ``retries`` more attempts after the first -> value, or None."""
        st = self.stats
        st["quadlet_reads"] += 1
        for attempt in range(retries + 1):
            if attempt:
                st["retries"] += 1
            tl = self.alloc_tl()
            pkt = codec.encode_quadlet_read(node, tl, address, noforward=noforward)
            r = await self.transact(tl, pkt, codec.TCODE_QRESPONSE, node, 0, addr, timeout_s)
            if isinstance(r, tuple):
                return r[0]
        return None

    def write_quadlet(self, node: int, address: int, value: int, addr: tuple[str, int], noforward: bool) -> None:
        """Quadlet write (the board does not answer writes: its tl is free again at once)."""
        tl = self.alloc_tl()
        self._slots[tl].state = _DONE
        pkt = codec.encode_quadlet_write(node, tl, address, value, noforward=noforward)
        self.stats["quadlet_writes"] += 1
        self.send(pkt, addr)

    def send(self, pkt: bytes, addr: tuple[str, int]) -> bool:
        self.send_seq += 1
        try:
            self._sock.sendto(pkt, addr)  # type: ignore[union-attr]
        except (OSError, AttributeError):  # incl. BlockingIOError: a full send buffer drops it, as UDP would
            self.stats["send_errors"] += 1
            return False
        self.stats["sent"] += 1
        return True

    # ------------------------------------------------------------------ the real-time path: begin + wait
    def begin(self, tl: int, pkt: bytes, kind: int, node: int, nbytes: int, addr: tuple[str, int]) -> bool:
        """Send one request whose reply ``wait`` will wait for (no future) -> False when it could not be sent
        (``result(tl)`` is then TIMEOUT, as an awaited transaction's would be)."""
        s = self._slots[tl]
        s.fut = None
        s.kind = kind
        s.node = node
        s.nbytes = nbytes
        s.addr = addr
        s.result = None
        s.state = _PENDING
        if not self.send(pkt, addr):
            s.state = _DONE
            s.result = _TIMEOUT
            return False
        return True

    def wait(self, tls: tuple[int, ...] | list[int], deadline_ns: int) -> None:
        """Read the socket until no slot of ``tls`` is pending or CLOCK_MONOTONIC reaches ``deadline_ns``; those
        still pending then time out (counted, quarantined like an awaited one). Every datagram read here is
        handled by ``on_datagram``, whoever it is for."""
        slots = self._slots
        waiting = tuple(slots[tl] for tl in tls)
        self._read_until(waiting, deadline_ns)
        for s in waiting:
            if s.state == _PENDING:
                self._expire_slot(s)

    def wait_one(self, tl: int, deadline_ns: int) -> tuple | ReadFailure:
        """``wait((tl,), deadline_ns)`` then ``result(tl)``: the one-board tick's read (returns as soon as that
        slot's reply is handled; datagrams still queued behind it are the loop's reader's, or the next wait's)."""
        s = self._slots[tl]
        self._read_until(self._one[tl], deadline_ns)
        if s.state == _PENDING:
            self._expire_slot(s)
        r = s.result
        return r if r is not None else _TIMEOUT

    def _read_until(self, waiting: tuple[_Slot, ...], deadline_ns: int) -> None:
        """Wait on the socket (``select`` for the time left; ``poll`` in whole milliseconds beyond FD_SETSIZE) and
        hand every datagram to ``on_datagram`` until no slot of ``waiting`` is pending (asked before waiting and
        after each datagram) or CLOCK_MONOTONIC reaches ``deadline_ns``."""
        sock = self._sock
        if sock is None or not _any_pending(waiting):
            return
        recvmsg, handle, clock, fd, stats = sock.recvmsg, self.on_datagram, time.monotonic_ns, self._fd, self.stats
        arrival = self.rx.arrival
        rlist = self._rlist
        while True:
            remaining_ns = deadline_ns - clock()
            if remaining_ns <= 0:
                # the deadline passed (perhaps while this thread was not running): what is already queued is read
                # once more, as the awaited path's loop handles ready datagrams before its expired timers -- the
                # caller's stale check then judges the reply by when it arrived (its kernel stamp, rx_stamp.py)
                remaining_ns = 0
            try:
                if fd < _FD_SETSIZE:
                    ready = _select(rlist, (), (), remaining_ns * 1e-9)[0]
                else:
                    ready = _poll_once(fd, remaining_ns)
            except (OSError, ValueError):
                stats["socket_errors"] += 1
                return
            if ready:
                while True:
                    try:
                        data, anc, _, addr = recvmsg(_RECV_BYTES, _ANC_BYTES)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # e.g. ICMP port unreachable from an earlier send
                        stats["socket_errors"] += 1
                        break
                    handle(data, addr, *arrival(anc))
                    if not _any_pending(waiting):
                        return
            if remaining_ns == 0:
                return
            # (not ready, or only others' datagrams: the clock decides whether the deadline passed)

    def result(self, tl: int) -> tuple | ReadFailure:
        """What ended the transaction on ``tl`` that ``begin`` started: (payload, t_ns, t_mono_ns) or a failure."""
        r = self._slots[tl].result
        return r if r is not None else _TIMEOUT

    def _expire_slot(self, s: _Slot) -> None:
        self.stats["timeouts"] += 1
        s.state = _EXPIRED
        s.expired_at = time.monotonic()
        s.result = _TIMEOUT

    def drain(self) -> None:
        """The loop's reader (and the core's tick loop between ticks): every datagram queued, to ``on_datagram``."""
        sock = self._sock
        if sock is None:
            return
        for _ in range(256):  # bounded: a flood cannot hold the loop
            try:
                data, anc, _, addr = sock.recvmsg(_RECV_BYTES, _ANC_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.stats["socket_errors"] += 1
                return
            self.on_datagram(data, addr, *self.rx.arrival(anc))

    async def transact(self, tl: int, pkt: bytes, kind: int, node: int, nbytes: int,
                       addr: tuple[str, int], timeout_s: float) -> tuple | ReadFailure:
        """Send one request, await its reply -> (payload, t_ns, t_mono_ns) or the ReadFailure that ended it."""
        s = self._slots[tl]
        fut = self._loop.create_future()  # type: ignore[union-attr]
        s.state = _PENDING
        s.fut = fut
        s.result = None
        s.kind = kind
        s.node = node
        s.nbytes = nbytes
        s.addr = addr
        if not self.send(pkt, addr):
            s.state = _DONE
            s.fut = None
            return _TIMEOUT
        s.timer = self._loop.call_later(timeout_s, self._expire, tl, fut)  # type: ignore[union-attr]
        try:
            r = await fut
        finally:
            if s.timer is not None:
                s.timer.cancel()
                s.timer = None
            if s.fut is fut:
                s.fut = None
                if s.state == _PENDING:
                    if fut.cancelled():  # the caller gave up: its reply may still come, so quarantine the tl
                        s.state = _EXPIRED
                        s.expired_at = time.monotonic()
                    else:
                        s.state = _DONE
        return r if r is not None else _TIMEOUT

    def _expire(self, tl: int, fut: asyncio.Future) -> None:
        s = self._slots[tl]
        if fut.done():
            return
        self.stats["timeouts"] += 1
        s.state = _EXPIRED
        s.expired_at = time.monotonic()
        s.timer = None
        fut.set_result(_TIMEOUT)

    def on_datagram(self, data: bytes, addr: tuple[str, int], t_ns: int = -1, t_mono_ns: int = -1) -> None:
        """One datagram, dated ``t_ns``/``t_mono_ns`` (its arrival; -1: now) -> the transaction it answers."""
        if t_mono_ns < 0:
            t_ns = time.time_ns()
            t_mono_ns = time.monotonic_ns()
        st = self.stats
        st["received"] += 1
        if addr not in self.known_addrs:
            st["foreign"] += 1
            return
        slots = self._slots
        if len(data) == codec.TRAILER_SIZE:  # "request dropped": no tl; charge a pending request to that addr
            st["dropped"] += 1
            for s in slots:
                if s.state == _PENDING and s.addr == addr and (s.fut is None or not s.fut.done()):
                    _complete(s, _DROPPED)
                    return
            return
        tl = codec.response_tl(data)
        if tl is None:
            st["malformed"] += 1
            return
        s = slots[tl]
        if s.state != _PENDING or s.addr != addr or (s.fut is not None and s.fut.done()):
            st["stale_tl"] += 1
            if s.state == _DONE:
                st["duplicates"] += 1
            elif s.state == _EXPIRED:
                st["late"] += 1
                s.state = _DONE  # its late reply came: the tl is safe to reuse
            return
        try:
            if s.kind == _BRESPONSE:
                _validate_block(data, tl, s.node, s.nbytes)
                payload: Any = data
            else:
                payload, _ = codec.decode_quadlet_response(data, tl=tl, node=s.node)
        except codec.CodecError:
            st["malformed"] += 1
            _complete(s, _MALFORMED)
            return
        _complete(s, (payload, t_ns, t_mono_ns))


def _next_free_tl(slots: list[_Slot], last: int) -> int:
    """The tl after ``last`` that is neither pending nor quarantined (``TL_QUARANTINE_S`` after it timed out);
    when every one is, the oldest quarantined one, never a pending one."""
    now = -1.0  # read only when a quarantined tl is met
    tl = last
    for _ in range(64):
        tl = (tl + 1) & 63
        state = slots[tl].state
        if state == _PENDING:
            continue
        if state == _EXPIRED:
            if now < 0.0:
                now = time.monotonic()
            if now - slots[tl].expired_at < TL_QUARANTINE_S:
                continue
        return tl
    cands = [i for i in range(64) if slots[i].state != _PENDING]
    return min(cands, key=lambda i: slots[i].expired_at) if cands else (last + 1) & 63


def _any_pending(slots: tuple[_Slot, ...]) -> bool:
    for s in slots:  # noqa: SIM110 -- a loop: any() builds a generator on every datagram of the tick
        if s.state == _PENDING:
            return True
    return False


def _complete(s: _Slot, result: tuple | ReadFailure) -> None:
    """End the pending transaction of slot ``s`` with ``result`` (its future's, or ``wait``'s to read)."""
    s.state = _DONE
    s.result = result
    if s.fut is not None:
        s.fut.set_result(result)


def _poll_once(fd: int, remaining_ns: int) -> bool:
    p = select.poll()
    p.register(fd, select.POLLIN)
    return bool(p.poll(-(-remaining_ns // 1_000_000)))


def split_host_port(text: str, default_port: int) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(":")
    if not sep:
        return str(text), int(default_port)
    try:
        return host, int(port)
    except ValueError:
        raise BoardConfigError(f"board address {text!r} must be 'host' or 'host:port'") from None


async def resolve_ipv4(loop: asyncio.AbstractEventLoop, host: str) -> str:
    try:
        ipaddress.IPv4Address(host)
        return host
    except ValueError:
        pass
    try:
        infos = await loop.getaddrinfo(host, None, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    except OSError as exc:
        raise BoardConfigError(
            f"board host {host!r} does not resolve to an IPv4 address ({exc}): fix board.host") from None
    ip = infos[0][4][0]
    addr = ipaddress.IPv4Address(ip)
    if addr.is_multicast or ip == "255.255.255.255":
        raise BoardConfigError(f"board host {host!r} resolves to {ip}, a broadcast/multicast address; "
                               "stringpose only talks unicast")
    return ip
