"""The emulated board's side of the wire: request decoding (memoized), reply headers (cached) and the trailer.

Part of ``board.DqlaBoard``: the bytes are what ``stringpose.fpga.codec`` produces (a unit test checks byte
equality); the board decides what to answer.
"""

from __future__ import annotations

import struct

from ..fpga import codec
from ..fpga import registers as R

TICKS_PER_NS = R.FPGA_CLOCK_HZ * 1e-9
_TRAILER = struct.Struct(">BBBBHH")  # flags, generation, state_invalid, error count, timeReceive, timeNow


def wire_ticks(nbytes: int) -> int:
    """Board ticks a UDP datagram of ``nbytes`` takes on 100 Mb/s Ethernet (with 42 bytes of headers)."""
    return int((nbytes + 42) * 8 / 100e6 * R.FPGA_CLOCK_HZ)


_WIRE_TICKS = [wire_ticks(n) for n in range(2200)]


class BoardWire:
    """Decoding and reply framing for the board at Ethernet node ``node``, timed on ``clock_ns``."""

    def __init__(self, node: int, clock_ns) -> None:
        self.node = node
        self.clock_ns = clock_ns
        self._req_cache: dict[bytes, codec.Request] = {}
        self._head_cache: dict[tuple[int, int, int], bytes] = {}

    def decode(self, datagram: bytes) -> codec.Request:
        """codec.decode_request, memoized for read requests (a client sends the same 64 block-read datagrams,
        one per transaction label, over and over). Raises codec.CodecError."""
        req = self._req_cache.get(datagram)
        if req is None:
            req = codec.decode_request(datagram)
            if req.is_read:
                if len(self._req_cache) >= 4096:
                    self._req_cache.clear()
                self._req_cache[bytes(datagram)] = req
        return req

    def head(self, kind: int, tl: int, nbytes: int) -> bytes:
        """Reply header bytes for (kind, tl, nbytes), built once by the fpga codec and cached:
        block: the 20-byte header; quadlet: the first 12 bytes (value, CRC and trailer follow)."""
        key = (kind, tl, nbytes)
        h = self._head_cache.get(key)
        if h is None:
            if kind == codec.TCODE_BRESPONSE:
                h = codec.encode_block_response(self.node, tl, bytes(nbytes))[: codec.BRESPONSE_HEADER]
            else:
                h = codec.encode_quadlet_response(self.node, tl, 0)[:12]
            if len(self._head_cache) >= 8192:
                self._head_cache.clear()
            self._head_cache[key] = h
        return h

    def trailer_into(self, buf: bytearray, offset: int, noforward: bool, nbytes_in: int, t_arrival_ns: int,
                     generation: int, errors: int) -> None:
        """``trailer(...)`` written into ``buf`` at ``offset``."""
        rx = _WIRE_TICKS[nbytes_in] if nbytes_in < len(_WIRE_TICKS) else wire_ticks(nbytes_in)
        dt = self.clock_ns() - t_arrival_ns
        elapsed = int(dt * TICKS_PER_NS) if dt > 0 else 0
        _TRAILER.pack_into(buf, offset, codec.FLAG_NOFORWARD if noforward else 0, generation, 0, errors & 0xFF,
                           rx & 0xFFFF, (rx + elapsed) & 0xFFFF)

    def trailer(self, noforward: bool, nbytes_in: int, t_arrival_ns: int, generation: int, errors: int) -> bytes:
        """The 8-byte trailer (layout of ``codec.Trailer``; a test checks they are identical)."""
        rx = _WIRE_TICKS[nbytes_in] if nbytes_in < len(_WIRE_TICKS) else wire_ticks(nbytes_in)
        dt = self.clock_ns() - t_arrival_ns  # the board's clock, the one that stamped the arrival
        elapsed = int(dt * TICKS_PER_NS) if dt > 0 else 0
        return _TRAILER.pack(codec.FLAG_NOFORWARD if noforward else 0, generation, 0, errors & 0xFF, rx & 0xFFFF,
                             (rx + elapsed) & 0xFFFF)
