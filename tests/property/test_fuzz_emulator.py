"""The emulated board's request parser fuzzed in-process with mutated requests (bit flips, truncation, extension,
splices, rewritten header fields of valid quadlet/block reads and writes) and random bytes.

Properties: DqlaBoard.respond never raises; every datagram lands in exactly one of its counters, the one the
fpga codec's request decoder implies (malformed, not_for_us, oversize_reads, block_reads, quadlet_reads,
quadlet_writes, block_writes); every reply it sends is a well-formed response to that request (label, node,
length, NOFORWARD echo, generation, error count = malformed datagrams seen); and garbage changes nothing: a twin
board that received only the datagrams that decode gives byte-identical replies (packet error count aside). The UDP
endpoint (BoardEndpoint) in front of it never records an internal error.

One clock: the boards, the twin and the endpoint all run on the emulator's fake clock (the endpoint takes the
emulator's clock by default), so nothing here depends on the machine's monotonic clock. (The endpoint used to
stamp datagrams with time.monotonic_ns(): on a machine up for less than T0 = 1000 s the twin was asked for times
before its start and the endpoint test failed.)
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from stringpose.config import Settings
from stringpose.emulator.app import BoardEndpoint, Emulator
from stringpose.emulator.board import MAX_READ_BYTES, DqlaBoard
from stringpose.fpga import codec
from stringpose.fpga import registers as R
from tests.property.fuzz_support import apply_mutations, mutations

CLASS_KEYS = ("malformed", "not_for_us", "oversize_reads", "block_reads", "quadlet_reads", "quadlet_writes",
              "block_writes")
T0 = 10**12


class Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> int:
        return self.t


@pytest.fixture(scope="module")
def emulator() -> Emulator:
    return Emulator(Settings(), seed=3, clock_ns=Clock())


def _boards(emu: Emulator, node: int) -> tuple[DqlaBoard, DqlaBoard, Clock]:
    clock = Clock()
    make = lambda: DqlaBoard(emu.twin, emu.settings.rig.encoder.to_spec(), board_id=node, noise_mm=0.0,  # noqa: E731
                             seed=9, clock_ns=clock)
    return make(), make(), clock


def _valid_requests(node: int, tl: int, address: int, value: int, nbytes: int, data: bytes) -> list[bytes]:
    return [
        codec.encode_quadlet_read(node, tl, address),
        codec.encode_quadlet_read(node, tl, R.address(1, R.OFF_ENC_DATA)),
        codec.encode_block_read(node, tl, 0, nbytes),
        codec.encode_block_read(node, tl, address, min(nbytes, 64)),
        codec.encode_quadlet_write(node, tl, address, value),
        codec.encode_quadlet_write(node, tl, R.address(2, R.OFF_ENC_LOAD), value & 0xFFFFFF),
        codec.encode_block_write(node, tl, address, data),
        codec.encode_block_read(node, tl, 0, MAX_READ_BYTES + 4),  # oversize: counted, not answered
        codec.encode_quadlet_read((node + 1) % 63, tl, address),  # another board's
        codec.encode_block_read(R.NODE_BROADCAST, tl, 0, nbytes),  # broadcast: answered as this board
    ]


def _expected_class(d: bytes, node: int) -> tuple[str, codec.Request | None]:
    try:
        req = codec.decode_request(d)
    except codec.CodecError:
        return "malformed", None
    if req.node not in (node, R.NODE_BROADCAST):
        return "not_for_us", req
    if req.tcode == codec.TCODE_BREAD:
        return ("oversize_reads" if req.nbytes > MAX_READ_BYTES else "block_reads"), req
    return {codec.TCODE_QREAD: "quadlet_reads", codec.TCODE_QWRITE: "quadlet_writes",
            codec.TCODE_BWRITE: "block_writes"}[req.tcode], req


def _classes(board: DqlaBoard) -> dict[str, int]:
    return {k: board.stats.get(k, 0) for k in CLASS_KEYS}


def _check_reply(reply: bytes | None, req: codec.Request | None, cls: str, board: DqlaBoard) -> None:
    if cls not in ("block_reads", "quadlet_reads"):
        assert reply is None, cls
        return
    assert reply is not None and req is not None
    if cls == "block_reads":
        data, trailer = codec.decode_block_response(reply, tl=req.tl, node=board.node, nbytes=req.nbytes)
        assert len(data) == req.nbytes
    else:
        _, trailer = codec.decode_quadlet_response(reply, tl=req.tl, node=board.node)
    assert trailer.noforward == req.noforward
    assert trailer.generation == board.generation
    assert trailer.error_count == board.stats.get("malformed", 0) & 0xFF
    assert not trailer.dropped


def _same_reply(a: bytes | None, b: bytes | None) -> None:
    """Identical but for the trailer's packet error count (byte -5). (timeNow counts on the boards' clock, the same
    fake clock for both.)"""
    if a is None or b is None:
        assert a is b
        return
    assert len(a) == len(b)
    assert a[:-5] == b[:-5] and a[-4:] == b[-4:]


request_plan = st.tuples(
    st.integers(0, 9),  # which valid request to start from
    st.one_of(mutations, st.just([])),  # [] : the valid request itself
    st.integers(0, 5_000_000),  # ns the clock moves before it arrives
)


@settings(derandomize=True, max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(node=st.sampled_from((0, 5)), tl=st.integers(0, 63), address=st.integers(0, 0x1FF),
       value=st.integers(0, 0xFFFFFFFF), nbytes=st.sampled_from((4, 72, 240, 400)),
       data=st.binary(min_size=4, max_size=32).map(lambda b: b[: len(b) // 4 * 4]),
       plan=st.lists(st.one_of(request_plan, st.binary(max_size=80).map(lambda b: (-1, b, 1000))), min_size=1,
                     max_size=12))
def test_mutated_requests_never_raise_are_counted_and_change_nothing(emulator, node, tl, address, value, nbytes,
                                                                     data, plan):
    board, twin, clock = _boards(emulator, node)
    valid = _valid_requests(node, tl, address, value, nbytes, data)
    for which, ops, dt in plan:
        clock.t += dt
        d = ops if which < 0 else apply_mutations(valid[which], ops, valid, prefix=2)
        cls, req = _expected_class(d, node)
        event(cls)
        before = _classes(board)
        reply = board.respond(d, clock(), clock())  # must not raise, whatever d is
        after = _classes(board)
        assert {k: after[k] - before[k] for k in CLASS_KEYS if after[k] != before[k]} == {cls: 1}, d.hex()
        _check_reply(reply, req, cls, board)
        if cls != "malformed":  # the twin sees only what decodes; garbage must leave no trace
            _same_reply(reply, twin.respond(d, clock(), clock()))
    # after all that, both still answer identity and the real-time block identically and correctly
    for probe in (codec.encode_quadlet_read(node, 1, R.address(0, R.REG_STATUS)),
                  codec.encode_block_read(node, 2, 0, 240), codec.encode_quadlet_read(node, 3, R.ADDR_LATCH_ID)):
        clock.t += 1_000_000
        a, b = board.respond(probe, clock(), clock()), twin.respond(probe, clock(), clock())
        _same_reply(a, b)
        _check_reply(a, codec.decode_request(probe), "block_reads" if len(probe) == 22 else "quadlet_reads", board)
    status, _ = codec.decode_quadlet_response(board.respond(codec.encode_quadlet_read(
        node, 4, R.address(0, R.REG_STATUS)), clock(), clock()), tl=4, node=node)
    assert R.channels_from_status(status) == 8 and R.board_id_from_status(status) == node
    assert board.stats.get("malformed", 0) == sum(
        1 for which, ops, _ in plan
        if _expected_class(ops if which < 0 else apply_mutations(valid[which], ops, valid, prefix=2), node)[0]
        == "malformed")


class _Transport:
    def __init__(self) -> None:
        self.sent: list[tuple[bytes, object]] = []

    def sendto(self, data: bytes, addr) -> None:
        self.sent.append((data, addr))

    def is_closing(self) -> bool:
        return False


@settings(derandomize=True, max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tl=st.integers(0, 63), plan=st.lists(st.tuples(st.integers(0, 9), mutations), min_size=1, max_size=10))
def test_board_endpoint_never_records_an_internal_error(emulator, tl, plan):
    """The UDP endpoint in front of the board (no faults active): one reply sent per read addressed to it, nothing
    for anything else, and no exception caught by its last-resort handler."""
    ep = BoardEndpoint(emulator)
    tr = _Transport()
    ep.connection_made(tr)
    valid = _valid_requests(0, tl, 0x15, 0x800010, 72, bytes(8))
    reads = 0
    for which, ops in plan:
        d = apply_mutations(valid[which], ops, valid, prefix=2)
        cls, _ = _expected_class(d, emulator.board.node)
        reads += cls in ("block_reads", "quadlet_reads")
        ep.datagram_received(d, ("127.0.0.1", 40000))
    assert ep.stats.internal_errors == 0, ep.stats.last_error
    assert ep.stats.datagrams == len(plan) and ep.stats.replies == ep.stats.sent == len(tr.sent) == reads
