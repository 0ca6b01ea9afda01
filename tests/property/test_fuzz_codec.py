"""Mutated board datagrams against the fpga codec: the parsers raise only CodecError, and they agree with an
independent reference checker (tests/property/fuzz_support.py, written from the protocol reference) on what
every mutant is: accepted (same value/data/trailer), a dropped reply, a late/foreign transaction label, or garbage.

Random bytes alone are covered by test_fpga_codec_fuzz.py; these start from valid datagrams the codec encodes
and flip bits, truncate, extend, splice and rewrite header fields, so the deeper checks are reached.
"""

from __future__ import annotations

from hypothesis import event, given, settings
from hypothesis import strategies as st

from stringpose.fpga import codec as c
from tests.property.fuzz_support import apply_mutations, mutations, ref_crc, ref_response

FUZZ = settings(derandomize=True, max_examples=400, deadline=None)

NBYTES = (4, 72, 240)
as_buffer = st.sampled_from((bytes, bytearray, memoryview))


def _pool(node: int, tl: int) -> list[bytes]:
    """Other valid datagrams to splice in: replies of other kinds/sizes/labels, a dropped reply, requests."""
    return [
        c.encode_quadlet_response(node, tl, 0xDEADBEEF),
        c.encode_quadlet_response(node, (tl + 1) & 63, 7, with_crc=True),
        c.encode_block_response(node, tl, bytes(range(72))),
        c.encode_block_response(node, tl, bytes(240), with_crc=True),
        c.encode_dropped_reply(),
        c.encode_block_read(node, tl, 0, 240),
        c.encode_quadlet_write(node, tl, 0x14, 0x800000),
    ]


def _valid_reply(kind: int, node: int, tl: int, data: bytes, value: int, trailer: c.Trailer, with_crc: bool) -> bytes:
    if kind == 0:
        return c.encode_quadlet_response(node, tl, value, trailer, with_crc=with_crc)
    return c.encode_block_response(node, tl, data, trailer, with_crc=with_crc)


trailers = st.builds(c.Trailer, st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.integers(0, 0xFFFF),
                     st.integers(0, 0xFFFF), st.integers(0, 255))


def _outcome(fn):
    """-> ('ok', result) | ('dropped', trailer) | ('tl', tl) | ('bad', message); anything but CodecError propagates."""
    try:
        return ("ok", fn())
    except c.DroppedReply as exc:
        return ("dropped", exc.trailer)
    except c.TlMismatch as exc:
        return ("tl", exc.tl_received)
    except c.CodecError as exc:
        assert str(exc), "a CodecError must say what was wrong"
        return ("bad", str(exc))


@FUZZ
@given(kind=st.sampled_from((0, 1, 2)), node=st.sampled_from((0, 1, 5, 62)), tl=st.integers(0, 63),
       value=st.integers(0, 0xFFFFFFFF), seed_data=st.binary(min_size=240, max_size=240), trailer=trailers,
       with_crc=st.booleans(), ops=mutations, buf=as_buffer, await_node=st.sampled_from((None, 0x3F)))
def test_mutated_responses_agree_with_the_reference(kind, node, tl, value, seed_data, trailer, with_crc, ops, buf,
                                                    await_node):
    """kind 0: quadlet response, 1: block of 72 bytes, 2: block of 240 bytes; awaited as what it was sent as."""
    nbytes = None if kind == 0 else (72, 240)[kind - 1]
    data = seed_data[: nbytes or 0]
    datagram = apply_mutations(_valid_reply(kind, node, tl, data, value, trailer, with_crc), ops, _pool(node, tl))
    want_node = node if await_node is None else await_node  # 0x3F: a broadcast request accepts any source
    ref = ref_response(datagram, tl=tl, node=want_node, nbytes=nbytes)
    if nbytes is None:
        got = _outcome(lambda: c.decode_quadlet_response(buf(bytearray(datagram)), tl=tl, node=want_node))
    else:
        got = _outcome(lambda: c.decode_block_response(buf(bytearray(datagram)), tl=tl, node=want_node, nbytes=nbytes))
        checked = _outcome(lambda: c.check_block_response(buf(bytearray(datagram)), tl=tl, node=want_node,
                                                          nbytes=nbytes))
        assert checked[0] == got[0]
    assert got[0] == ref[0], (got, ref, datagram.hex())
    event(f"response {got[0]}")
    if got[0] == "ok":
        payload, tr = got[1]
        assert payload == ref[1] and tr == c.Trailer.decode(ref[2])
        assert isinstance(tr, c.Trailer)
    elif got[0] == "dropped":
        assert got[1] == c.Trailer.decode(ref[1])
    elif got[0] == "tl":
        assert got[1] == ref[1] != tl
        assert c.response_tl(datagram) == ref[1]


@FUZZ
@given(kind=st.sampled_from((0, 1, 2)), node=st.integers(0, 63), tl=st.integers(0, 63),
       other_tl=st.integers(0, 63), nbytes_awaited=st.sampled_from((None, *NBYTES)), ops=mutations)
def test_mutants_awaited_as_anything(kind, node, tl, other_tl, nbytes_awaited, ops):
    """A mutant awaited with the wrong label, node or kind: still only CodecError, still what the reference says."""
    nbytes = None if kind == 0 else (72, 240)[kind - 1]
    datagram = apply_mutations(_valid_reply(kind, node & 62, tl, bytes(nbytes or 0), 1, c.ZERO_TRAILER, False), ops,
                               _pool(node & 62, tl))
    ref = ref_response(datagram, tl=other_tl, node=node, nbytes=nbytes_awaited)
    if nbytes_awaited is None:
        got = _outcome(lambda: c.decode_quadlet_response(datagram, tl=other_tl, node=node))
    else:
        got = _outcome(lambda: c.check_block_response(datagram, tl=other_tl, node=node, nbytes=nbytes_awaited))
    assert got[0] == ref[0], (got, ref, datagram.hex())


@FUZZ
@given(tcode=st.sampled_from((0, 1, 4, 5)), node=st.integers(0, 63), tl=st.integers(0, 63),
       address=st.integers(0, (1 << 48) - 1), value=st.integers(0, 0xFFFFFFFF), nofwd=st.booleans(),
       gen=st.integers(0, 255), data=st.binary(min_size=4, max_size=64).map(lambda b: b[: len(b) // 4 * 4]),
       ops=mutations, buf=as_buffer)
def test_mutated_requests(tcode, node, tl, address, value, nofwd, gen, data, ops, buf):
    """decode_request on mutated requests: only CodecError; what it accepts re-encodes to an equivalent request,
    and its crc_ok is exactly the reference CRC check."""
    enc = {0: lambda: c.encode_quadlet_write(node, tl, address, value, noforward=nofwd, generation=gen),
           1: lambda: c.encode_block_write(node, tl, address, data, noforward=nofwd, generation=gen),
           4: lambda: c.encode_quadlet_read(node, tl, address, noforward=nofwd, generation=gen),
           5: lambda: c.encode_block_read(node, tl, address, len(data), noforward=nofwd, generation=gen)}[tcode]
    pool = [c.encode_quadlet_read(node, tl, 0), c.encode_block_write(node, tl, 0, bytes(8)),
            c.encode_block_response(node, tl, bytes(8))]
    datagram = apply_mutations(enc(), ops, pool, prefix=2)
    got = _outcome(lambda: c.decode_request(buf(bytearray(datagram))))
    event(f"request {got[0]}")
    if got[0] != "ok":
        assert got[0] == "bad"
        return
    req: c.Request = got[1]
    assert req.tcode in (0, 1, 4, 5) and 0 <= req.node <= 63 and 0 <= req.tl <= 63 and 0 <= req.address < 1 << 48
    expected_len = {4: 18, 0: 22, 5: 22, 1: 26 + req.nbytes}[req.tcode]
    assert len(datagram) == expected_len
    head_crc = int.from_bytes(datagram[expected_len - 4:], "big") if req.tcode in (0, 4, 5) else int.from_bytes(
        datagram[18:22], "big")
    head_end = {4: 14, 0: 18, 5: 18, 1: 18}[req.tcode]
    crc_ok = head_crc in (0, ref_crc(datagram[2:head_end]))
    if req.tcode == 1:
        assert req.data == datagram[22:22 + req.nbytes]
        dcrc = int.from_bytes(datagram[22 + req.nbytes:], "big")
        crc_ok = crc_ok and dcrc in (0, ref_crc(req.data))
    assert req.crc_ok == crc_ok
    again = {0: lambda: c.encode_quadlet_write(req.node, req.tl, req.address, req.value, noforward=req.noforward,
                                               generation=req.generation),
             1: lambda: c.encode_block_write(req.node, req.tl, req.address, req.data, noforward=req.noforward,
                                             generation=req.generation),
             4: lambda: c.encode_quadlet_read(req.node, req.tl, req.address, noforward=req.noforward,
                                              generation=req.generation),
             5: lambda: c.encode_block_read(req.node, req.tl, req.address, req.nbytes, noforward=req.noforward,
                                            generation=req.generation)}[req.tcode]()
    re = c.decode_request(again)
    assert (re.tcode, re.node, re.tl, re.address, re.nbytes, re.value, re.data, re.noforward, re.generation) == (
        req.tcode, req.node, req.tl, req.address, req.nbytes, req.value, req.data, req.noforward, req.generation)
    assert re.crc_ok


ints = st.one_of(st.integers(-3, 3), st.integers(-(1 << 70), 1 << 70), st.sampled_from((63, 64, 255, 256, 0xFFFC,
                                                                                         0xFFFF, 1 << 48, 1 << 32)))


@FUZZ
@given(node=ints, tl=ints, address=ints, value=ints, gen=ints, nbytes=ints)
def test_encoders_refuse_out_of_range_fields_with_codec_error(node, tl, address, value, gen, nbytes):
    """Every encoder either builds a datagram its decoder reads back, or raises CodecError naming the field."""
    calls = (
        lambda: c.encode_quadlet_read(node, tl, address, generation=gen),
        lambda: c.encode_quadlet_write(node, tl, address, value, generation=gen),
        lambda: c.encode_block_read(node, tl, address, nbytes, generation=gen),
        lambda: c.encode_block_write(node, tl, address, bytes(max(0, min(nbytes, 64))), generation=gen),
    )
    for fn in calls:
        got = _outcome(fn)
        if got[0] == "ok":
            req = c.decode_request(got[1])
            assert (req.node, req.tl, req.address, req.generation) == (node, tl, address, gen)
        else:
            assert got[0] == "bad"
    for fn in (lambda: c.encode_quadlet_response(node, tl, value),
               lambda: c.encode_block_response(node, tl, bytes(max(0, min(nbytes, 64)))),
               lambda: c.Trailer(value, gen, nbytes, tl, node, address).encode(),
               lambda: c.bytes_from_quadlets([value, tl])):
        assert _outcome(fn)[0] in ("ok", "bad")
