"""The bridges' cost: added latency of ``stringpose ros2`` and ``stringpose foxglove``, and the core's lateness with
and without the ROS 2 bridge. Everything on loopback, in one run:

processes: ``stringpose emulator`` (walking subject), ``stringpose core`` (1 kHz, homed, calibrated), a Zenoh router
standing in for rmw_zenohd (tests/support/zenoh_router.py), and per phase the bridge under test. This process holds
a DIRECT subscriber to the core's pose (the baseline path) and the bridge's subscriber: an rmw_zenoh-rules
subscription through the router for ROS 2 (tests/support/rmw_zenoh_subscriber.py), a Foxglove WebSocket client for
Foxglove. Latency of a sample = this host's wall clock at reception minus the sample's own stamp (``t_ns``, the
core's wall clock at the board reply; the ROS header stamp and the Foxglove log time are that same value), so the
direct and the bridged figures share one clock and one start point; the added latency is their difference, p50.

Phases (``--phase-s`` each): A baseline (no bridge), B ROS 2 bridge, C Foxglove bridge, D baseline again.
Core lateness: the p50/p99 of the core's own status messages (lateness of its ticks) during each phase, median over
the phase. Prints a few lines, then ONE JSON object as the last line of stdout.
Usage: .venv/bin/python bench/bridges.py [--phase-s 20]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.processes import free_tcp_port, free_udp_port  # noqa: E402
from tests.support.rmw_zenoh_subscriber import RmwZenohSubscription  # noqa: E402

from stringpose.procutil import stop_process  # noqa: E402
from stringpose_client.messages import Keys, decode_pose, decode_status  # noqa: E402
from stringpose_client.session import open_session_retrying  # noqa: E402

PY = sys.executable
RIG = "bench"


class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs = tmp, []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def wait_log(self, name: str, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.log(name):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name}: no {text!r} after {timeout_s} s\n{self.log(name)[-3000:]}")
            time.sleep(0.1)

    def stop(self, p: subprocess.Popen) -> None:
        stop_process(p, 10.0)

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            with contextlib.suppress(Exception):
                stop_process(p, 10.0)


class Direct:
    """The baseline path: a plain subscriber to the core's pose and status in this process."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session_retrying("client", [endpoint], [], None, 180.0)  # numba may compile first
        self.lock = threading.Lock()
        self.lat_us: list[float] = []
        self.valid = 0
        self.late_p50: list[float] = []
        self.late_p99: list[float] = []
        keys = Keys(RIG)
        self.subs = [self.session.declare_subscriber(keys.pose, self._on_pose),
                     self.session.declare_subscriber(keys.status, self._on_status)]  # fmt: skip

    def _on_pose(self, z) -> None:
        rx = time.time_ns()
        s = decode_pose(z.payload.to_bytes())
        if s.valid:
            with self.lock:
                self.lat_us.append((rx - s.t_ns) / 1000)
                self.valid += 1

    def _on_status(self, z) -> None:
        st = decode_status(z.payload.to_bytes())
        with self.lock:
            self.late_p50.append(st.lateness_p50_us)
            self.late_p99.append(st.lateness_p99_us)

    def take(self) -> dict:
        with self.lock:
            out = {"lat_us": self.lat_us, "valid": self.valid, "late_p50": self.late_p50, "late_p99": self.late_p99}
            self.lat_us, self.valid, self.late_p50, self.late_p99 = [], 0, [], []
        return out

    def close(self) -> None:
        self.session.close()


def med(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def phase_figures(d: dict) -> dict:
    return {"direct_latency_p50_us": med(d["lat_us"]), "direct_valid": d["valid"],
            "core_lateness_p50_us": med(d["late_p50"]), "core_lateness_p99_us": med(d["late_p99"])}  # fmt: skip


def foxglove_client(port: int, stop: threading.Event, lat_us: list[float]) -> None:
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        chan = None
        while chan is None:
            m = json.loads(ws.recv(timeout=10))
            if m.get("op") == "advertise":
                chan = next((c["id"] for c in m["channels"] if c["topic"] == f"/stringpose/{RIG}/pose"), None)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": chan}]}))
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            rx = time.time_ns()
            if isinstance(frame, bytes) and frame[0] == 1:
                _, log_time = struct.unpack_from("<IQ", frame, 1)
                lat_us.append((rx - log_time) / 1000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phase-s", type=float, default=20.0)
    ap.add_argument("--keep", action="store_true", help="keep the logs (printed path)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-bridges-"))
    procs = Procs(tmp)
    direct = None
    try:
        udp, emu_ep = free_udp_port(), f"tcp/127.0.0.1:{free_tcp_port()}"
        core_port = free_tcp_port()
        core_ep, router_ep = f"tcp/127.0.0.1:{core_port}", f"tcp/127.0.0.1:{free_tcp_port()}"
        procs.start("emulator", [PY, "-m", "stringpose.cli", "emulator", "--port", str(udp), "--rig", RIG,
                                 "--zenoh-listen", emu_ep, "--motion", "walk", "--seed", "3"])  # fmt: skip
        offsets = emulator_offsets(emu_ep)
        procs.start("core", [PY, "-m", "stringpose.cli", "core", "--board-port", str(udp), "--rig", RIG,
                             "--zenoh-listen", core_ep, "--zenoh-connect", emu_ep, "--calibration",
                             str(REPO / "config/geometry-published-calibration.yaml"),
                             "--homing-offsets", ",".join(map(str, offsets))])  # fmt: skip
        procs.start("router", [PY, str(REPO / "tests/support/zenoh_router.py"), str(REPO / "docker/zenohd.json5"),
                               router_ep])  # fmt: skip
        procs.wait_log("router", "ROUTER READY", 30)
        direct = Direct(core_ep)
        deadline = time.monotonic() + 60
        while direct.valid < 1000:  # the core is up and its poses are valid
            if time.monotonic() > deadline:
                raise RuntimeError(f"no valid poses from the core\n{procs.log('core')[-3000:]}")
            time.sleep(0.2)
        time.sleep(2.0)
        direct.take()
        result: dict = {"phase_s": args.phase_s}

        # A: baseline
        time.sleep(args.phase_s)
        a = phase_figures(direct.take())
        print(f"A baseline: {a}")

        # B: the ROS 2 bridge and an rmw_zenoh subscription through the router
        bridge = procs.start("ros2", [PY, "-m", "stringpose.cli", "ros2", "--rig", RIG, "--zenoh-connect", core_ep,
                                      "--router", router_ep])  # fmt: skip
        procs.wait_log("ros2", "ROS2 BRIDGE READY", 60)
        ros = RmwZenohSubscription(router_ep, f"/stringpose/{RIG}/pose", "geometry_msgs/msg/PoseStamped")
        time.sleep(3.0)
        direct.take()
        n0 = len(ros.snapshot())
        time.sleep(args.phase_s)
        d_b = direct.take()
        got = ros.snapshot()[n0:]
        rejected = len(ros.rejected)
        ros.close()
        procs.stop(bridge)
        b = phase_figures(d_b)
        stamps = [a.message.header.stamp for a in got]
        ros_lat = [(a.rx_t_ns - (st.sec * 10**9 + st.nanosec)) / 1000 for a, st in zip(got, stamps, strict=True)]
        b.update({"ros2_latency_p50_us": med(ros_lat), "ros2_received": len(got), "ros2_rejected": rejected})
        print(f"B ros2 bridge: {b}")

        # C: the Foxglove bridge and a WebSocket client
        fport = free_tcp_port()
        fox = procs.start("foxglove", [PY, "-m", "stringpose.cli", "foxglove", "--rig", RIG, "--zenoh-connect",
                                       core_ep, "--port", str(fport)])  # fmt: skip
        procs.wait_log("foxglove", "FOXGLOVE READY", 60)
        stop, fox_lat = threading.Event(), []
        client = threading.Thread(target=foxglove_client, args=(fport, stop, fox_lat), daemon=True)
        client.start()
        time.sleep(3.0)
        direct.take()
        k0 = len(fox_lat)
        time.sleep(args.phase_s)
        d_c = direct.take()
        fl = fox_lat[k0:]
        stop.set()
        client.join(5)
        procs.stop(fox)
        c = phase_figures(d_c)
        c.update({"foxglove_latency_p50_us": med(fl), "foxglove_received": len(fl)})
        print(f"C foxglove bridge: {c}")

        # D: baseline again (drift of the machine over the run)
        time.sleep(args.phase_s)
        d = phase_figures(direct.take())
        print(f"D baseline: {d}")

        def ratio(x, y):
            return None if x is None or not y else x / y

        base_late50 = med([v for v in (a["core_lateness_p50_us"], d["core_lateness_p50_us"]) if v is not None])
        base_late99 = med([v for v in (a["core_lateness_p99_us"], d["core_lateness_p99_us"]) if v is not None])
        result.update({
            "A_baseline": a, "B_ros2": b, "C_foxglove": c, "D_baseline": d,
            "ros2_added_latency_p50_us": None if b["ros2_latency_p50_us"] is None
            else b["ros2_latency_p50_us"] - b["direct_latency_p50_us"],
            "ros2_latency_ratio_vs_direct": ratio(b["ros2_latency_p50_us"], b["direct_latency_p50_us"]),
            "ros2_delivered_ratio_vs_direct_valid": ratio(b["ros2_received"], b["direct_valid"]),
            "foxglove_added_latency_p50_us": None if c["foxglove_latency_p50_us"] is None
            else c["foxglove_latency_p50_us"] - c["direct_latency_p50_us"],
            "foxglove_latency_ratio_vs_direct": ratio(c["foxglove_latency_p50_us"], c["direct_latency_p50_us"]),
            "core_lateness_p50_ratio_ros2_vs_baseline": ratio(b["core_lateness_p50_us"], base_late50),
            "core_lateness_p99_ratio_ros2_vs_baseline": ratio(b["core_lateness_p99_us"], base_late99),
            "core_lateness_p99_ratio_foxglove_vs_baseline": ratio(c["core_lateness_p99_us"], base_late99),
        })  # fmt: skip
    finally:
        if direct is not None:
            direct.close()
        procs.stop_all()
        print(f"logs: {tmp}" if args.keep else "", end="\n" if args.keep else "")
    print(json.dumps(result))
    return 0


def emulator_offsets(endpoint: str) -> list[int]:
    import msgpack

    from stringpose_client.messages import encode_map

    s = open_session_retrying("client", [endpoint], [], None, 30.0)
    try:
        for _ in range(100):
            for r in s.get(f"stringpose/{RIG}/emulator/cmd/state", payload=encode_map({}), timeout=2.0):
                if r.ok is not None:
                    return msgpack.unpackb(r.ok.payload.to_bytes())["true_homing_offsets_counts"]
            time.sleep(0.2)
    finally:
        s.close()
    raise RuntimeError("the emulator did not answer its state query")


if __name__ == "__main__":
    sys.exit(main())
