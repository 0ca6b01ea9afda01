"""Byte-exact codec of the dVRK FPGA board's Ethernet/UDP protocol (pure functions, big-endian).

Requests (host -> board) are a 2-byte control prefix followed by an IEEE-1394 asynchronous packet:

    byte 0     control: bit 0 NOFORWARD          byte 1  host's copy of the FireWire bus generation
    Q0         dest_id 0xFFC0|node (16) | tl (6) | rt (2) = 0 | tcode (4) | pri (4) = 0
    Q1         src_id 0xFFD0 (16) | address bits 47:32
    Q2         address bits 31:0
    quadlet read  (tcode 4): Q3 header CRC                                    -> 18 bytes
    quadlet write (tcode 0): Q3 data, Q4 header CRC                           -> 22 bytes
    block read    (tcode 5): Q3 nbytes << 16, Q4 header CRC                   -> 22 bytes
    block write   (tcode 1): Q3 nbytes << 16, Q4 header CRC, data, data CRC   -> 26 + nbytes bytes

Responses (board -> host) have no control prefix:

    quadlet response (tcode 6): Q0 0xFFD0|tl|tcode, Q1 0xFFC0|node|rcode, Q2 0, Q3 data, Q4 CRC, trailer -> 28
    block response   (tcode 7): same Q0-Q2, Q3 nbytes << 16, Q4 CRC, data, data CRC, trailer -> 20+N+4+8
    dropped reply: the 8 trailer bytes only.

CRC: the host library (lib/code/EthBasePort.cpp, make_*_packet) sends
``bswap_32(BitReverse32(crc32(0, header, n)))`` where its crc32 feeds each byte bit-reversed into the
reflected table algorithm. That is the MSB-first CRC-32 of polynomial 0x04C11DB7, init and xorout
0xFFFFFFFF (catalogued as CRC-32/BZIP2, check value 0xFC891918 for b"123456789"), over the header
quadlets as they are on the wire (the control prefix is not covered), stored big-endian. The board's
firmware neither checks request CRCs nor computes reply CRCs (it sends zeros), and the host does not check
reply CRCs. So: requests carry real CRCs; decoders accept a zero CRC, check a nonzero one.

Checks on responses mirror the host library (EthBasePort::CheckFirewirePacket and the receive paths):
exact datagram length, tcode, echoed transaction label, source node (unless the request was broadcast),
and for block reads the length field. Every malformed datagram raises :class:`CodecError` (a ValueError),
never anything else; the subclasses :class:`DroppedReply` and :class:`TlMismatch` let a client tell the
board's "request dropped" reply and a late reply to an earlier transaction from garbage.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import Final

from .registers import NODE_BROADCAST, NODE_MASK, TL_MASK

# ------------------------------------------------------------------ constants
TCODE_QWRITE: Final = 0
TCODE_BWRITE: Final = 1
TCODE_WRESPONSE: Final = 2
TCODE_QREAD: Final = 4
TCODE_BREAD: Final = 5
TCODE_QRESPONSE: Final = 6
TCODE_BRESPONSE: Final = 7

CTRL_NOFORWARD: Final = 0x01
HOST_ID: Final = 0xFFD0  # src_id of the host (node 0x10 on bus 0x3FF)
BOARD_ID_BASE: Final = 0xFFC0  # dest_id base: bus 0x3FF, node in the low 6 bits

QREAD_SIZE: Final = 18
QWRITE_SIZE: Final = 22
BREAD_SIZE: Final = 22
BWRITE_OVERHEAD: Final = 26  # + nbytes
QRESPONSE_SIZE: Final = 28
BRESPONSE_OVERHEAD: Final = 32  # 20 header + 4 data CRC + 8 trailer, + nbytes
BRESPONSE_HEADER: Final = 20
TRAILER_SIZE: Final = 8
MAX_BLOCK_BYTES: Final = 0xFFFC  # the length field is 16 bits; blocks are whole quadlets

# trailer flag bits (byte 0)
FLAG_BUS_RESET: Final = 0x01
FLAG_PACKET_DROPPED: Final = 0x02
FLAG_INTERNAL_ERROR: Final = 0x04
FLAG_SUMMARY_ERROR: Final = 0x08
FLAG_NOFORWARD: Final = 0x10
FLAG_SRC_PORT_MASK: Final = 0x60  # newer firmware: which Ethernet port the request came in on

_TCODE_NAMES: Final = {0: "quadlet write", 1: "block write", 2: "write response", 4: "quadlet read",
                       5: "block read", 6: "quadlet response", 7: "block response"}

_U32: Final = struct.Struct(">I")
_HDR3: Final = struct.Struct(">III")  # Q0..Q2
_REQ_PREFIX: Final = struct.Struct(">BBIII")  # control, generation, Q0..Q2
_RESP5: Final = struct.Struct(">IIIII")  # Q0..Q4 of a response
_TRAILER: Final = struct.Struct(">BBBBHH")


class CodecError(ValueError):
    """A datagram or field that does not follow the board protocol; the message says what and the value."""


class DroppedReply(CodecError):
    """The board answered with only the 8-byte trailer: it dropped the request. ``.trailer`` holds it."""

    def __init__(self, message: str, trailer: Trailer) -> None:
        super().__init__(message)
        self.trailer = trailer


class TlMismatch(CodecError):
    """A well-formed-looking reply whose transaction label is not the one awaited (a late/duplicate reply)."""

    def __init__(self, message: str, tl_received: int) -> None:
        super().__init__(message)
        self.tl_received = tl_received


# ------------------------------------------------------------------ CRC
_BITREV8: Final = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def bitreverse32(x: int) -> int:
    """Reverse the 32 bits of ``x`` (the host library's BitReverse32)."""
    return int.from_bytes(x.to_bytes(4, "little").translate(_BITREV8), "big")


def crc32_from_bytes(data: bytes | bytearray | memoryview) -> int:
    """The host library's packet CRC of ``data`` (MSB-first CRC-32, poly 0x04C11DB7, CRC-32/BZIP2)."""
    return bitreverse32(zlib.crc32(bytes(data).translate(_BITREV8)))


def _check_crc(stored: int, covered: bytes | memoryview, what: str) -> None:
    if stored != 0 and stored != crc32_from_bytes(covered):
        raise CodecError(f"{what} CRC 0x{stored:08X} does not match the packet (expected 0x"
                         f"{crc32_from_bytes(covered):08X} or 0); the datagram is corrupt")


# ------------------------------------------------------------------ trailer
@dataclass(frozen=True, slots=True)
class Trailer:
    """The 8 bytes the board appends to every reply.

    flags:        FLAG_* bits (0x10 echoes NOFORWARD)
    generation:   the board's FireWire bus generation
    error_count:  packet error count (byte 3)
    time_receive: board clock ticks (49.152 MHz, u16) when the request was received
    time_now:     board clock ticks (u16) when the reply was sent
    state_invalid: byte 2 (newer firmware: count of invalid-state events; the reference says 0)
    """

    flags: int = 0
    generation: int = 0
    error_count: int = 0
    time_receive: int = 0
    time_now: int = 0
    state_invalid: int = 0

    def encode(self) -> bytes:
        try:
            return _TRAILER.pack(self.flags, self.generation, self.state_invalid, self.error_count,
                                 self.time_receive, self.time_now)
        except struct.error as exc:
            raise CodecError(f"trailer field out of range ({exc}): {self}") from None

    @classmethod
    def decode(cls, raw: bytes | bytearray | memoryview, offset: int = 0) -> Trailer:
        if len(raw) - offset < TRAILER_SIZE:
            raise CodecError(f"trailer needs 8 bytes, got {max(len(raw) - offset, 0)}")
        flags, gen, invalid, errs, t_rx, t_now = _TRAILER.unpack_from(raw, offset)
        return cls(flags, gen, errs, t_rx, t_now, invalid)

    @property
    def dropped(self) -> bool:
        return bool(self.flags & FLAG_PACKET_DROPPED)

    @property
    def noforward(self) -> bool:
        return bool(self.flags & FLAG_NOFORWARD)


ZERO_TRAILER: Final = Trailer()


def trailer_from_bytes(raw: bytes | bytearray | memoryview, offset: int = 0) -> Trailer:
    """8 bytes at ``offset`` -> Trailer."""
    return Trailer.decode(raw, offset)


def bytes_from_trailer(trailer: Trailer) -> bytes:
    """Trailer -> 8 bytes."""
    return trailer.encode()


# ------------------------------------------------------------------ requests
@dataclass(frozen=True, slots=True)
class Request:
    """A decoded host -> board request.

    value: the quadlet written (quadlet write), else None; data: block-write data, else None;
    nbytes: block length (block read/write), else 0; crc_ok: the header (and data) CRCs match or are zero
    (the board's firmware does not check them; an emulator may count mismatches).
    """

    tcode: int
    node: int
    tl: int
    address: int
    nbytes: int = 0
    value: int | None = None
    data: bytes | None = None
    noforward: bool = True
    generation: int = 0
    crc_ok: bool = True

    @property
    def is_read(self) -> bool:
        return self.tcode in (TCODE_QREAD, TCODE_BREAD)

    @property
    def kind(self) -> str:
        return _TCODE_NAMES.get(self.tcode, f"tcode {self.tcode}")


def _check_args(node: int, tl: int, address: int, generation: int) -> None:
    if not 0 <= node <= NODE_MASK:
        raise CodecError(f"node {node} outside 0..63")
    if not 0 <= tl <= TL_MASK:
        raise CodecError(f"transaction label {tl} outside 0..63")
    if not 0 <= address < (1 << 48):
        raise CodecError(f"address 0x{address:X} outside the 48-bit space")
    if not 0 <= generation <= 0xFF:
        raise CodecError(f"bus generation {generation} outside 0..255")


def _check_nbytes(nbytes: int) -> None:
    if not (0 < nbytes <= MAX_BLOCK_BYTES and nbytes % 4 == 0):
        raise CodecError(f"block length {nbytes} bytes must be a positive multiple of 4, at most {MAX_BLOCK_BYTES}")


def _request_header(node: int, tl: int, address: int, tcode: int, noforward: bool, generation: int) -> bytes:
    _check_args(node, tl, address, generation)
    return _REQ_PREFIX.pack(CTRL_NOFORWARD if noforward else 0, generation,
                            ((BOARD_ID_BASE | node) << 16) | (tl << 10) | (tcode << 4),
                            (HOST_ID << 16) | ((address >> 32) & 0xFFFF), address & 0xFFFFFFFF)


def encode_quadlet_read(node: int, tl: int, address: int, *, noforward: bool = True, generation: int = 0) -> bytes:
    """Quadlet read request -> 18 bytes."""
    head = _request_header(node, tl, address, TCODE_QREAD, noforward, generation)
    return head + _U32.pack(crc32_from_bytes(head[2:]))


def encode_quadlet_write(node: int, tl: int, address: int, value: int, *, noforward: bool = True,
                         generation: int = 0) -> bytes:
    """Quadlet write request (``value`` u32) -> 22 bytes. The board does not answer writes."""
    if not 0 <= value <= 0xFFFFFFFF:
        raise CodecError(f"quadlet value {value} outside 0..0xFFFFFFFF")
    head = _request_header(node, tl, address, TCODE_QWRITE, noforward, generation) + _U32.pack(value)
    return head + _U32.pack(crc32_from_bytes(head[2:]))


def encode_block_read(node: int, tl: int, address: int, nbytes: int, *, noforward: bool = True,
                      generation: int = 0) -> bytes:
    """Block read request of ``nbytes`` (multiple of 4) -> 22 bytes."""
    _check_nbytes(nbytes)
    head = _request_header(node, tl, address, TCODE_BREAD, noforward, generation) + _U32.pack(nbytes << 16)
    return head + _U32.pack(crc32_from_bytes(head[2:]))


def encode_block_write(node: int, tl: int, address: int, data: bytes | bytearray | memoryview, *,
                       noforward: bool = True, generation: int = 0) -> bytes:
    """Block write request carrying ``data`` (whole quadlets) -> 26 + len(data) bytes."""
    data = bytes(data)
    _check_nbytes(len(data))
    head = _request_header(node, tl, address, TCODE_BWRITE, noforward, generation) + _U32.pack(len(data) << 16)
    return head + _U32.pack(crc32_from_bytes(head[2:])) + data + _U32.pack(crc32_from_bytes(data))


def decode_request(datagram: bytes | bytearray | memoryview) -> Request:
    """A host -> board datagram -> Request. Raises CodecError for anything that is not one of the four
    request kinds with its exact length."""
    n = len(datagram)
    if n < QREAD_SIZE:
        raise CodecError(f"request of {n} bytes is shorter than the smallest request (18 bytes, quadlet read)")
    ctrl, gen, q0, q1, q2 = _REQ_PREFIX.unpack_from(datagram, 0)
    tcode = (q0 >> 4) & 0xF
    tl = (q0 >> 10) & TL_MASK
    node = (q0 >> 16) & NODE_MASK
    address = ((q1 & 0xFFFF) << 32) | q2
    noforward = bool(ctrl & CTRL_NOFORWARD)
    if tcode == TCODE_QREAD:
        _expect_len(n, QREAD_SIZE, "quadlet read")
        (crc,) = _U32.unpack_from(datagram, 14)
        ok = crc == 0 or crc == crc32_from_bytes(memoryview(datagram)[2:14])
        return Request(tcode, node, tl, address, 0, None, None, noforward, gen, ok)
    if tcode == TCODE_QWRITE:
        _expect_len(n, QWRITE_SIZE, "quadlet write")
        value, crc = struct.unpack_from(">II", datagram, 14)
        ok = crc == 0 or crc == crc32_from_bytes(memoryview(datagram)[2:18])
        return Request(tcode, node, tl, address, 0, value, None, noforward, gen, ok)
    if tcode in (TCODE_BREAD, TCODE_BWRITE):
        if n < BREAD_SIZE:
            raise CodecError(f"{_TCODE_NAMES[tcode]} request of {n} bytes is shorter than its 22-byte header")
        q3, crc = struct.unpack_from(">II", datagram, 14)
        nbytes = q3 >> 16
        if nbytes == 0 or nbytes % 4:
            raise CodecError(f"{_TCODE_NAMES[tcode]} length field {nbytes} bytes is not a positive multiple of 4")
        ok = crc == 0 or crc == crc32_from_bytes(memoryview(datagram)[2:18])
        if tcode == TCODE_BREAD:
            _expect_len(n, BREAD_SIZE, "block read")
            return Request(tcode, node, tl, address, nbytes, None, None, noforward, gen, ok)
        _expect_len(n, BWRITE_OVERHEAD + nbytes, f"block write of {nbytes} bytes")
        data = bytes(datagram[22:22 + nbytes])
        (dcrc,) = _U32.unpack_from(datagram, 22 + nbytes)
        ok = ok and (dcrc == 0 or dcrc == crc32_from_bytes(data))
        return Request(tcode, node, tl, address, nbytes, None, data, noforward, gen, ok)
    raise CodecError(f"request tcode {tcode} ({_TCODE_NAMES.get(tcode, 'unknown')}) is not a request the board "
                     f"answers (quadlet/block read or write)")


def _expect_len(n: int, expected: int, what: str) -> None:
    if n != expected:
        raise CodecError(f"{what} request must be exactly {expected} bytes, got {n}")


# ------------------------------------------------------------------ responses
def _response_head(node: int, tl: int, tcode: int, q3: int, with_crc: bool) -> bytes:
    if not 0 <= node <= NODE_MASK:
        raise CodecError(f"node {node} outside 0..63")
    if not 0 <= tl <= TL_MASK:
        raise CodecError(f"transaction label {tl} outside 0..63")
    q0 = (HOST_ID << 16) | (tl << 10) | (tcode << 4)
    q1 = (BOARD_ID_BASE | node) << 16
    head = _HDR3.pack(q0, q1, 0) + _U32.pack(q3)
    return head + _U32.pack(crc32_from_bytes(head) if with_crc else 0)


def encode_quadlet_response(node: int, tl: int, value: int, trailer: Trailer = ZERO_TRAILER, *,
                            with_crc: bool = False) -> bytes:
    """Quadlet read response -> 28 bytes. The stock firmware sends a zero CRC (``with_crc=False``)."""
    if not 0 <= value <= 0xFFFFFFFF:
        raise CodecError(f"quadlet value {value} outside 0..0xFFFFFFFF")
    return _response_head(node, tl, TCODE_QRESPONSE, value, with_crc) + trailer.encode()


def encode_block_response(node: int, tl: int, data: bytes | bytearray | memoryview,
                          trailer: Trailer = ZERO_TRAILER, *, with_crc: bool = False) -> bytes:
    """Block read response carrying ``data`` (whole quadlets) -> 20 + N + 4 + 8 bytes."""
    data = bytes(data)
    _check_nbytes(len(data))
    dcrc = crc32_from_bytes(data) if with_crc else 0
    return _response_head(node, tl, TCODE_BRESPONSE, len(data) << 16, with_crc) + data + _U32.pack(
        dcrc) + trailer.encode()


def encode_dropped_reply(trailer: Trailer = Trailer(flags=FLAG_PACKET_DROPPED)) -> bytes:
    """The board's 'request dropped' reply: the 8 trailer bytes alone."""
    return trailer.encode()


def response_tl(datagram: bytes | bytearray | memoryview) -> int | None:
    """Cheap peek: the transaction label of a response, or None if the datagram is too short to have one."""
    if len(datagram) < 4:
        return None
    return (datagram[2] >> 2) & TL_MASK


def _check_response_header(datagram: bytes | bytearray | memoryview, tcode_expected: int, tl: int, node: int,
                           what: str) -> tuple[int, int]:
    q0, q1, _q2, q3, crc = _RESP5.unpack_from(datagram, 0)
    tcode = (q0 >> 4) & 0xF
    if tcode != tcode_expected:
        raise CodecError(f"{what}: unexpected tcode {tcode} ({_TCODE_NAMES.get(tcode, 'unknown')}), "
                         f"expected {tcode_expected}")
    src = (q1 >> 16) & NODE_MASK
    if node != NODE_BROADCAST and src != node:
        raise CodecError(f"{what}: reply from source node {src}, expected node {node}")
    tl_recv = (q0 >> 10) & TL_MASK
    if tl_recv != tl:
        raise TlMismatch(f"{what}: transaction label {tl_recv} received, expected {tl}", tl_recv)
    if crc:
        _check_crc(crc, memoryview(datagram)[0:16], f"{what} header")
    return q3, src


def decode_quadlet_response(datagram: bytes | bytearray | memoryview, *, tl: int, node: int) -> tuple[int, Trailer]:
    """Quadlet read response -> (value, Trailer). 8 bytes only -> DroppedReply; anything else off -> CodecError."""
    n = len(datagram)
    if n == TRAILER_SIZE:
        trailer = Trailer.decode(datagram)
        raise DroppedReply(f"quadlet read dropped by the board (trailer flags 0x{trailer.flags:02X})", trailer)
    if n != QRESPONSE_SIZE:
        raise CodecError(f"quadlet response must be exactly {QRESPONSE_SIZE} bytes, got {n}")
    value, _ = _check_response_header(datagram, TCODE_QRESPONSE, tl, node, "quadlet response")
    return value, Trailer.decode(datagram, 20)


def check_block_response(datagram: bytes | bytearray | memoryview, *, tl: int, node: int, nbytes: int) -> Trailer:
    """Validate a block read response of ``nbytes`` without copying its data (data at bytes 20..20+nbytes).

    Returns the Trailer; raises DroppedReply / TlMismatch / CodecError like decode_block_response."""
    validate_block_response(datagram, tl, node, nbytes)
    return Trailer.decode(datagram, len(datagram) - TRAILER_SIZE)


def validate_block_response(datagram: bytes | bytearray | memoryview, tl: int, node: int, nbytes: int) -> None:
    """The checks of :func:`check_block_response` (same errors), without building the Trailer: the real-time
    path's (the board client reads nothing of a block reply's trailer)."""
    n = len(datagram)
    if n == TRAILER_SIZE:
        trailer = Trailer.decode(datagram)
        raise DroppedReply(f"block read dropped by the board (trailer flags 0x{trailer.flags:02X})", trailer)
    if n != BRESPONSE_OVERHEAD + nbytes:
        raise CodecError(f"block response of {nbytes} data bytes must be exactly {BRESPONSE_OVERHEAD + nbytes} "
                         f"bytes, got {n}")
    q3, _ = _check_response_header(datagram, TCODE_BRESPONSE, tl, node, "block response")
    length = q3 >> 16
    if length != nbytes:
        raise CodecError(f"block response length field {length} bytes, expected {nbytes}")
    (dcrc,) = _U32.unpack_from(datagram, BRESPONSE_HEADER + nbytes)
    if dcrc:
        _check_crc(dcrc, memoryview(datagram)[BRESPONSE_HEADER:BRESPONSE_HEADER + nbytes], "block response data")


def decode_block_response(datagram: bytes | bytearray | memoryview, *, tl: int, node: int,
                          nbytes: int) -> tuple[bytes, Trailer]:
    """Block read response -> (data bytes, Trailer)."""
    trailer = check_block_response(datagram, tl=tl, node=node, nbytes=nbytes)
    return bytes(datagram[BRESPONSE_HEADER:BRESPONSE_HEADER + nbytes]), trailer


def quadlets_from_bytes(data: bytes | bytearray | memoryview) -> tuple[int, ...]:
    """Big-endian bytes (whole quadlets) -> tuple of u32."""
    if len(data) % 4:
        raise CodecError(f"{len(data)} bytes is not a whole number of quadlets")
    return struct.unpack(f">{len(data) // 4}I", data)


def bytes_from_quadlets(values: list[int] | tuple[int, ...]) -> bytes:
    """Sequence of u32 -> big-endian bytes."""
    try:
        return struct.pack(f">{len(values)}I", *values)
    except struct.error as exc:
        raise CodecError(f"quadlet out of range: {exc}") from None
