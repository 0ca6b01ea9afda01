"""Shared pieces of the fuzz tests: byte-level mutations of valid datagrams, and an independent reference
checker of board responses written from the board's protocol as fpga/registers.py states it (not from the codec).

A mutation is a small tuple of ints drawn by hypothesis and applied at run time (so a test can mutate a reply
whose transaction label it only learns then). ``apply_mutations`` never raises.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

from hypothesis import strategies as st

# ------------------------------------------------------------------ mutations
# (quadlet index, shift, width) of the header fields a parser looks at, plus some it should ignore.
FIELDS = (
    (0, 10, 6),  # tl
    (0, 4, 4),  # tcode
    (0, 16, 16),  # dest id (ignored by the host)
    (0, 0, 4),  # pri
    (1, 16, 6),  # source node
    (1, 16, 16),  # source id
    (1, 0, 16),  # rcode / address bits 47:32
    (2, 0, 32),  # Q2
    (3, 16, 16),  # block length field
    (3, 0, 32),  # quadlet data
    (4, 0, 32),  # header CRC
)

_OPS = ("flip", "set_byte", "truncate", "extend", "insert", "delete", "splice", "field", "tail_quadlet", "dup", "swap")

mutation = st.tuples(st.sampled_from(_OPS), st.integers(0, 1 << 16), st.integers(0, 0xFFFFFFFF),
                     st.binary(max_size=24))
mutations = st.lists(mutation, min_size=1, max_size=4)


def _mutate(b: bytes, op: tuple, pool: Sequence[bytes], prefix: int) -> bytes:
    name, a, v, extra = op
    n = len(b)
    if name == "flip":
        if not n:
            return b
        i = a % (8 * n)
        out = bytearray(b)
        out[i // 8] ^= 1 << (i % 8)
        return bytes(out)
    if name == "set_byte":
        if not n:
            return bytes([v & 0xFF])
        out = bytearray(b)
        out[a % n] = v & 0xFF
        return bytes(out)
    if name == "truncate":
        return b[: a % (n + 1)]
    if name == "extend":
        return b + extra
    if name == "insert":
        i = a % (n + 1)
        return b[:i] + extra + b[i:]
    if name == "delete":
        i = a % (n + 1)
        return b[:i] + b[i + 1 + (v % 8):]
    if name == "splice":
        other = pool[v % len(pool)] if pool else b
        i = a % (n + 1)
        j = (v >> 8) % (len(other) + 1)
        return b[:i] + other[j:]
    if name == "dup":
        return b + b
    if name == "swap":  # another valid datagram wholesale (a dropped reply, another kind or label)
        return pool[v % len(pool)] if pool else b
    if name == "field":
        q, shift, width = FIELDS[a % len(FIELDS)]
        off = prefix + 4 * q
        if n < off + 4:
            return b
        (word,) = struct.unpack_from(">I", b, off)
        mask = ((1 << width) - 1) << shift
        word = (word & ~mask) | ((v << shift) & mask)
        return b[:off] + struct.pack(">I", word) + b[off + 4:]
    if name == "tail_quadlet":  # quadlets counted from the end: trailer halves, data CRC, last data quadlet
        k = 1 + a % 4
        off = n - 4 * k
        if off < 0:
            return b
        return b[:off] + struct.pack(">I", v) + b[off + 4:]
    raise AssertionError(name)


def apply_mutations(base: bytes, ops: Sequence[tuple], pool: Sequence[bytes] = (), *, prefix: int = 0) -> bytes:
    """``base`` with each mutation applied in turn. ``prefix``: bytes before Q0 (2 for requests, 0 for replies)."""
    b = bytes(base)
    for op in ops:
        b = _mutate(b, op, pool, prefix)
    return b


# ------------------------------------------------------------------ reference CRC (table-driven, MSB first)
def _make_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 24
        for _ in range(8):
            c = ((c << 1) ^ 0x04C11DB7) if c & 0x80000000 else (c << 1)
        table.append(c & 0xFFFFFFFF)
    return table


_TABLE = _make_table()


def ref_crc(data: bytes) -> int:
    """CRC-32/BZIP2: polynomial 0x04C11DB7 MSB first, init and xorout 0xFFFFFFFF."""
    c = 0xFFFFFFFF
    for byte in data:
        c = ((c << 8) & 0xFFFFFFFF) ^ _TABLE[((c >> 24) ^ byte) & 0xFF]
    return c ^ 0xFFFFFFFF


assert ref_crc(b"123456789") == 0xFC891918


# ------------------------------------------------------------------ reference response checker
def ref_response(d: bytes, *, tl: int, node: int, nbytes: int | None) -> tuple:
    """What a board response means, from the protocol reference alone.

    nbytes None: a quadlet read response is awaited, else a block read response of nbytes data bytes.
    Returns ('dropped', trailer bytes) | ('tl', tl received) | ('bad', reason) |
    ('ok', value or data bytes, trailer bytes). 'tl' is reported only for a datagram that is right in every
    other header field the host checks before the label (length, tcode, source node).
    """
    d = bytes(d)
    n = len(d)
    if n == 8:
        return ("dropped", d)
    expected = 28 if nbytes is None else 32 + nbytes
    if n != expected:
        return ("bad", "length")
    q0, q1, _q2, q3, crc = struct.unpack_from(">5I", d, 0)
    if (q0 >> 4) & 0xF != (6 if nbytes is None else 7):
        return ("bad", "tcode")
    if node != 0x3F and (q1 >> 16) & 0x3F != node:
        return ("bad", "node")
    if (q0 >> 10) & 0x3F != tl:
        return ("tl", (q0 >> 10) & 0x3F)
    if crc and crc != ref_crc(d[:16]):
        return ("bad", "header crc")
    if nbytes is None:
        return ("ok", q3, d[20:28])
    if q3 >> 16 != nbytes:
        return ("bad", "length field")
    (dcrc,) = struct.unpack_from(">I", d, 20 + nbytes)
    if dcrc and dcrc != ref_crc(d[20:20 + nbytes]):
        return ("bad", "data crc")
    return ("ok", d[20:20 + nbytes], d[n - 8:])
