"""``stringpose router`` as a process, outside containers: two Zenoh clients meet through it (as every participant
of the compose rig does), ``healthcheck router`` sees it, and SIGTERM stops it cleanly."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from stringpose_client.session import open_session
from tests.support.processes import REPO, free_tcp_port

pytestmark = pytest.mark.integration


def test_clients_meet_through_the_router_and_sigterm_stops_it(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    log = tmp_path / "router.log"
    p = subprocess.Popen(
        [sys.executable, "-m", "stringpose.cli", "router", "-c", str(REPO / "docker/zenohd.json5"), "--listen", ep],
        stdout=open(log, "wb"),
        stderr=subprocess.STDOUT,
    )  # noqa: SIM115
    try:
        deadline = time.monotonic() + 60
        while "listening on" not in log.read_text():
            assert p.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        assert f"listening on {ep}; multicast scouting off" in log.read_text()
        hc = subprocess.run(
            [sys.executable, "-m", "stringpose.cli", "healthcheck", "router", "--zenoh-connect", ep, "--timeout", "20"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert hc.returncode == 0 and "Zenoh router" in hc.stdout, hc.stdout + hc.stderr
        # two clients (client mode needs a router: nothing would pass without it)
        got: list[bytes] = []
        arrived = threading.Event()
        sub_s = open_session("client", [ep])
        pub_s = open_session("client", [ep])
        try:
            sub_s.declare_subscriber(
                "stringpose/test/router", lambda s: (got.append(bytes(s.payload.to_bytes())), arrived.set())
            )
            pub = pub_s.declare_publisher("stringpose/test/router")
            deadline = time.monotonic() + 30
            while not arrived.is_set() and time.monotonic() < deadline:
                pub.put(b"through the router")
                arrived.wait(0.2)
            assert got and got[0] == b"through the router"
        finally:
            pub_s.close()
            sub_s.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0, log.read_text()
        assert "stringpose router: stopped" in log.read_text()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _catches(pid: int, sig: int) -> bool:
    """The process has a handler for ``sig`` (/proc: SigCgt)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


def test_watch_stops_on_sigterm(tmp_path):
    """The compose viewer (`stringpose watch` under the container's init): SIGTERM ends it as Ctrl-C does, instead
    of the engine having to SIGKILL it after its stop timeout."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "stringpose.cli", "router", "--listen", ep],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert "listening on" in router.stdout.readline()
        log = tmp_path / "watch.log"
        w = subprocess.Popen(
            [sys.executable, "-m", "stringpose.cli", "watch", "--zenoh-connect", ep, "--plain", "--wait", "600"],
            stdout=open(log, "wb"),
            stderr=subprocess.STDOUT,
        )  # noqa: SIM115
        try:
            deadline = time.monotonic() + 60  # until its SIGTERM handler is in place (it is still importing before)
            while not _catches(w.pid, signal.SIGTERM):
                assert w.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.1)
            time.sleep(1)  # connecting, then waiting for a first sample (no core: none comes)
            w.send_signal(signal.SIGTERM)
            assert w.wait(timeout=30) == 130, log.read_text()
            assert "stringpose watch: interrupted" in log.read_text()
        finally:
            if w.poll() is None:
                w.kill()
                w.wait()
    finally:
        router.terminate()
        router.wait(timeout=30)
