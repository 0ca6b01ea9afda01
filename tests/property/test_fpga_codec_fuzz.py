"""Random bytes fed to the codec's parsers raise only CodecError (seeded, derandomized hypothesis)."""

from __future__ import annotations

import contextlib

from hypothesis import given, settings
from hypothesis import strategies as st

from stringpose.fpga import codec as c

FUZZ = settings(derandomize=True, max_examples=600, deadline=None)

# Arbitrary bytes, plus bytes that start like a real reply so the deeper checks are reached too.
QHEAD = c.encode_quadlet_response(0, 5, 0x12345678)
BHEAD = c.encode_block_response(0, 5, b"\x00" * 240)
datagrams = st.one_of(
    st.binary(max_size=300),
    st.binary(min_size=0, max_size=40).map(lambda b: QHEAD[: 28 - min(len(b), 28)] + b),
    st.binary(min_size=0, max_size=300).map(lambda b: BHEAD[:20] + b),
    st.integers(0, 271).flatmap(lambda i: st.integers(0, 255).map(lambda v: BHEAD[:i] + bytes([v]) + BHEAD[i + 1:])),
)


def _only_codec_error(fn) -> None:
    with contextlib.suppress(c.CodecError):
        fn()


@FUZZ
@given(datagrams, st.integers(0, 63), st.integers(0, 63))
def test_quadlet_response_parser_raises_only_codec_error(data, tl, node):
    _only_codec_error(lambda: c.decode_quadlet_response(data, tl=tl, node=node))


@FUZZ
@given(datagrams, st.integers(0, 63), st.sampled_from([4, 8, 48, 72, 240]))
def test_block_response_parser_raises_only_codec_error(data, tl, nbytes):
    _only_codec_error(lambda: c.decode_block_response(data, tl=tl, node=0, nbytes=nbytes))
    _only_codec_error(lambda: c.check_block_response(memoryview(data), tl=tl, node=0, nbytes=nbytes))


@FUZZ
@given(st.one_of(st.binary(max_size=300),
                 st.binary(max_size=280).map(lambda b: c.encode_block_write(0, 1, 0, b"\x00" * 8)[:18] + b)))
def test_request_parser_raises_only_codec_error(data):
    _only_codec_error(lambda: c.decode_request(data))
    _only_codec_error(lambda: c.Trailer.decode(data))
    c.response_tl(data)


@FUZZ
@given(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255),
       st.integers(0, 0xFFFF), st.integers(0, 0xFFFF))
def test_trailer_round_trip(flags, gen, invalid, errs, t_rx, t_now):
    t = c.Trailer(flags, gen, errs, t_rx, t_now, invalid)
    assert c.Trailer.decode(t.encode()) == t


@FUZZ
@given(st.integers(0, 63), st.integers(0, 63), st.integers(0, (1 << 48) - 1), st.booleans(), st.integers(0, 255),
       st.binary(min_size=4, max_size=64).filter(lambda b: len(b) % 4 == 0))
def test_request_round_trip(node, tl, addr, nofwd, gen, data):
    for pkt in (c.encode_quadlet_read(node, tl, addr, noforward=nofwd, generation=gen),
                c.encode_quadlet_write(node, tl, addr, int.from_bytes(data[:4], "big"), noforward=nofwd,
                                       generation=gen),
                c.encode_block_read(node, tl, addr, len(data), noforward=nofwd, generation=gen),
                c.encode_block_write(node, tl, addr, data, noforward=nofwd, generation=gen)):
        req = c.decode_request(pkt)
        assert (req.node, req.tl, req.address, req.noforward, req.generation, req.crc_ok) == (
            node, tl, addr, nofwd, gen, True)
