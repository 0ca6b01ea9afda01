"""The emulated board's compiled reply path against its Python specification, byte for byte.

Two emulators built alike (settings, seed, a fake clock each), one answering every read with the Python
specification (``BoardReplies.compiled = False``), the other with the compiled path wherever it may: the same
seeded sequence of requests, ticks and commands goes to both -- real-time block reads of several sizes and
labels, quadlet reads, preloads (one to the top of the 24-bit range, so a counter overflows), reads between ticks
and after the tick stalls (stale knots), homing gestures, detach, slips, count glitches, power cycles, motion
changes, a string moving on its own, digital outputs, on six strings and on eight -- and every reply, the board's counters and its state must be identical. A counting
wrapper around the kernel shows the compiled path answered most block reads, so the comparison cannot pass by
never running it.
"""

from __future__ import annotations

import random

import pytest

from stringpose.config import REPO_ROOT, Settings
from stringpose.emulator import board_reply
from stringpose.emulator.app import Emulator
from stringpose.fpga import codec
from stringpose.fpga import registers as R

MS = 1_000_000
T0 = 10**12


class FakeClock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> int:
        return self.t


EIGHT_STRINGS = str(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")


def _settings(n_strings: int) -> Settings:
    if n_strings == 6:
        return Settings()
    return Settings.model_validate({
        "rig": {"designed_geometry": EIGHT_STRINGS,
                "encoder": {"first_index_mm": [12.0, 13.5, 11.25, 14.0, 12.75, 13.0, 12.5, 13.25]}},
        "board": {"channels": list(range(1, 9)), "directions": [1] * 8},
        "emulator": {"true_geometry": EIGHT_STRINGS},
    })  # fmt: skip


def _pair(seed: int, n_strings: int = 6) -> tuple[Emulator, Emulator, FakeClock, FakeClock]:
    ca, cb = FakeClock(), FakeClock()
    spec = Emulator(_settings(n_strings), seed=seed, clock_ns=ca)
    fast = Emulator(_settings(n_strings), seed=seed, clock_ns=cb)
    spec.board.replies.compiled = False
    return spec, fast, ca, cb


COMMANDS = [
    ("gesture", {"kind": "homing", "speed_mm_s": 60}),
    ("fault", {"kind": "detach", "leg": 2, "speed_mm_s": 300}),
    ("fault", {"kind": "clear", "what": "detach"}),
    ("fault", {"kind": "glitch", "legs": [1, 4], "jump_counts": 300, "persistent": True}),
    ("fault", {"kind": "glitch", "legs": [0], "jump_counts": 400, "probability": 0.3}),
    ("fault", {"kind": "clear", "what": "glitch"}),
    ("fault", {"kind": "drift", "leg": 1, "speed_mm_s": 2.5}),
    ("fault", {"kind": "drift", "leg": 7, "speed_mm_s": -4.0}),  # string 8: refused alike on a six-string rig
    ("fault", {"kind": "detach", "leg": 6, "speed_mm_s": 300}),
    ("fault", {"kind": "clear", "what": "drift"}),
    ("power_cycle", {}),
    ("motion", {"kind": "walk"}),
    ("motion", {"kind": "hold"}),
    ("move", {"pose": [4.0, -2.0, 1.0, 0.02, -0.01, 0.01], "speed_mm_s": 150}),
]


def _requests(rng: random.Random) -> list[bytes]:
    tl = rng.randrange(64)
    ch = rng.randrange(1, 9)
    return [
        codec.encode_block_read(0, tl, 0, 240),
        codec.encode_block_read(0, tl, 0, rng.choice((4, 16, 64, 100, 236))),
        codec.encode_block_read(R.NODE_BROADCAST, tl, 0, 240, noforward=False),
        codec.encode_quadlet_read(0, tl, R.address(ch, R.OFF_ENC_DATA)),
        codec.encode_quadlet_read(0, tl, R.address(ch, R.OFF_LATCH)),
        codec.encode_quadlet_write(
            0, tl, R.address(ch, R.OFF_ENC_LOAD), R.preload_from_position(rng.choice((0, 1234, -5000, (1 << 23) - 20)))
        ),
        codec.encode_quadlet_write(
            0, tl, R.address(0, R.REG_DOUT), R.dout_write_value(rng.randrange(4), rng.random() < 0.5)
        ),
        codec.encode_block_read(0, tl, 0, 248),  # past the 60 quadlets: the specification's other path
    ]


def _scenario(seed: int, steps: int) -> list[tuple]:
    """A seeded sequence of (advance ns, what) -- a recording both emulators replay."""
    rng = random.Random(seed)
    out: list[tuple] = []
    clear_glitch_at = -1
    for k in range(steps):
        if k == clear_glitch_at:  # count glitches (answered by the specification alone) last a few dozen steps
            out.append((0, "command", ("fault", {"kind": "clear", "what": "glitch"})))
        r = rng.random()
        if r < 0.55:
            out.append((rng.randrange(0, MS // 3), "read", codec.encode_block_read(0, rng.randrange(64), 0, 240)))
        elif r < 0.8:
            out.append((rng.randrange(0, MS), "tick", None))
        elif r < 0.93:
            reqs = _requests(rng)
            weights = (4, 2, 2, 2, 1, 1, 1, 1)
            out.append((rng.randrange(0, MS // 2), "read", rng.choices(reqs, weights)[0]))
        elif r < 0.98:
            cmd = COMMANDS[rng.randrange(len(COMMANDS))]
            if cmd[1].get("probability"):
                clear_glitch_at = k + 40
            out.append((rng.randrange(0, 3 * MS), "command", cmd))
        else:
            out.append((rng.randrange(4 * MS, 9 * MS), "read", codec.encode_block_read(0, 5, 0, 240)))  # stalled
    return out


@pytest.mark.parametrize(("seed", "n_strings"), [(1, 6), (2, 6), (3, 6), (4, 6), (5, 8), (6, 8)])
def test_compiled_replies_equal_the_specification(seed, n_strings, monkeypatch):
    calls = {"n": 0, "answered": 0}
    kernel = board_reply._fill_reply

    def counting(*args):
        calls["n"] += 1
        r = kernel(*args)
        calls["answered"] += r >= 0
        return r

    monkeypatch.setattr(board_reply, "_fill_reply", counting)
    spec, fast, ca, cb = _pair(seed, n_strings)
    block_reads = 0
    for dt, what, arg in _scenario(seed, 3000):
        ca.t += dt
        cb.t = ca.t
        if what == "tick":
            spec._on_tick(ca.t, 1)
            fast._on_tick(cb.t, 1)
        elif what == "command":
            verb, payload = arg
            assert spec.handle_command(verb, dict(payload)) == fast.handle_command(verb, dict(payload))
        else:
            arrival = ca.t - dt // 4
            a = spec.board.respond(arg, ca.t, arrival)
            b = fast.board.respond(arg, cb.t, arrival)
            assert a == b, (what, arg.hex())
            block_reads += a is not None and len(a) == 272
    t = ca.t
    assert spec.board.describe(t) == fast.board.describe(t)
    assert spec.truth(t)["positions_exact"] == fast.truth(t)["positions_exact"]
    assert spec.board.stats == fast.board.stats
    assert spec.board.encoders._noise_i == fast.board.encoders._noise_i
    # the compiled path ran and answered most real-time reads; it declined some (stale knots after a stall)
    assert calls["answered"] >= 0.5 * block_reads, (calls, block_reads)
    assert calls["n"] > calls["answered"], calls


def test_an_overflowing_counter_is_answered_by_the_specification_then_compiled():
    """A counter pushed past the 24-bit range: the read that sets the sticky overflow bit goes to the
    specification, the reads after it (bit already set) to the compiled path -- the same bytes throughout."""
    spec, fast, ca, cb = _pair(5)
    top = R.preload_from_position((1 << 23) - 30)
    for e, c in ((spec, ca), (fast, cb)):
        e.board.respond(codec.encode_quadlet_write(0, 1, R.address(1, R.OFF_ENC_LOAD), top), c(), c())
        e.handle_command("move", {"pose": [-3.0, 0, 0, 0, 0, 0], "speed_mm_s": 100})
    req = codec.encode_block_read(0, 7, 0, 240)
    seen_overflow = False
    for _ in range(400):
        ca.t += MS
        cb.t = ca.t
        spec._on_tick(ca.t, 1)
        fast._on_tick(cb.t, 1)
        a, b = spec.board.respond(req, ca.t, ca.t), fast.board.respond(req, cb.t, cb.t)
        assert a == b
        seen_overflow = seen_overflow or fast.board.overflow[0]
    assert seen_overflow and spec.board.overflow == fast.board.overflow


async def test_the_endpoint_reads_its_socket_with_the_kernels_receive_stamps():
    """The started emulator reads its socket itself, each datagram with its receive stamp as ancillary data: a
    request left waiting 5 ms while the loop was busy is known to have arrived 5 ms before it was handled."""
    import asyncio
    import select
    import socket
    import time

    clock = FakeClock()
    e = Emulator(Settings(), seed=1, clock_ns=clock)
    host, port = await e.start("127.0.0.1", 0)
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    try:
        assert e.endpoint.arrivals.max_delay_ns == 0
        # one exchange first: the kernel switches datagram stamping on a moment after the first socket asks for it
        # (deferred work); a datagram received before that is stamped when it is read, not when it arrived
        sock.sendto(codec.encode_block_read(0, 2, 0, 240), (host, port))
        codec.check_block_response(await asyncio.wait_for(loop.sock_recv(sock, 2048), 5.0), tl=2, node=0, nbytes=240)
        await asyncio.sleep(0.05)
        assert e.endpoint.arrivals.late == 0
        sock.sendto(codec.encode_block_read(0, 3, 0, 240), (host, port))
        # the loop is busy: first until the datagram is in the emulator's socket (on a loaded host loopback delivery
        # itself can lag the send by milliseconds, and the stamp is taken on delivery), then 5 ms more
        assert select.select([e.endpoint._sock], [], [], 5.0)[0], "the datagram never reached the emulator's socket"
        time.sleep(0.005)
        reply = await asyncio.wait_for(loop.sock_recv(sock, 2048), 5.0)
        codec.check_block_response(reply, tl=3, node=0, nbytes=240)
        assert e.endpoint.arrivals.max_delay_ns >= 5_000_000 and e.endpoint.arrivals.late == 1
        st = e.endpoint.stats
        assert (st.datagrams, st.replies, st.sent, st.internal_errors) == (2, 2, 2, 0), st.last_error
    finally:
        sock.close()
        e.stop()


def test_a_reply_the_socket_refuses_is_counted_not_lost_silently():
    from stringpose.emulator.app import BoardEndpoint

    class Full:
        def sendto(self, data, addr):
            raise BlockingIOError(11, "Resource temporarily unavailable")

        def is_closing(self):
            return False

    e = Emulator(Settings(), seed=1, clock_ns=FakeClock())
    ep = BoardEndpoint(e)
    ep.connection_made(Full())
    ep.datagram_received(codec.encode_block_read(0, 1, 0, 240), ("127.0.0.1", 40000))
    st = ep.stats
    assert (st.datagrams, st.replies, st.sent, st.socket_errors, st.internal_errors) == (1, 1, 0, 1, 0)
    assert "BlockingIOError" in st.last_error
