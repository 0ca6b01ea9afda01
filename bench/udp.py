"""UDP benchmark of the emulated board. Prints a few lines, then ONE JSON object as the last line.

Processes (all on loopback, free ports): a bare UDP echo server (same event loop kind as the emulator: uvloop
when installed, else asyncio), and `stringpose emulator` (truth published on Zenoh every tick) — and, for the
cost of the truth publishing, the emulator again with ``--no-zenoh``.

Figures, each beside its baseline from the same run:
- round trip of a full 60-quadlet block read (22-byte request, 272-byte reply), p50/p99 (us), from a minimal
  codec-based client (a blocking socket; requests built with ``stringpose.fpga.codec``, replies checked with
  it after the clock stops); baseline: the same client against the echo server -> rtt_ratio_vs_echo.
  Runs alternate between the servers in rounds so drift hits both alike.
- the same block read through the fpga ``BoardClient``: awaited (``read_block``, asyncio) -> client_rtt_*; and the
  core's real-time read (``read_block_now``: the client waits on its socket itself) -> client_now_rtt_*, both
  including the client's checks, decode and unwrap, each beside the bare client in the same round
  (client_now_ratio_vs_bare); against the emulator and against the MINIMAL RESPONDER (bench/responder.py: the
  emulator's bytes with no model behind it) -> responder_client_now_ratio_vs_bare.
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
- phase 1 again with nothing pinned (unpinned_* figures): the scheduler's placement is part of what a reply costs.
- the board loop (``board_loop`` in the JSON line): the emulator as shipped (its board loop SCHED_FIFO where the
  host permits, waiting for the next request on its socket) beside the same emulator with ``--realtime-priority 0``
  and with ``--socket-wait off`` (real-time, the reply path before the wait), each with the three figures, pinned
  and unpinned, and whether its loop ran real-time: on one CPU a real-time loop keeps the client off the CPU until
  it sleeps, so all it does between a reply and its sleep is on the round trip (docs/performance.md).
Targets: emulator rtt p50 <= 1.5x echo, pinned and unpinned; >= 20,000 block reads/s (the
three together in ``issue_figures`` of the JSON line).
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
RIG = "bench"
# the board loop's variants beside the emulator as shipped (real-time where permitted, waiting for the next
# request on its socket): the loop at normal priority, and real-time without the wait (the reply path before it)
BOARD_LOOP_VARIANTS = (
    ("realtime_priority_0", ["--realtime-priority", "0"], "emulator, board loop at normal priority"),
    ("realtime_without_socket_wait", ["--socket-wait", "off"], "emulator, real-time loop without the socket wait"),
)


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


async def client_rtts(port: int, n: int, rounds: int = 10) -> tuple[np.ndarray, ...]:
    """Rounds alternating: the awaited read, the core's blocking read, the bare client -> (awaited, now, bare,
    the blocking read's transaction: called -> reply arrived) ns. The client reads the full 60-quadlet block the
    bare client reads."""
    from stringpose.fpga.client import BoardClient

    c = BoardClient(port=port)
    await c.open()
    await c.identify()
    for _ in range(200):
        await c.read_block()
        c.read_block_now()
    clock, mono = time.perf_counter_ns, time.monotonic_ns
    awaited, now, bare, transaction = [], [], [], []
    per = max(n // rounds, 1)
    for _ in range(rounds):
        a = np.empty(per, np.int64)
        for i in range(per):
            t0 = clock()
            r = await c.read_block()
            a[i] = clock() - t0
            if not r.ok:
                raise RuntimeError(f"BoardClient read failed: {r.error}")
        b = np.empty(per, np.int64)
        tx = np.empty(per, np.int64)
        for i in range(per):
            t0 = clock()
            t0_mono = mono()
            r = c.read_block_now()
            b[i] = clock() - t0
            tx[i] = r.t_mono_ns - t0_mono  # the transaction as the core times it: read called -> reply arrived
            if not r.ok:
                raise RuntimeError(f"BoardClient read_block_now failed: {r.error}")
        awaited.append(a)
        now.append(b)
        transaction.append(tx)
        bare.append(rtt_samples(port, per, check=False))
        # the bare client's reads moved the board's block-timestamp latch: the client's next reply is (rightly)
        # ruled out by its timestamp check; one read re-establishes the reference
        await c.read_block()
    await c.close()
    return np.concatenate(awaited), np.concatenate(now), np.concatenate(bare), np.concatenate(transaction)


def state_over_zenoh(ep: str, rig: str) -> dict:
    from stringpose.positioner.emulated import EmulatorCommands

    cmd = EmulatorCommands(rig, connect=[ep])
    try:
        return cmd.call("state", timeout_s=10.0)
    finally:
        cmd.close()


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q) / 1000.0)


class Servers:
    """The bench's servers (echo, emulator, minimal responder) as child processes, and the interleaved rounds."""

    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        self.py = sys.executable
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.tick10 = Path(tempfile.mkdtemp()) / "tick10.yaml"
        self.tick10.write_text("emulator:\n  tick_hz: 10\n")
        self.probe = codec.encode_block_read(0, 0, 0, NBYTES)

    def echo_server(self) -> tuple[subprocess.Popen, int]:
        port = free_udp_port()
        proc = subprocess.Popen([self.py, "-c", ECHO_SRC, str(port)], env=self.env, stdout=subprocess.DEVNULL)
        wait_udp(port, self.probe)
        return proc, port

    def emulator(self, extra: list[str]) -> tuple[subprocess.Popen, int]:
        port = free_udp_port()
        proc = subprocess.Popen([self.py, "-m", "stringpose.cli", "emulator", "--port", str(port), "--motion", "walk",
                                 *extra], env=self.env, cwd=REPO, stdout=subprocess.PIPE, text=True)
        wait_udp(port, self.probe)
        return proc, port

    def responder(self) -> tuple[subprocess.Popen, int]:
        proc = subprocess.Popen([self.py, str(REPO / "bench" / "responder.py"), "--port", "0", "--seconds", "600"],
                                env=self.env, cwd=REPO, stdout=subprocess.PIPE, text=True)
        port = int(json.loads(proc.stdout.readline())["port"])
        wait_udp(port, self.probe)
        return proc, port

    @staticmethod
    def stop(proc: subprocess.Popen) -> None:
        stop_process(proc, 5, group=False)

    def pair(self, echo_port: int, port: int, label: str) -> tuple[np.ndarray, np.ndarray]:
        """Interleaved rounds: echo, emulator, echo, emulator, ... (only these two servers running)."""
        rtt_samples(echo_port, 1000, check=False)
        rtt_samples(port, 1000, check=True)
        e, m = [], []
        for _ in range(self.a.rounds):
            e.append(rtt_samples(echo_port, self.a.n, check=False))
            m.append(rtt_samples(port, self.a.n, check=False))
        e_a, m_a = np.concatenate(e), np.concatenate(m)
        print(f"{label}: p50 echo {pct(e_a, 50):.1f} us, emulator {pct(m_a, 50):.1f} us "
              f"(x{pct(m_a, 50) / pct(e_a, 50):.2f}); p99 {pct(e_a, 99):.1f} / {pct(m_a, 99):.1f} us")
        return e_a, m_a


def phase_running(sv: Servers, echo_port: int) -> dict:
    """Phase 1: the emulator as it runs (1 kHz tick, truth on Zenoh): round trips, the board client, throughput."""
    a = sv.a
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc, port = sv.emulator(["--rig", RIG, "--zenoh-listen", ep])
    realtime, banner = startup_lines(proc)
    try:
        echo_a, emu_a = sv.pair(echo_port, port, "emulator (1 kHz tick, truth on Zenoh)")
        cl, cl_now, cl_bare, cl_tx = asyncio.run(client_rtts(port, 2000))
        print(f"fpga BoardClient to the emulator: awaited p50 {pct(cl, 50):.1f} us, read_block_now "
              f"{pct(cl_now, 50):.1f} us, bare blocking socket {pct(cl_bare, 50):.1f} us")
        thr_echo = throughput(echo_port, a.window, a.seconds)
        thr_emu = throughput(port, a.window, a.seconds)
        print(f"sustained with {a.window} in flight: echo {thr_echo:,.0f}/s, emulator {thr_emu:,.0f} block reads/s")
        st = state_over_zenoh(ep, RIG)
    finally:
        sv.stop(proc)
    tick = st["tick"]
    print(f"emulator tick: {tick['kind']}, {tick['ticks']} ticks, {tick['missed']} missed, cost mean "
          f"{tick['cost_us_mean']:.1f} us, max {tick['cost_us_max']:.1f} us; board {st['board']['stats']}")
    return {"echo": echo_a, "emu": emu_a, "cl": cl, "cl_now": cl_now, "cl_bare": cl_bare, "cl_tx": cl_tx,
            "thr_echo": thr_echo, "thr_emu": thr_emu, "tick": tick, "banner": banner, "realtime": realtime}


def startup_lines(proc: subprocess.Popen) -> tuple[bool, str]:
    """Echo the emulator's first lines up to its banner -> (its board loop runs real-time, the banner)."""
    realtime, banner = False, ""
    for _ in range(5):  # the real-time line, then the banner (it names the event loop and the socket wait)
        line = proc.stdout.readline().strip()
        print(line)
        realtime = realtime or "board loop: real-time SCHED_FIFO" in line
        if "DQLA board" in line:
            banner = line
            break
    return realtime, banner


def phase_board_loop(sv: Servers, echo_port: int) -> dict:
    """The board loop's variants beside the emulator as shipped, each alone beside the echo server as phase 1 ran:
    round trips and throughput."""
    out = {}
    for key, extra, label in BOARD_LOOP_VARIANTS:
        proc, port = sv.emulator(["--rig", RIG, "--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}", *extra])
        try:
            realtime, banner = startup_lines(proc)
            echo_a, emu_a = sv.pair(echo_port, port, label)
            thr_echo = throughput(echo_port, sv.a.window, sv.a.seconds)
            thr_emu = throughput(port, sv.a.window, sv.a.seconds)
            print(f"{label}: sustained echo {thr_echo:,.0f}/s, emulator {thr_emu:,.0f} block reads/s")
        finally:
            sv.stop(proc)
        out[key] = {"echo": echo_a, "emu": emu_a, "thr_echo": thr_echo, "thr_emu": thr_emu, "realtime": realtime,
                    "banner": banner}
    return out


def phase_responder(sv: Servers) -> dict:
    """The minimal responder: the client's figures with no model behind the replies."""
    proc, port = sv.responder()
    try:
        _, r_now, r_bare, r_tx = asyncio.run(client_rtts(port, 2000))
        print(f"fpga BoardClient to the minimal responder: read_block_now p50 {pct(r_now, 50):.1f} us, bare "
              f"{pct(r_bare, 50):.1f} us")
    finally:
        sv.stop(proc)
    return {"r_now": r_now, "r_bare": r_bare, "r_tx": r_tx}


def phase_variants(sv: Servers, echo_port: int) -> dict:
    """Phase 2: no truth publishing; phase 3: a 10 Hz tick (diagnostics)."""
    out = {}
    for key, extra, label in (("nz", ["--no-zenoh"], "emulator without Zenoh"),
                              ("t10", ["--no-zenoh", "--config", str(sv.tick10)], "emulator with a 10 Hz tick")):
        proc, port = sv.emulator(extra)
        try:
            out[key] = sv.pair(echo_port, port, label)
        finally:
            sv.stop(proc)
    return out


def phase_unpinned(sv: Servers, all_cpus) -> dict:
    """Phase 1 unpinned, the emulator as shipped and each board-loop variant: new servers placed by the scheduler
    (the bench's own affinity restored first) -> {variant: (echo, emulator) round trips}."""
    os.sched_setaffinity(0, all_cpus)
    echo_proc, echo_port = sv.echo_server()
    out = {}
    try:
        for key, extra, label in (("as_shipped", [], "emulator (1 kHz tick, truth on Zenoh)"), *BOARD_LOOP_VARIANTS):
            proc, port = sv.emulator(["--rig", RIG, "--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}", *extra])
            try:
                out[key] = sv.pair(echo_port, port, f"unpinned: {label}")
            finally:
                sv.stop(proc)
    finally:
        sv.stop(echo_proc)
    return out


def _p(x: np.ndarray, q: float = 50) -> float:
    return round(pct(x, q), 2)


def _r(x: np.ndarray, base: np.ndarray, q: float = 50) -> float:
    return round(pct(x, q) / pct(base, q), 3)


def board_loop_figures(p1: dict, loops: dict, unpinned_all: dict | None) -> dict:
    """The emulator as shipped and its board-loop variants: the three figures each, against the echo server of the
    same phase, and what the loop ran as."""
    out = {}
    for key, ph in (("as_shipped", p1), *loops.items()):
        un = (unpinned_all or {}).get(key)
        out[key] = {
            "rtt_ratio_vs_echo_pinned": _r(ph["emu"], ph["echo"]), "rtt_p50_us_pinned": _p(ph["emu"]),
            "echo_rtt_p50_us_pinned": _p(ph["echo"]),
            "rtt_ratio_vs_echo_unpinned": None if un is None else _r(un[1], un[0]),
            "rtt_p50_us_unpinned": None if un is None else _p(un[1]),
            "block_reads_per_s": round(ph["thr_emu"]),
            "throughput_ratio_vs_echo": round(ph["thr_emu"] / ph["thr_echo"], 3),
            "board_loop_realtime": ph["realtime"], "socket_wait": "socket wait on" in ph["banner"],
        }
    return out


def rtt_figures(p1: dict, var: dict, unpinned) -> dict:
    emu, echo = p1["emu"], p1["echo"]
    (echo_nz, nz), (echo_t10, t10) = var["nz"], var["t10"]
    un = {"unpinned_rtt_p50_us": None, "unpinned_echo_rtt_p50_us": None, "unpinned_rtt_ratio_vs_echo": None}
    if unpinned is not None:
        un = {"unpinned_rtt_p50_us": _p(unpinned[1]), "unpinned_echo_rtt_p50_us": _p(unpinned[0]),
              "unpinned_rtt_ratio_vs_echo": _r(unpinned[1], unpinned[0])}
    return {
        "rtt_p50_us": _p(emu), "rtt_p99_us": _p(emu, 99), "echo_rtt_p50_us": _p(echo),
        "echo_rtt_p99_us": _p(echo, 99), "rtt_ratio_vs_echo": _r(emu, echo), "rtt_p99_ratio_vs_echo": _r(emu, echo, 99),
        **un,
        "no_zenoh_rtt_p50_us": _p(nz), "no_zenoh_rtt_p99_us": _p(nz, 99), "no_zenoh_rtt_ratio_vs_echo": _r(nz, echo_nz),
        "truth_publish_rtt_p50_ratio": round(_r(emu, echo) / _r(nz, echo_nz), 3),
        "tick10_rtt_p50_us": _p(t10), "tick10_rtt_p99_us": _p(t10, 99), "tick10_rtt_ratio_vs_echo": _r(t10, echo_t10),
    }


def client_figures(p1: dict, rs: dict) -> dict:
    cl, cl_now, cl_bare, cl_tx = p1["cl"], p1["cl_now"], p1["cl_bare"], p1["cl_tx"]
    r_now, r_bare, r_tx = rs["r_now"], rs["r_bare"], rs["r_tx"]
    return {
        "client_rtt_p50_us": _p(cl), "client_rtt_p99_us": _p(cl, 99), "client_now_rtt_p50_us": _p(cl_now),
        "client_now_rtt_p99_us": _p(cl_now, 99), "client_bare_rtt_p50_us": _p(cl_bare),
        "client_ratio_vs_bare": _r(cl, cl_bare), "client_now_ratio_vs_bare": _r(cl_now, cl_bare),
        "client_transaction_p50_us": _p(cl_tx), "client_transaction_ratio_vs_bare": _r(cl_tx, cl_bare),
        "responder_transaction_p50_us": _p(r_tx), "responder_transaction_ratio_vs_bare": _r(r_tx, r_bare),
        "responder_client_now_rtt_p50_us": _p(r_now), "responder_bare_rtt_p50_us": _p(r_bare),
        "responder_client_now_ratio_vs_bare": _r(r_now, r_bare),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200, help="round trips per round per server")
    ap.add_argument("--rounds", type=int, default=40, help="rounds, alternating between echo and emulator")
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--no-pin", action="store_true", help="do not pin the bench and its servers to one CPU")
    a = ap.parse_args()
    all_cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    pinned = None
    if not a.no_pin and all_cpus is not None:
        pinned = min(all_cpus)
        os.sched_setaffinity(0, {pinned})  # children inherit it
    sv = Servers(a)
    echo_proc, echo_port = sv.echo_server()
    try:
        p1 = phase_running(sv, echo_port)
        loops = phase_board_loop(sv, echo_port)
        rs = phase_responder(sv)
        var = phase_variants(sv, echo_port)
    finally:
        sv.stop(echo_proc)
    unpinned_all = phase_unpinned(sv, all_cpus) if pinned is not None else None
    rtt = rtt_figures(p1, var, unpinned_all["as_shipped"] if unpinned_all is not None else None)
    cli, loop_figs = client_figures(p1, rs), board_loop_figures(p1, loops, unpinned_all)
    thr_emu, thr_echo, tick = p1["thr_emu"], p1["thr_echo"], p1["tick"]
    res = {
        **rtt, **cli,
        "emulator_block_reads_per_s": round(thr_emu), "echo_reads_per_s": round(thr_echo),
        "throughput_ratio_vs_echo": round(thr_emu / thr_echo, 3),
        "tick_cost_us_mean": round(tick["cost_us_mean"], 2), "tick_cost_us_max": round(tick["cost_us_max"], 2),
        "ticks_missed": tick["missed"], "block_bytes": NBYTES, "samples_per_server": int(len(p1["emu"])),
        "rtt_client": "minimal codec-based blocking-socket client (fpga BoardClient figures: client_*)",
        "event_loop": "uvloop" if "uvloop" in p1["banner"] else "asyncio",
        "cpu_pinned": pinned,
        # the emulator's three figures and their targets together, each against the echo server of the same run
        "issue_figures": {
            "emulator_rtt_ratio_vs_echo_pinned": rtt["rtt_ratio_vs_echo"],
            "emulator_rtt_ratio_vs_echo_unpinned": rtt["unpinned_rtt_ratio_vs_echo"],
            "emulator_block_reads_per_s": round(thr_emu),
            "emulator_throughput_ratio_vs_echo": round(thr_emu / thr_echo, 3),
            "board_loop_realtime": p1["realtime"],
        },
        # the same three figures for the board loop as shipped (real-time, waiting on its socket), at normal priority
        # and real-time without the socket wait (the reply path before it): the cause and the fix, in one run
        "board_loop": loop_figs,
        "targets_met": {
            "rtt_pinned": bool(rtt["rtt_ratio_vs_echo"] <= 1.5),
            "rtt_unpinned": bool(unpinned_all is not None and rtt["unpinned_rtt_ratio_vs_echo"] <= 1.5),
            "throughput": bool(thr_emu >= 20_000),
            "transaction_emulator": bool(cli["client_transaction_ratio_vs_bare"] <= 1.3),
            "transaction_responder": bool(cli["responder_transaction_ratio_vs_bare"] <= 1.3),
        },
    }
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
