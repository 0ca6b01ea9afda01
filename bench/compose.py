"""The compose rig on this machine's engine: time to healthy, the pose stream through the router against a core
outside containers, recovery after a restart and a SIGKILL of the core, the image's size.

    .venv/bin/python bench/compose.py [--duration 30] [--no-cache]

Needs the engine scripts/engine.sh provides (root: dockerd, compose v2, STRINGPOSE_BASE_IMAGE where no registry
answers); `source scripts/engine.sh && ensure_engine "$PWD"` first, or run it after ./scripts/test did. The rig is
docker/compose.yaml with the project's router (compose.router-stringpose.yaml) and, where dockerd grants one, the
real-time budget (compose.rt-budget.yaml), as tests/integration/test_compose_engine.py runs it, on free ports.

Figures, in this order (one run; the host's load average is given at each step, as the machine is shared):

* build_s: ``docker compose build`` (``--no-cache``: every layer again, pip's downloads included; else what the
  engine's cache leaves to do); image_mb: the image's size;
* compose: ``up -d`` to router, emulator, core and API healthy (up_healthy_first_s: the first start of the image;
  viewer_healthy_first: when the viewer was too, None if not within 2 more minutes); homing and
  paper-table2 through ``exec api``;
* side by side, over the same ``--duration`` s: a host subscriber through the router's published port (compose) and
  one connected to the baseline, the same rig's processes outside containers on loopback at the same priorities
  (the emulator's board loop at SCHED_FIFO 40, the core at 50, homed with the emulator's true offsets and paper
  Table 2, under its own rig id), started beside the running compose rig. received_ratio and valid_ratio are
  compose's against the baseline's: one window, so the host's load (other work on a shared machine) is the same
  for both (measured one after the other, the ratio mixed the route's cost with the load's change);
* restart_recovery_s / restart_valid_s: ``docker compose restart core`` to the first sample (first valid sample)
  of the new core the host receives (a new core: from the first sample whose seq went back); kill_recovery_s /
  kill_valid_s: the same after a SIGKILL of the core's process; where a valid sample did not come within 180 s,
  api_resync_log: the API's last resync with the core (its status);
* up_healthy_again_s: ``down`` then ``up -d`` to healthy again (the image and its numba cache already there).

The LAST line of stdout is one JSON object with these figures.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support.compose_engine import ComposeRig, engine_unavailable  # noqa: E402
from tests.support.processes import REPO, free_tcp_port, free_udp_port  # noqa: E402

PY = sys.executable


def load() -> float:
    return round(os.getloadavg()[0], 2)


class Counter:
    """Samples a host subscriber receives: (monotonic arrival, seq, valid)."""

    def __init__(self, endpoint: str, rig: str = "rig1") -> None:
        from stringpose_client.subscriber import PoseSubscriber

        self.lock = threading.Lock()
        self.rows: list[tuple[float, int, bool]] = []
        self.sub = PoseSubscriber(rig, [endpoint], on_sample=self._on, stale_after_ms=200, open_timeout_s=60)

    def _on(self, s) -> None:
        with self.lock:
            self.rows.append((time.monotonic(), s.seq, s.valid))

    def count(self, t0: float, t1: float) -> dict:
        """What arrived in [t0, t1)."""
        with self.lock:
            rows = [r for r in self.rows if t0 <= r[0] < t1]
        n = len(rows)
        valid = sum(1 for r in rows if r[2])
        return {
            "received": n,
            "valid": valid,
            "rate_hz": round(n / (t1 - t0), 1),
            "valid_fraction": round(valid / n, 4) if n else 0.0,
        }

    def first_after(self, t: float, valid: bool, timeout_s: float, new_core: bool = False) -> float | None:
        """Seconds from ``t`` to the first sample (valid one) that arrived after it; with ``new_core``, the first
        one from a core started after ``t``: from the first sample whose seq went back (a new core counts from 0),
        not a last sample of the old one. (Comparing with the last seq before ``t`` instead missed every valid
        sample of a new core that ran longer than the old one had before it became valid.)"""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                before = [r[1] for r in self.rows if r[0] <= t]
                rows = [r for r in self.rows if r[0] > t]
            prev = before[-1] if before else None
            started = not new_core or prev is None
            for r in rows:
                if not started:
                    started = r[1] < prev  # the seq went back: a new core
                    prev = r[1]
                    if not started:
                        continue
                if r[2] or not valid:
                    return round(r[0] - t, 2)
            time.sleep(0.1)
        return None

    def close(self) -> None:
        self.sub.close()


class Baseline:
    """The same rig's processes outside containers, on loopback, at the same priorities (the emulator's board
    loop at SCHED_FIFO 40, the core at 50), homed with the emulator's true offsets and paper Table 2, under their
    own rig id; ``counter``: a subscriber on this host connected to the core."""

    RIG = "baseline1"

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        self.counter: Counter | None = None

    def _start(self, name: str, *argv: str) -> None:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115
        self.procs.append(subprocess.Popen([PY, "-m", "stringpose.cli", *argv], stdout=log, stderr=subprocess.STDOUT,
                                           cwd=self.tmp))  # fmt: skip

    def __enter__(self) -> Baseline:
        import yaml

        udp = free_udp_port()
        ep, emu_ep = f"tcp/127.0.0.1:{free_tcp_port()}", f"tcp/127.0.0.1:{free_tcp_port()}"
        cfg = self.tmp / "rig.yaml"
        emulator = {"port": udp, "motion": "walk", "realtime_priority": 40}
        cfg.write_text(yaml.safe_dump({"rig": {"id": self.RIG}, "board": {"port": udp}, "zenoh": {"listen": [ep]},
                                       "core": {"calibration_store": str(self.tmp / "store")},
                                       "emulator": emulator}))  # fmt: skip
        # warm, as the image is: its build fills numba's cache the same way
        subprocess.run([PY, "-m", "stringpose.tools.compile_kernels"], check=True, cwd=self.tmp, timeout=900,
                       capture_output=True)  # fmt: skip
        try:
            self._start("emulator", "emulator", "--config", str(cfg), "--zenoh-connect", ep, "--zenoh-listen", emu_ep)
            offsets = self._true_offsets(emu_ep)
            self._start("core", "core", "--config", str(cfg), "--realtime-priority", "50", "--calibration",
                        str(REPO / "config/geometry-published-calibration.yaml"), "--calibration-id", "paper-table2",
                        "--homing-offsets", ",".join(map(str, offsets)))  # fmt: skip
            self._wait_log("core", "core running", 300)  # a loaded host: the core's start can take minutes
            self.counter = Counter(ep, self.RIG)
            assert self.counter.first_after(0.0, True, 120) is not None, (self.tmp / "core.log").read_text()[-3000:]
        except BaseException:
            self.__exit__()
            raise
        return self

    def _true_offsets(self, emu_ep: str) -> list[int]:
        import msgpack

        from stringpose_client.messages import Keys, encode_map
        from stringpose_client.session import open_session

        deadline = time.monotonic() + 120
        while True:
            assert time.monotonic() < deadline, (self.tmp / "emulator.log").read_text()
            try:
                s = open_session("client", [emu_ep])
                try:
                    for r in s.get(f"{Keys(self.RIG).emulator_cmd}/state", payload=encode_map({}), timeout=2.0):
                        if r.ok is not None:
                            return msgpack.unpackb(r.ok.payload.to_bytes())["true_homing_offsets_counts"]
                finally:
                    s.close()
            except Exception:
                time.sleep(0.5)

    def _wait_log(self, name: str, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        log = self.tmp / f"{name}.log"
        while text not in log.read_text(errors="replace"):
            assert time.monotonic() < deadline, f"{name}: no {text!r} within {timeout_s:g} s\n{log.read_text()[-3000:]}"
            assert self.procs[-1].poll() is None, f"{name} exited\n{log.read_text()[-3000:]}"
            time.sleep(0.5)

    @property
    def core_realtime(self) -> bool:
        return "core loop thread: real-time SCHED_FIFO" in (self.tmp / "core.log").read_text()

    def __exit__(self, *exc) -> None:
        if self.counter is not None:
            self.counter.close()
            self.counter = None
        for p in reversed(self.procs):
            p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        self.procs.clear()


def side_by_side(rig: ComposeRig, compose: Counter, tmp: Path, duration_s: float) -> dict:
    """The pose stream through the router and a core outside containers, counted over the same window (the two rigs
    side by side: the same host, the same load, whatever the other work on it does)."""
    with Baseline(tmp) as base:
        time.sleep(2)
        t0 = time.monotonic()
        time.sleep(duration_s)
        t1 = time.monotonic()
        out = {"baseline": base.counter.count(t0, t1), "compose": compose.count(t0, t1)}  # type: ignore[union-attr]
        out["baseline"]["core_realtime"] = base.core_realtime
    out["compose"]["core_realtime"] = "core loop thread: real-time SCHED_FIFO" in rig.logs("core")
    out["load"] = load()
    b, c = out["baseline"], out["compose"]
    out["received_ratio"] = round(c["received"] / b["received"], 4) if b["received"] else None
    out["valid_ratio"] = round(c["valid"] / b["valid"], 4) if b["valid"] else None
    return out


# up -> healthy is timed on the rig's own services; the viewer (a client like any other) is reported beside them:
# on a loaded host its healthcheck, a Python process in a starved container, can take longer than its timeout
RIG_SERVICES = ("zenoh", "emulator", "core", "api")


def viewer_healthy(rig: ComposeRig, t0: float, timeout_s: float = 120.0) -> float | None:
    """Seconds from ``t0`` until the viewer is healthy too, or None when not within ``timeout_s`` more."""
    try:
        rig.wait_healthy(("viewer",), timeout_s=timeout_s)
    except AssertionError:
        return None
    return round(time.monotonic() - t0, 1)


def api_resync_log(rig: ComposeRig) -> object:
    """What the API did when the core came back (its status's resync log), for a recovery that did not come."""
    r = rig.exec("api", "python", "-c", "import json, os, urllib.request as u; print(json.load(u.urlopen(u.Request("
                 "'http://127.0.0.1:8000/api/v1/status', headers={'Authorization': 'Bearer ' + "
                 "os.environ['STRINGPOSE_API_TOKEN']})))['resync'])")  # fmt: skip
    return r.stdout.strip() or r.stderr.strip()[-2000:]


def recovery(rig: ComposeRig, counter: Counter) -> dict:
    """``restart core``, then a SIGKILL of the core's process: seconds to the new core's first (first valid) sample."""
    out: dict = {}
    t = time.monotonic()
    rig.compose("restart", "core", timeout_s=180)
    out["restart_recovery_s"] = counter.first_after(t, False, 180, new_core=True)
    out["restart_valid_s"] = counter.first_after(t, True, 180, new_core=True)
    t = time.monotonic()
    os.kill(rig.main_pid("core"), signal.SIGKILL)
    out["kill_recovery_s"] = counter.first_after(t, False, 180, new_core=True)
    out["kill_valid_s"] = counter.first_after(t, True, 180, new_core=True)
    if out["kill_valid_s"] is None or out["restart_valid_s"] is None:
        out["api_resync_log"] = api_resync_log(rig)
    return out


def through_api(rig: ComposeRig, *argv: str) -> None:
    for attempt in range(3):
        r = rig.exec("api", "stringpose", *argv)
        if r.returncode == 0:
            return
        if attempt == 2 or not ("retry" in r.stderr or "Timeout" in r.stderr):
            raise RuntimeError(f"stringpose {' '.join(argv)}: {r.stdout}\n{r.stderr}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds each pose stream is counted (30)")
    ap.add_argument("--no-cache", action="store_true", help="build every layer again (a cold build)")
    args = ap.parse_args()
    why = engine_unavailable()
    if why:
        print(f"bench/compose.py: {why}", file=sys.stderr)
        return 2
    res: dict = {"bench": "compose", "duration_s": args.duration, "load_start": load(), "nproc": os.cpu_count()}
    rig = ComposeRig(f"stringpose-bench-{os.getpid()}")
    res["rt_budget"] = rig.rt_budget
    tmp = Path(tempfile.mkdtemp(prefix="stringpose-bench-compose-"))
    t0 = time.monotonic()
    if args.no_cache:
        rig.compose("build", "--no-cache", timeout_s=3000)
    else:
        rig.build()
    res["build_s"] = round(time.monotonic() - t0, 1)
    res["build_no_cache"] = args.no_cache
    size = subprocess.run(
        ["docker", "image", "inspect", "-f", "{{.Size}}", "stringpose:0.1.0"],
        capture_output=True,
        text=True,
        timeout=30,
    ).stdout.strip()
    res["image_mb"] = round(int(size) / 1e6, 1)
    print(f"compose bench: built in {res['build_s']} s, image {res['image_mb']} MB; up next", flush=True)
    counter = None
    try:
        t0 = time.monotonic()
        rig.compose("up", "-d", timeout_s=600)
        rig.wait_healthy(RIG_SERVICES)
        res["up_healthy_first_s"] = round(time.monotonic() - t0, 1)
        res["viewer_healthy_first"] = viewer_healthy(rig, t0)
        res["load_up"] = load()
        through_api(rig, "home", "--plain")
        through_api(rig, "calibrate", "activate", "paper-table2")
        counter = Counter(rig.router_endpoint)
        assert counter.first_after(0.0, True, 120) is not None, "no valid sample through the router"
        both = side_by_side(rig, counter, tmp, args.duration)
        res["baseline"], res["compose"] = both["baseline"], both["compose"]
        res["load_window"] = both["load"]
        res["received_ratio"], res["valid_ratio"] = both["received_ratio"], both["valid_ratio"]
        print(f"compose bench: side by side {both}", flush=True)
        res.update(recovery(rig, counter))
        counter.close()
        counter = None
        rig.compose("down", "-t", "30", timeout_s=300)
        t0 = time.monotonic()
        rig.compose("up", "-d", timeout_s=600)
        rig.wait_healthy(RIG_SERVICES)
        res["up_healthy_again_s"] = round(time.monotonic() - t0, 1)
        res["viewer_healthy_again"] = viewer_healthy(rig, t0)
    finally:
        if counter is not None:
            counter.close()
        rig.down()
    res["load_end"] = load()
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
