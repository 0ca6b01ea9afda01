"""UDP benchmark of the emulated board. Prints a few lines, then ONE JSON object as the last line.

Processes (all on loopback, free ports): a bare UDP echo server (same event loop kind as the emulator: uvloop
when installed, else asyncio), and `stringpose emulator` (truth published on Zenoh every tick) — and, for the
cost of the truth publishing, the emulator again with ``--no-zenoh``.

Figures, each beside its baseline from the same run:
- round trip of a full 60-quadlet block read (22-byte request, 272-byte reply), p50/p99 (us), from a minimal
  codec-based client (a blocking socket; requests built with ``stringpose.fpga.codec``, replies checked with
  it after the clock stops); baseline: the same client against the echo server -> rtt_ratio_vs_echo.
  Runs alternate between the servers in rounds so drift hits both alike.
- the same block read through the fpga ``BoardClient`` (asyncio) -> client_rtt_p50_us (extra; includes the
  client's own decode/unwrap work).
- sustained block reads/s: the client keeps ``--window`` requests in flight for ``--seconds``; baseline: the
  echo server under the same load -> throughput_ratio_vs_echo.
- rtt with truth publishing off (``--no-zenoh``) -> truth_publish_rtt_p50_ratio (ratio of the two
  ratios vs echo): what publishing costs a reply.
- Each emulator variant runs alone beside the echo server (one phase each), rounds alternating between the two.
- rtt of an emulator ticking at 10 Hz instead of 1 kHz (diagnostic, ``tick10_rtt_*``): separates the cost of
  the 1 kHz tick (its work and its wake-ups) from the reply path.
- CPU placement: by default the bench and every server it starts are pinned to one CPU (``--no-pin`` to
  not). On the 2-vCPU Firecracker VM this was written on, a reply whose server sleeps on the *other* vCPU
  pays that vCPU's wake-up (tens of us), and the scheduler places the echo server and the emulator
  differently, so unpinned ratios measure placement luck (seen: 1.3x to 4x for the same code). Pinned, both
  servers pay the same wake-up and the ratio is the emulator's own work.
Targets (issue 3): rtt p50 <= 1.5x echo; >= 5,000 block reads/s.
Usage: .venv/bin/python bench/udp.py [--n N] [--rounds R] [--window W] [--seconds S]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.processes import free_tcp_port, free_udp_port  # noqa: E402

from stringpose.fpga import codec  # noqa: E402
from stringpose.procutil import stop_process  # noqa: E402

ECHO_SRC = r"""
import asyncio, sys
class P(asyncio.DatagramProtocol):
    def connection_made(self, t): self.t = t
    def datagram_received(self, d, a): self.t.sendto(d, a)
async def main(port):
    await asyncio.get_running_loop().create_datagram_endpoint(P, local_addr=("127.0.0.1", port))
    print("ready", flush=True)
    await asyncio.sleep(3600)
try:
    import uvloop
    run = uvloop.run
except ImportError:
    run = asyncio.run
run(main(int(sys.argv[1])))
"""

NBYTES = 240


def wait_udp(port: int, request: bytes, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.1)
        while time.monotonic() < deadline:
            s.sendto(request, ("127.0.0.1", port))
            try:
                s.recv(4096)
                return
            except TimeoutError:
                continue
    raise RuntimeError(f"nothing answered on udp 127.0.0.1:{port} within {timeout_s} s")


def rtt_samples(port: int, n: int, check: bool) -> np.ndarray:
    """n block-read round trips (ns) through a connected blocking socket; replies checked afterwards."""
    reqs = [codec.encode_block_read(0, tl, 0, NBYTES) for tl in range(64)]
    out = np.empty(n, np.int64)
    replies = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("127.0.0.1", port))
        s.settimeout(1.0)
        send, recv, clock = s.send, s.recv, time.perf_counter_ns
        for i in range(n):
            r = reqs[i & 63]
            t0 = clock()
            send(r)
            data = recv(4096)
            out[i] = clock() - t0
            if check and i < 64:
                replies.append((i & 63, data))
    for tl, data in replies:
        codec.check_block_response(data, tl=tl, node=0, nbytes=NBYTES)  # raises if the board got it wrong
    return out


def throughput(port: int, window: int, seconds: float) -> float:
    """Replies per second with ``window`` requests kept in flight."""
    reqs = [codec.encode_block_read(0, tl, 0, NBYTES) for tl in range(64)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("127.0.0.1", port))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.settimeout(0.5)
        for k in range(window):
            s.send(reqs[k & 63])
        got = 0
        k = window
        t0 = time.perf_counter()
        t_end = t0 + seconds
        try:
            while True:
                s.recv(4096)
                got += 1
                if (got & 255) == 0 and time.perf_counter() >= t_end:
                    break
                s.send(reqs[k & 63])
                k += 1
        except TimeoutError:  # a reply lost under load: the window shrank; stop here
            pass
        dt = time.perf_counter() - t0
    return got / dt


async def client_rtts(port: int, n: int) -> np.ndarray:
    from stringpose.fpga.client import BoardClient

    c = BoardClient(port=port)
    await c.open()
    await c.identify()
    for _ in range(200):
        await c.read_block()
    out = np.empty(n, np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        r = await c.read_block()
        out[i] = clock() - t0
        if not r.ok:
            raise RuntimeError(f"BoardClient read failed: {r.error}")
    await c.close()
    return out


def state_over_zenoh(ep: str, rig: str) -> dict:
    from stringpose.positioner.emulated import EmulatorCommands

    cmd = EmulatorCommands(rig, connect=[ep])
    try:
        return cmd.call("state", timeout_s=10.0)
    finally:
        cmd.close()


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q) / 1000.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200, help="round trips per round per server")
    ap.add_argument("--rounds", type=int, default=40, help="rounds, alternating between echo and emulator")
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--no-pin", action="store_true", help="do not pin the bench and its servers to one CPU")
    a = ap.parse_args()
    pinned = None
    if not a.no_pin and hasattr(os, "sched_setaffinity"):
        pinned = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {pinned})  # children inherit it

    py = sys.executable
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    echo_port = free_udp_port()
    tick10 = Path(tempfile.mkdtemp()) / "tick10.yaml"
    tick10.write_text("emulator:\n  tick_hz: 10\n")
    rig = "bench"
    probe = codec.encode_block_read(0, 0, 0, NBYTES)
    echo_proc = subprocess.Popen([py, "-c", ECHO_SRC, str(echo_port)], env=env, stdout=subprocess.DEVNULL)

    def emulator(extra: list[str]) -> tuple[subprocess.Popen, int]:
        port = free_udp_port()
        proc = subprocess.Popen([py, "-m", "stringpose.cli", "emulator", "--port", str(port), "--motion", "walk",
                                 *extra], env=env, cwd=REPO, stdout=subprocess.PIPE, text=True)
        wait_udp(port, probe)
        return proc, port

    def stop(proc: subprocess.Popen) -> None:
        stop_process(proc, 5, group=False)

    def pair(port: int, label: str) -> tuple[np.ndarray, np.ndarray]:
        """Interleaved rounds: echo, emulator, echo, emulator, ... (only these two servers running)."""
        rtt_samples(echo_port, 1000, check=False)
        rtt_samples(port, 1000, check=True)
        e, m = [], []
        for _ in range(a.rounds):
            e.append(rtt_samples(echo_port, a.n, check=False))
            m.append(rtt_samples(port, a.n, check=False))
        e_a, m_a = np.concatenate(e), np.concatenate(m)
        print(f"{label}: p50 echo {pct(e_a, 50):.1f} us, emulator {pct(m_a, 50):.1f} us "
              f"(x{pct(m_a, 50) / pct(e_a, 50):.2f}); p99 {pct(e_a, 99):.1f} / {pct(m_a, 99):.1f} us")
        return e_a, m_a

    try:
        wait_udp(echo_port, probe)
        # phase 1: the emulator as it runs (1 kHz tick, truth on Zenoh)
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        proc, port = emulator(["--rig", rig, "--zenoh-listen", ep])
        banner = proc.stdout.readline().strip()
        print(banner)
        try:
            echo_a, emu_a = pair(port, "emulator (1 kHz tick, truth on Zenoh)")
            cl = asyncio.run(client_rtts(port, 2000))
            print(f"fpga BoardClient (asyncio) to the emulator: p50 {pct(cl, 50):.1f} us, p99 {pct(cl, 99):.1f} us")
            thr_echo = throughput(echo_port, a.window, a.seconds)
            thr_emu = throughput(port, a.window, a.seconds)
            print(f"sustained with {a.window} in flight: echo {thr_echo:,.0f}/s, emulator {thr_emu:,.0f} block reads/s")
            st = state_over_zenoh(ep, rig)
        finally:
            stop(proc)
        tick = st["tick"]
        print(f"emulator tick: {tick['kind']}, {tick['ticks']} ticks, {tick['missed']} missed, cost mean "
              f"{tick['cost_us_mean']:.1f} us, max {tick['cost_us_max']:.1f} us; board {st['board']['stats']}")
        # phase 2: no truth publishing; phase 3: 10 Hz tick (diagnostic)
        proc, port = emulator(["--no-zenoh"])
        try:
            echo_nz, nz_a = pair(port, "emulator without Zenoh")
        finally:
            stop(proc)
        proc, port = emulator(["--no-zenoh", "--config", str(tick10)])
        try:
            echo_t10, t10_a = pair(port, "emulator with a 10 Hz tick")
        finally:
            stop(proc)
    finally:
        stop(echo_proc)

    res = {
        "rtt_p50_us": round(pct(emu_a, 50), 2),
        "rtt_p99_us": round(pct(emu_a, 99), 2),
        "echo_rtt_p50_us": round(pct(echo_a, 50), 2),
        "echo_rtt_p99_us": round(pct(echo_a, 99), 2),
        "rtt_ratio_vs_echo": round(pct(emu_a, 50) / pct(echo_a, 50), 3),
        "rtt_p99_ratio_vs_echo": round(pct(emu_a, 99) / pct(echo_a, 99), 3),
        "no_zenoh_rtt_p50_us": round(pct(nz_a, 50), 2),
        "no_zenoh_rtt_p99_us": round(pct(nz_a, 99), 2),
        "no_zenoh_rtt_ratio_vs_echo": round(pct(nz_a, 50) / pct(echo_nz, 50), 3),
        "truth_publish_rtt_p50_ratio": round(pct(emu_a, 50) / pct(echo_a, 50) / (pct(nz_a, 50) / pct(echo_nz, 50)), 3),
        "tick10_rtt_p50_us": round(pct(t10_a, 50), 2),
        "tick10_rtt_p99_us": round(pct(t10_a, 99), 2),
        "tick10_rtt_ratio_vs_echo": round(pct(t10_a, 50) / pct(echo_t10, 50), 3),
        "client_rtt_p50_us": round(pct(cl, 50), 2),
        "client_rtt_p99_us": round(pct(cl, 99), 2),
        "emulator_block_reads_per_s": round(thr_emu),
        "echo_reads_per_s": round(thr_echo),
        "throughput_ratio_vs_echo": round(thr_emu / thr_echo, 3),
        "tick_cost_us_mean": round(tick["cost_us_mean"], 2),
        "tick_cost_us_max": round(tick["cost_us_max"], 2),
        "ticks_missed": tick["missed"],
        "block_bytes": NBYTES,
        "samples_per_server": int(len(emu_a)),
        "rtt_client": "minimal codec-based blocking-socket client (fpga BoardClient figures: client_rtt_*)",
        "event_loop": "uvloop" if "uvloop" in banner else "asyncio",
        "cpu_pinned": pinned,
        "targets_met": bool(pct(emu_a, 50) <= 1.5 * pct(echo_a, 50) and thr_emu >= 5000),
    }
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
