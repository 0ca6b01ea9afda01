"""The core's tick path in one process: what waiting for a tick and turning a reply into a reading cost.

Prints a few lines, then ONE JSON object as the last line of stdout. Each figure is the CPU time of this thread
(``time.thread_time_ns``) per tick or per call, beside its baseline measured in the same run:

1. The wait for a tick at ``--rate-hz`` for ``--seconds``: ``Pacer.next_tick_now`` (one ``poll`` on the timerfd
   in this thread, the core's way) against ``await Pacer.next_tick()`` (the timerfd's reader callback on the
   asyncio loop, a future, a task step: the way while a task runs beside the ticks, and the only way before).
   Interleaved in blocks of 100 ticks so that both see the same load.
2. A block reply -> the reading's counts: ``block_kernel.apply_reply`` (one compiled call: decode, timestamp
   window, reset sentinel, unwrap) against the same work as two compiled calls with the window and the sentinel
   in Python between them (``decode_into``, ``TimestampWindow.plausible``, ``Sentinel.check``,
   ``CountUnwrapper.update``), on the same replies.
3. A block reply -> the pose sample's bytes: the core's one compiled call (core/reply_tick.py ``OneCall``: the board
   client's wait, ``reply_tick``, the client's bookkeeping, the sample's record) against the two calls (the board
   client's ``read_block_now``, then ``Acquisition.sample_from_block``), the board's reads fed from memory (no
   socket), a helmet at rest (FK tracking), interleaved in blocks of 200; the two must build the same bytes.

On a loaded host the absolute figures swing; the ratios are what to compare.

Usage: .venv/bin/python bench/tick_path.py [--seconds 4] [--rate-hz 1000] [--calls 20000]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import struct
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def wait_costs(rate_hz: float, seconds: float) -> dict:
    """CPU ns per tick of each way to wait, interleaved in blocks of 100 ticks."""
    from stringpose.core.pacer import Pacer

    period_ns = int(1e9 / rate_hz)
    blocks = max(2, int(seconds * rate_hz / 200))
    cpu = {"now": 0, "awaited": 0}
    ticks = {"now": 0, "awaited": 0}
    lateness: dict[str, list[int]] = {"now": [], "awaited": []}

    async def run() -> None:
        pacer = Pacer(period_ns)
        pacer.start()
        try:
            for _ in range(blocks):
                t0 = time.thread_time_ns()
                for _ in range(100):
                    t = pacer.next_tick_now()
                    if t is not None:
                        lateness["now"].append(t.woke_ns - t.scheduled_ns)
                cpu["now"] += time.thread_time_ns() - t0
                ticks["now"] += 100
                t0 = time.thread_time_ns()
                for _ in range(100):
                    t = await pacer.next_tick()
                    lateness["awaited"].append(t.woke_ns - t.scheduled_ns)
                cpu["awaited"] += time.thread_time_ns() - t0
                ticks["awaited"] += 100
        finally:
            pacer.stop()

    asyncio.run(run())
    now_ns = cpu["now"] / ticks["now"]
    awaited_ns = cpu["awaited"] / ticks["awaited"]
    return {
        "wait_now_cpu_us": round(now_ns / 1e3, 2),
        "wait_awaited_cpu_us": round(awaited_ns / 1e3, 2),
        "wait_now_vs_awaited": round(now_ns / awaited_ns, 3),
        "wait_now_lateness_p50_us": round(float(np.percentile(lateness["now"], 50)) / 1e3, 1),
        "wait_awaited_lateness_p50_us": round(float(np.percentile(lateness["awaited"], 50)) / 1e3, 1),
        "wait_ticks_each": ticks["now"],
    }


def _replies(n: int) -> tuple[list[bytes], list[tuple[int, int]], int]:
    """``n`` block replies of a DQLA walking slowly, the legs' ENC_DATA offsets and the sentinel's."""
    from stringpose.fpga import codec
    from stringpose.fpga import registers as reg

    header = codec.BRESPONSE_HEADER
    layout = reg.BlockLayout(*reg.motors_encoders_from_hardware(reg.HW_DQLA))
    enc = [(leg, header + 4 * layout.enc_data_index(leg + 1)) for leg in range(6)]
    s_off = header + 4 * layout.enc_data_index(8)
    rng = np.random.default_rng(7)
    pos = rng.integers(-100_000, 100_000, 6)
    out = []
    for _ in range(n):
        pos = pos + rng.integers(-30, 31, 6)
        q = [0] * 60
        for leg, off in enc:
            q[(off - header) // 4] = (int(pos[leg]) + (1 << 23)) & 0xFFFFFF
        q[(s_off - header) // 4] = ((1 << 21) + 5 + (1 << 23)) & 0xFFFFFF
        q[0] = 49_151  # 1 ms of the board's clock
        out.append(bytes(header) + struct.pack(">60I", *q) + bytes(12))
    return out, enc, s_off


def reply_costs(calls: int) -> dict:
    """CPU ns per reply: the one compiled call against the two calls with Python between them."""
    from stringpose.fpga import block_kernel as bk
    from stringpose.fpga.reset_detect import RESET_ZERO_TOL, Sentinel, TimestampWindow
    from stringpose.fpga.unwrap import CountUnwrapper

    bk.warm_up()
    replies, enc, s_off = _replies(calls)
    legs = np.array([leg for leg, _ in enc], np.int64)
    offs = np.array([off for _, off in enc], np.int64)
    pos, live, over = np.zeros(6, np.int64), np.zeros(6, bool), np.zeros(6, bool)
    u8, frombuffer, header = np.uint8, np.frombuffer, 20

    def fresh() -> tuple[TimestampWindow, Sentinel, CountUnwrapper]:
        w, s = TimestampWindow(), Sentinel()
        s.offset = s_off
        s.arm((1 << 21) + 5)
        return w, s, CountUnwrapper([1] * 6, 2000, RESET_ZERO_TOL)

    def one_call() -> int:
        w, s, u = fresh()
        t0 = time.thread_time_ns()
        t = 1_000_000_000
        for k, data in enumerate(replies):
            w.a[0] += 1
            w.a[1] = t
            bk.apply_reply(frombuffer(data, u8), legs, offs, header, w.a, s.a, True, t + 100_000, u.state, k, 2000,
                           RESET_ZERO_TOL, pos, live, over)  # fmt: skip
            t += 1_000_000
        return time.thread_time_ns() - t0

    def two_calls() -> int:
        w, s, u = fresh()
        t0 = time.thread_time_ns()
        t = 1_000_000_000
        for k, data in enumerate(replies):
            w.sends += 1
            w.last_send_ns = t
            ts, _status, got = bk.decode_into(frombuffer(data, u8), legs, offs,
                                              s.offset if s.marker is not None else 0, header, pos, live, over)
            if w.plausible(ts, t + 100_000, True) and (s.marker is None or s.check(got) != Sentinel.DISCARD):
                u.update(legs, pos, k)
            t += 1_000_000
        return time.thread_time_ns() - t0

    one = min(one_call() for _ in range(3))
    two = min(two_calls() for _ in range(3))
    return {
        "reply_one_call_cpu_us": round(one / calls / 1e3, 2),
        "reply_two_calls_cpu_us": round(two / calls / 1e3, 2),
        "reply_one_call_vs_two_calls": round(one / two, 3),
        "reply_calls": calls,
    }


def _sample_world(one_call: bool, enc_offs: list[int]):
    """A board client (no socket: its reads are fed below), an Acquisition homed on the designed geometry, and
    the core's way of turning one reply into the sample's bytes -> (feed(reply_bytes, k) -> payload, the core)."""
    from stringpose.config import designed_geometry
    from stringpose.core import reply_tick
    from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
    from stringpose.core.pacer import Tick
    from stringpose.fpga.client import BoardClient
    from stringpose.fpga.types import BlockRead

    c = BoardClient(timeout_ms=0.6, retries=0, reset_silence_ms=1e9)
    c._identified, c._transport._sock = True, object()  # "open": its reads are fed below, nothing is sent
    b = c._boards[0]
    b.enc_legs, b.enc_offs = np.arange(6, dtype=np.int64), np.array(enc_offs, np.int64)
    acq = Acquisition(ActiveCalibration.from_geometry("designed", designed_geometry()), Limits(), _OFFSETS)
    acq.board_identified = True
    block = BlockRead(counts=np.zeros(6, np.int64), index_live=np.zeros(6, bool), enc_overflow=np.zeros(6, bool))
    oc = reply_tick.OneCall(c, acq)
    reply = [None]
    c._reader.attempts_now = lambda boards, timeout_ns, retries: ([reply[0]], None, 1)

    def feed(data: bytes, k: int) -> bytes:
        t = 1_000_000_000 + k * 1_000_000
        b.window.sends += 1
        b.window.last_send_ns = t
        reply[0] = (data, t, t + 100_000)
        tick = Tick(k, t, t, 0)
        if one_call:
            return oc.read_and_build(tick, block, time.monotonic_ns(), 10**9)[1]  # (read in time: not LATE)
        return acq.sample_from_block(tick, c.read_block_now(block))

    return feed, oc


_OFFSETS = [-6000] * 6  # the homing offsets of the fed replies


def sample_costs(calls: int) -> dict:
    """CPU ns per reply -> sample's bytes: the one call (core/reply_tick.py) against the two calls (the board
    client's read, then the Acquisition's sample), on the same replies of a helmet at rest (FK tracking), in
    interleaved blocks of 200."""
    from stringpose.config import designed_geometry
    from stringpose.core import reply_tick
    from stringpose.fpga import codec
    from stringpose.fpga import registers as reg
    from stringpose.kinematics.ik import lengths_from_pose

    reply_tick.warm_up()
    layout = reg.BlockLayout(*reg.motors_encoders_from_hardware(reg.HW_DQLA))
    enc_offs = [codec.BRESPONSE_HEADER + 4 * layout.enc_data_index(leg + 1) for leg in range(6)]
    g = designed_geometry()
    counts = np.round((lengths_from_pose(np.zeros(6), g) - g.dl_mm) * 60.0 - 0.5).astype(np.int64) - _OFFSETS
    q = [0] * 60
    q[0] = 49_151  # 1 ms of the board's clock
    for leg in range(6):
        q[(enc_offs[leg] - codec.BRESPONSE_HEADER) // 4] = (int(counts[leg]) + (1 << 23)) & 0xFFFFFF
    data = bytes(codec.BRESPONSE_HEADER) + struct.pack(">60I", *q) + bytes(12)
    worlds = {"one": _sample_world(True, enc_offs), "two": _sample_world(False, enc_offs)}
    cpu = {"one": 0, "two": 0}
    payloads = {"one": b"", "two": b""}
    for block in range(max(1, calls // 200)):
        for name, (feed, _) in worlds.items():
            t0 = time.thread_time_ns()
            for k in range(block * 200, block * 200 + 200):
                payloads[name] = feed(data, k)
            cpu[name] += time.thread_time_ns() - t0
    n = max(1, calls // 200) * 200
    assert payloads["one"] == payloads["two"], "the one call and the two calls built different samples"
    return {
        "sample_one_call_cpu_us": round(cpu["one"] / n / 1e3, 2),
        "sample_two_calls_cpu_us": round(cpu["two"] / n / 1e3, 2),
        "sample_one_call_vs_two_calls": round(cpu["one"] / cpu["two"], 3),
        "sample_one_call_share": round(worlds["one"][1].calls / n, 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--calls", type=int, default=20_000)
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"bench/tick_path.py: {os.cpu_count()} CPUs, load {load:.2f}", flush=True)
    res = {**wait_costs(args.rate_hz, args.seconds), **reply_costs(args.calls), **sample_costs(args.calls // 4)}
    print(f"wait for a tick: poll {res['wait_now_cpu_us']} us CPU, awaited {res['wait_awaited_cpu_us']} us; "
          f"reply -> reading: one call {res['reply_one_call_cpu_us']} us, two {res['reply_two_calls_cpu_us']} us; "
          f"reply -> sample: one call {res['sample_one_call_cpu_us']} us, two {res['sample_two_calls_cpu_us']} us")
    res.update(rate_hz=args.rate_hz, cpus=os.cpu_count(), loadavg_1min_start=round(load, 2),
               loadavg_1min_end=round(os.getloadavg()[0], 2))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
