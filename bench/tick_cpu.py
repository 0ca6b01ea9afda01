"""Where the core's tick thread spends its CPU at 1 kHz: per-part thread CPU time against the minimal responder.

Starts bench/responder.py, the core (in this script's ``--role core``: the ordinary ``stringpose core`` with a
thread-CPU counter wrapped around each part of the tick, listed in ``PARTS``) and a subscriber, like bench/loop.py's
responder phase. Every wrapper adds its own cost (two ``thread_time_ns`` reads and a call; ``wrapper_us``, measured
in the same process), so the parts read as directions: the total ``tick_thread_us_per_tick`` includes them too.
Each part is also given as a share of the tick thread's CPU per tick (the baseline, measured in the same run).

Prints a few lines, then ONE JSON object as the last line.

Usage: .venv/bin/python bench/tick_cpu.py [--seconds 15] [--realtime-priority 0]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
PY = sys.executable

# (module, class, method): inclusive thread CPU per call; nested parts are inside their callers' figures
PARTS = (
    ("stringpose.core.pacer", "Pacer", "next_tick_now"),
    ("stringpose.core.runtime", "Core", "_read_and_put"),
    ("stringpose.core.reply_tick", "OneCall", "read_and_build"),
    ("stringpose.fpga.client", "BoardClient", "wait_reply_now"),
    ("stringpose.fpga.transport", "Transport", "send"),
    ("stringpose.fpga.transport", "Transport", "_read_until"),
    ("stringpose.fpga.transport", "Transport", "on_datagram"),
    ("stringpose.fpga.client", "BoardClient", "reply_kernel_args"),
    ("stringpose.fpga.client", "BoardClient", "finish_reply"),
    ("stringpose.core.acquisition", "Acquisition", "one_call_before"),
    ("stringpose.core.acquisition", "Acquisition", "one_call_args"),
    ("stringpose.core.acquisition", "Acquisition", "one_call_after"),
    ("stringpose.core.runtime", "Core", "_after_read"),
    ("stringpose.core.runtime", "Core", "_tick_ends"),
    ("stringpose.core.runtime", "Core", "_collect_garbage"),
    ("stringpose.core.telemetry", "Telemetry", "status"),
    ("stringpose.core.telemetry", "Telemetry", "flush"),
    ("stringpose.core.zenoh_side", "ZenohSide", "publish_status"),
)


def _counter(acc: dict[str, list[int]]):
    """-> ``counted(key, f)``: ``f`` with its thread CPU time and calls added to ``acc[key]``."""
    tt = time.thread_time_ns

    def counted(key: str, f):
        cell = acc.setdefault(key, [0, 0])

        @functools.wraps(f)
        def w(*a, **k):
            t0 = tt()
            try:
                return f(*a, **k)
            finally:
                cell[0] += tt() - t0
                cell[1] += 1

        return w

    return counted


def _figures(acc: dict[str, list[int]], total_ns: int, ticks: int) -> dict:
    n = max(ticks, 1)
    e = acc.pop("_empty")
    return {"ticks": n, "tick_thread_us_per_tick": total_ns / n / 1e3, "wrapper_us": e[0] / e[1] / 1e3,
            "per_tick_us": {k: v[0] / n / 1e3 for k, v in acc.items()},
            "per_call_us": {k: v[0] / max(v[1], 1) / 1e3 for k, v in acc.items()},
            "calls_per_tick": {k: v[1] / n for k, v in acc.items()}}  # fmt: skip


def role_core(out: Path, core_args: list[str]) -> int:
    """The core, with a thread-CPU counter around each part; the per-tick figures to ``out`` when the ticks end."""
    import importlib

    acc: dict[str, list[int]] = {}
    counted = _counter(acc)
    for mod, cls, name in PARTS:
        c = getattr(importlib.import_module(mod), cls)
        setattr(c, name, counted(f"{cls}.{name}", getattr(c, name)))
    from stringpose.core import reply_tick, runtime

    reply_tick.reply_tick = counted("reply_tick (the compiled call)", reply_tick.reply_tick)
    bind, ticks, tick = runtime.Core._bind, runtime.Core._ticks, runtime.Core._tick
    tt = time.thread_time_ns

    def _bind(self, zs):
        bind(self, zs)
        self._put = counted("put (Zenoh)", self._put)

    async def _tick(self, t):
        t0 = tt()
        try:
            return await tick(self, t)
        finally:
            cell = acc.setdefault("Core._tick", [0, 0])
            cell[0] += tt() - t0
            cell[1] += 1

    async def _ticks(self, end_ns):
        empty = counted("_empty", lambda: None)  # the counter's own cost
        for _ in range(20_000):
            empty()
        t0 = tt()
        try:
            return await ticks(self, end_ns)
        finally:
            out.write_text(json.dumps(_figures(acc, tt() - t0, self.telemetry.ticks)))

    runtime.Core._bind, runtime.Core._ticks, runtime.Core._tick = _bind, _ticks, _tick
    from stringpose import cli

    return cli.main(["core", *core_args])


def _run(seconds: float, realtime_priority: int) -> dict:
    """The responder, the counted core and a subscriber for ``seconds`` -> the core's figures."""
    import loop  # bench/loop.py: the responder, the subscriber and the process harness

    tmp = Path(tempfile.mkdtemp(prefix="tick-cpu-"))
    procs = loop.Procs(tmp)
    try:
        udp, offsets = loop.start_responder(procs, "cpu")
        out, sub_out = tmp / "parts.json", tmp / "sub.json"
        core_ep = f"tcp/127.0.0.1:{loop.free_port('tcp')}"
        core = procs.start("core", [
            PY, __file__, "--role", "core", "--out", str(out), "--board-port", str(udp), "--rig", "bench",
            "--zenoh-listen", core_ep, "--rate-hz", "1000", "--calibration",
            str(REPO / "config/geometry-published-calibration.yaml"), "--homing-offsets", ",".join(map(str, offsets)),
            "--duration", str(seconds), "--realtime-priority", str(realtime_priority)])  # fmt: skip
        loop.wait_tcp(int(core_ep.rsplit(":", 1)[1]), 30, f"core\n{procs.log('core')[-3000:]}")
        procs.start("sub", [PY, str(REPO / "bench" / "loop.py"), "--role", "subscriber", "--rig", "bench",
                            "--endpoint", core_ep, "--out", str(sub_out)])  # fmt: skip
        load0 = os.getloadavg()[0]
        core.wait(seconds + 60)
        res = loop.wait_file(out, 10, f"core\n{procs.log('core')[-3000:]}")
    finally:
        procs.stop_all()
    res["load_average"] = [load0, os.getloadavg()[0]]
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=("core",))
    ap.add_argument("--out", type=Path)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--realtime-priority", type=int, default=0)
    args, rest = ap.parse_known_args()
    if args.role == "core":
        return role_core(args.out, rest)
    res = _run(args.seconds, args.realtime_priority)
    total = res["tick_thread_us_per_tick"]
    for k, v in sorted(res["per_tick_us"].items(), key=lambda kv: -kv[1]):
        print(f"{k:40s} {v:7.2f} us/tick  {v / total:6.1%}  ({res['calls_per_tick'][k]:.3f} calls/tick)")
    res["share_of_tick_thread"] = {k: round(v / total, 4) for k, v in res["per_tick_us"].items()}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
