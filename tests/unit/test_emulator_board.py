"""The emulated DQLA board in-process: wire bytes against the fpga codec, registers, counters, latches, faults."""

from __future__ import annotations

import asyncio
import math
import socket
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stringpose.config import Settings
from stringpose.emulator.app import BoardEndpoint, Emulator
from stringpose.emulator.board import TICKS_PER_NS
from stringpose.emulator.faults import ReplyFaults
from stringpose.emulator.ticker import PeriodicTicker
from stringpose.fpga import codec
from stringpose.fpga import registers as R

MS = 1_000_000


class FakeClock:
    def __init__(self, t0: int = 10**12) -> None:
        self.t = t0

    def __call__(self) -> int:
        return self.t

    def advance(self, ns: int) -> int:
        self.t += ns
        return self.t


@pytest.fixture
def emu() -> tuple[Emulator, FakeClock]:
    clock = FakeClock()
    return Emulator(Settings(), seed=3, clock_ns=clock), clock


def run_ms(emu: Emulator, clock: FakeClock, ms: float) -> None:
    """Advance the fake clock in 1 ms ticks, as the emulator's ticker would."""
    for _ in range(int(ms)):
        emu._on_tick(clock.advance(MS), 1)


def qread(emu: Emulator, clock: FakeClock, address: int, tl: int = 1) -> int:
    reply = emu.board.respond(codec.encode_quadlet_read(0, tl, address), clock(), clock())
    value, trailer = codec.decode_quadlet_response(reply, tl=tl, node=0)
    assert trailer.noforward
    return value


def block(emu: Emulator, clock: FakeClock, nbytes: int = 240, tl: int = 2) -> tuple[int, ...]:
    reply = emu.board.respond(codec.encode_block_read(0, tl, 0, nbytes), clock(), clock())
    data, _ = codec.decode_block_response(reply, tl=tl, node=0, nbytes=nbytes)
    return codec.quadlets_from_bytes(data)


def positions(emu, clock) -> np.ndarray:
    q = block(emu, clock)
    lay = R.BlockLayout(8, 8)
    return np.array([R.position_from_enc_data(q[lay.enc_data_index(c)]) for c in range(1, 7)])


# ---------------------------------------------------------------- identity and registers
def test_identity_registers(emu):
    e, c = emu
    status = qread(e, c, R.address(0, R.REG_STATUS))
    assert R.channels_from_status(status) == 8 and R.board_id_from_status(status) == 0
    assert qread(e, c, R.address(0, R.REG_HARDWARE_VERSION)) == R.HW_DQLA
    assert qread(e, c, R.address(0, R.REG_FIRMWARE_VERSION)) == 9
    assert R.fpga_major_from_eth_status(qread(e, c, R.address(0, R.REG_ETH_STATUS))) == 3
    assert qread(e, c, R.ADDR_LATCH_ID) == R.LATCH_EXTENSION_ID
    assert qread(e, c, R.address(2, R.OFF_LATCH_ID)) == 0  # LATCH_ID only at channel 1


def test_board_id_from_config():
    s = Settings.model_validate({"emulator": {"board_id": 5}})
    e = Emulator(s, clock_ns=FakeClock())
    req = codec.encode_quadlet_read(5, 3, 0)
    value, _ = codec.decode_quadlet_response(e.board.respond(req, 0, 0), tl=3, node=5)
    assert R.board_id_from_status(value) == 5
    # a request for another node is not answered, the broadcast node is
    assert e.board.respond(codec.encode_quadlet_read(0, 3, 0), 0, 0) is None
    assert e.board.stats["not_for_us"] == 1
    assert e.board.respond(codec.encode_quadlet_read(R.NODE_BROADCAST, 4, 4), 0, 0) is not None


def test_writes_get_no_reply_ip_is_stored_block_writes_ignored(emu):
    e, c = emu
    ip = 0x7F000005
    assert e.board.respond(codec.encode_quadlet_write(0, 5, R.address(0, R.REG_IP_ADDR), ip), c(), c()) is None
    assert qread(e, c, R.address(0, R.REG_IP_ADDR)) == ip
    assert e.board.respond(codec.encode_block_write(0, 6, 0, bytes(64)), c(), c()) is None
    assert e.board.stats["block_writes"] == 1


def test_replies_are_what_the_codec_encodes(emu):
    e, c = emu
    for n in (4, 72, 240, 400):
        reply = e.board.respond(codec.encode_block_read(0, 9, 0, n), c(), c())
        data = reply[20:20 + n]
        trailer = codec.Trailer.decode(reply, len(reply) - 8)
        assert reply == codec.encode_block_response(0, 9, data, trailer)
        assert len(reply) == 20 + n + 4 + 8
        if n > 240:
            assert data[240:] == bytes(n - 240)
    reply = e.board.respond(codec.encode_quadlet_read(0, 63, 0x15), c(), c())
    value = struct.unpack_from(">I", reply, 12)[0]
    assert reply == codec.encode_quadlet_response(0, 63, value, codec.Trailer.decode(reply, 20))


def test_trailer_noforward_echo_and_generation(emu):
    e, c = emu
    r1 = e.board.respond(codec.encode_quadlet_read(0, 1, 0, noforward=False), c(), c())
    t1 = codec.Trailer.decode(r1, 20)
    assert not t1.noforward and t1.generation == 1 and t1.time_now >= t1.time_receive > 0
    e.handle_command("power_cycle", {})
    t2 = codec.Trailer.decode(e.board.respond(codec.encode_quadlet_read(0, 1, 0), c(), c()), 20)
    assert t2.noforward and t2.generation == 2


def test_block_timestamp_counts_ticks_since_previous_block_read(emu):
    e, c = emu
    block(e, c)
    c.advance(2 * MS)
    q = block(e, c)
    assert q[0] == int(2e-3 * R.FPGA_CLOCK_HZ) - 1  # the firmware latches (now - prev) - 1
    assert q[1] == qread(e, c, 0)  # STATUS in the block


def test_trailer_time_now_counts_on_the_boards_clock(emu):
    """timeNow - timeReceive: the ticks from the request's arrival to the reply, on the board's clock (the
    emulator's). It used to read time.monotonic_ns() against the arrival time of the caller's (fake) clock: the
    u16 of the difference of two clocks."""
    e, c = emu
    for wait_ns, ticks in ((0, 0), (10_000, int(10_000 * TICKS_PER_NS)), (MS, int(MS * TICKS_PER_NS)), (-5_000, 0)):
        t = codec.Trailer.decode(e.board.respond(codec.encode_quadlet_read(0, 1, 0), c(), c() - wait_ns), 20)
        assert (t.time_now - t.time_receive) & 0xFFFF == ticks, wait_ns


def test_block_timestamp_never_goes_back(emu):
    """A block read stamped at or before the previous one (only another clock, or a test's, can do that): timestamp
    0, and the next read counts from the later of the two."""
    e, c = emu
    block(e, c)
    c.advance(2 * MS)
    assert block(e, c)[0] == int(2e-3 * R.FPGA_CLOCK_HZ) - 1
    assert block(e, c)[0] == 0  # no time since the previous read
    c.advance(-MS)
    assert block(e, c)[0] == 0  # earlier than it
    c.advance(2 * MS)
    assert block(e, c)[0] == int(1e-3 * R.FPGA_CLOCK_HZ) - 1


def test_board_asked_before_the_twins_start_answers_as_at_power_up(emu):
    """Found on a fresh machine: a request stamped before the twin's start (the UDP endpoint used the real monotonic
    clock, a test's fake clock started at 1000 s, the machine had been up 60 s) made respond raise
    ZeroDivisionError. It is answered as at the board's power-up (counts 0, board clock 0) and counted as what it
    is."""
    c = FakeClock()
    e = Emulator(Settings.model_validate({"emulator": {"noise_mm": 0.0, "motion": "walk"}}), clock_ns=c)
    early = e.twin.epoch_ns - 940 * 10**9  # walking: an answer for any other instant would show
    reply = e.board.respond(codec.encode_block_read(0, 2, 0, 240), early, early)
    data, trailer = codec.decode_block_response(reply, tl=2, node=0, nbytes=240)
    q = codec.quadlets_from_bytes(data)
    lay = R.BlockLayout(8, 8)
    assert [R.position_from_enc_data(q[lay.enc_data_index(ch)]) for ch in range(1, 7)] == [0] * 6
    assert q[0] == 0 and trailer.time_now == trailer.time_receive
    reply = e.board.respond(codec.encode_quadlet_read(0, 3, R.address(1, R.OFF_ENC_DATA)), early, early)
    value, _ = codec.decode_quadlet_response(reply, tl=3, node=0)
    assert R.position_from_enc_data(value) == 0
    assert e.board.stats["before_power_up"] == 2
    c.advance(300 * MS)
    assert max(abs(p) for p in positions(e, c)) > 2  # the walk moves the strings from there on
    assert e.board.board_ticks(early) == 0 and e.board.describe(early)["board_ticks"] == 0


class _Transport:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data: bytes, addr) -> None:
        self.sent.append(data)

    def is_closing(self) -> bool:
        return False


def test_board_endpoint_stamps_datagrams_with_the_emulators_clock(emu):
    """The UDP endpoint's arrival times come from the emulator's clock, the one the twin and the board run on
    (it once read time.monotonic_ns(), and with a fake clock ahead of it the twin was asked for times before
    its start -- internal errors on a machine up for less than 1000 s)."""
    e, c = emu
    ep = BoardEndpoint(e)
    tr = _Transport()
    ep.connection_made(tr)
    req = codec.encode_block_read(0, 2, 0, 240)
    ep.datagram_received(req, ("127.0.0.1", 40000))
    c.advance(2 * MS)
    ep.datagram_received(req, ("127.0.0.1", 40000))
    ts = [codec.quadlets_from_bytes(codec.decode_block_response(r, tl=2, node=0, nbytes=240)[0])[0] for r in tr.sent]
    assert ts[1] == int(2e-3 * R.FPGA_CLOCK_HZ) - 1  # exactly the fake clock's 2 ms
    e.handle_command("power_cycle", {"down_ms": 5})  # down until the emulator's clock says otherwise
    ep.datagram_received(req, ("127.0.0.1", 40000))
    c.advance(6 * MS)
    ep.datagram_received(req, ("127.0.0.1", 40000))
    assert ep.stats.down == 1 and len(tr.sent) == 3 and ep.stats.internal_errors == 0, ep.stats.last_error
    own = BoardEndpoint(e, clock_ns=lambda: c() + MS)  # an injected clock is used as given
    own.connection_made(tr)
    own.datagram_received(req, ("127.0.0.1", 40000))
    assert codec.quadlets_from_bytes(tr.sent[-1][20:260])[0] == int(1e-3 * R.FPGA_CLOCK_HZ) - 1


async def test_ticker_stamps_ticks_with_its_clock():
    got: list[int] = []
    tk = PeriodicTicker(1_000_000, lambda t, n: got.append(t), clock_ns=lambda: 42)
    tk.start()
    try:
        for _ in range(200):
            await asyncio.sleep(0.005)
            if len(got) >= 3:
                break
    finally:
        tk.stop()
    assert len(got) >= 3 and set(got) == {42}


async def test_started_emulator_endpoint_and_ticker_run_on_its_clock(emu):
    """Emulator.start wires its clock into the UDP endpoint and the ticker: over a real socket, a block read's
    timestamp is exactly the fake clock's interval."""
    e, c = emu
    host, port = await e.start("127.0.0.1", 0)
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    try:
        assert e.endpoint.clock_ns is e.clock_ns and e.ticker.clock_ns is e.clock_ns
        stamps = []
        for k in range(2):
            sock.sendto(codec.encode_block_read(0, k, 0, 240), (host, port))
            reply = await asyncio.wait_for(loop.sock_recv(sock, 2048), 5.0)
            data, _ = codec.decode_block_response(reply, tl=k, node=0, nbytes=240)
            stamps.append(codec.quadlets_from_bytes(data)[0])
            c.advance(3 * MS)
        assert stamps[1] == int(3e-3 * R.FPGA_CLOCK_HZ) - 1
        assert e.endpoint.stats.internal_errors == 0, e.endpoint.stats.last_error
    finally:
        sock.close()
        e.stop()


# ---------------------------------------------------------------- counters
def test_power_up_counters_read_zero_and_preload(emu):
    e, c = emu
    p = positions(e, c)
    assert np.all(np.abs(p) <= 1)  # noise 0.005 mm = 0.3 counts
    e.board.respond(codec.encode_quadlet_write(0, 1, R.address(1, R.OFF_ENC_LOAD), R.preload_from_position(1234)),
                    c(), c())
    assert abs(positions(e, c)[0] - 1234) <= 1
    assert qread(e, c, R.address(1, R.OFF_ENC_LOAD)) == R.preload_from_position(1234)


def test_counts_follow_true_lengths(emu):
    e, c = emu
    e.handle_command("move", {"pose": [5.0, -3.0, 2.0, 0.02, -0.01, 0.015], "speed_mm_s": 200})
    run_ms(e, c, 400)
    t = e.truth(c())
    expected = np.floor(np.array(t["raw_lengths_mm"]) * 60.0) - np.array(e.board.origin)
    assert np.all(np.abs(positions(e, c) - expected) <= 2)
    assert t["positions_exact"] == expected.astype(int).tolist()


def test_24_bit_wrap_and_sticky_overflow(emu):
    e, c = emu
    top = (1 << 23) - 30
    e.board.respond(codec.encode_quadlet_write(0, 1, R.address(1, R.OFF_ENC_LOAD), R.preload_from_position(top)),
                    c(), c())
    # lengthen string 1 by ~1 mm: the counter passes 2^23 - 1 and wraps to -2^23
    e.handle_command("move", {"pose": [-3.0, 0, 0, 0, 0, 0], "speed_mm_s": 100})
    run_ms(e, c, 300)
    lay = R.BlockLayout(8, 8)
    q = block(e, c)[lay.enc_data_index(1)]
    true_pos = e.board.positions_exact(c())[0]
    assert true_pos >= 1 << 23  # unwrapped truth is past the 24-bit range
    assert R.position_from_enc_data(q) == pytest.approx(true_pos - (1 << 24), abs=2)
    assert q & R.ENC_OVERFLOW_BIT


def test_reads_between_ticks_see_continuous_motion(emu):
    """Counts come from the state at the request's arrival, not a 1 kHz staircase."""
    e, c = emu
    e.handle_command("move", {"pose": [10.0, 0, 0, 0, 0, 0], "speed_mm_s": 100})
    run_ms(e, c, 50)
    L = []
    for _ in range(10):  # ten reads inside one millisecond
        c.advance(MS // 10)
        L.append(e.twin.lengths_now(c())[0])
    # +x shortens string 1: strictly decreasing, a new value at every read
    assert all(b < a for a, b in zip(L, L[1:], strict=False))
    exact = e.twin.raw_lengths_at(e.twin.t_s(c()))
    assert L[-1] == pytest.approx(exact[0], abs=1e-4)


def test_interpolation_matches_the_model_during_walking(emu):
    e, c = emu
    e.handle_command("motion", {"kind": "walk"})
    worst = 0.0
    for _ in range(300):
        e._on_tick(c.advance(MS), 1)
        for k in (1, 3, 7):
            t = c() + k * MS // 10
            worst = max(worst, max(abs(a - b) for a, b in zip(e.twin.lengths_now(t),
                                                                e.twin.raw_lengths_at(e.twin.t_s(t)), strict=True)))
    assert worst < 1e-3  # a count is 0.0167 mm


# ---------------------------------------------------------------- index pulses
def test_homing_gesture_passes_every_first_index_and_latches_it(emu):
    e, c = emu
    r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 60})
    assert r["ok"], r
    seen_low = np.full(6, np.inf)
    live = np.zeros(6, bool)
    lay = R.BlockLayout(8, 8)
    for _ in range(int(r["duration_s"] * 1000) + 20):
        e._on_tick(c.advance(MS), 1)
        seen_low = np.minimum(seen_low, e.twin.lengths_now(c()))
        q = block(e, c)
        live |= np.array([bool(q[lay.enc_data_index(ch)] & R.ENC_I_BIT) for ch in range(1, 7)])
    first = np.array(e.rig.encoder.first_index_mm)
    assert np.all(seen_low < first)  # every string went below its first index ...
    assert live.all()  # ... the live I level was seen high on every string ...
    st = e.handle_command("state", {})
    b = st["board"]
    assert b["latch_counter"] == [2] * 6  # ... it was crossed down and up ...
    first_counts = [row[0] for row in b["index_abs_counts"]]
    expected = [f - o for f, o in zip(first_counts, b["origin_abs_counts"], strict=True)]
    assert b["latched_positions"] == expected  # ... and the latch holds the count at the index
    for ch in range(1, 7):
        n, pos = R.fields_from_latch(qread(e, c, R.address(ch, R.OFF_LATCH)))
        assert (n, pos) == (2, expected[ch - 1])
    # homing offsets: absolute count = board count + offset
    offs = st["true_homing_offsets_counts"]
    assert [p + o for p, o in zip(expected, offs, strict=True)] == first_counts
    # back where it started
    assert np.allclose(e.twin.lengths_now(c()), e.twin.pose_raw_lengths(e.twin.pose_at(e.twin.t_s(c()))))


def test_latch_is_direction_independent_and_survives_preload(emu):
    e, c = emu
    e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 200, "hold_s": 0.0})
    run_ms(e, c, 60)  # partway down: crossed once going down
    mid = e.handle_command("state", {})["board"]
    if mid["latch_counter"][0] == 1:
        down = mid["latched_positions"][0]
        run_ms(e, c, 400)
        assert e.handle_command("state", {})["board"]["latched_positions"][0] == down
    run_ms(e, c, 400)
    before = qread(e, c, R.address(1, R.OFF_LATCH))
    e.board.respond(codec.encode_quadlet_write(0, 1, R.address(1, R.OFF_ENC_LOAD), R.preload_from_position(0)),
                    c(), c())
    assert qread(e, c, R.address(1, R.OFF_LATCH)) == before


def test_counting_direction_minus_one():
    s = Settings.model_validate({"board": {"directions": [-1, 1, 1, 1, 1, 1]}})
    c = FakeClock()
    e = Emulator(s, clock_ns=c)
    e.handle_command("move", {"pose": [4.0, 0, 0, 0, 0, 0], "speed_mm_s": 200})
    run_ms(e, c, 300)
    p = positions(e, c)
    assert p[0] > 100  # string 1 got shorter (+x): a down-counting encoder counts up
    r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 100})
    run_ms(e, c, r["duration_s"] * 1000 + 20)
    b = e.handle_command("state", {})
    assert b["board"]["latch_counter"][0] == 2
    # leg count (board x direction) + offset = absolute count of the first index
    leg_latched = -b["board"]["latched_positions"][0]
    assert leg_latched + b["true_homing_offsets_counts"][0] == b["board"]["index_abs_counts"][0][0]


# ---------------------------------------------------------------- string faults
def test_detach_collapses_the_string_and_clear_lets_it_out(emu):
    e, c = emu
    before = positions(e, c)
    assert e.handle_command("fault", {"kind": "detach", "leg": 2})["ok"]
    run_ms(e, c, 200)
    t = e.truth(c())
    assert t["raw_lengths_mm"][2] == pytest.approx(0.5) and t["detached"] == [2]
    after = positions(e, c)
    assert after[2] < before[2] - 30 * 60  # collapsed by tens of mm
    assert np.all(np.abs(after[[0, 1, 3, 4, 5]] - before[[0, 1, 3, 4, 5]]) <= 2)
    e.handle_command("fault", {"kind": "clear", "what": "detach"})
    run_ms(e, c, 1000)
    assert np.all(np.abs(positions(e, c) - before) <= 2)


def test_glitch_spikes_and_slips(emu):
    e, c = emu
    base = positions(e, c)
    e.handle_command("fault", {"kind": "glitch", "leg": 1, "jump_counts": 500, "probability": 0.5})
    jumps = [abs(positions(e, c)[1] - base[1]) for _ in range(200)]
    assert 50 < sum(j >= 499 for j in jumps) < 150 and all(j <= 502 for j in jumps)
    e.handle_command("fault", {"kind": "clear", "what": "glitch"})
    assert abs(positions(e, c)[1] - base[1]) <= 2
    e.handle_command("fault", {"kind": "glitch", "legs": [4], "jump_counts": -300, "persistent": True})
    assert abs(positions(e, c)[4] - base[4] + 300) <= 2  # the count jumped by -300 and stays there


# ---------------------------------------------------------------- malformed input
@settings(derandomize=True, max_examples=300, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(min_size=0, max_size=300))
def test_random_datagrams_never_raise(emu, data):
    e, c = emu
    before = e.board.stats.get("malformed", 0)
    try:
        codec.decode_request(data)
        valid = True
    except codec.CodecError:
        valid = False
    e.board.respond(data, c(), c())  # must not raise
    assert e.board.stats.get("malformed", 0) == before + (0 if valid else 1)


def test_malformed_count_is_in_the_trailer(emu):
    e, c = emu
    for junk in (b"", b"\x00" * 17, b"\xff" * 22, codec.encode_quadlet_read(0, 1, 0)[:-1]):
        assert e.board.respond(junk, c(), c()) is None
    t = codec.Trailer.decode(e.board.respond(codec.encode_quadlet_read(0, 1, 0), c(), c()), 20)
    assert t.error_count == 4


# ---------------------------------------------------------------- reply faults
def test_reply_faults_each_as_what_it_is():
    reply = codec.encode_block_response(0, 7, bytes(240), codec.Trailer(flags=0x10))
    f = ReplyFaults(seed=1)
    f.set("drop", {"fraction": 0.3})
    sent = sum(len(f.apply(reply)) for _ in range(2000))
    assert 1250 < sent < 1550
    f.clear()
    f.set("drop", {"notify": True})
    [(_, notice)] = f.apply(reply)
    with pytest.raises(codec.DroppedReply):
        codec.decode_block_response(notice, tl=7, node=0, nbytes=240)
    f.clear()
    for mode in ("header", "truncate"):
        f.set("corrupt", {"mode": mode})
        for _ in range(50):
            [(_, bad)] = f.apply(reply)
            with pytest.raises(codec.CodecError):
                codec.decode_block_response(bad, tl=7, node=0, nbytes=240)
    f.set("corrupt", {"mode": "payload"})
    [(_, bad)] = f.apply(reply)
    data, _ = codec.decode_block_response(bad, tl=7, node=0, nbytes=240)  # undetectable by design
    assert data != bytes(240)
    f.clear()
    f.set("duplicate", {})
    assert [d for _, d in f.apply(reply)] == [reply, reply]
    f.clear()
    f.set("delay", {"delay_ms": 40, "jitter_ms": 10})
    [(delay, same)] = f.apply(reply)
    assert same == reply and 0.040 <= delay <= 0.050
    f.set("silent", {})
    assert f.apply(reply) == []
    f.clear()
    assert f.apply(reply) == [(0.0, reply)]


def test_fault_parameter_errors_say_what_was_wrong(emu):
    e, _ = emu
    r = e.handle_command("fault", {"kind": "drop", "fraction": 2})
    assert not r["ok"] and "fraction" in r["error"] and "2" in r["error"]
    r = e.handle_command("fault", {"kind": "detach"})
    assert not r["ok"] and "leg" in r["error"]
    r = e.handle_command("fault", {"kind": "melt"})
    assert not r["ok"] and "melt" in r["error"]
    r = e.handle_command("nosuch", {})
    assert not r["ok"] and "commands" in r["error"]


def test_power_cycle_restarts_counters_at_zero(emu):
    e, c = emu
    e.handle_command("move", {"pose": [6.0, 2.0, 0, 0, 0, 0], "speed_mm_s": 200})
    run_ms(e, c, 300)
    assert np.abs(positions(e, c)).max() > 60
    e.handle_command("power_cycle", {})
    assert np.abs(positions(e, c)).max() <= 1
    assert math.isclose(qread(e, c, R.address(0, R.REG_IP_ADDR)), 0x7F000001)
