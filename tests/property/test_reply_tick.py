"""The one compiled call from a reply's bytes to the sample's (core/reply_tick.py) against the two-call path.

Two worlds, each a board client, an Acquisition and the core's board link, are fed the same scripted ticks; one
reads through the core's two-call path (``read_block_now`` then ``sample_from_block``), the other through the one
call (``OneCall``), both by the core's own ``Core._read_and_put``. After every tick the published bytes, the
reading, the client's state (counters, unwrap state, timestamp window, sentinel, board ticks, last reading) and
the acquisition's (workspaces, homing offsets, last sample) must be identical. The ticks cover every flag path:
ordinary motion, length jumps, board timeouts and errors, replies after the timeout (stale), replies read late,
late ticks, ruled-out timestamps, sentinel glitches and a lost sentinel, zero-jump resets, re-homing. Hypothesis,
derandomized; the clocks are scripted (the same in both worlds).
"""

from __future__ import annotations

import struct
import types

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

from stringpose.config import designed_geometry
from stringpose.core import reply_tick, runtime
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits, flags_valid
from stringpose.core.board_link import BoardLink
from stringpose.core.pacer import Tick
from stringpose.core.runtime import Core, CoreOptions
from stringpose.fpga import client as client_mod
from stringpose.fpga import codec
from stringpose.fpga import registers as reg
from stringpose.fpga.client import BoardClient
from stringpose.fpga.reset_detect import S_ARMED, S_MARKER, S_OFFSET
from stringpose.fpga.types import BlockRead, ReadFailure
from stringpose.kinematics.ik import lengths_from_pose
from stringpose_client.messages import Flags

HEADER = codec.BRESPONSE_HEADER
N = 6
PERIOD_NS = 1_000_000
STALE_NS = 600_000
MARKER = 123_457
LAYOUT = reg.BlockLayout(*reg.motors_encoders_from_hardware(reg.HW_DQLA))
ENC_OFFS = np.array([HEADER + 4 * LAYOUT.enc_data_index(c) for c in range(1, N + 1)], np.int64)
SENTINEL_OFF = HEADER + 4 * LAYOUT.enc_data_index(8)
GEOMETRY = designed_geometry()
OFFSETS = [-6000] * N  # (the counts then sit far from the power-up value 0: a zero jump is a reset)


class Clock:
    """The scripted clocks of both worlds (monotonic and wall, ns)."""

    def __init__(self) -> None:
        self.mono = 10_000_000_000

    def monotonic_ns(self) -> int:
        return self.mono

    def time_ns(self) -> int:
        return self.mono + 1_700_000_000_000_000_000

    def monotonic(self) -> float:
        return self.mono * 1e-9


def _block() -> BlockRead:
    return BlockRead(counts=np.zeros(N, np.int64), index_live=np.zeros(N, bool), enc_overflow=np.zeros(N, bool))


class World:
    """A board client (scripted replies, no socket), an Acquisition, the core's link, read as the core does."""

    def __init__(self, one_call: bool, clock: Clock) -> None:
        self.clock = clock
        c = self.client = BoardClient(timeout_ms=0.6, retries=0, reset_silence_ms=1e9)  # (no re-identify task)
        c._identified = True
        c._transport._sock = object()  # "open": nothing is ever sent (attempts_now is scripted)
        b = c._boards[0]
        b.enc_legs, b.enc_offs = np.arange(N, dtype=np.int64), ENC_OFFS.copy()
        b.sentinel.channel = 8
        b.sentinel.a[S_OFFSET], b.sentinel.a[S_ARMED], b.sentinel.a[S_MARKER] = SENTINEL_OFF, 1, MARKER
        self.script: tuple | None = None
        c._reader.attempts_now = self._attempts
        self.acq = Acquisition(ActiveCalibration.from_geometry("designed", GEOMETRY), Limits(), OFFSETS, PERIOD_NS)
        self.acq.board_identified = True
        self.link = BoardLink(c, self.acq, CoreOptions(), PERIOD_NS)  # on_reset: clears the homing offsets
        self.put: list[bytes] = []
        self.flags: list[int] = []  # each tick's sample's
        core = self.core = types.SimpleNamespace(
            acq=self.acq,
            _block=_block(),
            _read_now=c.read_block_now,
            stale_reply_ns=STALE_NS,
            link=self.link,
            telemetry=types.SimpleNamespace(stale_reply=lambda: None),
            _put=self.put.append,
            _one_call=reply_tick.OneCall(c, self.acq) if one_call else None,
        )
        core._two_call_sample = types.MethodType(Core._two_call_sample, core)

    def _attempts(self, boards, timeout_ns, retries):
        """The scripted wait: the request counted and dated as attempts_now does, then the reply or the failure."""
        w = boards[0].window
        w.sends += 1
        w.last_send_ns = self.clock.mono
        reply, failure, read_at = self.script
        self.clock.mono = read_at  # the thread reads the reply at read_at
        return ([reply], None, 1) if failure is None else (None, failure, 1)

    def tick(self, tick: Tick, script: tuple) -> tuple:
        self.script = script
        block, payload, *_ = Core._read_and_put(self.core, tick)
        return block, payload

    def state(self) -> dict:
        c, rd, acq = self.client, self.client._reader, self.acq
        b = c._boards[0]
        last = acq.last
        return {
            "stats": c.stats,
            "unwrap": rd.unwrap.state.tolist(),
            "window": b.window.a.tolist(),
            "sentinel": b.sentinel.a.tolist(),
            "board_ticks": rd.board_ticks,
            "last": rd.last.counts.tolist(),
            "wi": acq.wi.tolist(),
            "wf": acq.wf.tobytes(),
            "offsets": None if acq.offsets_counts is None else acq.offsets_counts.tolist(),
            "homing_lost": self.link.homing_lost_reason,
            "acq_last": (
                last.seq,
                last.payload,
                last.flags,
                last.valid,
                list(last.counts),
                last.counts_seq,
                last.board_ticks,
                last.t_ns,
                last.t_mono_ns,
                bool(last.fk_ns),
            ),
        }


def _reading(block: BlockRead) -> tuple:
    return (
        block.ok,
        block.error,
        block.counts.tolist(),
        block.index_live.tolist(),
        block.board_ticks,
        block.t_ns,
        block.t_mono_ns,
        block.reset,
        block.sentinel_lost,
        block.status,
        block.digital_word,
        block.timestamp_ticks,
    )


def _reply(pos, ts: int, sentinel: int, digin: int) -> bytes:
    q = [0] * 60
    q[0] = ts & 0xFFFFFFFF
    q[1] = 0x8000_0000
    q[LAYOUT.DIGIN] = digin
    for leg in range(N):
        q[(ENC_OFFS[leg] - HEADER) // 4] = (int(pos[leg]) + reg.ENC_MIDRANGE) & reg.ENC_COUNT_MASK
    q[(SENTINEL_OFF - HEADER) // 4] = (sentinel + reg.ENC_MIDRANGE) & reg.ENC_COUNT_MASK
    return bytes(HEADER) + struct.pack(">60I", *q) + bytes(12)


def _counts(pose) -> np.ndarray:
    """The board counts of the helmet at ``pose`` (designed geometry, homed with OFFSETS)."""
    lengths = lengths_from_pose(np.asarray(pose, float), GEOMETRY)
    return np.round((lengths - GEOMETRY.dl_mm) * 60.0 - 0.5).astype(np.int64) - np.array(OFFSETS)


_KINDS = ["move"] * 8 + [
    "jump",
    "timeout",
    "error",
    "stale",
    "read_late",
    "late_tick",
    "missed",
    "bad_ts",
    "sentinel_bad",
    "zero",
    "rehome",
]
_event = st.tuples(
    st.sampled_from(_KINDS), st.lists(st.floats(-0.08, 0.08), min_size=6, max_size=6), st.integers(0, 2**32 - 1)
)


def _script(kind: str, t_send: int, t_prev: int, pos, digin: int) -> tuple:
    """One tick's scripted read -> (reply or None, failure or None, when the thread reads it)."""
    if kind == "timeout":
        return None, ReadFailure.TIMEOUT, t_send + 600_000
    if kind == "error":
        return None, ReadFailure.MALFORMED, t_send + 90_000
    t_reply = t_send + (STALE_NS + 200_000 if kind == "stale" else 120_000)
    read_at = t_send + STALE_NS + 300_000 if kind == "read_late" else t_reply + 7_000
    ts = 0xFFFF_FF00 if kind == "bad_ts" else int(round((t_send - t_prev) * reg.FPGA_CLOCK_HZ * 1e-9)) - 1
    sentinel = MARKER + 77 if kind == "sentinel_bad" else MARKER
    return (_reply(pos, ts, sentinel, digin), t_reply + 1_700_000_000_000_000_000, t_reply), None, read_at


def _patched_clocks(clock: Clock):
    fake = types.SimpleNamespace(
        monotonic_ns=clock.monotonic_ns,
        time_ns=clock.time_ns,
        monotonic=clock.monotonic,
        perf_counter_ns=__import__("time").perf_counter_ns,
    )
    saved = [(m, m.time) for m in (runtime, reply_tick, client_mod)]
    for m, _ in saved:
        m.time = fake
    return saved


@settings(derandomize=True, max_examples=40, deadline=None)
@given(events=st.lists(_event, min_size=4, max_size=40))
def test_one_call_is_the_two_call_path_byte_for_byte(events):
    clock = Clock()
    saved = _patched_clocks(clock)
    try:
        _run_both(events, clock, event)
    finally:
        for m, t in saved:
            m.time = t


def _run_both(events, clock: Clock, record=None) -> World:
    """Both worlds through ``events`` (kind, pose step, DIGIN), compared after every tick -> the one-call world."""
    two, one = World(False, clock), World(True, clock)
    pose = np.zeros(6)
    t_prev = clock.mono - PERIOD_NS
    for k, (kind, step, digin) in enumerate(events):
        if record is not None:
            record(kind)
        pose = np.clip(pose + np.array(step) * [1, 1, 1, 0.01, 0.01, 0.01], -5, 5)
        pos = _counts(pose)
        if kind == "jump":
            pos[k % N] += 400
        if kind == "zero":
            pos = np.array([(k + i) % 3 - 1 for i in range(N)], np.int64)
        if kind == "rehome":
            for w in (two, one):
                w.acq.set_offsets(OFFSETS)
                w.client._boards[0].sentinel.arm(MARKER)
                w.link.homing_restored()
        t_send = 10_000_000_000 + (k + 1) * PERIOD_NS
        woke = t_send + (700_000 if kind == "late_tick" else 20_000)
        tick = Tick(k, t_send, woke, 2 if kind == "missed" else 0)
        script = _script(kind, t_send, t_prev, pos, digin)
        got = []
        for w in (two, one):
            clock.mono = t_send
            block, payload = w.tick(tick, script)
            got.append((payload, _reading(block), w.state()))
        assert got[1][0] == got[0][0], f"tick {k} ({kind}): the sample's bytes differ"
        assert got[1][1] == got[0][1], f"tick {k} ({kind}): the reading differs"
        assert got[1][2] == got[0][2], f"tick {k} ({kind}): the state differs"
        t_prev = t_send
        one.flags.append(one.acq.last.flags)
    return one


def test_the_one_call_builds_ordinary_replies_and_leaves_the_rest_to_two_calls():
    """A fixed run through every path, compared as above: ordinary replies go through the one call; a ruled-out
    timestamp, a sentinel's first mismatch, a lost sentinel and a zero-jump reset through two (the reset's homing
    offsets cleared before its sample); every flag path is seen."""
    kinds = (
        ["move"] * 5 + ["jump", "move", "timeout", "move", "error", "move", "stale", "move"] + ["timeout"] * 6
        + ["move"] * 4 + ["read_late", "late_tick", "missed", "move", "bad_ts", "move", "sentinel_bad", "move"]
        + ["move", "sentinel_bad", "sentinel_bad", "move", "rehome", "move", "move", "move", "zero", "move"]
        + ["rehome"] + ["move"] * 5
    )  # fmt: skip
    clock = Clock()
    saved = _patched_clocks(clock)
    try:
        one = _run_both([(k, [0.01] * 6, 5) for k in kinds], clock)
    finally:
        for m, t in saved:
            m.time = t
    seen = 0
    for f in one.flags:
        seen |= f
    for flag in (
        Flags.LENGTH_JUMP,
        Flags.BOARD_TIMEOUT,
        Flags.BOARD_ERROR,
        Flags.LATE,
        Flags.NOT_HOMED,
        Flags.AFTER_GAP,
    ):
        assert seen & int(flag), flag
    assert any(flags_valid(f) for f in one.flags)
    oc = one.core._one_call
    assert oc.calls >= 15 and oc.two_calls >= 5, (oc.calls, oc.two_calls)
    stats = one.client.stats
    assert stats["bad_timestamps"] == 1 and stats["sentinel_glitches"] == 1 and stats["resets"] == 2, stats
