"""The real-time core's loop benchmark: emulator, core and a subscriber as separate processes on loopback.

Prints a few lines, then ONE JSON object as the last line of stdout.

Phases (each figure beside its baseline, measured in the same run):
1. 1 kHz: ``stringpose emulator`` (walking motion) + ``stringpose core`` (homed with the emulator's power-up
   offsets, the true geometry as calibration) + a subscriber process (PoseSubscriber), for ``--duration`` s.
   The core's loop thread runs SCHED_FIFO when the system permits (``core.realtime_priority``; override with
   --realtime-priority, 0 = never). Beside it, at the same time, the REFERENCE PACER: a plain thread in its own
   process (normal scheduling) that sleeps until shortly before each deadline, then spins on perf_counter, doing
   no work -- this machine's pacing limit under the same load. Core figures come from the core's --stats-file
   (whole-run histograms): achieved rate, tick lateness (wake-up time minus the scheduled time) p50/p99/max,
   missed ticks, FK (the compiled tick kernel) time per tick, the board transaction (read called -> reply
   arrived), reply -> put. End-to-end latency: the board reply's arrival (the sample's t_mono_ns) to the
   subscriber's callback (monotonic clock of the same host), p50/p99.
   Before the core starts, the BARE CLIENT: a blocking socket sending the core's block read to the same server at
   the same rate (one request per period, ``--bare-seconds``), timing send -> reply: the baseline of the core's
   board transaction, and with the Zenoh floor the baseline of the end-to-end latency.
1b. The same at normal priority for ``--plain-duration`` s (``no_rt_*`` figures), when phase 1 used SCHED_FIFO.
1r. 1 kHz against the MINIMAL RESPONDER (bench/responder.py: the emulator's bytes with no model behind it), for
   ``--responder-duration`` s: the core's own CPU time per second (psutil, over the steady part of the run; the
   server's cost does not count), its board transaction against the bare client's to the responder, reply -> put
   against FK.
2. Zenoh floor: a bare publisher (timerfd-paced, same publisher options, the same encoded pose payload with
   t_mono_ns stamped just before the put) and the same subscriber process, with the emulator still running.
3. 5 kHz against the minimal responder with the reference pacer at 5 kHz beside it (``--duration-5khz`` s), then
   5 kHz against the emulator (``emu5k_*`` figures, for information).
4. A quiet reference pacer (nothing else running), for information.

Targets (issue 15; each a ratio within this run): the core's board transaction p50 <= 1.3x the bare client's (to
the emulator and to the responder); latency p50 <= 1.3x (bare rtt p50 + Zenoh floor p50), p99 <= 2x (bare rtt p99
+ floor p99); reply -> put p50 <= 3x FK p50; 5 kHz ticks >= 0.99 of the reference pacer's (responder); CPU at 1 kHz
<= 15 % of one core (responder). Kept from issue 4: 1 kHz ticks >= 0.99 of the reference, lateness p99 <= 2x the
reference's. These machines are noisy shared VMs: the ratios are the figures that count.

Usage: .venv/bin/python bench/loop.py [--duration 60] [--duration-5khz 20] [--floor-duration 20]
       [--responder-duration 20] [--bare-seconds 3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
PY = sys.executable

TARGETS = {"ticks_ratio_min": 0.99, "lateness_p99_ratio_max": 2.0, "transaction_ratio_max": 1.3,
           "latency_p50_ratio_max": 1.3, "latency_p99_ratio_max": 2.0, "reply_to_put_vs_fk_max": 3.0,
           "ticks_5khz_ratio_min": 0.99, "cpu_fraction_max": 0.15}


# ---------------------------------------------------------------------------------------------- roles
def role_reference(rate_hz: float, duration_s: float, out: Path, rt_priority: int | None = None) -> None:
    """A bare thread: sleep until ~spin_ns before the deadline, spin on perf_counter; absolute schedule, skips.
    With ``rt_priority`` the thread runs SCHED_FIFO like the core's loop (when the system permits)."""
    import numpy as np

    period = 1.0 / rate_hz
    spin = min(200e-6, period * 0.4)
    lat: list[float] = []
    ticks = 0
    missed = 0

    def run() -> None:
        nonlocal ticks, missed
        if rt_priority:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        t0 = time.perf_counter() + 0.01
        k = 0
        end = t0 + duration_s
        while True:
            due = t0 + k * period
            if due > end:
                break
            now = time.perf_counter()
            if due - now > spin:
                time.sleep(due - now - spin)
            while time.perf_counter() < due:
                pass
            now = time.perf_counter()
            lat.append(now - due)
            ticks += 1
            k_next = int((now - t0) / period) + 1  # skip deadlines already passed (no bursts)
            missed += k_next - k - 1
            k = k_next

    th = threading.Thread(target=run)
    t_start = time.perf_counter()
    th.start()
    th.join()
    elapsed = time.perf_counter() - t_start
    a = np.array(lat) * 1e6
    out.write_text(
        json.dumps(
            {
                "ticks": ticks,
                "missed": missed,
                "elapsed_s": elapsed,
                "rate_hz": ticks / duration_s,
                "lateness_p50_us": float(np.percentile(a, 50)),
                "lateness_p99_us": float(np.percentile(a, 99)),
                "lateness_max_us": float(a.max()),
            }
        )
    )


def bare_rtts(port: int, rate_hz: float, seconds: float) -> dict:
    """The bare client: the core's block read request (a full 60-quadlet block) from a connected blocking socket,
    one per period on an absolute schedule (as the core paces), send -> reply timed -> p50/p99 (us)."""
    import socket

    import numpy as np

    from stringpose.fpga import codec

    reqs = [codec.encode_block_read(0, tl, 0, 240) for tl in range(64)]
    period = 1.0 / rate_hz
    n = max(int(seconds * rate_hz), 100)
    out = np.zeros(n, np.int64)
    got = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("127.0.0.1", port))
        s.settimeout(0.05)
        t0 = time.perf_counter() + 0.01
        clock = time.perf_counter_ns
        for i in range(n):
            due = t0 + i * period
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            t = clock()
            s.send(reqs[i & 63])
            try:
                s.recv(4096)
            except TimeoutError:
                continue
            out[got] = clock() - t
            got += 1
    a = out[:got] / 1e3
    return {"n": got, "lost": n - got, "p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99))}


def start_responder(procs: Procs, tag: str) -> tuple[int, list[int]]:
    """bench/responder.py on a free port -> (port, the homing offsets of its frozen counts)."""
    p = procs.start(f"responder-{tag}", [PY, str(REPO / "bench" / "responder.py"), "--port", "0",
                                         "--seconds", "3600"])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        for line in procs.log(f"responder-{tag}").splitlines():
            if line.startswith("{"):
                info = json.loads(line)
                return int(info["port"]), list(info["homing_offsets_counts"])
        if p.poll() is not None:
            break
        time.sleep(0.1)
    raise RuntimeError(f"the minimal responder did not start\n{procs.log('responder-' + tag)[-3000:]}")


def role_subscriber(rig: str, endpoint: str, out: Path) -> None:
    """PoseSubscriber; records receive - t_mono_ns of each sample until SIGTERM, then writes percentiles."""
    import numpy as np

    from stringpose_client.subscriber import PoseSubscriber

    lat = np.zeros(2_000_000, dtype=np.int64)
    n = [0]
    valid = [0]

    def cb(s) -> None:
        i = n[0]
        if i < lat.size:
            lat[i] = time.monotonic_ns() - s.t_mono_ns
            n[0] = i + 1
        if s.valid:
            valid[0] += 1

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    sub = PoseSubscriber(rig, [endpoint], on_sample=cb, stale_after_ms=50)
    print("subscriber ready", flush=True)
    stop.wait()
    st = sub.stats
    sub.close()
    a = lat[: n[0]]
    a = a[a > 0] / 1e3
    res = {"n": int(n[0]), "valid": valid[0], "stats": st}
    if a.size:
        res.update(p50_us=float(np.percentile(a, 50)), p99_us=float(np.percentile(a, 99)), max_us=float(a.max()))
    out.write_text(json.dumps(res))
    os._exit(0)


def role_floor_pub(rig: str, endpoint: str, rate_hz: float, duration_s: float) -> None:
    """Bare Zenoh publisher with the core's publisher options and payload, paced by the core's timerfd pacer."""
    import asyncio

    import zenoh

    from stringpose.core.pacer import Pacer
    from stringpose_client.messages import ENCODING, Keys, encode_pose_fields
    from stringpose_client.session import open_session

    session = open_session("peer", [], [endpoint])
    pub = session.declare_publisher(
        Keys(rig).pose,
        encoding=ENCODING,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )
    time.sleep(1.5)  # let the subscriber connect
    pose = [0.1, -0.2, 0.3]
    euler = [0.001, 0.002, 0.003]
    quat = [1.0, 0.0005, 0.001, 0.0015]
    lengths = [40.1, 41.2, 39.3, 41.4, 38.5, 40.6]

    async def run() -> None:
        pacer = Pacer(int(1e9 / rate_hz))
        pacer.start()
        end = time.monotonic_ns() + int(duration_s * 1e9)
        while True:
            tick = await pacer.next_tick()
            if tick.woke_ns > end:
                break
            t = time.monotonic_ns()
            payload = encode_pose_fields(
                tick.index, time.time_ns(), t, tick.index * 49152, pose, quat, euler, lengths, 5e-5, 1, True, 0, "x"
            )
            pub.put(payload)
        pacer.stop()

    asyncio.run(run())
    session.close()
    os._exit(0)


# ---------------------------------------------------------------------------------------------- harness
def fifo_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (probe, then back to normal scheduling)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def free_port(kind: str) -> int:
    from tests.support.processes import free_tcp_port, free_udp_port

    return free_tcp_port() if kind == "tcp" else free_udp_port()


class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115
        p = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append((name, p))
        return p

    def stop(self, p: subprocess.Popen, timeout_s: float = 10.0) -> None:
        from stringpose.procutil import stop_process

        stop_process(p, timeout_s)

    def stop_all(self) -> None:
        for _, p in reversed(self.procs):
            self.stop(p)

    def log(self, name: str) -> str:
        f = self.tmp / f"{name}.log"
        return f.read_text(errors="replace") if f.exists() else ""


def wait_file(path: Path, timeout_s: float, what: str) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > 0:
            with contextlib.suppress(ValueError):
                return json.loads(path.read_text())
        time.sleep(0.1)
    raise RuntimeError(f"{what}: no result in {path} after {timeout_s} s")


def wait_tcp(port: int, timeout_s: float, what: str) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{what}: port {port} not open after {timeout_s} s")


def emulator_offsets(rig: str, endpoint: str) -> list[int]:
    import msgpack

    from stringpose_client.messages import encode_map
    from stringpose_client.session import open_session_retrying

    s = open_session_retrying("client", [endpoint], [], None, 30.0)  # a loaded host starts the emulator slowly
    try:
        for _ in range(50):
            for r in s.get(f"stringpose/{rig}/emulator/cmd/state", payload=encode_map({}), timeout=2.0):
                if r.ok is not None:
                    return msgpack.unpackb(r.ok.payload.to_bytes())["true_homing_offsets_counts"]
            time.sleep(0.2)
    finally:
        s.close()
    raise RuntimeError("the emulator did not answer its state query")


def run_stack(procs: Procs, tag: str, rate_hz: float, duration_s: float, with_reference: bool,
              rt: int | None = None, loop: str = "auto", server: str = "emulator", bare_s: float = 3.0) -> dict:
    """A server (the emulator, or the minimal responder) + the bare client's baseline + core + subscriber (+ the
    reference pacer beside them) -> figures of one phase."""
    import psutil

    rig = "bench"
    tmp = procs.tmp
    zenoh_connect: list[str] = []
    if server == "emulator":
        udp = free_port("udp")
        ep = f"tcp/127.0.0.1:{free_port('tcp')}"
        emu = procs.start(f"emulator-{tag}", [PY, "-m", "stringpose.cli", "emulator", "--port", str(udp), "--rig",
                                              rig, "--zenoh-listen", ep, "--motion", "walk", "--seed", "3"])
        time.sleep(2.0)
        offsets = emulator_offsets(rig, ep)
        zenoh_connect = ["--zenoh-connect", ep]
    else:
        udp, offsets = start_responder(procs, tag)
        emu = None
    bare = bare_rtts(udp, rate_hz, bare_s) if bare_s > 0 else None
    stats_file = tmp / f"core-{tag}.json"
    sub_out = tmp / f"sub-{tag}.json"
    ref_out = tmp / f"ref-{tag}.json"
    core_port = free_port("tcp")
    core_ep = f"tcp/127.0.0.1:{core_port}"
    core = procs.start(f"core-{tag}", [
        PY, "-m", "stringpose.cli", "core", "--board-port", str(udp), "--rig", rig, "--zenoh-listen", core_ep,
        *zenoh_connect, "--rate-hz", str(rate_hz), "--calibration",
        str(REPO / "config/geometry-published-calibration.yaml"), "--homing-offsets", ",".join(map(str, offsets)),
        "--stats-file", str(stats_file), "--duration", str(duration_s + 3.0), "--loop", loop,
        "--realtime-priority", str(rt or 0)])
    wait_tcp(core_port, 30, f"core ({tag})\n{procs.log('core-' + tag)[-3000:]}")
    sub = procs.start(f"sub-{tag}", [PY, __file__, "--role", "subscriber", "--rig", rig, "--endpoint", core_ep,
                                     "--out", str(sub_out)])
    time.sleep(3.0)  # start-up (FK load, connections); the figures below cover the steady part too
    ref = None
    if with_reference:
        ref = procs.start(f"ref-{tag}", [PY, __file__, "--role", "reference", "--rate-hz", str(rate_hz),
                                         "--duration", str(duration_s), "--out", str(ref_out),
                                         "--realtime-priority", str(rt or 0)])
    ps = psutil.Process(core.pid)
    c0, w0 = ps.cpu_times(), time.monotonic()
    time.sleep(duration_s)
    c1, w1 = ps.cpu_times(), time.monotonic()
    cpu_fraction = ((c1.user + c1.system) - (c0.user + c0.system)) / (w1 - w0)
    core.wait(30)
    procs.stop(sub)
    if emu is not None:
        procs.stop(emu)
    core_stats = wait_file(stats_file, 10, f"core stats ({tag})\n{procs.log('core-' + tag)[-3000:]}")
    sub_stats = wait_file(sub_out, 30, f"subscriber ({tag})\n{procs.log('sub-' + tag)[-3000:]}")
    ref_stats = wait_file(ref_out, duration_s + 20, f"reference ({tag})") if ref is not None else None
    return {"core": core_stats, "sub": sub_stats, "ref": ref_stats, "bare": bare, "cpu_fraction": cpu_fraction}


def run_floor(procs: Procs, rate_hz: float, duration_s: float) -> dict:
    rig = "floor"
    udp = free_port("udp")
    zport = free_port("tcp")
    ep = f"tcp/127.0.0.1:{zport}"
    emu_ep = f"tcp/127.0.0.1:{free_port('tcp')}"
    emu = procs.start("emulator-floor", [PY, "-m", "stringpose.cli", "emulator", "--port", str(udp), "--rig", rig,
                                         "--zenoh-listen", emu_ep, "--motion", "walk", "--seed", "3"])
    out = procs.tmp / "sub-floor.json"
    pub = procs.start("floor-pub", [PY, __file__, "--role", "floor-pub", "--rig", rig, "--endpoint", ep,
                                    "--rate-hz", str(rate_hz), "--duration", str(duration_s)])
    sub = procs.start("sub-floor", [PY, __file__, "--role", "subscriber", "--rig", rig, "--endpoint", ep,
                                    "--out", str(out)])
    pub.wait(duration_s + 30)
    procs.stop(sub)
    procs.stop(emu)
    return wait_file(out, 10, f"floor subscriber\n{procs.log('sub-floor')[-3000:]}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--role", choices=("reference", "subscriber", "floor-pub"))
    ap.add_argument("--rig", default="bench")
    ap.add_argument("--endpoint")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--duration-5khz", type=float, default=20.0)
    ap.add_argument("--floor-duration", type=float, default=20.0)
    ap.add_argument("--quiet-reference-duration", type=float, default=10.0)
    ap.add_argument("--realtime-priority", type=int, default=-1,
                    help="SCHED_FIFO priority of the core's loop thread (default: 50 when the system permits, "
                         "0: never); the reference pacer stays a plain thread")
    ap.add_argument("--plain-duration", type=float, default=20.0,
                    help="a second 1 kHz run with the core at normal priority (no_rt_* figures); 0 skips it")
    ap.add_argument("--responder-duration", type=float, default=20.0,
                    help="1 kHz against the minimal responder (CPU, transaction, reply -> put figures)")
    ap.add_argument("--bare-seconds", type=float, default=3.0, help="the bare client's baseline per phase")
    ap.add_argument("--loop", default="asyncio", choices=("auto", "asyncio", "uvloop"), help="the core's event loop")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory with logs")
    args = ap.parse_args()
    if args.role == "reference":
        role_reference(args.rate_hz, args.duration, args.out, None)
        return 0
    if args.role == "subscriber":
        role_subscriber(args.rig, args.endpoint, args.out)
        return 0
    if args.role == "floor-pub":
        role_floor_pub(args.rig, args.endpoint, args.rate_hz, args.duration)
        return 0

    tmp = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    procs = Procs(tmp)
    load_start = os.getloadavg()[0]
    try:
        print(f"bench/loop.py: logs in {tmp}; {os.cpu_count()} CPUs", flush=True)
        print(f"phase 1: 1 kHz for {args.duration} s with the reference pacer beside it", flush=True)
        rt = args.realtime_priority if args.realtime_priority >= 0 else (50 if fifo_permitted() else 0)
        rt = rt or None
        print(f"core loop thread: {'SCHED_FIFO ' + str(rt) if rt else 'normal priority'}", flush=True)
        one = run_stack(procs, "1khz", 1000.0, args.duration, with_reference=True, rt=rt, loop=args.loop,
                        bare_s=args.bare_seconds)
        plain = None
        if rt and args.plain_duration > 0:
            print(f"phase 1b: 1 kHz at normal priority for {args.plain_duration} s, reference beside it", flush=True)
            plain = run_stack(procs, "plain", 1000.0, args.plain_duration, with_reference=True, rt=None,
                              loop=args.loop)
        print(f"phase 1r: 1 kHz against the minimal responder for {args.responder_duration} s", flush=True)
        resp = run_stack(procs, "resp", 1000.0, args.responder_duration, with_reference=False, rt=rt,
                         loop=args.loop, server="responder", bare_s=args.bare_seconds)
        print(f"phase 2: Zenoh floor for {args.floor_duration} s", flush=True)
        floor = run_floor(procs, 1000.0, args.floor_duration)
        print(f"phase 3: 5 kHz against the minimal responder for {args.duration_5khz} s, reference beside it",
              flush=True)
        five = run_stack(procs, "5khz", 5000.0, args.duration_5khz, with_reference=True, rt=rt, loop=args.loop,
                         server="responder", bare_s=0)
        print(f"phase 3e: 5 kHz against the emulator for {args.duration_5khz} s", flush=True)
        five_emu = run_stack(procs, "5khz-emu", 5000.0, args.duration_5khz, with_reference=False, rt=rt,
                             loop=args.loop, bare_s=0)
        print(f"phase 4: quiet reference pacer for {args.quiet_reference_duration} s", flush=True)
        qref_out = tmp / "ref-quiet.json"
        role_reference(1000.0, args.quiet_reference_duration, qref_out, None)
        qref = json.loads(qref_out.read_text())
    finally:
        procs.stop_all()

    c, s, r = one["core"], one["sub"], one["ref"]
    c5, r5, c5e = five["core"], five["ref"], five_emu["core"]
    cr, bare_e, bare_r = resp["core"], one["bare"], resp["bare"]
    # the steady figures: achieved rate over the whole core run (ticks / elapsed, start-up included)
    res = {
        "rate_hz": round(c["rate_hz"], 2),
        "reference_rate_hz": round(r["rate_hz"], 2),
        "ticks_ratio_vs_reference": round(c["rate_hz"] / r["rate_hz"], 4),
        "lateness_p50_us": c["lateness"]["p50_us"],
        "lateness_p99_us": c["lateness"]["p99_us"],
        "lateness_max_us": round(c["lateness"]["max_us"], 1),
        "reference_lateness_p50_us": round(r["lateness_p50_us"], 1),
        "reference_lateness_p99_us": round(r["lateness_p99_us"], 1),
        "lateness_p99_ratio_vs_reference": round(c["lateness"]["p99_us"] / max(r["lateness_p99_us"], 1e-3), 3),
        "missed_ticks": c["missed_ticks"],
        "ticks": c["ticks"],
        "fk_p50_us": c["fk"]["p50_us"],
        "fk_p99_us": c["fk"]["p99_us"],
        "reply_to_put_p50_us": c["reply_to_put"]["p50_us"],
        "reply_to_resume_p50_us": c["reply_to_resume"]["p50_us"],
        "build_p50_us": c["build"]["p50_us"],
        "put_p50_us": c["put"]["p50_us"],
        "board_rtt_p50_us": c["board_rtt"]["p50_us"],
        "timer_wake_p50_us": c["timer_wake"]["p50_us"],
        "timer_wake_p99_us": c["timer_wake"]["p99_us"],
        "timer_to_tick_p50_us": c["timer_to_tick"]["p50_us"],
        "latency_p50_us": round(s["p50_us"], 1),
        "latency_p99_us": round(s["p99_us"], 1),
        "zenoh_floor_p50_us": round(floor["p50_us"], 1),
        "zenoh_floor_p99_us": round(floor["p99_us"], 1),
        "latency_ratio_vs_zenoh": round(s["p50_us"] / floor["p50_us"], 3),
        "bare_rtt_p50_us": round(bare_e["p50_us"], 1),
        "bare_rtt_p99_us": round(bare_e["p99_us"], 1),
        "transaction_ratio_vs_bare": round(c["board_rtt"]["p50_us"] / bare_e["p50_us"], 3),
        "latency_p50_ratio_vs_bare_plus_floor": round(s["p50_us"] / (bare_e["p50_us"] + floor["p50_us"]), 3),
        "latency_p99_ratio_vs_bare_plus_floor": round(s["p99_us"] / (bare_e["p99_us"] + floor["p99_us"]), 3),
        "reply_to_put_vs_fk": round(c["reply_to_put"]["p50_us"] / max(c["fk"]["p50_us"], 1e-3), 3),
        "responder_cpu_fraction": round(resp["cpu_fraction"], 4),
        "responder_board_rtt_p50_us": cr["board_rtt"]["p50_us"],
        "responder_bare_rtt_p50_us": round(bare_r["p50_us"], 1),
        "responder_transaction_ratio_vs_bare": round(cr["board_rtt"]["p50_us"] / bare_r["p50_us"], 3),
        "responder_reply_to_put_p50_us": cr["reply_to_put"]["p50_us"],
        "responder_fk_p50_us": cr["fk"]["p50_us"],
        "responder_reply_to_put_vs_fk": round(cr["reply_to_put"]["p50_us"] / max(cr["fk"]["p50_us"], 1e-3), 3),
        "reply_to_put_span": "the reply's arrival (its kernel receive stamp) -> the put returned: the tick thread's "
                             "wake-up after the datagram, the transport's checks, the compiled call(s), the put",
        "fk_span": "the tick's compiled call: with the one call (six strings, an ordinary reply) the reply's decode "
                   "and unwrap (~2 us) as well as the tick kernel; else the tick kernel alone",
        "responder_one_call_share": round(cr.get("loop", {}).get("one_call_samples", 0)
                                          / max(cr["counters"]["samples"], 1), 4),
        "responder_valid_fraction": round(cr["counters"]["valid"] / max(cr["counters"]["samples"], 1), 5),
        "responder_lateness_p99_us": cr["lateness"]["p99_us"],
        "cpu_fraction_1khz_emulator": round(one["cpu_fraction"], 4),
        "subscriber_seq_gaps": s["stats"]["seq_gaps"],
        "valid_fraction": round(c["counters"]["valid"] / max(c["counters"]["samples"], 1), 5),
        "board_timeouts": c["counters"]["board_timeouts"],
        "rate_5khz_hz": round(c5["rate_hz"], 1),
        "reference_rate_5khz_hz": round(r5["rate_hz"], 1),
        "ticks_5khz_ratio_vs_reference": round(c5["rate_hz"] / r5["rate_hz"], 4),
        "missed_ticks_5khz": c5["missed_ticks"],
        "lateness_p99_us_5khz": c5["lateness"]["p99_us"],
        "latency_p50_us_5khz": round(five["sub"].get("p50_us", float("nan")), 1),
        "board_timeouts_5khz": c5["counters"]["board_timeouts"],
        "valid_fraction_5khz": round(c5["counters"]["valid"] / max(c5["counters"]["samples"], 1), 5),
        "cpu_fraction_5khz": round(five["cpu_fraction"], 4),
        "emu5k_rate_hz": round(c5e["rate_hz"], 1),
        "emu5k_missed_ticks": c5e["missed_ticks"],
        "emu5k_board_timeouts": c5e["counters"]["board_timeouts"],
        "quiet_reference_rate_hz": round(qref["rate_hz"], 2),
        "quiet_reference_lateness_p99_us": round(qref["lateness_p99_us"], 1),
        "duration_s": args.duration,
        "realtime_priority": rt,
        "reference": "plain thread (SCHED_OTHER): sleep, then spin on perf_counter",
        "loop": args.loop,
        "cpus": os.cpu_count(),
        "loadavg_1min_start": round(load_start, 2),
        "loadavg_1min_end": round(os.getloadavg()[0], 2),
    }
    if plain is not None:
        pc, pr, ps = plain["core"], plain["ref"], plain["sub"]
        res.update({
            "no_rt_rate_hz": round(pc["rate_hz"], 2),
            "no_rt_ticks_ratio_vs_reference": round(pc["rate_hz"] / pr["rate_hz"], 4),
            "no_rt_lateness_p99_us": pc["lateness"]["p99_us"],
            "no_rt_reference_lateness_p99_us": round(pr["lateness_p99_us"], 1),
            "no_rt_lateness_p99_ratio_vs_reference": round(pc["lateness"]["p99_us"] / max(pr["lateness_p99_us"], 1e-3),
                                                           3),
            "no_rt_missed_ticks": pc["missed_ticks"],
            "no_rt_latency_p50_us": round(ps["p50_us"], 1),
            "no_rt_latency_ratio_vs_zenoh": round(ps["p50_us"] / floor["p50_us"], 3),
        })
    res["meets_targets"] = {
        "ticks": res["ticks_ratio_vs_reference"] >= TARGETS["ticks_ratio_min"],
        "lateness": res["lateness_p99_ratio_vs_reference"] <= TARGETS["lateness_p99_ratio_max"],
        "transaction_emulator": res["transaction_ratio_vs_bare"] <= TARGETS["transaction_ratio_max"],
        "transaction_responder": res["responder_transaction_ratio_vs_bare"] <= TARGETS["transaction_ratio_max"],
        "latency_p50": res["latency_p50_ratio_vs_bare_plus_floor"] <= TARGETS["latency_p50_ratio_max"],
        "latency_p99": res["latency_p99_ratio_vs_bare_plus_floor"] <= TARGETS["latency_p99_ratio_max"],
        "reply_to_put": res["responder_reply_to_put_vs_fk"] <= TARGETS["reply_to_put_vs_fk_max"],
        "ticks_5khz": res["ticks_5khz_ratio_vs_reference"] >= TARGETS["ticks_5khz_ratio_min"],
        "cpu_1khz": res["responder_cpu_fraction"] <= TARGETS["cpu_fraction_max"],
    }
    print(f"core 1 kHz: {res['rate_hz']} Hz (reference {res['reference_rate_hz']}), lateness p99 "
          f"{res['lateness_p99_us']} us (reference {res['reference_lateness_p99_us']}), missed {res['missed_ticks']}")
    print(f"latency p50 {res['latency_p50_us']} us vs Zenoh floor {res['zenoh_floor_p50_us']} us; "
          f"5 kHz: {res['rate_5khz_hz']} Hz")
    if not args.keep:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
