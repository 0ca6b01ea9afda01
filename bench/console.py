"""Does an open operator console slow the core? The core's lateness with two consoles open, against none, in one run.

Processes: ``stringpose emulator``, ``stringpose core``, ``stringpose api`` on free loopback ports; the rig is
homed and runs the paper's Table 2 (valid poses, FK every tick). Then phases alternate, ``--rounds`` times each:
``none`` (no console) and ``consoles`` (two consoles open), ``--phase-s`` seconds each, interleaved so that a
change in the shared host's load hits both alike.

A console is either (``--clients``):
* ``stream`` (default): what a console asks of the API, without a browser's own CPU: the live stream
  (``/api/v1/console/stream`` at 30 Hz, every frame read and decoded) plus ``/api/v1/status`` every second and
  ``/metrics`` every 2 s, as the page does;
* ``browser``: headless Chromium (Debian's, via selenium) with the console page open -- on a 2-core host the
  browsers' software WebGL competes with the core for CPU, which a lab avoids by opening the console elsewhere.

The core's lateness comes from its status messages (read through ``/api/v1/status`` every 0.5 s in both phases):
per phase the median of the status windows' p50 and p99 lateness, and missed ticks per second. Figures are
ratios ``consoles / none`` from this run; below ~1.1 is "no worse" within the host's noise.

Prints a few lines, then ONE JSON object as the last line of stdout.
Usage: .venv/bin/python bench/console.py [--clients stream|browser] [--phase-s 15] [--rounds 3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import yaml  # noqa: E402
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until  # noqa: E402

TOKEN = "bench-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _ok(url: str) -> bool:
    try:
        return httpx.get(url, timeout=0.5).status_code == 200
    except httpx.HTTPError:
        return False


class StreamConsole:
    """What one console asks of the API: the 30 Hz stream, /status each second, /metrics every 2 s."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.stop = threading.Event()
        self.frames = 0
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._stream, self._polls)]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(5)

    def _stream(self) -> None:
        with (
            httpx.Client(base_url=self.url, timeout=10) as c,
            c.stream("GET", "/api/v1/console/stream", params={"rate_hz": 30}) as r,
        ):
            for line in r.iter_lines():
                if line.startswith("data: "):
                    json.loads(line[6:])
                    self.frames += 1
                if self.stop.is_set():
                    return

    def _polls(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as c:
            k = 0
            while not self.stop.wait(1.0):
                c.get("/api/v1/status").json()
                if k % 2 == 0:
                    c.get("/metrics").text  # noqa: B018
                k += 1


class BrowserConsole:
    def __init__(self, url: str) -> None:
        self.url = url
        self.driver = None

    def start(self) -> None:
        from tests.support.browser import start_chromium

        self.driver = start_chromium(1400, 1000)
        self.driver.get(self.url + "/console/")

    @property
    def frames(self) -> int:
        return int(self.driver.execute_script("return window.consoleState ? window.consoleState.frames : 0"))

    def close(self) -> None:
        if self.driver is not None:
            self.driver.quit()


def sample_phase(c: httpx.Client, seconds: float) -> dict:
    """Status windows seen during ``seconds``: p50 / p99 lateness (distinct windows), missed ticks per second."""
    windows: dict[int, tuple[float, float]] = {}
    first = last = None
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        st = c.get("/api/v1/status").json()
        cs = st.get("core_status") or {}
        loop = st.get("loop") or {}
        if cs:
            windows[cs["seq"]] = (loop["lateness_p50_us"], loop["lateness_p99_us"])
            point = (time.monotonic(), loop["missed_ticks"], loop["late_ticks"])
            first = first or point
            last = point
        time.sleep(0.5)
    dt = (last[0] - first[0]) if first and last and last[0] > first[0] else float("nan")
    return {
        "p50_us": [w[0] for w in windows.values()],
        "p99_us": [w[1] for w in windows.values()],
        "missed_per_s": (last[1] - first[1]) / dt if dt == dt else float("nan"),
        "late_per_s": (last[2] - first[2]) / dt if dt == dt else float("nan"),
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", choices=("stream", "browser"), default="stream")
    ap.add_argument("--consoles", type=int, default=2)
    ap.add_argument("--phase-s", type=float, default=15.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-console-"))
    udp, zport, http = free_udp_port(), free_tcp_port(), free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    cfg = tmp / "rig.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "rig": {"id": "rig1"},
                "board": {"host": "127.0.0.1", "port": udp},
                "emulator": {"host": "127.0.0.1", "port": udp, "robot_speed_mm_s": 250.0, "seed": 5},
                "zenoh": {"listen": [endpoint]},
                "core": {"calibration_store": str(tmp / "store")},
                "api": {"host": "127.0.0.1", "port": http, "state_dir": str(tmp / "state")},
            }
        )
    )
    url = f"http://127.0.0.1:{http}"
    phases: dict[str, list[dict]] = {"none": [], "consoles": []}
    frames = []
    with contextlib.ExitStack() as stack:
        stack.enter_context(
            spawn(stringpose_cmd("emulator", "--config", str(cfg), "--zenoh-connect", endpoint), tmp, "emulator")
        )
        core = stack.enter_context(spawn(stringpose_cmd("core", "--config", str(cfg)), tmp, "core"))
        api = stack.enter_context(
            spawn(stringpose_cmd("api", "--config", str(cfg)), tmp, "api", env={"STRINGPOSE_API_TOKEN": TOKEN})
        )
        wait_until(lambda: _ok(url + "/healthz"), 90, "API", api)
        c = stack.enter_context(httpx.Client(base_url=url, timeout=30))
        wait_until(lambda: c.get("/api/v1/status").json().get("homed") is not None, 90, "core status", core)
        jid = c.post("/api/v1/homing", json={"timeout_s": 60}, headers=AUTH).json()["id"]
        wait_until(lambda: c.get(f"/api/v1/jobs/{jid}").json()["state"] == "succeeded", 90, "homing", api)
        assert c.post("/api/v1/calibrations/paper-table2/activate", headers=AUTH).status_code == 200
        print(f"rig up and homed; {args.rounds} rounds of {args.phase_s:g} s per phase, consoles: {args.clients}")
        time.sleep(3.0)
        for k in range(args.rounds):
            phases["none"].append(sample_phase(c, args.phase_s))
            consoles = [(StreamConsole if args.clients == "stream" else BrowserConsole)(url) for _ in range(2)]
            consoles = consoles[: args.consoles]
            for con in consoles:
                con.start()
            time.sleep(2.0)  # the consoles settle (page load, first frames)
            f0 = [con.frames for con in consoles]
            t0 = time.monotonic()
            phases["consoles"].append(sample_phase(c, args.phase_s))
            rates = [(con.frames - f) / (time.monotonic() - t0) for con, f in zip(consoles, f0, strict=True)]
            frames.append(rates)
            for con in consoles:
                con.close()
            time.sleep(1.0)
            n, w = phases["none"][-1], phases["consoles"][-1]
            print(
                f"round {k + 1}: none p50 {statistics.median(n['p50_us']):.0f} p99 {statistics.median(n['p99_us']):.0f}"
                f" us missed {n['missed_per_s']:.1f}/s | consoles p50 {statistics.median(w['p50_us']):.0f} p99 "
                f"{statistics.median(w['p99_us']):.0f} us missed {w['missed_per_s']:.1f}/s | frames/s per console "
                f"{', '.join(f'{r:.1f}' for r in rates)}",
                flush=True,
            )

    def agg(name: str) -> dict:
        ps = phases[name]
        return {
            "lateness_p50_us_median": statistics.median(v for p in ps for v in p["p50_us"]),
            "lateness_p99_us_median": statistics.median(v for p in ps for v in p["p99_us"]),
            "missed_ticks_per_s_median": statistics.median(p["missed_per_s"] for p in ps),
            "late_ticks_per_s_median": statistics.median(p["late_per_s"] for p in ps),
        }

    none, cons = agg("none"), agg("consoles")

    def ratio(k: str) -> float | None:
        return None if not none[k] else cons[k] / none[k]

    out = {
        "bench": "console",
        "clients": args.clients,
        "consoles": args.consoles,
        "rounds": args.rounds,
        "phase_s": args.phase_s,
        "none": none,
        "consoles_open": cons,
        "frames_per_s_per_console_median": statistics.median(r for rs in frames for r in rs),
        "ratio_lateness_p50": ratio("lateness_p50_us_median"),
        "ratio_lateness_p99": ratio("lateness_p99_us_median"),
        "ratio_missed_ticks_per_s": ratio("missed_ticks_per_s_median"),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
