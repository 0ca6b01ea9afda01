"""The compiled block decode and unwrap (fpga/block_kernel.py) against their plain-Python references.

``decode_into`` must read a block reply exactly as ``fpga.decode.decode_block`` does, and ``CountUnwrapper`` (the
compiled update the client uses) must give exactly what ``ReferenceUnwrapper`` (the specification) gives, over
random sequences of slow motion, 24-bit wraps, one-read glitches (bit 23 flips), persistent jumps, returns to the
power-up value (resets), preloads and restarts. Hypothesis, derandomized.
"""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st

from stringpose.fpga import block_kernel as bk
from stringpose.fpga import codec
from stringpose.fpga import registers as reg
from stringpose.fpga.decode import decode_block
from stringpose.fpga.reset_detect import RESET_ZERO_TOL, at_power_up
from stringpose.fpga.unwrap import CountUnwrapper, ReferenceUnwrapper

HEADER = codec.BRESPONSE_HEADER
N = 6


@settings(derandomize=True, max_examples=300, deadline=None)
@given(quadlets=st.lists(st.integers(0, 2**32 - 1), min_size=60, max_size=60),
       channels=st.permutations(range(1, 9)), sentinel=st.booleans())
def test_decode_into_reads_what_decode_block_reads(quadlets, channels, sentinel):
    layout = reg.BlockLayout(*reg.motors_encoders_from_hardware(reg.HW_DQLA))
    data = bytes(HEADER) + struct.pack(">60I", *quadlets) + bytes(12)
    enc = [(leg, HEADER + 4 * layout.enc_data_index(channels[leg])) for leg in range(N)]
    s_off = HEADER + 4 * layout.enc_data_index(channels[7]) if sentinel else 0
    pos_ref, live_ref, over_ref = [0] * N, np.zeros(N, bool), np.zeros(N, bool)
    want = decode_block(data, enc, s_off, pos_ref, live_ref, over_ref)
    pos, live, over = np.zeros(N, np.int64), np.zeros(N, bool), np.zeros(N, bool)
    got = bk.decode_into(np.frombuffer(data, np.uint8), np.array([e[0] for e in enc], np.int64),
                         np.array([e[1] for e in enc], np.int64), s_off, HEADER, pos, live, over)
    assert tuple(int(x) for x in got) == want
    assert pos.tolist() == pos_ref and live.tolist() == live_ref.tolist() and over.tolist() == over_ref.tolist()


_step = st.one_of(
    st.integers(-300, 300),  # motion within a read
    # jumps: a bit-23 flip, slips, a big glitch
    st.sampled_from([1 << 23, -(1 << 23), 5000, -5000, 1 << 22]),
    # both sides of the jump threshold, whatever max_step_counts the test drew (resolved in the test)
    st.sampled_from(["at+", "at-", "over+", "over-"]),
)
_EDGE = {"at+": 0, "at-": 0, "over+": 1, "over-": 1}
_event = st.one_of(
    st.tuples(st.just("read"), st.lists(_step, min_size=N, max_size=N), st.booleans()),  # (steps, one-read only)
    st.tuples(st.just("reset"), st.lists(st.integers(-RESET_ZERO_TOL, RESET_ZERO_TOL), min_size=N, max_size=N),
              st.just(False)),  # every counter back at power-up
    st.tuples(st.just("preload"), st.integers(0, N - 1), st.integers(-(1 << 22), 1 << 22)),
    st.tuples(st.just("forget"), st.lists(st.integers(0, N - 1), max_size=3), st.just(False)),
)


@settings(derandomize=True, max_examples=400, deadline=None)
@given(start=st.lists(st.integers(-(1 << 23), (1 << 23) - 1), min_size=N, max_size=N),
       directions=st.lists(st.sampled_from([1, -1]), min_size=N, max_size=N),
       legs_first=st.integers(1, N), events=st.lists(_event, min_size=1, max_size=60),
       max_step=st.sampled_from([1, 300, 2000, 1 << 20, (1 << 23) - 1]))  # BoardClient(max_step_counts=...)
def test_compiled_unwrap_is_the_reference(start, directions, legs_first, events, max_step):
    ref = ReferenceUnwrapper(directions, max_step)
    fast = CountUnwrapper(directions, max_step, RESET_ZERO_TOL)

    def step(x):
        if isinstance(x, int):
            return x
        d = max_step + _EDGE[x]
        return d if x.endswith("+") else -d

    # two "boards": legs [0, legs_first) and [legs_first, 6), read one after the other like the client does
    boards = [list(range(legs_first)), list(range(legs_first, N))]
    boards = [b for b in boards if b]
    raw = list(start)
    seq = 0
    wrap = lambda p: ((p + (1 << 23)) & 0xFFFFFF) - (1 << 23)  # noqa: E731
    for kind, a, b in events:
        if kind == "preload":
            seq += 1
            ref.preloaded(a, seq)
            fast.preloaded(a, seq)
            raw[a] = b
            continue
        if kind == "forget":
            ref.forget(a)
            fast.forget(a)
            continue
        shown = list(raw)
        if kind == "reset":
            shown = raw = list(a)
        elif b:  # a one-read glitch: shown once, the counters do not move
            shown = [wrap(r + step(s)) for r, s in zip(raw, a, strict=True)]
        else:
            raw = shown = [wrap(r + step(s)) for r, s in zip(raw, a, strict=True)]
        seq += 1
        pos = np.array(shown, np.int64)
        for legs in boards:
            n_ref = ref.update(legs, shown, seq, at_power_up)
            reset_ref = n_ref > 0 and at_power_up(legs, shown)
            n_fast = fast.update(np.array(legs, np.int64), pos, seq)
            assert (n_fast, bool(fast.reset) if n_fast else False) == (n_ref, reset_ref)
        assert fast.out.tolist() == ref.out, (kind, a, b)
        for leg in range(N):
            assert fast.unwrap_near(leg, shown[leg] + 7) == ref.unwrap_near(leg, shown[leg] + 7)


# ---------------------------------------------------------------- the whole reply: apply_reply against its parts
_MARKER = (1 << 21) + 12345


def _reference_apply(data, enc, s_off, window, sentinel, check, t_mono_ns, ref, legs, seq, pos, live, over):
    """The client's order in plain Python: decode_block, TimestampWindow.plausible, Sentinel.check, the unwrap."""
    ts, status, got = decode_block(data, enc, s_off if sentinel.marker is not None else 0, pos, live, over)
    if not window.plausible(ts, t_mono_ns, check):
        return bk.A_BAD_TIMESTAMP, ts, status, 0, False
    verdict = sentinel.check(got) if sentinel.marker is not None else 0
    if verdict == bk.A_DISCARD:
        return verdict, ts, status, 0, False
    if verdict == bk.A_LOST:
        ref.forget(legs)
    n = ref.update(legs, pos, seq, at_power_up)
    return verdict, ts, status, n, n > 0 and at_power_up(legs, pos)


_reply = st.tuples(
    st.lists(st.integers(-2500, 2500), min_size=N, max_size=N),  # steps (beyond max_step 2000: jumps)
    st.sampled_from(["marker", "marker", "marker", "other", "zero"]),  # what the sentinel channel reads
    st.one_of(st.just(None), st.integers(0, 2**32 - 1)),  # the timestamp: as the host clock says, or anything
    st.integers(0, 400_000),  # round trip (ns)
    st.booleans(),  # a reset: every counter back at power-up
)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(replies=st.lists(_reply, min_size=1, max_size=40), check=st.booleans(), armed=st.booleans(),
       channels=st.permutations(range(1, 9)), start=st.lists(st.integers(-(1 << 22), 1 << 22), min_size=N,
                                                             max_size=N))
def test_apply_reply_is_the_python_order_of_its_parts(replies, check, armed, channels, start):
    from stringpose.fpga.reset_detect import Sentinel, TimestampWindow

    layout = reg.BlockLayout(*reg.motors_encoders_from_hardware(reg.HW_DQLA))
    enc = [(leg, HEADER + 4 * layout.enc_data_index(channels[leg])) for leg in range(N)]
    s_off = HEADER + 4 * layout.enc_data_index(channels[7])
    legs = list(range(N))
    legs_a = np.array(legs, np.int64)
    offs = np.array([o for _, o in enc], np.int64)
    w_ref, w_fast = TimestampWindow(), TimestampWindow()
    s_ref, s_fast = Sentinel(), Sentinel()
    for s in (s_ref, s_fast):
        s.offset = s_off
        s.arm(_MARKER if armed else None)
    ref = ReferenceUnwrapper([1] * N, 2000)
    fast = CountUnwrapper([1] * N, 2000, RESET_ZERO_TOL)
    raw = list(start)
    t = 1_000_000_000
    for seq, (steps, sent, ts_given, rtt, reset) in enumerate(replies, 1):
        raw = [0] * N if reset else [((r + s + (1 << 23)) & 0xFFFFFF) - (1 << 23) for r, s in zip(raw, steps,
                                                                                                     strict=True)]
        quadlets = [0] * 60
        for leg, off in enc:
            quadlets[(off - HEADER) // 4] = (raw[leg] + (1 << 23)) & 0xFFFFFF
        sval = {"marker": _MARKER, "other": -_MARKER, "zero": 0}[sent]
        quadlets[(s_off - HEADER) // 4] = (sval + (1 << 23)) & 0xFFFFFF
        t_send = t
        t_recv = t + rtt
        quadlets[0] = ts_given if ts_given is not None else int(1e6 / (1e9 / reg.FPGA_CLOCK_HZ)) - 1
        data = bytes(HEADER) + struct.pack(">60I", *quadlets) + bytes(12)
        for w in (w_ref, w_fast):
            w.sends += 1
            w.last_send_ns = t_send
        pos_r, live_r, over_r = [0] * N, np.zeros(N, bool), np.zeros(N, bool)
        want = _reference_apply(data, enc, s_off, w_ref, s_ref, check, t_recv, ref, legs, seq, pos_r, live_r, over_r)
        pos_f, live_f, over_f = np.zeros(N, np.int64), np.zeros(N, bool), np.zeros(N, bool)
        got = bk.apply_reply(np.frombuffer(data, np.uint8), legs_a, offs, HEADER, w_fast.a, s_fast.a, check, t_recv,
                             fast.state, seq, 2000, RESET_ZERO_TOL, pos_f, live_f, over_f)
        verdict, ts, status, _sentinel_pos, n_big, was_reset = got
        event(f"verdict {int(verdict)}{' reset' if was_reset else ''}")
        assert (int(verdict), int(ts), int(status), int(n_big), bool(was_reset)) == want
        assert pos_f.tolist() == pos_r and live_f.tolist() == live_r.tolist() and over_f.tolist() == over_r.tolist()
        assert w_fast.a.tolist() == w_ref.a.tolist()
        assert s_fast.a.tolist() == s_ref.a.tolist() and s_fast.marker == s_ref.marker
        assert fast.state[bk.R_OUT].tolist() == ref.out
        for leg in range(N):
            assert fast.unwrap_near(leg, raw[leg] + 3) == ref.unwrap_near(leg, raw[leg] + 3)
        t += 1_000_000
