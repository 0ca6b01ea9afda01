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

Quadlet reads (with retries) and writes are whole transactions here; block reads are the client's (it dates
each attempt for the timestamp check). Counters: the transport adds to the client's ``stats`` dict (sent, received,
timeouts, malformed, dropped, stale_tl, duplicates, late, foreign, send_errors, socket_errors, quadlet_reads,
quadlet_writes, retries of quadlet reads). Also here: resolving a board's address to one
unicast IPv4 address (:func:`resolve_ipv4`) and parsing ``host[:port]`` (:func:`split_host_port`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import socket
import time
from typing import Any

from . import codec
from .types import BoardConfigError, ReadFailure

__all__ = ["TL_QUARANTINE_S", "Transport", "resolve_ipv4", "split_host_port"]

TL_QUARANTINE_S = 0.5

# tl states
_FREE, _PENDING, _DONE, _EXPIRED = 0, 1, 2, 3
_TIMEOUT, _DROPPED, _MALFORMED = ReadFailure.TIMEOUT, ReadFailure.DROPPED, ReadFailure.MALFORMED


class _Slot:
    """The state of one transaction label (reused; no allocation per transaction)."""

    __slots__ = ("state", "fut", "kind", "node", "nbytes", "addr", "timer", "expired_at")

    def __init__(self) -> None:
        self.state = _FREE
        self.fut: asyncio.Future | None = None
        self.kind = 0  # codec.TCODE_QRESPONSE or TCODE_BRESPONSE
        self.node = 0
        self.nbytes = 0
        self.addr: tuple[str, int] | None = None
        self.timer: asyncio.TimerHandle | None = None
        self.expired_at = 0.0


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, transport: Transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.transport.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.transport.stats["socket_errors"] += 1


class Transport:
    """One datagram endpoint shared by every transaction with the board(s) at ``known_addrs``.

    ``stats``: the counters dict to add to (the client's). ``send_seq`` counts every datagram sent (a preload is
    ordered against block reads by it)."""

    def __init__(self, stats: dict[str, int]) -> None:
        self.stats = stats
        self.known_addrs: set[tuple[str, int]] = set()
        self.send_seq = 0
        self._slots = [_Slot() for _ in range(64)]
        self._next_tl = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._dgram: asyncio.DatagramTransport | None = None

    @property
    def is_open(self) -> bool:
        return self._dgram is not None

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        """The datagram endpoint's (``sockname``, ...), as an asyncio transport answers it."""
        return default if self._dgram is None else self._dgram.get_extra_info(name, default)

    async def open(self, addrs: set[tuple[str, int]]) -> None:
        """Open the endpoint for the boards at ``addrs`` (resolved IPv4): bound to 127.0.0.1 when all are loopback."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self.known_addrs = set(addrs)
        loopback = all(ipaddress.ip_address(ip).is_loopback for ip, _ in addrs)
        local = ("127.0.0.1", 0) if loopback else ("0.0.0.0", 0)
        dgram, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self), local_addr=local,
                                                       family=socket.AF_INET)
        self._dgram = dgram  # type: ignore[assignment]

    def close(self) -> None:
        """End every pending transaction (as a timeout) and close the endpoint."""
        for s in self._slots:
            if s.state == _PENDING and s.fut is not None and not s.fut.done():
                s.fut.set_result(None)
            if s.timer is not None:
                s.timer.cancel()
        if self._dgram is not None:
            self._dgram.close()
            self._dgram = None

    def alloc_tl(self) -> int:
        """The next free tl: never a pending one, and a timed-out one only after its quarantine."""
        slots = self._slots
        now = time.monotonic()
        tl = self._next_tl
        for _ in range(64):
            tl = (tl + 1) & 63
            s = slots[tl]
            if s.state == _PENDING:
                continue
            if s.state == _EXPIRED and now - s.expired_at < TL_QUARANTINE_S:
                continue
            break
        else:  # everything pending or quarantined: take the oldest quarantined, never a pending one
            cands = [i for i in range(64) if slots[i].state != _PENDING]
            tl = min(cands, key=lambda i: slots[i].expired_at) if cands else (self._next_tl + 1) & 63
        self._next_tl = tl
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
            self._dgram.sendto(pkt, addr)  # type: ignore[union-attr]
        except (OSError, AttributeError, RuntimeError):
            self.stats["send_errors"] += 1
            return False
        self.stats["sent"] += 1
        return True

    async def transact(self, tl: int, pkt: bytes, kind: int, node: int, nbytes: int,
                       addr: tuple[str, int], timeout_s: float) -> tuple | ReadFailure:
        """Send one request, await its reply -> (payload, t_ns, t_mono_ns) or the ReadFailure that ended it."""
        s = self._slots[tl]
        fut = self._loop.create_future()  # type: ignore[union-attr]
        s.state = _PENDING
        s.fut = fut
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

    def on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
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
                if s.state == _PENDING and s.addr == addr and s.fut is not None and not s.fut.done():
                    s.state = _DONE
                    s.fut.set_result(_DROPPED)
                    return
            return
        tl = codec.response_tl(data)
        if tl is None:
            st["malformed"] += 1
            return
        s = slots[tl]
        if s.state != _PENDING or s.fut is None or s.fut.done() or s.addr != addr:
            st["stale_tl"] += 1
            if s.state == _DONE:
                st["duplicates"] += 1
            elif s.state == _EXPIRED:
                st["late"] += 1
                s.state = _DONE  # its late reply came: the tl is safe to reuse
            return
        try:
            if s.kind == codec.TCODE_BRESPONSE:
                codec.check_block_response(data, tl=tl, node=s.node, nbytes=s.nbytes)
                payload: Any = data
            else:
                payload, _ = codec.decode_quadlet_response(data, tl=tl, node=s.node)
        except codec.CodecError:
            st["malformed"] += 1
            s.state = _DONE
            s.fut.set_result(_MALFORMED)
            return
        s.state = _DONE
        s.fut.set_result((payload, t_ns, t_mono_ns))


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
